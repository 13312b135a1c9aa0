"""The walking controller: sensors -> EKF -> DCM-MPC (+ step adaptation) -> task stack -> joint targets.

One :meth:`WalkingController.step` per loop tick (``controller.tick``: ``controller.estimator_dt``,
or ``controller.dt`` when that is 0). Steps 1-2 run every tick; steps 3-5 every control period
``controller.dt`` (every ``dt / estimator_dt``-th tick), and in between the joint targets are held:

1. :class:`~wbc_dcm.sensors.SensorProcessor`: encoders + IMU + sole wrenches -> kinematic CoM
   anchored on a sole whose world pose the controller believes (its own footsteps, corrected by
   the measured landings), measured CoP, trunk acceleration.
2. Estimator: :class:`~wbc_dcm.ekf.DcmEkf` (``controller.ekf = true``) or the raw estimator.
3. :class:`~wbc_dcm.mpc.DcmMpc` tracks the DCM reference of :mod:`wbc_dcm.dcm_planner` over a
   receding horizon with the CoP constrained to the support polygon of each stage (SSP and DSP).
   ``controller.mpc.kind = "zmp"`` puts the paper's baseline, the cart-table ZMP MPC of
   :mod:`wbc_dcm.zmp_mpc`, in its place (:meth:`WalkingController._zmp_cop`).
4. CoP realisation. A kinematic task stack on position servos cannot command a CoP; the real CoP
   follows from where the CoM reference sits relative to the body, through a lightly damped servo
   compliance. We keep the nominal (stable) LIPM CoM reference of the plan and command
   ``c_cmd = c_ref - (p_mpc - p_ref) / kappa + k_ff (c_ref - p_ref)``: the first term realises the
   MPC's CoP change (``controller.cop_gain = kappa``), the second pre-compensates the sway of the
   compliance (``controller.compliance_ff``, about omega^2 / omega_servo^2). Integrating the LIPM
   under the commanded CoP, or re-anchoring on the measured CoM, fell within seconds in our
   measurements (``shared/notes/closed-loop-findings.md``).
5. :class:`~wbc_dcm.task_stack.TaskStack` (PlaCo): CoM, both soles, trunk orientation, posture;
   its leg joint angles are the servo targets.

Gait events: swing ``k`` follows the plan's lift-off/touchdown times, retimed and retargeted by
step adaptation (:mod:`wbc_dcm.step_adaptation`, outside a dead band of DCM error); the landing
target then moves smoothly and the swing phase is integrated to reach 1 at the new touchdown time.
Touchdown is declared from the swing sole's normal force (an early contact ends the swing; on
known terrain a late one extends it while the foot keeps descending); the landed position is
re-measured while it settles, and the rest of the plan continues from it. Every change of
footsteps or timing rebuilds the support timeline (the MPC's polygons) and replans the DCM
reference from the current one.

Controller side: numpy, pinocchio/placo and proxsuite only; no MuJoCo, no Meshcat, no truth.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from .config import Scenario
from .dcm_planner import DcmPlan, end_of_step_dcm, plan_from_gait, replan
from .ekf import DcmEkf, RawEstimator, WeightTuner
from .footsteps import GaitPlan, plan_footsteps
from .lipm import GRAVITY, omega as lipm_omega, padded_halfspaces, support_polygon
from .errors import SolverError
from .mpc import DcmMpc
from .zmp_mpc import ZmpMpc
from .step_adaptation import StepAdapter, outside_band
from .robot import RobotSpec, build_placo
from .sensors import Measurement, SensorProcessor
from .swing import swing_point
from .task_stack import TaskStack

SIDE_FRAME = {"left": "left_foot", "right": "right_foot"}


def _tilt_R(normal: np.ndarray) -> np.ndarray:
    """Smallest rotation taking world z to the unit ``normal`` (a sole lying on a slope)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, normal)
    s, c = float(np.linalg.norm(v)), float(normal[2])
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _yaw_T(position: np.ndarray, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = position
    return T


@dataclass
class ControlOutput:
    """What one tick decided, for the log (all world frame, SI).

    The arrays are made fresh every tick and some are also kept by the controller until the next
    one (``dcm_est``, ``cop_cmd``): read them, copy before writing."""

    ctrl: np.ndarray  # (12,) joint position targets
    dcm_est: np.ndarray
    dcm_ref: np.ndarray
    cop_ref: np.ndarray
    cop_cmd: np.ndarray
    cop_meas: np.ndarray
    com_ref: np.ndarray  # (3,) the task stack's CoM target
    com_est: np.ndarray  # (3,)
    support: np.ndarray  # (V, 2) current support polygon vertices
    swing_side: str  # "left", "right" or "" in double support
    mpc_status: str = ""
    extras: dict = field(default_factory=dict)


class WalkingController:
    """The paper's controller on a robot (see the module docstring).

    Mutable gait state (the plan adapts): footstep positions ``fs_pos`` (F, 3) / yaws ``fs_yaw``,
    their contact intervals ``fs_t0``/``fs_t1``, the swings ``swings`` (dicts: side, src, dst,
    stance, t_lift, t_land) and the step boundaries ``bounds`` (M-1,) of the instant-transfer model.
    Swing ``k`` (0-based here) is step ``k + 1`` of the DCM plan.
    """

    HORIZON_STEPS = 12  # steps kept in a replan (the truncation error is ~exp(-omega 10 T))
    EARLY_LIFTOFF = True  # lift the next swing foot early when the DCM runs ahead of / behind the support
    EARLY_TOUCHDOWN_SHIFT = False  # measured: pulling the gait forward to early contacts made pushes worse
    MIN_SWING_LEFT = 0.15  # s of swing kept after a step adaptation (the foot must get there)
    SWING_RETARGET_SPEED = 3.0  # m/s, fastest motion of the landing target when adaptation moves it
    SETTLE_TIME = 0.15  # s after a touchdown during which the landed sole's position is re-measured
    DSP_HYSTERESIS = 0.3  # share of m g by which the other sole must be more loaded to anchor on it (DSP)
    INWARD_LATE_PHASE = 0.3  # a disturbance toward the stance side starting past this swing phase
    #                          leaves the swing unadapted (the next one adapts)
    GROUND_TAU = 0.4  # s, low-pass of the support height the CoM height follows (terrain)
    LATE_DESCENT = 0.15  # m/s: a swing that found no ground on time keeps descending ...
    LATE_MAX = 0.06  # m ... at most this far below its target

    def __init__(self, sc: Scenario, spec: RobotSpec, terrain=None):
        self.sc = sc
        self.spec = spec
        cfg = sc.controller
        self.dt = cfg.dt  # control period (swing, MPC, task stack)
        self.est_dt = cfg.tick  # sensor processing and estimator period
        self._every = max(1, round(cfg.dt / self.est_dt))  # ticks per control period
        self._n_tick = 0
        self._last_out: ControlOutput | None = None
        self.z_c = sc.gait.com_height if sc.gait.com_height > 0 else spec.com_height
        self.omega = lipm_omega(self.z_c)
        self.terrain = terrain if sc.terrain.known else None
        height = None if self.terrain is None else (lambda x, y: float(self.terrain.height_at(x, y)))
        self.gait: GaitPlan = plan_footsteps(sc.gait, sole_size=spec.sole_size, height=height)
        g = self.gait
        self.fs_pos = np.array([f.position for f in g.footsteps], dtype=float)
        self.fs_yaw = np.array([f.yaw for f in g.footsteps])
        self.fs_side = [f.side for f in g.footsteps]
        self.fs_t0 = np.array([f.t_start for f in g.footsteps])
        self.fs_t1 = np.array([f.t_end for f in g.footsteps])
        self.fs_tilt = None if self.terrain is None else np.tile(np.eye(3), (len(self.fs_pos), 1, 1))
        self._fit_terrain(2)
        self.fs_planned = self.fs_pos.copy()
        self.swings = [dict(side=w.side, src=w.src, dst=w.dst, stance=w.stance, t_lift=w.t_lift, t_land=w.t_land)
                       for w in g.swings]
        self.bounds = g.step_t1[:-1].copy()
        self.t_ds, self.split = g.t_ds, g.ds_split
        self.plan: DcmPlan = plan_from_gait(g, self.omega)
        self.robot = build_placo(spec)
        self.stack = TaskStack.from_toml("walking", self.robot, name=spec.name)
        model = self.robot.model
        self.leg_idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in spec.leg_joints])
        self.q_stand = self.robot.state.q.copy()
        self.proc = SensorProcessor(spec, self.est_dt, sc.gait.direction, cfg.estimator)
        self.mass = self.proc.mass
        m = cfg.mpc
        # solved every control tick (faster than its stage period): warm start unshifted
        self.mpc = DcmMpc(self.omega, m.dt, m.horizon, q=m.q, s=m.s, warm_start_shift=1 if cfg.dt >= m.dt else 0)
        # the baseline of the paper's Figure 10: a cart-table ZMP MPC in the DCM-MPC's place
        self.zmp = ZmpMpc(self.omega, m.dt, m.zmp_horizon) if m.kind == "zmp" else None
        self._stage_ticks = max(1, round(m.dt / cfg.dt))  # control periods per MPC stage
        self._zmp_state = None  # (t0, s0 (3, 2), first jerk (2,)) of the last ZMP MPC solve
        if self.zmp is not None:
            self._tk_zmp = m.dt * np.arange(1, m.zmp_horizon + 1)
        self.est = DcmEkf(self.est_dt, cfg.estimator) if cfg.ekf else RawEstimator(self.est_dt, cfg.estimator)
        self.tuner = WeightTuner.for_mpc(self.mpc) if cfg.weight_tuning else None
        self._tune_e0 = None
        self.kappa = cfg.cop_gain
        self.k_ff = cfg.compliance_ff
        st = cfg.step
        self.dead_band = st.dead_band
        self._band_fwd, self._band_lat = (float(v) for v in self.dead_band)
        self.adapter = None
        if cfg.step_adaptation:
            # bounds are on the whole step of the instant-transfer model: single support + DSP
            # at least MIN_SWING_LEFT of swing after an adaptation: the foot must be able to get there
            self.adapter = StepAdapter(self.omega, st.min_duration + self.gait.t_ds, st.max_duration + self.gait.t_ds,
                                       st.max_length, st.min_width, st.max_width,
                                       min_remaining=self.MIN_SWING_LEFT + self.gait.ds_split * self.gait.t_ds)
        self.adaptations: list = []  # (t, swing index, new touchdown time, new footstep x, y)
        self.adapt_failures: list = []  # (t, message) of step-adaptation QPs that failed
        self.current = {"left": 0, "right": 1}  # footstep each foot stands on (or left from)
        self.k = 0  # current / next swing
        self.swing_started = False
        self.lift_pos = None
        self.s_phase = 0.0  # swing phase in [0, 1], reaches 1 at the (possibly adapted) touchdown time
        self.swing_goal = None  # rate-limited landing target the swing trajectory aims at
        self._xi_last = None
        self._first_trigger = None
        self._settle = None
        self._settle_moved = False
        self.ground_f = 0.0
        self._sent = [None, None, None]  # the left, right foot and trunk targets last given to the stack
        self.late = 0.0  # how far a late swing has descended below its target
        self._T_cache: dict = {}
        self._fwd = np.array([math.cos(sc.gait.direction), math.sin(sc.gait.direction)])  # walking direction
        self._build_support_timeline()
        self._tk_offsets = self.mpc.dt * np.arange(self.mpc.horizon + 1)  # MPC stage times from now
        self.cop_cmd = self.plan.cops[0].copy()
        self.tick = 0
        self.touchdowns: list = []  # (t, side, measured landing position (3,))
        self.anchor = "right" if sc.gait.first_swing == "left" else "left"
        yaw = sc.gait.direction
        self.R_trunk = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0, 0, 1.0]])

    # ---------------------------------------------------------------------------------------
    def initial_q(self) -> np.ndarray:
        """Standing configuration (Pinocchio order), soles on the ground: for the plant's reset."""
        return self.q_stand.copy()

    def footstep_table(self) -> np.ndarray:
        """(F, 7) current footsteps: side (0 left, 1 right), x, y, z, yaw, t_start, t_end."""
        side = np.array([0.0 if s == "left" else 1.0 for s in self.fs_side])
        return np.column_stack([side, self.fs_pos, self.fs_yaw, self.fs_t0, self.fs_t1])

    def foot_T(self, i: int) -> np.ndarray:
        """World pose (4x4) of footstep ``i`` as the controller believes it (tilted on known terrain).

        Cached; the cache is dropped whenever footsteps change (:meth:`_footsteps_changed`)."""
        return self._foot_T_ref(i).copy()

    def _foot_T_ref(self, i: int) -> np.ndarray:
        """:meth:`foot_T`'s cached array itself: read it, never write it."""
        T = self._T_cache.get(i)
        if T is None:
            T = _yaw_T(self.fs_pos[i], self.fs_yaw[i])
            if self.fs_tilt is not None:
                T[:3, :3] = self.fs_tilt[i] @ T[:3, :3]
            self._T_cache[i] = T
        return T

    def _footsteps_changed(self, timing: bool = True) -> None:
        """Footsteps moved (and, with ``timing``, their contact times changed): drop the cached
        poses and polygons. Without a timing change the events and contact sets stay."""
        self._T_cache.clear()
        if timing:
            self._build_support_timeline()
        else:
            self._drop_polygons()

    def _fit_terrain(self, first: int) -> None:
        """Known terrain: height and sole tilt of footsteps ``first ..`` from the map (the only truth
        the controller reads). The initial stance stays as it stands."""
        if self.terrain is None:
            return
        L, W = self.spec.sole_size
        for i in range(max(first, 2), len(self.fs_pos)):
            z, n = self.terrain.plane_under(self.fs_pos[i, 0], self.fs_pos[i, 1], self.fs_yaw[i], L, W)
            self.fs_pos[i, 2] = z
            self.fs_tilt[i] = _tilt_R(n)

    def _swing_clearance(self, p0: np.ndarray, p1: np.ndarray) -> float:
        """Extra apex (m) so the swing clears known terrain bulging above the straight path."""
        if self.terrain is None:
            return 0.0
        a = np.linspace(0.0, 1.0, 12)
        xy = p0[:2] + a[:, None] * (p1[:2] - p0[:2])
        bump = self.terrain.height_at(xy[:, 0], xy[:, 1]) - (p0[2] + a * (p1[2] - p0[2]))
        return float(max(0.0, bump.max()))

    def step_cops(self) -> np.ndarray:
        """CoP reference of every step (M, 2) from the current footsteps (see :mod:`footsteps`)."""
        last = {}
        for i, side in enumerate(self.fs_side):
            last[side] = i
        cops = [0.5 * (self.fs_pos[0, :2] + self.fs_pos[1, :2])]
        cops += [self.fs_pos[w["stance"], :2] for w in self.swings]
        cops.append(0.5 * (self.fs_pos[last["left"], :2] + self.fs_pos[last["right"], :2]))
        return np.array(cops)

    def _build_support_timeline(self) -> None:
        """Support segments between contact events of the footsteps, for vectorised look-up.

        Only the event times and the contact sets are computed here; a segment's polygon is built
        when a look-up first reaches it (:meth:`_support_at`, :meth:`_support_index`), since a footstep change (every tick
        while a landing settles) invalidates all later segments and most are never looked at
        before the next change."""
        t0, t1 = self.fs_t0, self.fs_t1
        ev = np.unique(np.concatenate([t0, t1[np.isfinite(t1)]]))
        self._seg_t = ev
        self._seg_tl = ev.tolist()
        self._seg_in = (t0[None, :] <= ev[:, None]) & (ev[:, None] < t1[None, :])  # (S, F) contacts
        rows = self.mpc.n_poly_rows
        self._seg_A = np.empty((len(ev), rows, 2))
        self._seg_b = np.empty((len(ev), rows))
        self._drop_polygons()

    def _drop_polygons(self) -> None:
        """Forget every segment's polygon (rebuilt on the next look-up) and the horizon stacks."""
        self._seg_v: list = [None] * len(self._seg_t)
        self._seg_sag: list = [None] * len(self._seg_t)  # (a_x, a_y, b) of the sagittal edges
        self._horizon_cache = None

    def _support_at(self, tk: np.ndarray) -> np.ndarray:
        """Segment index of each (sorted) time in ``tk``; the polygons of those segments are built."""
        i = self._seg_t.searchsorted(tk, "right")
        i -= 1
        if i[0] < 0:
            np.maximum(i, 0, out=i)
        v = self._seg_v
        for j in range(int(i[0]), int(i[-1]) + 1):
            if v[j] is None:
                self._build_segment(j)
        return i

    def _support_index(self, t: float) -> int:
        """Segment index at one time ``t`` (polygon built); the scalar form of :meth:`_support_at`."""
        j = max(bisect_right(self._seg_tl, t) - 1, 0)
        if self._seg_v[j] is None:
            self._build_segment(j)
        return j

    def _horizon_polygons(self, tk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment indices and stacked polygons ``A`` (N, m, 2), ``b`` (N, m) of the stage times
        ``tk``; the stacks are reused while neither the timeline nor the indices change (most
        ticks: a stage crosses an event every 4th tick at most)."""
        seg = self._support_at(tk)
        key = seg.tobytes()
        hit = self._horizon_cache
        if hit is None or hit[0] != key:
            hit = self._horizon_cache = (key, seg, self._seg_A[seg], self._seg_b[seg])
        return hit[1], hit[2], hit[3]

    def _build_segment(self, j: int) -> None:
        contacts = np.nonzero(self._seg_in[j])[0]
        feet = [(self.fs_pos[c], self.fs_yaw[c]) for c in contacts]
        verts = support_polygon(feet, *self.spec.sole_size)
        A, b = self._seg_A[j], self._seg_b[j] = padded_halfspaces(verts, self.mpc.n_poly_rows)
        self._seg_v[j] = verts
        fx, fy = self._fwd.tolist()  # the edges facing forward / backward, for _dcm_escaping
        self._seg_sag[j] = [(a0, a1, c) for (a0, a1), c in zip(A.tolist(), b.tolist()) if abs(a0 * fx + a1 * fy) > 0.9]

    def _steps_from(self, i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """CoP references, durations (the last one infinite) and start time of steps ``i ..`` over
        the replanning horizon, from the current footsteps and timing."""
        cops = self.step_cops()
        t0s = np.concatenate([[0.0], self.bounds])
        t1s = np.concatenate([self.bounds, [math.inf]])
        sel = slice(i, min(i + self.HORIZON_STEPS, len(cops)))
        dur = (t1s - t0s)[sel].copy()
        dur[-1] = math.inf
        return cops[sel], dur, float(t0s[i])

    def _replan(self, t: float, xi_from: np.ndarray | None = None) -> None:
        """Rebuild the DCM reference from ``t`` with the current footsteps and timing.

        The new reference starts where the old one is at ``t`` (the offset fades out over the
        current step), and the CoM reference continues from the old one: references stay continuous.
        """
        bounds = self.bounds
        j = int(np.searchsorted(bounds, t, side="right"))  # current step (instant-transfer model)
        if j > 0 and t < bounds[j - 1] + (1 - self.split) * self.t_ds:
            j -= 1  # inside the DSP window straddling the start of step j: keep the previous one
        if j == 0:
            return  # still in the standing start: nothing has changed yet
        c, d, t_first = self._steps_from(j)
        xi_old, _ = self.plan.dcm(t)
        c_old, _ = self.plan.com(t)
        if xi_from is not None:
            xi_old = xi_from
        self.plan = replan(t, xi_old, c, d, self.omega, self.t_ds, self.split, t_first=t_first, com=c_old)

    # ---------------------------------------------------------------------------------------
    def step(self, meas: Measurement) -> ControlOutput:
        meas.check()
        t = meas.t
        decide = self._n_tick % self._every == 0 or self._last_out is None
        self._n_tick += 1
        sw = self.swings[self.k] if self.k < len(self.swings) else None
        if (decide and self.EARLY_LIFTOFF and sw is not None and t < sw["t_lift"] and self.adapter is not None
                and self._dcm_escaping(t)):
            self._shift_events(sw["t_lift"], t - sw["t_lift"])  # lift the next swing foot now
            self._footsteps_changed()
            self._replan(t)
        in_swing = sw is not None and t >= sw["t_lift"]
        f = meas.force
        m_fz = {"left": -f["left_foot"].item(2), "right": -f["right_foot"].item(2)}  # sole normal load
        # --- 1. kinematics anchored on a sole whose world pose the controller believes: the stance
        #        sole in single support and while a landing settles, else the clearly more loaded one
        if in_swing:
            self.anchor = "left" if sw["side"] == "right" else "right"
        elif self._settle is not None:  # measure the landing foot from the other sole
            self.anchor = "left" if self._settle[1] == "right" else "right"
        else:  # double support: the clearly more loaded sole
            o = "left" if self.anchor == "right" else "right"
            if m_fz[o] > m_fz[self.anchor] + self.DSP_HYSTERESIS * self.mass * GRAVITY:
                self.anchor = o
        anchor = self._foot_T_ref(self.current[self.anchor])
        pr = self.proc.process(meas, SIDE_FRAME[self.anchor], anchor)
        if self._settle is not None:
            self._settle_landing(t, pr)
        # --- 2. state estimate (the robot starts standing still)
        if self.tick == 0:
            self.est.reset(pr.com, com_vel0=np.zeros(3), cop0=pr.cop if pr.cop_valid else self.cop_cmd,
                           z_ground=float(anchor[2, 3]), cop_z=pr.cop_z)
        e = self.est.step(pr.com, pr.cop, pr.cop_valid, pr.acc_world, self.cop_cmd, z_ground=float(anchor[2, 3]),
                          cop_z=pr.cop_z)
        xi = e.dcm
        self._xi_last = xi
        if not decide:
            return self._hold(t, e, pr)
        # --- 3. swing: touchdown from the sole force (or the end of the swing on the clock)
        swing_side = ""
        if in_swing:
            if not self.swing_started:
                self.swing_started = True
                self.lift_pos = self.fs_pos[sw["src"]].copy()
                self.swing_goal = self.fs_pos[sw["dst"]].copy()
                self._clearance = self._swing_clearance(self.lift_pos, self.swing_goal)
                self._first_trigger = None
                self.s_phase = 0.0
                self.late = 0.0
            else:  # the phase reaches 1 exactly at the (possibly adapted) touchdown time
                self.s_phase += self.dt * (1.0 - self.s_phase) / max(sw["t_land"] - t + self.dt, self.dt)
            s = min(self.s_phase, 1.0)
            gx, gy, gz = (self.fs_pos[sw["dst"]] - self.swing_goal).tolist()
            goal_reached = gx * gx + gy * gy + gz * gz < 1e-4  # within 1 cm
            contact = m_fz[sw["side"]] > 0.25 * self.mass * GRAVITY
            waiting = s >= 1.0 - 1e-9 and self.terrain is not None and not contact and self.late < self.LATE_MAX
            if waiting:  # no contact yet on uneven ground: extend the single support, keep lowering
                self.late += self.LATE_DESCENT * self.dt
                self._shift_events(sw["t_land"], t + self.dt - sw["t_land"])
                self._footsteps_changed()
                self._replan(t)
            elif (s > 0.6 and goal_reached and contact) or s >= 1.0 - 1e-9:
                self._touchdown(t, sw, pr)
                in_swing = False
            else:
                swing_side = sw["side"]
                if self.adapter is not None and s < 0.8:
                    self._adapt(t, sw, xi)
        # --- 4. MPC over the horizon
        N = self.mpc.horizon
        tk = self._tk_offsets + t
        xi_ref, xid_ref = self.plan.dcm(tk)
        cop_ref = xi_ref - xid_ref / self.omega
        if self.tuner is not None:  # paper eqs. 29-30: the EKF over (q, s), once per MPC period
            e_now = xi - xi_ref[0]
            if self.tick % self._stage_ticks == 0:
                if self._tune_e0 is not None:
                    q_w, s_w = self.tuner.update(self._tune_e0, e_now)
                    self.mpc.set_weights(q=q_w, s=s_w)
                self._tune_e0 = e_now
        seg, A_h, b_h = self._horizon_polygons(tk[:N])
        if self.zmp is None:
            sol = self.mpc.solve(xi, xi_ref, cop_ref[:N], A_h, b_h)
            p_cmd, status = sol.cop[0], sol.status
        else:
            p_cmd, status = self._zmp_cop(t, e)
        self.cop_cmd = p_cmd
        # --- 5. CoM reference with the CoP-realising offset
        cx, cy, _, _ = self.plan.com_at(t)
        px, py = p_cmd.tolist()
        rx, ry = cop_ref[0].tolist()
        ka, kf = self.kappa, self.k_ff
        ground = 0.5 * (self.fs_pos[self.current["left"], 2] + self.fs_pos[self.current["right"], 2])
        self.ground_f += (ground - self.ground_f) * min(1.0, self.dt / self.GROUND_TAU)
        com_target = np.array((cx - (px - rx) / ka + kf * (cx - rx), cy - (py - ry) / ka + kf * (cy - ry),
                               self.ground_f + self.z_c))
        # --- 6. feet and task stack
        # the stance feet's targets are the cached poses (not copied: never written), passed to the
        # stack only when they change; the swing foot's is a fresh pose every tick
        targets = {side: self._foot_T_ref(self.current[side]) for side in ("left", "right")}
        if in_swing:
            dst = sw["dst"]
            # the landing target moves smoothly when step adaptation retargets it
            err = self.fs_pos[dst] - self.swing_goal
            n = math.sqrt(float(err.dot(err)))
            lim = self.SWING_RETARGET_SPEED * self.dt
            self.swing_goal = self.fs_pos[dst].copy() if n <= lim else self.swing_goal + err * (lim / n)
            # apex: the gait's swing height plus the known terrain's bump above the straight path
            x, y, z = swing_point(self.lift_pos, self.swing_goal, self.sc.gait.swing_height + self._clearance, s)
            T_sw = self.foot_T(dst)
            T_sw[0, 3], T_sw[1, 3], T_sw[2, 3] = x, y, z - self.late
            targets[sw["side"]] = T_sw
        sent = self._sent
        lf, rf = targets["left"], targets["right"]
        self.stack.set_targets(com=com_target, left_foot=None if lf is sent[0] else lf,
                               right_foot=None if rf is sent[1] else rf,
                               trunk_R=None if self.R_trunk is sent[2] else self.R_trunk)
        sent[0], sent[1], sent[2] = lf, rf, self.R_trunk
        q = self.stack.solve(self.tick)
        self.tick += 1
        out = self._last_out = ControlOutput(
            ctrl=q[self.leg_idx_q],
            dcm_est=xi,
            dcm_ref=xi_ref[0],
            cop_ref=cop_ref[0],
            cop_cmd=p_cmd,
            cop_meas=pr.cop,
            com_ref=com_target,
            com_est=e.com,
            support=self._seg_v[int(seg[0])],
            swing_side=swing_side,
            mpc_status=status,
        )
        return out

    def _hold(self, t: float, e, pr) -> ControlOutput:
        """A tick between control periods: the estimate is new, the decision (joint targets, CoP
        command, CoM target, support) is the last control period's; the reference is the plan's now."""
        last = self._last_out
        rx, ry, vx, vy = self.plan.dcm_at(t)
        w = self.omega
        return ControlOutput(ctrl=last.ctrl, dcm_est=e.dcm, dcm_ref=np.array((rx, ry)),
                             cop_ref=np.array((rx - vx / w, ry - vy / w)), cop_cmd=last.cop_cmd, cop_meas=pr.cop,
                             com_ref=last.com_ref, com_est=e.com, support=last.support, swing_side=last.swing_side,
                             mpc_status=last.mpc_status)

    def _zmp_cop(self, t: float, e) -> tuple[np.ndarray, str]:
        """The ZMP baseline's CoP command now (``controller.mpc.kind = "zmp"``).

        Once per stage the cart-table MPC (:mod:`wbc_dcm.zmp_mpc`) is solved from the estimated CoM
        position and velocity and its own CoM acceleration (preview control keeps the acceleration
        as internal state), tracking the plan's CoP over ``zmp_horizon`` stages within the same
        support polygons; in between its state is integrated under the first jerk. The command is
        the cart-table ZMP ``c - c_ddot / omega^2`` of that state, realised like the DCM-MPC's CoP.
        """
        w2 = self.omega**2
        st = self._zmp_state
        if st is None or self.tick % self._stage_ticks == 0:
            c, v = e.com[:2], e.com_vel[:2]
            if st is None:
                a = w2 * (c - self.cop_cmd)  # the LIPM acceleration under the last CoP
            else:
                a = self._zmp_integrate(t)[2]
            tz = self._tk_zmp + t
            xi_z, xid_z = self.plan.dcm(tz)
            ref = xi_z - xid_z / self.omega
            seg = self._support_at(tz)  # z_{k+1}, at t + (k + 1) T, in the polygon of that time
            A, b = self._seg_A[seg], self._seg_b[seg]
            s0 = np.array([c, v, a])
            sol = self.zmp.solve(s0, ref, A, b)
            self._zmp_state = st = (t, s0, sol.first_jerk)
            self._zmp_status = sol.status
        c, _, a = self._zmp_integrate(t)
        return c - a / w2, self._zmp_status

    def _zmp_integrate(self, t: float) -> np.ndarray:
        """(c, cdot, cddot) (3, 2) of the last ZMP MPC solve's state at ``t`` under its first jerk."""
        t0, s0, j = self._zmp_state
        h = t - t0
        c, v, a = s0
        return np.array([c + v * h + a * (h * h / 2) + j * (h**3 / 6), v + a * h + j * (h * h / 2), a + j * h])

    def _dcm_escaping(self, t: float) -> bool:
        """In double support after a swing: the estimated DCM has left the support polygon by more
        than the dead band, so waiting for the planned lift-off would let it run away."""
        if self.k == 0 or self._xi_last is None:
            return False
        x, y = self._xi_last.tolist()
        lim = self.dead_band[0] * 0.5
        return any(a0 * x + a1 * y - b > lim for a0, a1, b in self._seg_sag[self._support_index(t)])

    def _adapt(self, t: float, sw: dict, xi: np.ndarray) -> None:
        """Step duration and location adaptation (Khadiv-style QP) when the DCM leaves the dead band.

        The QP chooses the next footstep ``u`` and the remaining step time ``T`` so the measured DCM
        ends the step at ``u + b`` with ``b`` near its nominal offset; the landing, every later event
        and every later footstep shift accordingly, and the reference is replanned from the
        measured DCM (which the adapted step makes consistent with the plan again).
        """
        k = self.k
        i = k + 1  # DCM-plan step of this swing
        stance = sw["stance"]
        yaw = float(self.fs_yaw[stance])
        rx, ry, _, _ = self.plan.dcm_at(t)
        mx, my = xi.tolist()
        if not outside_band(mx - rx, my - ry, self._band_fwd, self._band_lat, yaw):
            return
        xi_ref = np.array((rx, ry))
        lat = np.array([-math.sin(yaw), math.cos(yaw)]) * (1.0 if sw["side"] == "left" else -1.0)
        fwd = np.array([math.cos(yaw), math.sin(yaw)])
        e = xi - xi_ref
        inward = float(lat @ e) < -self.dead_band[1] and abs(float(fwd @ e)) < self.dead_band[0]
        if self._first_trigger is None:
            self._first_trigger = (self.s_phase, inward)  # how this swing's disturbance began
        s0, inward0 = self._first_trigger
        if inward and inward0 and s0 > self.INWARD_LATE_PHASE:
            # the disturbance hit mid-swing toward the stance side: this swing cannot catch it (no
            # crossing), and shortening it would only hand the support to the far foot sooner;
            # the next swing (the other foot) adapts. Measured: -15 N s 1/3 -> 3/3 seeds.
            return
        cops, dur, t_start = self._steps_from(i)
        xi_eos_nom = end_of_step_dcm(cops, dur, self.omega)[0]
        dst = sw["dst"]
        u_nom = self.fs_pos[dst, :2].copy()
        b_end = float(self.bounds[i])
        try:
            res = self.adapter.solve(t - t_start, xi, cops[0], yaw, sw["side"], u_nom, b_end - t,
                                     xi_eos_nom - u_nom, stance_foot=self.fs_pos[stance, :2])
        except SolverError as e:  # the step stays as planned; the failure is counted and reported
            self.adapt_failures.append((t, str(e)))
            return
        if not res.changed:
            return
        self._shift_events(sw["t_land"], t + res.T_remaining - b_end)
        self.fs_pos[dst:, :2] += res.u - u_nom
        self._fit_terrain(dst)
        self.adaptations.append((t, k, sw["t_land"], *self.fs_pos[dst, :2]))
        self._footsteps_changed()
        self._replan(t, xi_from=xi)

    def _shift_events(self, t_from: float, delta: float) -> None:
        """Move every gait event at or after ``t_from`` (lift-offs, touchdowns, step boundaries,
        contact intervals) by ``delta`` seconds."""
        if delta == 0.0:
            return
        eps = 1e-9
        for w in self.swings[self.k :]:
            for key in ("t_lift", "t_land"):
                if w[key] >= t_from - eps:
                    w[key] += delta
        self.bounds[self.bounds >= t_from - eps] += delta
        self.fs_t0[self.fs_t0 >= t_from - eps] += delta
        late = np.isfinite(self.fs_t1) & (self.fs_t1 >= t_from - eps)
        self.fs_t1[late] += delta

    def _touchdown(self, t: float, sw: dict, pr) -> None:
        """Swing ``sw`` has ended: the foot stands on footstep ``sw['dst']``, where it was measured.

        The rest of the plan continues from the measured landing (the error is not accumulated):
        later footsteps shift by the landing error, and the DCM reference is replanned.
        """
        dst = sw["dst"]
        if self.EARLY_TOUCHDOWN_SHIFT and t < sw["t_land"]:  # early contact: the gait comes forward with it
            self._shift_events(sw["t_land"], t - sw["t_land"])
        landed = pr.feet[SIDE_FRAME[sw["side"]]][:3, 3]
        err = landed[:2] - self.fs_pos[dst, :2]
        self.fs_pos[dst:, :2] += err  # this and every later footstep
        # heights stay the map's (known terrain) or the plan's (flat): the kinematic z of a landing
        # drifts by millimetres per step and would tilt the whole plan
        self._fit_terrain(dst)
        self.current[sw["side"]] = dst
        self.fs_t0[dst] = min(self.fs_t0[dst], t)
        self.touchdowns.append((t, sw["side"], self.fs_pos[dst].copy()))
        self.k += 1
        self.swing_started = False
        self._footsteps_changed()
        self._replan(t)
        # the foot may still slide to rest after first contact: keep measuring it from the stance
        # sole for a while (a retargeted swing landed ~5 cm before where it came to rest)
        self._settle = (t + self.SETTLE_TIME, sw["side"], dst)

    def _settle_landing(self, t: float, pr) -> None:
        """During the settle window after a touchdown: follow the landed sole's measured position."""
        t_end, side, dst = self._settle
        err = pr.feet[SIDE_FRAME[side]][:2, 3] - self.fs_pos[dst, :2]
        if float(err @ err) > 1e-6:  # > 1 mm
            self.fs_pos[dst:, :2] += err
            self._fit_terrain(dst)
            self._footsteps_changed(timing=False)
            self._settle_moved = True
        if t >= t_end:
            self._settle = None
            if self._settle_moved:
                self._replan(t)
            self._settle_moved = False
