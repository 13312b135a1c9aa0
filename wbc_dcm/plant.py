"""The physics plant: MuJoCo at ``sim.dt`` (1 kHz, ``implicitfast`` integrator), position servos.

The plant owns the truth. It gives the controller only :class:`~wbc_dcm.sensors.Measurement` (with
seeded noise and per-run biases, see ``[noise]`` of the scenario) and takes only joint position
targets. The runner reads :meth:`MujocoPlant.truth` for logging and fall detection, never the
controller. Pushes (``[push]``) are external forces on a named body at a point, applied through
``xfrc_applied``.

Swappable: anything with ``reset/step/measure/truth`` and the same types can replace it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .config import NoiseConfig, PushConfig
from .errors import ConfigError, StateError
from .mujoco_model import MjRobot, build_model
from .robot import RobotSpec
from .sensors import SIDES, Measurement, quat_wxyz_to_R


@dataclass
class Truth:
    t: float
    qpos: np.ndarray
    com: np.ndarray  # (3,)
    com_vel: np.ndarray  # (3,)
    cop: np.ndarray  # (2,) from the true sole wrenches (nan when airborne)
    tilt: float  # rad, angle between trunk z and world z
    feet: dict  # side -> (position (3,), R (3, 3)) of the sole frames
    fz: dict  # side -> true normal force (N)
    non_foot_contacts: list


def _cross(a, b) -> np.ndarray:
    """3-vector cross product (numpy's is ~100 us for one pair here)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _small_rotation(v: np.ndarray) -> tuple:
    """Unit quaternion (w, x, y, z) of the rotation vector ``v`` (rad)."""
    x, y, z = v.tolist()
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-15:
        return (1.0, 0.0, 0.0, 0.0)
    k = math.sin(a / 2) / a
    return (math.cos(a / 2), k * x, k * y, k * z)


def _quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a.tolist()
    w2, x2, y2, z2 = b
    return np.array(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        )
    )


class MujocoPlant:
    """MuJoCo model of a robot with noisy sensors and optional pushes."""

    def __init__(
        self,
        spec: RobotSpec,
        noise: NoiseConfig,
        rng: np.random.Generator,
        terrain=None,
        push: PushConfig | None = None,
        dt: float = 0.001,
    ):
        self.spec = spec
        self.mj: MjRobot = build_model(spec, terrain)
        self.model = self.mj.model
        self.model.opt.timestep = dt
        self.data = mujoco.MjData(self.model)
        self.noise = noise
        self.rng = rng
        self.gyro_bias = rng.normal(0.0, noise.gyro_bias, 3)
        self.acc_bias = rng.normal(0.0, noise.accel_bias, 3)
        self.push = push if (push is not None and push.enabled) else None
        self.push_body = -1
        if self.push is not None:
            self.push_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, self.push.body)
            if self.push_body < 0:
                bodies = ", ".join(self.model.body(i).name for i in range(1, self.model.nbody))
                raise ConfigError(f"push.body: {self.push.body!r} is not a body of {spec.name}; bodies: {bodies}")
        self.qadr = np.array([self.mj.qpos_adr[n] for n in spec.leg_joints])
        self.vadr = np.array([self.mj.dof_adr[n] for n in spec.leg_joints])
        self._s = {n: slice(a, a + d) for n, (a, d) in self.mj.sensor_adr.items()}
        self.total_mass = float(self.model.body_subtreemass[1])
        self._foot_or_world = np.zeros(self.model.nbody, dtype=bool)
        self._foot_or_world[0] = True
        self._foot_or_world[list(self.mj.all_foot_body_ids)] = True
        self._sole_bodies = {s: self.mj.frame_body_ids[s] for s in SIDES}
        sa = self.mj.sensor_adr
        self._ft_idx = np.concatenate([np.arange(sa[f"{s}_{k}"][0], sa[f"{s}_{k}"][0] + 3)
                                       for s in SIDES for k in ("force", "torque")])
        self._noise_scale = np.repeat([noise.encoder, noise.orientation, noise.gyro, noise.accel,
                                       noise.force, noise.torque, noise.force, noise.torque],
                                      [12, 3, 3, 3, 3, 3, 3, 3])
        self._noise_scale = np.concatenate([self._noise_scale, np.zeros(3)])  # 3 spare draws a tick (the stream of earlier versions)
        self._noise = np.empty((0, 36))
        self._noise_i = 0
        self._trunk_body = self.mj.frame_body_ids["trunk"]
        self._sole_ids = [self.mj.frame_body_ids[s] for s in SIDES]
        # geoms whose contact with the floor is a fall (every colliding geom not on a foot)
        self._fall_geoms = frozenset(np.nonzero(~self._foot_or_world[self.model.geom_bodyid])[0].tolist())

    # -- state ------------------------------------------------------------------------------
    def reset(self, qpos: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.ctrl[:] = qpos[self.qadr]
        mujoco.mj_forward(self.model, self.data)

    def settle(self, duration: float) -> None:
        """Let the robot come to rest on its soles holding its posture, then restart the clock at 0.

        Placed with the soles exactly on the ground, soft contacts let the robot sink a little and
        bounce (both soles unloaded ~20 ms after the start, measured); the controller then starts
        from a hop. Settling first gives it the standing robot the scenario describes.
        """
        ctrl = self.data.ctrl.copy()
        for _ in range(int(round(duration / self.model.opt.timestep))):
            self.data.ctrl[:] = ctrl
            mujoco.mj_step(self.model, self.data)
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)

    @property
    def t(self) -> float:
        return float(self.data.time)

    def push_active(self, t: float | None = None) -> bool:
        t = self.t if t is None else t
        return self.push is not None and self.push.time <= t < self.push.time + self.push.duration

    def step(self, ctrl: np.ndarray, n: int = 1) -> None:
        """Hold the joint targets ``ctrl`` (12,) for ``n`` physics steps."""
        ctrl = np.asarray(ctrl, dtype=float)
        if not math.isfinite(sum(ctrl.tolist())) and not np.all(np.isfinite(ctrl)):  # (the sum: 1 us)
            raise StateError(f"t={self.t:.3f} s: non-finite joint command refused by the plant")
        self.data.ctrl[:] = ctrl
        if self.push is None:
            mujoco.mj_step(self.model, self.data, n)
            return
        for _ in range(n):
            self._apply_push()
            mujoco.mj_step(self.model, self.data)

    def _apply_push(self) -> None:
        b = self.push_body
        xf = self.data.xfrc_applied
        # the step integrates over [t, t + dt): push on while that interval overlaps the push
        if self.push_active(self.t + 0.5 * self.model.opt.timestep):
            R = self.data.xmat[b].reshape(3, 3)
            p = self.data.xpos[b] + R @ np.asarray(self.push.point)
            f = np.asarray(self.push.force, dtype=float)
            xf[b, :3] = f
            xf[b, 3:] = _cross(p - self.data.xipos[b], f)
        else:
            xf[b] = 0.0

    # -- what the controller sees ----------------------------------------------------------
    def measure(self) -> Measurement:
        d, nz = self.data, self.noise
        sd = d.sensordata
        # 36 standard normals a tick: 12 encoders, 3 orientation, 3 gyro, 3 accel, 2 x (3 force +
        # 3 torque), 3 spare; drawn 256 ticks at a time (the same stream as one draw a tick)
        if self._noise_i >= len(self._noise):
            self._noise = self.rng.standard_normal((256, 36)) * self._noise_scale
            self._noise_i = 0
        e = self._noise[self._noise_i]
        self._noise_i += 1
        q = d.qpos[self.qadr] + e[:12]
        s = self._s
        quat = _quat_mul(sd[s["imu_quat"]], _small_rotation(e[12:15]))
        gyro = sd[s["imu_gyro"]] + self.gyro_bias + e[15:18]
        acc = sd[s["imu_acc"]] + self.acc_bias + e[18:21]
        ft = sd[self._ft_idx] + e[21:33]
        force = {"left_foot": ft[0:3], "right_foot": ft[6:9]}
        torque = {"left_foot": ft[3:6], "right_foot": ft[9:12]}
        return Measurement(d.time, q, quat, gyro, acc, force, torque)

    # -- the truth, for the runner ----------------------------------------------------------
    def truth(self) -> Truth:
        m, d = self.model, self.data
        com = d.subtree_com[1].copy()
        mujoco.mj_subtreeVel(m, d)
        cvel = d.subtree_linvel[1].copy()  # CoM velocity of the whole robot
        tilt = math.acos(max(-1.0, min(1.0, float(d.xmat[self._trunk_body, 8]))))  # trunk z . world z
        feet, fz = {}, {}
        # CoP of the true sole wrenches, on the plane of the loaded soles (Python floats: 3-vectors)
        Fx = Fy = Fz = nx = ny = zsum = 0.0
        ft = d.sensordata[self._ft_idx].tolist()
        for i, (side, b) in enumerate(zip(SIDES, self._sole_ids)):
            o = d.xpos[b].copy()
            R = d.xmat[b].reshape(3, 3).copy()
            feet[side] = (o, R)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = d.xmat[b].tolist()
            ox, oy, oz = o.tolist()
            a0, a1, a2, t0, t1, t2 = ft[6 * i : 6 * i + 6]  # readings: minus the reaction, sole frame
            f0 = -(r00 * a0 + r01 * a1 + r02 * a2)
            f1 = -(r10 * a0 + r11 * a1 + r12 * a2)
            f2 = -(r20 * a0 + r21 * a1 + r22 * a2)
            fz[side] = max(f2, 0.0)
            if f2 > 1.0:
                Fx, Fy, Fz = Fx + f0, Fy + f1, Fz + f2
                nx += (oy * f2 - oz * f1) - (r00 * t0 + r01 * t1 + r02 * t2)
                ny += (oz * f0 - ox * f2) - (r10 * t0 + r11 * t1 + r12 * t2)
                zsum += f2 * oz
        if Fz > 1.0:
            z0 = zsum / Fz
            cop = np.array(((z0 * Fx - ny) / Fz, (nx + z0 * Fy) / Fz))
        else:
            cop = np.full(2, np.nan)
        return Truth(d.time, d.qpos.copy(), com, cvel, cop, tilt, feet, fz, self.non_foot_contacts())

    def non_foot_contacts(self) -> list[int]:
        """Bodies other than the feet touching the ground (vectorised over the contact list)."""
        n = self.data.ncon
        if n == 0:
            return []
        c = self.data.contact
        if self._fall_geoms.isdisjoint(c.geom1.tolist()) and self._fall_geoms.isdisjoint(c.geom2.tolist()):
            return []  # the usual case: feet only
        g = c.geom[:n]
        b = self.model.geom_bodyid[g]
        bad = (g[:, ::-1] == self.mj.floor_geom_id) & ~self._foot_or_world[b]
        return sorted(set(b[bad].tolist()))

    def trunk_R(self) -> np.ndarray:
        return quat_wxyz_to_R(self.data.xquat[self.mj.frame_body_ids["trunk"]])
