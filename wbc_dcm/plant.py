"""The physics plant: MuJoCo at ``sim.dt`` (1 kHz, ``implicitfast`` integrator), position servos.

The plant owns the truth. It gives the controller only :class:`~wbc_dcm.sensors.Measurement` (with
seeded noise and per-run biases, see ``[noise]`` of the scenario) and takes only joint position
targets. The runner reads :meth:`MujocoPlant.truth` for logging and fall detection, never the
controller. Pushes (``[push]``) are external forces on a named body at a point, applied through
``xfrc_applied``.

Swappable: anything that implements :class:`wbc_dcm.sim.Plant` can replace it.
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
from .sensors import SIDES, Measurement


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


@dataclass(frozen=True)
class Push:
    """A push the plant applies: its configuration and the MuJoCo body it acts on (id, name)."""

    config: PushConfig
    body: int
    body_name: str

    def active(self, t: float) -> bool:
        return self.config.time <= t < self.config.time + self.config.duration


class MujocoPlant:
    """MuJoCo model of a robot with noisy sensors and pushes (any number, each on its own body)."""

    def __init__(
        self,
        spec: RobotSpec,
        noise: NoiseConfig,
        rng: np.random.Generator,
        terrain=None,
        pushes=(),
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
        self.pushes: list[Push] = []
        for p in pushes:
            self.add_push(p)
        self.qadr = np.array([self.mj.qpos_adr[n] for n in spec.leg_joints])
        self.vadr = np.array([self.mj.dof_adr[n] for n in spec.leg_joints])
        self._s = {n: slice(a, a + d) for n, (a, d) in self.mj.sensor_adr.items()}
        self.total_mass = float(self.model.body_subtreemass[1])
        self._foot_or_world = np.zeros(self.model.nbody, dtype=bool)
        self._foot_or_world[0] = True
        self._foot_or_world[list(self.mj.all_foot_body_ids)] = True
        sa = self.mj.sensor_adr
        # per reading of measure(): 12 encoders, gyro, accelerometer, 2 x (sole force, torque)
        self._noise_scale = np.repeat([noise.encoder, noise.gyro, noise.accel, noise.force, noise.torque,
                                       noise.force, noise.torque], [12, 3, 3, 3, 3, 3, 3])
        self._bias = np.concatenate((np.zeros(12), self.gyro_bias, self.acc_bias, np.zeros(12)))
        self._trunk_body = self.mj.frame_body_ids["trunk"]
        self._zero3 = np.zeros(3)
        self._ft_adr = sa["left_foot_force"][0]  # the four sole sensors are one block of 12
        ft_idx = [sa[f"{s}_{k}"][0] + i for s in SIDES for k in ("force", "torque") for i in range(3)]
        if ft_idx != list(range(self._ft_adr, self._ft_adr + 12)):
            raise ConfigError(f"{spec.name}: sole force/torque sensors are not contiguous in sensordata")
        # the fields of a sample() row, in order, and their slices
        sizes = {"t": 1, "qpos": self.model.nq, "com": 3, "com_vel": 3, "feet_pos": 6, "feet_R": 18, "ft": 12,
                 "trunk_zz": 1, "push_point": 3}
        ends = np.cumsum(list(sizes.values())).tolist()
        self._row = {k: slice(e - n, e) for (k, n), e in zip(sizes.items(), ends)}
        self._sole_ids = [self.mj.frame_body_ids[s] for s in SIDES]
        # geoms whose contact with the floor is a fall (every colliding geom not on a foot)
        self._fall_geoms = frozenset(np.nonzero(~self._foot_or_world[self.model.geom_bodyid])[0].tolist())
        self._ground = np.array(sorted(self.mj.ground_geom_ids))  # the floor, or every tread of steps
        # views of the MjData arrays read every tick, made once (each attribute read of MjData makes
        # a new view: ~0.3 us); MjData's buffers never move
        d, (l, r), a, sd = self.data, self._sole_ids, self._ft_adr, self.data.sensordata
        self._t_buf = np.empty(1)
        self._sample_views = (self._t_buf, d.qpos, d.subtree_com[1], d.subtree_linvel[1], d.xpos[l], d.xpos[r],
                              d.xmat[l], d.xmat[r], sd[a : a + 12], d.xmat[self._trunk_body, 8:])
        self._readings = (d.qpos, sd[self._s["imu_gyro"]], sd[self._s["imu_acc"]], sd[a : a + 12])
        self._quat_view = sd[self._s["imu_quat"]]

    # -- state ------------------------------------------------------------------------------
    @property
    def joint_names(self) -> list[str]:
        """The joints of ``qpos[7:]``, in order."""
        return list(self.mj.joint_names)

    def start(self, q: np.ndarray, model, settle: float) -> None:
        """Reset to the Pinocchio configuration ``q`` of ``model`` (joints mapped by name), hold it
        for ``settle`` s (see :meth:`settle`), and restart the clock at 0."""
        self.reset(self.mj.joint_map(model).pin_q_to_mj_qpos(q))
        self.settle(settle)

    def reset(self, qpos: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.ctrl[:] = qpos[[self.mj.qpos_adr[n] for n in self.mj.joint_names]]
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

    def frame_pose(self, name: str) -> np.ndarray:
        """True world pose (4x4) of a frame or link of the robot now."""
        return self.mj.frame_pose(self.data, name)

    def add_push(self, push: PushConfig) -> Push:
        """Apply ``push`` too (from the start, or from now: e.g. the viewer's push button); its body
        named as in :func:`push_body_id`. Returns it with its body resolved."""
        body = push_body_id(self.model, self.spec, push.body)
        p = Push(push, body, self.model.body(body).name)  # (a generic name resolved)
        self.pushes.append(p)
        return p

    @property
    def push_body_name(self) -> str:
        """The body the first push acts on ("" without pushes)."""
        return self.pushes[0].body_name if self.pushes else ""

    def push_active(self, t: float | None = None) -> bool:
        t = self.t if t is None else t
        return any(p.active(t) for p in self.pushes)

    def step(self, ctrl: np.ndarray, n: int = 1) -> None:
        """Hold the joint targets ``ctrl`` (``spec.joints``: 12 legs, then any free joints) for ``n``
        physics steps."""
        ctrl = np.asarray(ctrl, dtype=float)
        if not math.isfinite(sum(ctrl.tolist())) and not np.all(np.isfinite(ctrl)):  # (the sum: 1 us)
            raise StateError(f"t={self.t:.3f} s: non-finite joint command refused by the plant")
        m, d = self.model, self.data
        d.ctrl[:] = ctrl
        # (switching the sensors off in all but the last step saves nothing measurable here: the
        # toggle costs more than they do)
        if not self.pushes:
            mujoco.mj_step(m, d, n)
        else:
            for _ in range(n):
                self._apply_pushes()
                mujoco.mj_step(m, d)

    def _apply_pushes(self) -> None:
        """The external wrench of every push active during the next physics step on its body (the
        step integrates over [t, t + dt): a push acts while that interval's middle lies in it)."""
        xf = self.data.xfrc_applied
        t = self.t + 0.5 * self.model.opt.timestep
        for p in self.pushes:
            xf[p.body] = 0.0
        for p in self.pushes:
            if p.active(t):
                f = np.asarray(p.config.force, dtype=float)
                xf[p.body, :3] += f
                xf[p.body, 3:] += np.cross(self._push_point_world(p) - self.data.xipos[p.body], f)

    # -- what the controller sees ----------------------------------------------------------
    def measure(self) -> Measurement:
        """The sensor readings now: encoders, gyro, accelerometer and the sole force-torque sensors,
        each with its per-run bias (gyro, accelerometer) and white noise ([noise]); no orientation
        (the controller estimates it from the gyro and the accelerometer)."""
        qpos, gyro, acc, ft = self._readings
        v = np.concatenate((qpos.take(self.qadr), gyro, acc, ft))
        v += self._bias
        v += self.rng.standard_normal(len(v)) * self._noise_scale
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
        push_p = self._zero3 if not self.pushes else self._push_point_world(self._latest_push())
        self._t_buf[0] = d.time
        return np.concatenate((*self._sample_views, push_p))

    def push_force(self, t: float) -> np.ndarray:
        """The force (3,) of the push that began last by ``t`` (zeros before any)."""
        begun = [p for p in self.pushes if p.config.time <= t]
        return np.asarray(max(begun, key=lambda p: p.config.time).config.force, float) if begun else np.zeros(3)

    def _latest_push(self) -> Push:
        """The push that began last by now (the first one before any has begun)."""
        begun = [p for p in self.pushes if p.config.time <= self.data.time]
        return max(begun, key=lambda p: p.config.time) if begun else self.pushes[0]

    def _push_point_world(self, p: Push) -> np.ndarray:
        """Where push ``p`` applies now (world, m): its ``point`` in the pushed body's frame."""
        d = self.data
        return d.xpos[p.body] + d.xmat[p.body].reshape(3, 3).dot(np.asarray(p.config.point, dtype=float))

    def fall_state(self, row: np.ndarray) -> tuple[float, float, list[str]]:
        """Trunk tilt (rad, trunk z against world z) and CoM height (m) of a :meth:`sample` row, and
        the names of the bodies other than the feet touching the ground now."""
        r = self._row
        return (math.acos(max(-1.0, min(1.0, float(row[r["trunk_zz"].start])))), float(row[r["com"].stop - 1]),
                [self.model.body(b).name for b in self.non_foot_contacts()])

    def truth_series(self, rows) -> dict:
        """The truth of K :meth:`sample` rows: ``t`` (K,), ``qpos`` (K, nq), ``com``, ``com_vel``
        (K, 3); ``feet_pos`` (K, 2, 3) and ``feet_R`` (K, 2, 3, 3) of the left and right sole frames;
        ``tilt`` (K,) of the trunk; ``fz`` (K, 2) normal forces (N, >= 0); ``cop`` (K, 2) of the
        true sole wrenches on the plane of the loaded soles (nan when no sole carries 1 N);
        ``push_point`` (K, 3), where the push applies (zeros without one)."""
        X = np.asarray(rows, dtype=float).reshape(len(rows), self._row["push_point"].stop)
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
        tilt, touching = self.fall_state(row)[0], self.non_foot_contacts()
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
        bad = np.isin(g[:, ::-1], self._ground) & ~self._foot_or_world[b]
        return sorted(set(b[bad].tolist()))
