"""The walking controller: sensors -> estimator -> balance (+ step adaptation) -> CoP realisation -> task stack.

One :meth:`WalkingController.step` per loop tick, which reads like the paper's block diagram:

1. sensing (:mod:`wbc_dcm.sensors`): encoders + IMU + sole wrenches -> kinematic CoM anchored on a
   sole whose world pose the controller believes (its own footsteps, corrected by the measured
   landings), measured CoP, trunk acceleration; that sole's believed orientation also corrects the
   attitude filter while it carries load and its own CoP is not at its edge (a sole loaded at its
   edge may be tipping: ``controller.estimator.attitude_edge_margin``);
2. estimation (:mod:`wbc_dcm.ekf`): the EKF (``controller.ekf``) or the raw estimator;
3. gait events (:mod:`wbc_dcm.gait`, :mod:`wbc_dcm.swing`, :mod:`wbc_dcm.step_adaptation`):
   lift-off, the swing in flight and its touchdown from the sole force, step adaptation outside a
   dead band of DCM error; every change of the gait replans the DCM reference
   (:mod:`wbc_dcm.dcm_planner`) from the current one;
4. balance (:mod:`wbc_dcm.balance`): the DCM-MPC (or the ZMP baseline) chooses the CoP inside the
   support polygons of the contact schedule (:mod:`wbc_dcm.contacts`);
5. CoP realisation (:mod:`wbc_dcm.cop_realisation`): the CoP command becomes a CoM target;
6. task stack (:mod:`wbc_dcm.task_stack`, PlaCo): CoM, both soles, trunk orientation, posture;
   its leg joint angles are the servo targets.

Steps 1-2 run every tick (``controller.tick``: ``controller.estimator_dt``, or ``controller.dt``
when that is 0); steps 3-6 every control period ``controller.dt``, and in between the joint
targets are held. What the runner, the bench and the viewer need leaves as one
:class:`ControlReport` per tick.

Controller side: numpy, pinocchio/placo and proxsuite only; no MuJoCo, no Meshcat, no truth. On
known terrain it reads the height map it is given (:class:`~wbc_dcm.gait.HeightMap`), nothing else.
Blind on uneven ground (``terrain.known = false``) it has no map: each landed sole's height and
tilt are measured once its landing settles, the next footstep is expected on the plane that sole
stands on (:meth:`~wbc_dcm.gait.GaitState.extend_ground`), a loaded sole may turn far enough to
lie on the ground (``controller.cop_loop.blind_limit``), a landed sole that hangs unloaded is lowered until
it stands (:meth:`WalkingController._seek_ground`, on known ground too), and the feet correct the
attitude filter's roll and pitch no more than gravity does (:mod:`wbc_dcm.attitude`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .balance import BalanceCommand, make_balance
from .config import Scenario
from .contacts import ContactSchedule
from .cop_realisation import ComOffset, CopTracking, FootState, Realised, local_cop, model_gains, world_cop
from .dcm_planner import plan_from_gait, replan
from .ekf import DcmEkf, Estimate, RawEstimator
from .footsteps import plan_footsteps, sole_foothold
from .gait import GaitState, HeightMap, Side, Swing
from .lipm import GRAVITY, omega as lipm_omega
from .robot import KINDS, RobotSpec, ankle_axes, build_placo, leg_stiffness
from .sensors import Measurement, Processed, SensorProcessor
from .step_adaptation import StepAdaptationPolicy
from .swing import SwingFoot, swing_clearance
from .task_stack import TaskDef, TaskStack, read_tasks

LANDING_MOVED = 1e-3  # m: a settling landing that moved more than this moves its footstep at once
# rad, m: a larger angle or distance between the measured trunk and the task stack's model trunk
# (trunk_discrepancy) is a kinematics glitch and the last correction is kept. Measured on
# biped12, largest while the anchor sole is loaded: flat seed 0 1.1 deg / 29 mm, terrain seed 2
# 3.8 deg / 68 mm, steps seed 25 4.6 deg / 53 mm, a -35 N s push at 9.00 s 13 deg / 108 mm (held
# for its peak, and recovered); steps seed 4, whose stance foot slips 25 deg in yaw before it
# falls, up to 34 deg / 0.49 m.
SWING_CORRECTION_MAX = (0.3, 0.1)
LANDING_TAU = 0.02  # s, low-pass of a settling landing's measured position (encoder noise ~0.3 mm a tick)


def trunk_discrepancy(model: pin.SE3, measured: pin.SE3) -> tuple[float, float]:
    """How far apart two poses of the trunk are: the angle (rad) of the rotation between them and
    the distance (m) between their origins. Both are independent of where in the world the robot
    stands, unlike the translation of ``model * measured.inverse()``, which also carries the
    rotation times the distance from the world origin (a 3 degree pitch 1.9 m out reads 0.1 m)."""
    d = model.translation - measured.translation
    return float(pin.AngleAxis(model.rotation @ measured.rotation.T).angle), math.sqrt(d @ d)


@dataclass(frozen=True)
class ControlReport:
    """What one tick measured and decided (world frame, SI). Arrays are fresh or read-only.

    ``ctrl`` joint position targets (the robot's actuated joints, ``RobotSpec.joints``); ``dcm_est`` (2,), ``com_est`` (3,) the estimate;
    the reference now: ``dcm_ref``, ``cop_ref``, ``com_ref`` (2,) of the current plan, which every
    replan re-anchors (the plan made before walking is :attr:`WalkingController.nominal`); the
    commands: ``cop_cmd`` (2,) the balance part's CoP, ``com_cmd`` (3,) the task stack's CoM target;
    ``cop_meas`` (2,) the CoP from the sole sensors (nan when unloaded); ``support`` (V, 2) the
    support polygon now; ``swing_side`` ("left", "right", "" in double support); ``status`` and
    ``active`` of the balance solve; the gait's ``footsteps`` (F, 7), ``touchdowns`` (n, 8) and
    ``adaptations`` (n, 5) so far (:meth:`~wbc_dcm.gait.GaitState.table`,
    :meth:`~wbc_dcm.gait.GaitState.touchdown_table`, :meth:`~wbc_dcm.gait.GaitState.adaptation_table`);
    ``adaptation_failures``, the step-adaptation QPs that failed so far.
    """

    ctrl: np.ndarray
    dcm_est: np.ndarray
    com_est: np.ndarray
    dcm_ref: np.ndarray
    cop_ref: np.ndarray
    com_ref: np.ndarray
    cop_cmd: np.ndarray
    com_cmd: np.ndarray
    cop_meas: np.ndarray
    support: np.ndarray
    swing_side: str
    status: str
    active: int
    footsteps: np.ndarray
    touchdowns: np.ndarray
    adaptations: np.ndarray
    adaptation_failures: int


class WalkingController:
    """The paper's controller on a robot (see the module docstring). ``height_map``: the ground the
    controller may read (known terrain), or None. ``tasks``: extra tasks the task stack carries
    while walking (a task file's name or path, or :class:`~wbc_dcm.task_stack.TaskDef` s), e.g.
    hands held in front of the trunk; the walk starts from a posture that already meets them."""

    def __init__(self, sc: Scenario, spec: RobotSpec, height_map: HeightMap | None = None,
                 tasks: str | list[TaskDef] | None = None):
        cfg = self.cfg = sc.controller
        self.sc, self.spec = sc, spec
        self.z_c = sc.gait.com_height if sc.gait.com_height > 0 else spec.com_height
        self.omega = lipm_omega(self.z_c)
        self.height_map = height_map if sc.terrain.known else None
        foothold = None if self.height_map is None else sole_foothold(self.height_map, spec.sole_size)
        plan = plan_footsteps(sc.gait, sole_size=spec.sole_size,
                              height=None if self.height_map is None else self._ground_height, foothold=foothold)
        # blind on uneven ground: footstep heights and tilts come from the landings, and a swing that
        # finds no ground on time keeps descending, as on known terrain
        self.blind = sc.terrain.kind != "flat" and not sc.terrain.known
        self.uneven = self.height_map is not None or self.blind  # ground a landing may not find where it was aimed
        self.gait = GaitState(plan, spec.sole_size, self.height_map, cop_inset=sc.gait.cop_inset,
                              measured_ground=self.blind)
        self.schedule = ContactSchedule(self.gait, rows=8, margin=cfg.mpc.margin)
        self.nominal = self.plan = plan_from_gait(plan, self.omega)
        self.robot = build_placo(spec)
        self.stack = TaskStack.from_toml("walking", self.robot, name=spec.name, dt=cfg.dt)  # velocity limits' period
        extra = read_tasks(tasks) if isinstance(tasks, (str, Path)) else list(tasks or [])
        self.extra_tasks = self.stack.add_tasks(extra)
        model = self.robot.model
        # the servo targets: the actuated joints (the 12 leg joints, then a robot's free joints)
        self.joint_idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in spec.joints])
        self.q_stand = self.stack.converge() if self.extra_tasks else self.robot.state.q.copy()
        self.sensing = SensorProcessor(spec, cfg.tick, sc.gait.direction, cfg.estimator, ground_known=not self.blind)
        self.weight = self.sensing.mass * GRAVITY
        self.contact_force = cfg.swing.contact_load * self.weight  # N: a sole carrying more stands
        self.estimator = DcmEkf(cfg.tick, cfg.estimator) if cfg.ekf else RawEstimator(cfg.tick, cfg.estimator)
        self.cop_cmd = self.plan.cops[0].copy()
        self.balance = make_balance(self.omega, cfg, self.cop_cmd)
        self.realisation = self._make_realisation()
        # the paper's ZMP baseline walks its footsteps as planned: no step adaptation (nor early lift-off)
        adapts = cfg.step_adaptation and cfg.mpc.kind != "zmp_fixed"
        self.adaptation = (StepAdaptationPolicy(self.omega, cfg.step, plan.t_ds, plan.ds_split, cfg.replan_steps,
                                                foothold=foothold)
                           if adapts else None)
        self.swing_foot = SwingFoot(sc.gait.swing_height, cfg.swing.retarget_speed, cfg.swing.late_descent,
                                    cfg.swing.late_max, cfg.dt, cfg.swing.lag_tolerance, cfg.swing.lag_lift,
                                    cfg.swing.lag_lift_max)
        self.ticks_per_decision = max(1, round(cfg.dt / cfg.tick))
        self.anchor = Side(sc.gait.first_swing).other  # the sole the kinematics are anchored on
        self.settling: tuple[float, Side, int] | None = None  # (until, side, footstep) of a landing
        self._landing: np.ndarray | None = None  # its filtered measured position (2,)
        self._sought = 0.0  # m the landing's footstep was lowered to find the ground (_seek_ground)
        self.ground = 0.0  # low-passed support height (terrain)
        self.R_trunk = np.array([[np.cos(sc.gait.direction), -np.sin(sc.gait.direction), 0.0],
                                 [np.sin(sc.gait.direction), np.cos(sc.gait.direction), 0.0], [0.0, 0.0, 1.0]])
        self._ticks = 0
        self._estimate: Estimate | None = None
        self._last: ControlReport | None = None
        self._correction = np.eye(4)  # measured trunk -> model trunk (see _trunk_correction)
        self._flat_half = 0.5 * np.asarray(spec.sole_size, dtype=float) - cfg.estimator.attitude_edge_margin
        self._tables = (-1, None, None, None)  # (gait version, footsteps, touchdowns, adaptations)

    def _make_realisation(self):
        """The CoP realisation ``controller.cop_mode`` names, its gains from the robot model."""
        cfg, spec = self.cfg, self.spec
        ankle_kp = spec.actuators[spec.leg_joints[KINDS.index("ankle_pitch")]].kp
        self.gains = model_gains(cfg, self.sensing.mass, self.z_c, ankle_kp, spec.sole_size[0], blind=self.blind)
        kappa, k_ff = self.gains["cop_gain"], self.gains["compliance_ff"]
        # the ankle (pitch, roll) servo targets the CoP loop offsets, per side
        self.ankle_idx = {side: [6 * side.index + KINDS.index(k) for k in ("ankle_pitch", "ankle_roll")] for side in Side}
        if cfg.cop_mode == "com_offset":
            return ComOffset(kappa, k_ff)
        loop = cfg.cop_loop
        return CopTracking(kappa, k_ff, ankle_axes(spec, self.sensing.model), ankle_kp,
                           leg_stiffness(spec, self.sensing.model), self.gains["bandwidth"],
                           loop.release, self.gains["limit"], spec.sole_size, cfg.mpc.margin, loop.min_load * self.weight,
                           cfg.dt)

    # -- interface for the runner ------------------------------------------------------------
    def initial_q(self) -> np.ndarray:
        """Standing configuration (Pinocchio order), soles on the ground: for the plant's reset."""
        return self.q_stand.copy()

    @property
    def walk_end(self) -> float:
        """Time (s) at which the planned walk has ended and the robot stands still."""
        return self.nominal.t_end

    def parts(self) -> dict:
        """The parts of the controller by name (for profiling: ``wbc-dcm bench`` times their calls)."""
        parts = {"sensing": self.sensing, "estimator": self.estimator, "balance": self.balance,
                 "realisation": self.realisation, "stack": self.stack, "adaptation": self.adaptation}
        inner = getattr(self.balance, "mpc", None) or getattr(self.balance, "zmp", None)
        parts["mpc"] = inner
        return parts

    # -- one tick -----------------------------------------------------------------------------
    def step(self, meas: Measurement) -> ControlReport:
        """One loop tick: the block diagram of the module docstring."""
        meas.check()
        t = meas.t
        decide = self._ticks % self.ticks_per_decision == 0
        self._ticks += 1
        loads, soles = {}, {}  # side -> sole normal load (N); side -> (its own CoP, load) (local_cop)
        for side in Side:
            frame = side.frame
            loads[side] = -float(meas.force[frame][2])
            soles[side] = local_cop(meas.force[frame], meas.torque[frame])
        if decide:
            self._early_liftoff(t)
        swing = self._swing_at(t)
        self._choose_anchor(swing, loads)
        contact = self.contact_force
        anchored = loads[self.anchor] > contact and self._flat(soles[self.anchor][0])
        still = self.gait.k == 0 and swing is None and min(loads.values()) > contact  # the standing start
        sensed = self.sensing.process(meas, self.anchor.frame, self.gait.stance_pose(self.anchor), anchored, still)
        if self.settling is not None:
            self._follow_landing(t, sensed, loads)
        est = self._estimate = self._estimate_state(sensed)
        if not decide:
            return self._hold(t, est, sensed)
        if swing is not None:
            swing = self._swing_events(t, swing, loads, sensed, est)
        cmd = self.balance.command(t, est, self.plan, self.schedule)
        self.cop_cmd = cmd.cop
        com_ref = self.plan.com(t)[0]
        realised = self.realisation.realise(com_ref, cmd.cop, cmd.cop_ref, self._feet(soles, sensed, cmd))
        com_cmd = self._com_command(realised.com, swing)
        q = self._solve_stack(t, com_cmd, swing, realised.lift, self._trunk_correction(sensed, loads))
        return self._report(est, sensed, cmd, com_ref, com_cmd, self._servo_targets(q, realised), swing)

    # -- the stages ---------------------------------------------------------------------------
    def _swing_at(self, t: float) -> Swing | None:
        sw = self.gait.swing
        return sw if sw is not None and t >= sw.t_lift else None

    def _choose_anchor(self, swing: Swing | None, loads: dict) -> None:
        """The sole whose world pose the kinematics trust: the stance sole in single support and
        while a landing settles (the landing foot is measured from the other sole), else the
        clearly more loaded one (``controller.anchor_hysteresis``)."""
        if swing is not None:
            self.anchor = swing.side.other
        elif self.settling is not None:
            self.anchor = self.settling[1].other
        elif loads[self.anchor.other] > loads[self.anchor] + self.cfg.anchor_hysteresis * self.weight:
            self.anchor = self.anchor.other

    def _flat(self, cop: np.ndarray) -> bool:
        """Whether a sole's own CoP ``cop`` (2,) (sole frame, from its force-torque reading: nan
        without load) lies at least ``estimator.attitude_edge_margin`` inside its edges: a sole that
        may not be tipping."""
        if self.cfg.estimator.attitude_edge_margin <= 0.0:
            return True
        return bool(np.all(np.abs(cop) <= self._flat_half))

    def _estimate_state(self, sensed: Processed) -> Estimate:
        z_ground = float(self.gait.stance_pose(self.anchor)[2, 3])
        if self._estimate is None:  # the robot starts standing still
            self.estimator.reset(sensed.com, com_vel0=np.zeros(3), z_ground=z_ground,
                                 cop0=sensed.cop if sensed.cop_valid else self.cop_cmd, cop_z=sensed.cop_z)
        return self.estimator.step(sensed.com, sensed.cop, sensed.cop_valid, sensed.acc_world, self.cop_cmd,
                                   z_ground=z_ground, cop_z=sensed.cop_z)

    def _early_liftoff(self, t: float) -> None:
        """In double support after a swing: when the estimated DCM has left the support polygon
        forward or backward, or sideways toward the foot that swings next, by more than half the
        dead band of that direction, lift that foot now: waiting for the planned lift-off would let
        the DCM run away before the next step can catch it."""
        sw = self.gait.swing
        if (self.adaptation is None or not self.cfg.step.early_liftoff or sw is None or t >= sw.t_lift
                or self.gait.k == 0 or self._estimate is None):
            return
        poly = self.schedule.at(t)
        yaw = self.sc.gait.direction
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        outward = sw.side.sign * np.array([-np.sin(yaw), np.cos(yaw)])
        band = self.cfg.step.dead_band
        outside = poly.A @ self._estimate.dcm - poly.b  # > 0: beyond that edge (m)
        sagittal = np.abs(poly.A @ fwd) > 0.9  # the edges facing forward or backward
        lateral = poly.A @ outward > 0.9  # the edges facing the swing foot's side
        if np.any(outside[sagittal] > 0.5 * band[0]) or np.any(outside[lateral] > 0.5 * band[1]):
            self.gait.shift_events(sw.t_lift, t - sw.t_lift)
            self._replan(t)

    def _swing_events(self, t: float, swing: Swing, loads: dict, sensed: Processed, est: Estimate) -> Swing | None:
        """The swing in flight: its phase, a touchdown from the sole force (or the end of the swing
        on the clock), on known terrain a late landing, and step adaptation. Returns the swing still
        in flight, or None once it has landed."""
        foot, gait = self.swing_foot, self.gait
        if not foot.active:
            foot.start(gait.positions[swing.src], gait.positions[swing.dst], self._clearance(swing))
            if self.adaptation is not None:
                self.adaptation.new_swing()
        else:
            foot.advance(t, swing.t_land)
        foot.measure(sensed.feet[swing.side.frame][:3, 3])
        contact = loads[swing.side] > self.contact_force
        if foot.ended and (self.uneven or foot.lagging) and not contact and foot.can_descend():
            foot.descend()  # no ground yet (uneven ground, or a foot behind its target): extend the single support
            gait.shift_events(swing.t_land, t + self.cfg.dt - swing.t_land)
            self._replan(t)
        elif foot.ended or (contact and foot.phase > self.cfg.swing.early_contact_phase
                            and foot.at_goal(gait.positions[swing.dst])):
            self._touchdown(t, swing, sensed)
            return None
        elif self.adaptation is not None:
            proposal = self.adaptation.propose(t, min(foot.phase, 1.0), gait, self.plan, est.dcm,
                                               None if foot.measured is None else foot.measured[:2])
            if proposal is not None:
                gait.adapt(t, *proposal)
                self._replan(t, xi=est.dcm)
        return swing

    def _touchdown(self, t: float, swing: Swing, sensed: Processed) -> None:
        """The swing has landed: the plan continues from the measured landing, which keeps being
        re-measured while the foot settles (``controller.swing.settle_time``)."""
        self.gait.touchdown(t, swing, sensed.feet[swing.side.frame])
        self.swing_foot.active = False
        self._replan(t)
        self.settling = (t + self.cfg.swing.settle_time, swing.side, swing.dst)
        self._sought = 0.0

    def _follow_landing(self, t: float, sensed: Processed, loads: dict) -> None:
        """While a landing settles: follow the landed sole's measured position, low-passed over
        ``LANDING_TAU`` against the encoders' noise; at the end of the window the footstep takes the
        filtered measurement exactly (and its heading, and on unknown ground its height and tilt:
        :meth:`~wbc_dcm.gait.GaitState.place`) and the plan continues from there.

        The landing is measured from the anchor, the old stance sole, and only while that sole
        carries at least the landed sole's load: past that it unloads, rolls onto its toe and creeps
        back in push-off, and kinematics anchored on it would carry the creep into the landing as a
        believed world ahead of the true one (flat seed 1: the single-support CoP's sagittal mean
        error -3.1 mm with every tick of the window measured, -2.2 without the unloaded ones)."""
        until, side, i = self.settling
        if self.uneven and loads[side] < self.contact_force:
            until = self._seek_ground(t, side, i, until)
        measured = sensed.feet[side.frame][:3, 3]
        if self._landing is None:
            self._landing = measured.copy()
        elif loads[self.anchor] >= loads[side]:
            self._landing = self._landing + (measured - self._landing) * min(1.0, self.cfg.tick / LANDING_TAU)
        error = self._landing[:2] - self.gait.positions[i, :2]
        if np.linalg.norm(error) > LANDING_MOVED and t < until:
            self.gait.move_footsteps(i, error)
        if t >= until:  # where, how turned (and on unknown ground how high, how tilted) it came to rest
            rest = sensed.feet[side.frame].copy()
            rest[:3, 3] = self._landing
            self.gait.place(i, rest)
            if self.blind:
                self.realisation.absorb(side)  # the footstep has the tilt its sole turned to
            self.settling, self._landing = None, None
            self._replan(t)

    def _seek_ground(self, t: float, side: Side, i: int, until: float) -> float:
        """Uneven ground: a landed sole that carries no load (it met the ground with an edge and
        tipped back, or bounced) is lowered at ``controller.swing.late_descent``, at most
        ``late_max`` in all, and its landing's window stays open: its pose is taken once it stands.
        Returns the window's end. (Blind on the random ground, seeds 1-10: soles planned in contact
        hung 5-80 mm above the ground for 80-260 ticks of each run; none on known ground where the
        walk succeeds.) On a known map the lowering mostly does not hold: a settling landing that
        moves its footstep (``move_footsteps``) has its height fitted to the map again (correlation
        0.2 m seed 4: lowered 36 mm in 0.25 s, aimed 1 mm above the map's plane throughout). Keeping
        the drop walked known seeds 1-20 20 of 20 (19 without) but 21-40 17 (19), so it is not kept."""
        late = self.cfg.swing
        if self._sought < late.late_max:
            step = late.late_descent * self.cfg.tick
            self.gait.lower(i, step)
            self._sought += step
            until = max(until, t + self.cfg.tick)
            self.settling = (until, side, i)
        return until

    def _replan(self, t: float, xi: np.ndarray | None = None) -> None:
        """Rebuild the DCM reference from ``t`` with the current footsteps and timing, starting
        where the current one is (or at the estimated DCM ``xi``), the CoM continuing from it."""
        step = self.gait.step_index(t)
        if step == 0:
            return  # still in the standing start: nothing has changed yet
        cops, durations, t_first = self.gait.steps_from(step, self.cfg.replan_steps)
        xi_now = self.plan.dcm(t)[0] if xi is None else xi
        self.plan = replan(t, xi_now, cops, durations, self.omega, self.gait.t_ds, self.gait.split,
                           t_first=t_first, com=self.plan.com(t)[0])

    def _feet(self, soles: dict, sensed: Processed, cmd: BalanceCommand) -> dict[Side, FootState]:
        """Each sole's pose, load and own CoP as measured (``soles``: side -> its :func:`local_cop`),
        and whether the plan has it in contact now."""
        planned = {self.gait.sides[i] for i in cmd.support.feet}
        feet = {}
        for side in Side:
            pose = sensed.feet[side.frame]
            local, fz = soles[side]
            feet[side] = FootState(pose, fz, world_cop(pose, local), side in planned)
        return feet

    def _servo_targets(self, q: np.ndarray, realised: Realised) -> np.ndarray:
        """The joint targets: the task stack's, plus the CoP realisation's ankle offsets."""
        ctrl = q[self.joint_idx_q]
        for side, idx in self.ankle_idx.items():
            ctrl[idx] += realised.ankle[side]
        return ctrl

    def _com_command(self, com_xy: np.ndarray, swing: Swing | None) -> np.ndarray:
        """The task stack's CoM target: the CoP realisation's x-y at the LIPM height above the
        low-passed support height (``controller.ground_tau``). The support height is the mean of
        the two soles' footsteps; on known ground, during a swing down to a lower footstep, that
        footstep's height, so the CoM goes down while the foot does: the stance leg cannot lower the
        swing foot a step down and a step ahead from the height of the tread it stands on (known
        steps, 2.4-4 cm down: the swing hung above its tread and the stance sole lifted off). Blind,
        the landing's height is a guess until it lands (blind seeds 21-30: 0 of 10 with the rule, 1
        of 10 without)."""
        g = self.gait
        support = 0.5 * (g.positions[g.current[Side.LEFT], 2] + g.positions[g.current[Side.RIGHT], 2])
        if swing is not None and self.height_map is not None:
            support = min(support, float(g.positions[swing.dst, 2]))
        self.ground += (support - self.ground) * min(1.0, self.cfg.dt / self.cfg.ground_tau)
        return np.array([com_xy[0], com_xy[1], self.ground + self.z_c])

    def _trunk_correction(self, sensed: Processed, loads: dict) -> np.ndarray:
        """The transform (4x4) from where the measured trunk is to where the task stack's model has
        it: what carries a world target of the swing sole into the model. Updated only while the
        anchor sole carries load (else the kinematic trunk pose is unanchored) and while the two
        trunks are within ``SWING_CORRECTION_MAX`` of each other (:func:`trunk_discrepancy`)."""
        if loads[self.anchor] > self.cfg.cop_loop.min_load * self.weight:
            model, measured = pin.SE3(self.robot.get_T_world_frame("trunk")), pin.SE3(sensed.trunk)
            angle, distance = trunk_discrepancy(model, measured)
            if angle <= SWING_CORRECTION_MAX[0] and distance <= SWING_CORRECTION_MAX[1]:
                self._correction = (model * measured.inverse()).homogeneous
        return self._correction

    def _solve_stack(self, t: float, com: np.ndarray, swing: Swing | None, lift: dict, correction: np.ndarray) -> np.ndarray:
        """Targets of the soles (stance: where the controller believes them, raised by the CoP
        realisation's ``lift``; swing: in flight), CoM and trunk, and one task-stack solve.

        The swing sole's target is where the foot should be in the world, carried into the task
        stack's model through the measured trunk pose (``correction``, :meth:`_trunk_correction`): the swing leg holds its joint
        angles, so the real foot sits where the model's does relative to the trunk, and a body the
        servos let tilt (a push) would otherwise put the foot down short."""
        feet = {side: self.gait.stance_pose(side).copy() for side in Side}
        for side in Side:
            feet[side][2, 3] += lift[side]
        if swing is not None:
            self.swing_foot.retarget(self.gait.positions[swing.dst])
            T = self.gait.foot_pose(swing.dst).copy()
            T[:3, 3] = self.swing_foot.target()
            feet[swing.side] = correction @ T
        self.stack.set_targets(com=com, left_foot=feet[Side.LEFT], right_foot=feet[Side.RIGHT], trunk_R=self.R_trunk,
                               check=False)
        if self.extra_tasks:
            self.stack.update_targets(t)
        return self.stack.solve(self._ticks)

    def _clearance(self, swing: Swing) -> float:
        """Extra apex (m) so the swing sole clears known terrain (:func:`~wbc_dcm.swing.swing_clearance`)."""
        if self.height_map is None:
            return 0.0
        g = self.gait
        return swing_clearance(self.height_map.height_at, g.positions[swing.src], g.positions[swing.dst],
                               g.foot_pose(swing.dst)[:3, :3], self.spec.sole_size[0])

    def _ground_height(self, x: float, y: float) -> float:
        return float(self.height_map.height_at(x, y))

    # -- reports ------------------------------------------------------------------------------
    def _gait_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The gait's tables for the report, made once per change of the gait (read-only)."""
        if self._tables[0] != self.gait.version:
            tables = (self.gait.table(), self.gait.touchdown_table(), self.gait.adaptation_table())
            for a in tables:
                a.flags.writeable = False
            self._tables = (self.gait.version, *tables)
        return self._tables[1:]

    def _report(self, est, sensed, cmd: BalanceCommand, com_ref, com_cmd, ctrl, swing) -> ControlReport:
        steps, touchdowns, adaptations = self._gait_tables()
        report = self._last = ControlReport(
            ctrl=ctrl, dcm_est=est.dcm, com_est=est.com, dcm_ref=cmd.dcm_ref, cop_ref=cmd.cop_ref, com_ref=com_ref,
            cop_cmd=cmd.cop, com_cmd=com_cmd, cop_meas=sensed.cop, support=cmd.support.vertices,
            swing_side=swing.side.value if swing is not None else "", status=cmd.status, active=cmd.active,
            footsteps=steps, touchdowns=touchdowns, adaptations=adaptations,
            adaptation_failures=len(self.adaptation.failures) if self.adaptation is not None else 0)
        return report

    def _hold(self, t: float, est: Estimate, sensed: Processed) -> ControlReport:
        """A tick between control periods: the estimate is new, the decision (joint targets, CoP
        and CoM commands, support) is the last control period's; the references are those now."""
        last = self._last
        xi, xi_dot = self.plan.dcm(t)
        return ControlReport(**{
            **last.__dict__, "dcm_est": est.dcm, "com_est": est.com, "cop_meas": sensed.cop, "dcm_ref": xi,
            "cop_ref": xi - xi_dot / self.omega, "com_ref": self.plan.com(t)[0]})
