"""What the controller is allowed to see: simulated sensor readings, and their first processing.

:class:`Measurement` is filled by the plant (noise included) and read by the controller; nothing else
of the plant crosses over. Frames and signs:

- ``q`` (12,): leg joint encoders (rad), in ``RobotSpec.leg_joints`` order.
- ``imu_quat`` (4,): trunk orientation in the world, ``w x y z`` (MuJoCo order).
- ``gyro`` (3,): trunk angular velocity in the trunk (IMU site) frame, rad/s.
- ``acc`` (3,): specific force in the trunk frame, m/s^2 (reads +9.81 along world z at rest).
- ``force``/``torque`` ``{"left_foot", "right_foot"}`` (3,): sole force-torque sensor readings in
  the sole frame, about the sole centre; the ground reaction on the foot is *minus* the reading.

:class:`SensorProcessor` turns a measurement into world-frame quantities with the Pinocchio model:
the kinematic CoM anchored on the stance sole (whose world pose the controller knows from its own
footstep plan and touchdown detection), the CoP from the sole wrenches, and the trunk acceleration.
Controller side: numpy + pinocchio only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import StateError
from .robot import RobotSpec, pin_model, wxyz_to_xyzw

SIDES = ("left_foot", "right_foot")


@dataclass
class Measurement:
    t: float
    q: np.ndarray
    imu_quat: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    force: dict = field(default_factory=dict)
    torque: dict = field(default_factory=dict)

    def check(self) -> None:
        for name in ("q", "imu_quat", "gyro", "acc"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise StateError(f"t={self.t:.3f} s: sensor {name} is not finite")
        for s in SIDES:
            if not (np.all(np.isfinite(self.force[s])) and np.all(np.isfinite(self.torque[s]))):
                raise StateError(f"t={self.t:.3f} s: force-torque sensor {s} is not finite")


def quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Processed:
    """World-frame quantities derived from one measurement."""

    com: np.ndarray  # (3,) kinematic CoM
    feet: dict  # side -> 4x4 world pose of the sole frame (kinematics, anchored on the stance sole)
    trunk: np.ndarray  # 4x4 world pose of the trunk frame
    fz: dict  # side -> normal ground reaction (N), >= 0
    cop: np.ndarray  # (2,) CoP from the sole wrenches (valid if fz total > threshold)
    cop_valid: bool
    acc_world: np.ndarray  # (3,) trunk linear acceleration, world, gravity removed


class SensorProcessor:
    """Encoders + IMU + sole force-torque -> CoM, sole and trunk poses, CoP (world frame)."""

    def __init__(self, spec: RobotSpec, min_force: float = 30.0):
        import pinocchio as pin

        self.pin = pin
        self.spec = spec
        self.model = pin_model(spec)
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        self.idx_q = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in spec.leg_joints])
        self.frame_ids = {f: self.model.getFrameId(f) for f in ("trunk", *SIDES)}
        self.min_force = min_force
        self.mass = float(pin.computeTotalMass(self.model))

    def process(self, m: Measurement, stance: str, stance_pose: np.ndarray) -> Processed:
        """``stance``: the side whose world sole pose ``stance_pose`` (4x4) is taken as known."""
        pin = self.pin
        q = self.q
        q[:3] = 0.0
        q[3:7] = wxyz_to_xyzw(m.imu_quat)
        q[self.idx_q] = m.q
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        com = pin.centerOfMass(self.model, self.data, q, False)
        oMf = {f: self.data.oMf[i] for f, i in self.frame_ids.items()}
        # the trunk's orientation is the IMU's; its position follows from the stance sole: translate
        # the whole kinematic picture so the stance sole lands on its known position (the sole's
        # measured orientation keeps its own tilt: we trust the IMU for orientation)
        shift = stance_pose[:3, 3] - oMf[stance].translation
        feet = {}
        for s in SIDES:
            T = oMf[s].homogeneous.copy()
            T[:3, 3] += shift
            feet[s] = T
        trunk = oMf["trunk"].homogeneous.copy()
        trunk[:3, 3] += shift
        # sole wrenches -> CoP on the plane of the loaded soles
        F = np.zeros(3)
        n = np.zeros(3)
        fz = {}
        zsum = 0.0
        for s in SIDES:
            R = feet[s][:3, :3]
            o = feet[s][:3, 3]
            f = -R @ m.force[s]
            tau = -R @ m.torque[s]
            fz[s] = max(float(f[2]), 0.0)
            if fz[s] > 0:
                F += f
                n += np.array([o[1] * f[2] - o[2] * f[1], o[2] * f[0] - o[0] * f[2], o[0] * f[1] - o[1] * f[0]]) + tau
                zsum += fz[s] * o[2]
        valid = F[2] > self.min_force
        if valid:
            z0 = zsum / F[2]
            cop = np.array([(z0 * F[0] - n[1]) / F[2], (n[0] + z0 * F[1]) / F[2]])
        else:
            cop = np.full(2, np.nan)
        Rt = quat_wxyz_to_R(m.imu_quat)
        acc_world = Rt @ m.acc - np.array([0.0, 0.0, 9.81])
        c = com + shift
        if not np.all(np.isfinite(c)):
            raise StateError(f"t={m.t:.3f} s: kinematic CoM is not finite")
        return Processed(c, feet, trunk, fz, cop, bool(valid), acc_world)
