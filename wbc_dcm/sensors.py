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

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import StateError
from .robot import RobotSpec, pin_model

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
        # Fast path: one Python sum over every reading is finite iff all are (or on overflow, when
        # the per-sensor tests below decide, as they do to name the failing sensor).
        try:
            total = sum(self.q.tolist()) + sum(self.imu_quat.tolist()) + sum(self.gyro.tolist()) + sum(self.acc.tolist())
            for s in SIDES:
                total += sum(self.force[s].tolist()) + sum(self.torque[s].tolist())
            if math.isfinite(total):
                return
        except (AttributeError, TypeError):  # not float arrays: the general tests below
            pass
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
        self._fid_t, self._fid_l, self._fid_r = (self.frame_ids[f] for f in ("trunk", *SIDES))
        self._kin_pos = pin.KinematicLevel.POSITION
        self.min_force = min_force
        self.mass = float(pin.computeTotalMass(self.model))

    def process(self, m: Measurement, stance: str, stance_pose: np.ndarray) -> Processed:
        """``stance``: the side whose world sole pose ``stance_pose`` (4x4) is taken as known."""
        pin = self.pin
        model, data = self.model, self.data
        q = self.q
        q[:3] = 0.0
        qw, qx, qy, qz = np.asarray(m.imu_quat, float).tolist()
        q[3:7] = (qx, qy, qz, qw)  # wxyz_to_xyzw
        q[self.idx_q] = m.q
        pin.forwardKinematics(model, data, q)
        com = pin.centerOfMass(model, data, self._kin_pos, False)  # on the kinematics just computed
        # only the three frames used (updateFramePlacements would do all of them)
        Tl = pin.updateFramePlacement(model, data, self._fid_l).homogeneous
        Tr = pin.updateFramePlacement(model, data, self._fid_r).homogeneous
        trunk = pin.updateFramePlacement(model, data, self._fid_t).homogeneous
        # the trunk's orientation is the IMU's; its position follows from the stance sole: translate
        # the whole kinematic picture so the stance sole lands on its known position (the sole's
        # measured orientation keeps its own tilt: we trust the IMU for orientation)
        Ts = {"left_foot": Tl, "right_foot": Tr, "trunk": trunk}[stance]
        px, py, pz = stance_pose[:3, 3].tolist()
        ux, uy, uz = Ts[:3, 3].tolist()
        sx, sy, sz = px - ux, py - uy, pz - uz
        feet = {}
        # sole wrenches -> CoP on the plane of the loaded soles (Python floats: 3-vectors)
        Fx = Fy = Fz = 0.0
        nx = ny = nz = 0.0
        fz = {}
        zsum = 0.0
        for side, T in (("left_foot", Tl), ("right_foot", Tr)):
            (r00, r01, r02, ox), (r10, r11, r12, oy), (r20, r21, r22, oz), _ = T.tolist()
            ox, oy, oz = ox + sx, oy + sy, oz + sz
            T[:3, 3] = (ox, oy, oz)
            feet[side] = T
            a0, a1, a2 = m.force[side].tolist()
            f0 = -(r00 * a0 + r01 * a1 + r02 * a2)
            f1 = -(r10 * a0 + r11 * a1 + r12 * a2)
            f2 = -(r20 * a0 + r21 * a1 + r22 * a2)
            a0, a1, a2 = m.torque[side].tolist()
            t0 = -(r00 * a0 + r01 * a1 + r02 * a2)
            t1 = -(r10 * a0 + r11 * a1 + r12 * a2)
            t2 = -(r20 * a0 + r21 * a1 + r22 * a2)
            fzs = max(f2, 0.0)
            fz[side] = fzs
            if fzs > 0:
                Fx, Fy, Fz = Fx + f0, Fy + f1, Fz + f2
                nx = nx + ((oy * f2 - oz * f1) + t0)
                ny = ny + ((oz * f0 - ox * f2) + t1)
                nz = nz + ((ox * f1 - oy * f0) + t2)
                zsum += fzs * oz
        ux, uy, uz = trunk[:3, 3].tolist()
        trunk[:3, 3] = (ux + sx, uy + sy, uz + sz)
        valid = Fz > self.min_force
        if valid:
            z0 = zsum / Fz
            cop = np.array(((z0 * Fx - ny) / Fz, (nx + z0 * Fy) / Fz))
        else:
            cop = np.full(2, np.nan)
        # trunk acceleration in the world (quat_wxyz_to_R, inlined)
        nrm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        w, x, y, z = qw / nrm, qx / nrm, qy / nrm, qz / nrm
        b0, b1, b2 = np.asarray(m.acc, float).tolist()
        acc_world = np.array((
            (1 - 2 * (y * y + z * z)) * b0 + 2 * (x * y - w * z) * b1 + 2 * (x * z + w * y) * b2,
            2 * (x * y + w * z) * b0 + (1 - 2 * (x * x + z * z)) * b1 + 2 * (y * z - w * x) * b2,
            2 * (x * z - w * y) * b0 + 2 * (y * z + w * x) * b1 + (1 - 2 * (x * x + y * y)) * b2 - 9.81,
        ))
        cx, cy, cz = com.tolist()
        cx, cy, cz = cx + sx, cy + sy, cz + sz
        if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(cz)):
            raise StateError(f"t={m.t:.3f} s: kinematic CoM is not finite")
        return Processed(np.array((cx, cy, cz)), feet, trunk, fz, cop, bool(valid), acc_world)
