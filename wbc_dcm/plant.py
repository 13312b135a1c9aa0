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
from .robot import KINDS, RobotSpec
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


def push_body_id(model: mujoco.MjModel, spec: RobotSpec, name: str) -> int:
    """The MuJoCo body a push names: a body of the robot, or ``<left|right>_<kind>`` (a leg joint
    kind, e.g. ``right_hip_roll``) for the body that joint moves, the same on every robot."""
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if b >= 0:
        return b
    side, _, kind = name.partition("_")
    if side in ("left", "right") and kind in KINDS:
        joint = spec.leg_joints[(0 if side == "left" else 6) + KINDS.index(kind)]
        return int(model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])
    bodies = ", ".join(model.body(i).name for i in range(1, model.nbody))
    raise ConfigError(f"push.body: {name!r} is neither a body of {spec.name} nor <left|right>_<joint kind> "
                      f"({', '.join(KINDS)}); bodies: {bodies}")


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
        self.push_body, self.push_body_name = -1, ""
        if self.push is not None:
            self.push_body = push_body_id(self.model, spec, self.push.body)
            self.push_body_name = self.model.body(self.push_body).name  # (a generic name resolved)
        self.qadr = np.array([self.mj.qpos_adr[n] for n in spec.leg_joints])
        self.vadr = np.array([self.mj.dof_adr[n] for n in spec.leg_joints])
        self._s = {n: slice(a, a + d) for n, (a, d) in self.mj.sensor_adr.items()}
        self.total_mass = float(self.model.body_subtreemass[1])
        self._foot_or_world = np.zeros(self.model.nbody, dtype=bool)
        self._foot_or_world[0] = True
        self._foot_or_world[list(self.mj.all_foot_body_ids)] = True
        sa = self.mj.sensor_adr
        self._noise_scale = np.repeat([noise.encoder, noise.orientation, noise.gyro, noise.accel,
                                       noise.force, noise.torque, noise.force, noise.torque],
                                      [12, 3, 3, 3, 3, 3, 3, 3])
        self._noise_scale = np.concatenate([self._noise_scale, np.zeros(3)])  # 3 spare draws a tick (the stream of earlier versions)
        self._noise = np.empty((0, 30))
        self._add_idx = np.r_[0:12, 15:33]  # the additive noises of a 36-draw (see measure)
        self._bias = np.concatenate((np.zeros(12), self.gyro_bias, self.acc_bias, np.zeros(12)))
        self._noise_i = 0
        self._trunk_body = self.mj.frame_body_ids["trunk"]
        self._zero3 = np.zeros(3)
        self._ft_adr = sa["left_foot_force"][0]  # the four sole sensors are one block of 12
        ft_idx = [sa[f"{s}_{k}"][0] + i for s in SIDES for k in ("force", "torque") for i in range(3)]
        if ft_idx != list(range(self._ft_adr, self._ft_adr + 12)):
            raise ConfigError(f"{spec.name}: sole force/torque sensors are not contiguous in sensordata")
        self._push_point = np.asarray(self.push.point, dtype=float) if self.push is not None else None
        # the fields of a sample() row, in order, and their slices
        sizes = {"t": 1, "qpos": self.model.nq, "com": 3, "com_vel": 3, "feet_pos": 6, "feet_R": 18, "ft": 12,
                 "trunk_zz": 1, "push_point": 3}
        ends = np.cumsum(list(sizes.values())).tolist()
        self._row = {k: slice(e - n, e) for (k, n), e in zip(sizes.items(), ends)}
        self._sole_ids = [self.mj.frame_body_ids[s] for s in SIDES]
        # geoms whose contact with the floor is a fall (every colliding geom not on a foot)
        self._fall_geoms = frozenset(np.nonzero(~self._foot_or_world[self.model.geom_bodyid])[0].tolist())
        # views of the MjData arrays read every tick, made once (each attribute read of MjData makes
        # a new view: ~0.3 us); MjData's buffers never move
        d, (l, r), a, sd = self.data, self._sole_ids, self._ft_adr, self.data.sensordata
        self._t_buf = np.empty(1)
        self._sample_views = (self._t_buf, d.qpos, d.subtree_com[1], d.subtree_linvel[1], d.xpos[l], d.xpos[r],
                              d.xmat[l], d.xmat[r], sd[a : a + 12], d.xmat[self._trunk_body, 8:])
        self._readings = (d.qpos, sd[self._s["imu_gyro"]], sd[self._s["imu_acc"]], sd[a : a + 12])
        self._quat_view = sd[self._s["imu_quat"]]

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
        m, d = self.model, self.data
        d.ctrl[:] = ctrl
        # (switching the sensors off in all but the last step saves nothing measurable here: the
        # toggle costs more than they do)
        if self.push is None:
            mujoco.mj_step(m, d, n)
        else:
            for _ in range(n):
                self._apply_push()
                mujoco.mj_step(m, d)

    def _apply_push(self) -> None:
        b = self.push_body
        xf = self.data.xfrc_applied
        # the step integrates over [t, t + dt): push on while that interval overlaps the push
        if self.push_active(self.t + 0.5 * self.model.opt.timestep):
            p = self._push_point_world()
            f = np.asarray(self.push.force, dtype=float)
            xf[b, :3] = f
            xf[b, 3:] = _cross(p - self.data.xipos[b], f)
        else:
            xf[b] = 0.0

    # -- what the controller sees ----------------------------------------------------------
    def measure(self) -> Measurement:
        """The sensor readings now: encoders, gyro, accelerometer and the sole force-torque sensors,
        each with its per-run bias (gyro, accelerometer) and white noise ([noise]); no orientation
        (the controller estimates it from the gyro and the accelerometer)."""
        qpos, gyro, acc, ft = self._readings
        v = np.concatenate((qpos.take(self.qadr), gyro, acc, ft))
        v += self._bias
        v += self.rng.standard_normal(len(v)) * self._noise_scale[self._add_idx]
        force = {"left_foot": v[18:21], "right_foot": v[24:27]}
        torque = {"left_foot": v[21:24], "right_foot": v[27:30]}
        return Measurement(self.data.time, v[:12], v[12:15], v[15:18], force, torque)

    # -- the truth, for the runner ----------------------------------------------------------
    # Per control tick the runner keeps only :meth:`sample` (copies of the MuJoCo arrays the truth
    # is made of) and tests :meth:`fall_state`; :meth:`truth_series` turns the samples of a whole
    # run into CoM, feet, CoP ... arrays at once, :meth:`truth` one sample (the viewer's frames).
    # Kinematic quantities are those of the last physics step's forward pass (MuJoCo computes them
    # before integrating), as the sole force-torque readings are.
    def sample(self) -> np.ndarray:
        """One flat row, fields in the order of ``self._row``: t, qpos, CoM, CoM velocity, sole
        positions (left, right) and rotations (row-major), the true sole force-torque readings
        (left f, tau, right f, tau), the trunk's z.z (cosine of its tilt), the push point."""
        d = self.data
        mujoco.mj_subtreeVel(self.model, d)
        push_p = self._zero3 if self.push is None else self._push_point_world()
        self._t_buf[0] = d.time
        return np.concatenate((*self._sample_views, push_p))

    def _push_point_world(self) -> np.ndarray:
        """Where the push applies now (world, m): ``push.point`` in the pushed body's frame."""
        b, d = self.push_body, self.data
        return d.xpos[b] + d.xmat[b].reshape(3, 3).dot(self._push_point)

    def fall_state(self, row: np.ndarray) -> tuple[float, float, list[int]]:
        """Trunk tilt (rad, trunk z against world z) and CoM height (m) of a :meth:`sample` row, and
        the bodies other than the feet touching the ground now."""
        r = self._row
        return (math.acos(max(-1.0, min(1.0, float(row[r["trunk_zz"].start])))), float(row[r["com"].stop - 1]),
                self.non_foot_contacts())

    def truth_series(self, rows) -> dict:
        """The truth of K :meth:`sample` rows: ``t`` (K,), ``qpos`` (K, nq), ``com``, ``com_vel``
        (K, 3); ``feet_pos`` (K, 2, 3) and ``feet_R`` (K, 2, 3, 3) of the left and right sole frames;
        ``tilt`` (K,) of the trunk; ``fz`` (K, 2) normal forces (N, >= 0); ``cop`` (K, 2) of the
        true sole wrenches on the plane of the loaded soles (nan when no sole carries 1 N);
        ``push_point`` (K, 3), where the push applies (zeros without one)."""
        X = np.asarray(rows, dtype=float).reshape(len(rows), -1)
        K, r = len(X), self._row
        pos = X[:, r["feet_pos"]].reshape(K, 2, 3)
        R = X[:, r["feet_R"]].reshape(K, 2, 3, 3)
        ft = X[:, r["ft"]].reshape(K, 2, 6)  # per sole: force, torque (sole frame, minus the reaction)
        f = -np.einsum("ksij,ksj->ksi", R, ft[:, :, :3])  # the ground's reaction on each sole, world
        tau = -np.einsum("ksij,ksj->ksi", R, ft[:, :, 3:])
        loaded = f[:, :, 2] > 1.0
        F = np.where(loaded[:, :, None], f, 0.0).sum(axis=1)
        n = np.where(loaded[:, :, None], np.cross(pos, f) + tau, 0.0).sum(axis=1)
        zs = np.where(loaded, f[:, :, 2] * pos[:, :, 2], 0.0).sum(axis=1)
        ok = F[:, 2] > 1.0
        Fz = np.where(ok, F[:, 2], 1.0)
        z0 = zs / Fz
        cop = np.stack([(z0 * F[:, 0] - n[:, 1]) / Fz, (n[:, 0] + z0 * F[:, 1]) / Fz], axis=1)
        cop[~ok] = np.nan
        return {"t": X[:, 0], "qpos": X[:, r["qpos"]], "com": X[:, r["com"]], "com_vel": X[:, r["com_vel"]],
                "feet_pos": pos, "feet_R": R, "tilt": np.arccos(np.clip(X[:, r["trunk_zz"].start], -1.0, 1.0)),
                "fz": np.maximum(f[:, :, 2], 0.0), "cop": cop, "push_point": X[:, r["push_point"]]}

    def truth(self) -> Truth:
        """The truth now: one :meth:`sample` through :meth:`truth_series`, and the fall state."""
        row = self.sample()
        s = {k: a[0] for k, a in self.truth_series([row]).items()}
        tilt, _, touching = self.fall_state(row)
        feet = {side: (s["feet_pos"][i], s["feet_R"][i]) for i, side in enumerate(SIDES)}
        fz = {side: float(s["fz"][i]) for i, side in enumerate(SIDES)}
        return Truth(float(s["t"]), s["qpos"], s["com"], s["com_vel"], s["cop"], tilt, feet, fz, touching)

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
