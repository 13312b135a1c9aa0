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
        # the per-sensor tests below decide, as they do to name the failing sensor). Nested sums
        # (each the start value of the next) save the additions of separate sums.
        try:
            f, t = self.force, self.torque
            if math.isfinite(sum(self.q.tolist(), sum(self.imu_quat.tolist(), sum(self.gyro.tolist(), sum(
                    self.acc.tolist(), sum(f["left_foot"].tolist(), sum(f["right_foot"].tolist(), sum(
                        t["left_foot"].tolist(), sum(t["right_foot"].tolist()))))))))):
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
        n_ff = 7  # free flyer: position, quaternion (x y z w)
        # process() writes the encoders with a slice when they fill the rest of q in order (the usual case)
        self._q_leg = slice(n_ff, None) if self.idx_q.tolist() == list(range(n_ff, self.model.nq)) else self.idx_q
        self.frame_ids = {f: self.model.getFrameId(f) for f in ("trunk", *SIDES)}
        self._fid_t, self._fid_l, self._fid_r = (self.frame_ids[f] for f in ("trunk", *SIDES))
        self._kin_pos = pin.KinematicLevel.POSITION
        self.min_force = min_force
        self.mass = float(pin.computeTotalMass(self.model))

    def process(self, m: Measurement, stance: str, stance_pose: np.ndarray) -> Processed:
        """``stance``: the side whose world sole pose ``stance_pose`` (4x4) is taken as known."""
        # Small vectors in Python floats and as few numpy/Pinocchio calls as possible: at this size
        # each costs ~1 us of overhead, far more than its arithmetic.
        pin = self.pin
        model, data = self.model, self.data
        q = self.q
        try:  # (n,) arrays; else any array-like, as float
            qw, qx, qy, qz = m.imu_quat.tolist()
            b0, b1, b2 = m.acc.tolist()
        except AttributeError:
            qw, qx, qy, qz = np.asarray(m.imu_quat, float).tolist()
            b0, b1, b2 = np.asarray(m.acc, float).tolist()
        # free flyer at the origin, orientation wxyz_to_xyzw (scalar stores: cheaper than q[:7] = (...))
        q[0] = q[1] = q[2] = 0.0
        q[3], q[4], q[5], q[6] = qx, qy, qz, qw
        q[self._q_leg] = m.q
        pin.forwardKinematics(model, data, q)
        com = pin.centerOfMass(model, data, self._kin_pos, False)  # on the kinematics just computed
        # only the three frames used (updateFramePlacements would do all of them); .homogeneous is a
        # fresh array, the output
        Tl = pin.updateFramePlacement(model, data, self._fid_l).homogeneous
        Tr = pin.updateFramePlacement(model, data, self._fid_r).homogeneous
        trunk = pin.updateFramePlacement(model, data, self._fid_t).homogeneous
        (l00, l01, l02, lx), (l10, l11, l12, ly), (l20, l21, l22, lz), _ = Tl.tolist()
        (r00, r01, r02, rx), (r10, r11, r12, ry), (r20, r21, r22, rz), _ = Tr.tolist()
        tx, ty, tz = trunk.item(3), trunk.item(7), trunk.item(11)
        # the trunk's orientation is the IMU's; its position follows from the stance sole: translate
        # the whole kinematic picture so the stance sole lands on its known position (the sole's
        # measured orientation keeps its own tilt: we trust the IMU for orientation)
        if stance == "left_foot":
            ux, uy, uz = lx, ly, lz
        elif stance == "right_foot":
            ux, uy, uz = rx, ry, rz
        elif stance == "trunk":
            ux, uy, uz = tx, ty, tz
        else:
            raise KeyError(stance)
        sx, sy, sz = stance_pose.item(3) - ux, stance_pose.item(7) - uy, stance_pose.item(11) - uz
        lx, ly, lz, rx, ry, rz = lx + sx, ly + sy, lz + sz, rx + sx, ry + sy, rz + sz
        # (scalar stores: cheaper than one T[:3, 3] = (...) slice assignment)
        Tl[0, 3], Tl[1, 3], Tl[2, 3] = lx, ly, lz
        Tr[0, 3], Tr[1, 3], Tr[2, 3] = rx, ry, rz
        trunk[0, 3], trunk[1, 3], trunk[2, 3] = tx + sx, ty + sy, tz + sz
        # sole wrenches -> CoP on the plane of the loaded soles; the ground reaction is minus the
        # reading, rotated to the world (f = -R f_s, tau = -R tau_s; Python floats, both soles
        # written out), its moment about the world origin n = o x f + tau
        a0, a1, a2 = m.force["left_foot"].tolist()
        t0, t1, t2 = m.torque["left_foot"].tolist()
        f0 = -(l00 * a0 + l01 * a1 + l02 * a2)
        f1 = -(l10 * a0 + l11 * a1 + l12 * a2)
        f2 = -(l20 * a0 + l21 * a1 + l22 * a2)
        fz_l = 0.0 if f2 < 0.0 else f2  # max(f2, 0.0)
        if fz_l > 0:  # (x - y below is x + (-y): the same rounding as adding tau = -R tau_s)
            Fx, Fy, Fz = f0, f1, f2
            nx = (ly * f2 - lz * f1) - (l00 * t0 + l01 * t1 + l02 * t2)
            ny = (lz * f0 - lx * f2) - (l10 * t0 + l11 * t1 + l12 * t2)
            zsum = fz_l * lz
        else:
            Fx = Fy = Fz = nx = ny = zsum = 0.0
        a0, a1, a2 = m.force["right_foot"].tolist()
        t0, t1, t2 = m.torque["right_foot"].tolist()
        f0 = -(r00 * a0 + r01 * a1 + r02 * a2)
        f1 = -(r10 * a0 + r11 * a1 + r12 * a2)
        f2 = -(r20 * a0 + r21 * a1 + r22 * a2)
        fz_r = 0.0 if f2 < 0.0 else f2
        if fz_r > 0:
            Fx, Fy, Fz = Fx + f0, Fy + f1, Fz + f2
            nx = nx + ((ry * f2 - rz * f1) - (r00 * t0 + r01 * t1 + r02 * t2))
            ny = ny + ((rz * f0 - rx * f2) - (r10 * t0 + r11 * t1 + r12 * t2))
            zsum += fz_r * rz
        valid = Fz > self.min_force
        if valid:
            z0 = zsum / Fz
            cop_x, cop_y = (z0 * Fx - ny) / Fz, (nx + z0 * Fy) / Fz
        else:
            cop_x = cop_y = math.nan
        # trunk acceleration in the world (quat_wxyz_to_R, inlined)
        nrm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        w, x, y, z = qw / nrm, qx / nrm, qy / nrm, qz / nrm
        cx, cy, cz = com.tolist()
        cx, cy, cz = cx + sx, cy + sy, cz + sz
        if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(cz)):
            raise StateError(f"t={m.t:.3f} s: kinematic CoM is not finite")
        # one buffer, three disjoint views: CoM, CoP, acceleration (one allocation instead of three)
        out = np.array((cx, cy, cz, cop_x, cop_y,
                        (1 - 2 * (y * y + z * z)) * b0 + 2 * (x * y - w * z) * b1 + 2 * (x * z + w * y) * b2,
                        2 * (x * y + w * z) * b0 + (1 - 2 * (x * x + z * z)) * b1 + 2 * (y * z - w * x) * b2,
                        2 * (x * z - w * y) * b0 + 2 * (y * z + w * x) * b1 + (1 - 2 * (x * x + y * y)) * b2 - 9.81))
        return Processed(out[0:3], {"left_foot": Tl, "right_foot": Tr}, trunk, {"left_foot": fz_l, "right_foot": fz_r},
                         out[3:5], bool(valid), out[5:8])
