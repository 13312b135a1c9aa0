"""What the controller is allowed to see: simulated sensor readings, and their first processing.

:class:`Measurement` is filled by the plant (noise included) and read by the controller; nothing else
of the plant crosses over. Frames and signs:

- ``q`` (12,): leg joint encoders (rad), in ``RobotSpec.leg_joints`` order.
- ``gyro`` (3,): trunk angular velocity in the trunk (IMU site) frame, rad/s.
- ``acc`` (3,): specific force in the trunk frame, m/s^2 (reads +9.81 along world z at rest).
- ``force``/``torque`` ``{"left_foot", "right_foot"}`` (3,): sole force-torque sensor readings in
  the sole frame, about the sole centre; the ground reaction on the foot is *minus* the reading.

There is no orientation reading: :class:`SensorProcessor` estimates the trunk's attitude from the
gyro and the accelerometer (:mod:`wbc_dcm.attitude`; the yaw is the gyro's integral and drifts),
then turns the measurement into world-frame quantities with the Pinocchio model: the kinematic CoM
anchored on the stance sole (whose world pose the controller knows from its own footstep plan and
touchdown detection), the sole poses, the CoP from the sole wrenches (:func:`cop_from_wrenches`),
and the trunk acceleration. Controller side: numpy + pinocchio only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .attitude import AttitudeFilter
from .config import EstimatorConfig
from .errors import StateError
from .lipm import GRAVITY
from .robot import RobotSpec, pin_model

SIDES = ("left_foot", "right_foot")
_FRAMES = ("trunk", *SIDES)
_GRAVITY = np.array([0.0, 0.0, GRAVITY])  # world frame


@dataclass
class Measurement:
    t: float
    q: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    force: dict = field(default_factory=dict)
    torque: dict = field(default_factory=dict)

    def check(self) -> None:
        """StateError naming the first sensor with a non-finite reading (one test of all the
        readings at once; the per-sensor search runs only when it fails)."""
        readings = (self.q, self.gyro, self.acc, *(self.force[s] for s in SIDES), *(self.torque[s] for s in SIDES))
        if np.isfinite(np.concatenate(readings, axis=None)).all():
            return
        for name in ("q", "gyro", "acc"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise StateError(f"t={self.t:.3f} s: sensor {name} is not finite")
        for s in SIDES:
            if not (np.all(np.isfinite(self.force[s])) and np.all(np.isfinite(self.torque[s]))):
                raise StateError(f"t={self.t:.3f} s: force-torque sensor {s} is not finite")


def cop_from_wrenches(soles: dict, force: dict, torque: dict, min_force: float) -> tuple[np.ndarray, dict]:
    """The CoP of the ground reactions on the soles.

    ``soles``: side -> world pose (pin.SE3) of the sole frame; ``force``/``torque``: side -> the sole
    sensor's reading (sole frame, about the sole centre; the reaction is minus the reading).
    Each loaded sole's reaction is carried to the world origin (``SE3.act``), the wrenches summed
    to (F, n), and the CoP is the point of the plane z = z0 (the loaded soles' heights weighted by
    their normal forces) where the total moment has no horizontal part:

        p_x = (z0 F_x - n_y) / F_z,   p_y = (n_x + z0 F_y) / F_z.

    Returns (p (3,): x, y, z0, all nan when F_z <= min_force; side -> normal reaction >= 0 [N]).
    """
    total, z_weighted = pin.Force.Zero(), 0.0
    fz = {}
    for s in SIDES:
        w = -soles[s].act(pin.Force(np.asarray(force[s], dtype=float), np.asarray(torque[s], dtype=float)))
        fz[s] = max(float(w.linear[2]), 0.0)
        if fz[s] > 0.0:
            total += w
            z_weighted += fz[s] * soles[s].translation[2]
    (Fx, Fy, Fz), (nx, ny, _) = total.linear.tolist(), total.angular.tolist()
    if not Fz > min_force:
        return np.full(3, np.nan), fz
    z0 = z_weighted / Fz
    return np.array([(z0 * Fx - ny) / Fz, (nx + z0 * Fy) / Fz, z0]), fz


@dataclass
class Processed:
    """World-frame quantities derived from one measurement."""

    com: np.ndarray  # (3,) kinematic CoM
    feet: dict  # side -> 4x4 world pose of the sole frame (kinematics, anchored on the stance sole)
    trunk: np.ndarray  # 4x4 world pose of the trunk frame (orientation: the attitude filter's)
    fz: dict  # side -> normal ground reaction (N), >= 0
    cop: np.ndarray  # (2,) CoP from the sole wrenches (valid if fz total > threshold)
    cop_valid: bool
    cop_z: float  # height of the CoP's plane (the loaded soles'); the stance sole's when no CoP
    acc_world: np.ndarray  # (3,) trunk linear acceleration, world, gravity removed


class SensorProcessor:
    """Encoders + IMU + sole force-torque -> attitude, CoM, sole and trunk poses, CoP (world frame).

    Args:
        spec: the robot.
        dt: processing period [s] (the attitude filter's step).
        yaw0: the trunk's initial yaw [rad] (the scenario's walking direction).
        config: the attitude filter's gains and the CoP's minimum force (EstimatorConfig).
        ground_known: the stance footsteps' tilts come from a known height map; False (blind), the
            standing sole corrects the filter's roll and pitch with the gravity gain ``attitude_kp`` at
            most, its heading with ``attitude_kinematic`` (:mod:`wbc_dcm.attitude`, ``kinematic_tilt``).
    """

    def __init__(self, spec: RobotSpec, dt: float = 0.005, yaw0: float = 0.0, config: EstimatorConfig | None = None,
                 ground_known: bool = True):
        cfg = EstimatorConfig() if config is None else config
        self.spec = spec
        self.model = pin_model(spec)
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        self.idx_q = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in spec.leg_joints])
        self.frame_ids = {f: self.model.getFrameId(f) for f in _FRAMES}
        self.min_force = cfg.cop_min_force
        self.mass = float(pin.computeTotalMass(self.model))
        self.yaw0 = float(yaw0)
        self.attitude = AttitudeFilter(dt, cfg.attitude_kp, cfg.attitude_ki, cfg.attitude_gate,
                                       cfg.attitude_max_error, cfg.attitude_start_age, cfg.attitude_kinematic,
                                       None if ground_known else min(cfg.attitude_kp, cfg.attitude_kinematic))

    def process(self, m: Measurement, stance: str, stance_pose: np.ndarray, stance_loaded: bool = False,
                still: bool = False) -> Processed:
        """``stance``: the frame (a sole, or ``"trunk"``) whose world pose ``stance_pose`` (4x4) is
        taken as known: its position anchors the kinematic picture; with ``stance_loaded`` (a sole
        carrying load) its orientation also corrects the attitude filter (:mod:`wbc_dcm.attitude`);
        ``still``: the feet stand still (the standing start), so the filter calibrates the gyro's bias."""
        stance_pose = np.asarray(stance_pose, dtype=float)
        q = self.q
        q[:7] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # the picture in the root's frame first
        q[self.idx_q] = m.q
        com_root = pin.centerOfMass(self.model, self.data, q)  # (runs the forward kinematics)
        pin.updateFramePlacements(self.model, self.data)
        anchor = self.data.oMf[self.frame_ids[stance]]  # (KeyError for a frame that is not one of _FRAMES)
        R_kin = None
        if stance_loaded and stance != "trunk":
            R_kin = stance_pose[:3, :3] @ anchor.rotation.T
        if self.attitude.initialised:
            R = self.attitude.update(m.gyro, m.acc, R_kin, still)
        else:
            self.attitude.reset(m.acc, self.yaw0, R_kin)
            R = self.attitude.R
        # the world picture: turned by the attitude, translated so the stance frame lands on its
        # known position
        shift = stance_pose[:3, 3] - R @ anchor.translation
        world = pin.SE3(R, shift)
        oMf = {f: world * self.data.oMf[i] for f, i in self.frame_ids.items()}
        com = R @ com_root + shift
        if not np.isfinite(com).all():
            raise StateError(f"t={m.t:.3f} s: kinematic CoM is not finite")
        cop, fz = cop_from_wrenches({s: oMf[s] for s in SIDES}, m.force, m.torque, self.min_force)
        valid = bool(np.isfinite(cop).all())
        acc_world = R @ np.asarray(m.acc, dtype=float) - _GRAVITY
        return Processed(com=com, feet={s: oMf[s].homogeneous for s in SIDES}, trunk=oMf["trunk"].homogeneous,
                         fz=fz, cop=cop[:2], cop_valid=valid,
                         cop_z=float(cop[2]) if valid else float(oMf[stance].translation[2]), acc_world=acc_world)
