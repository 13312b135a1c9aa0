"""The reference walker: PlaCo's own pattern generator, open loop, in the same MuJoCo plant.

Issue 5 measures wbc-dcm against it ("match its distance, beat its tracking, run as fast"), and
``wbc-dcm bench --only reference`` times it beside the closed loop, so a speed figure can be read
relative to this machine rather than as a bare number.

What runs, as in PlaCo's ``walk/walk.py`` example:

- ``placo.WalkPatternGenerator``: PlaCo's ZMP jerk MPC over the footsteps of
  ``placo.FootstepsPlannerRepetitive`` (``gait.n_steps`` steps of ``gait.step_length``, feet
  ``gait.step_width`` apart, single support ``(1 - double_support_ratio) step_duration``, double
  support the rest; the CoM at ``gait.com_height`` or the robot's nominal), 10 QP steps a single
  support and a horizon of 48 (the example's values), replanned every ``replan_dt`` (0.1 s, the
  example's) from its own trajectory: a receding horizon of at most 10 footsteps ahead (the
  example's), counted down at the end so the walk stops after ``gait.n_steps``; ``replan_dt = 0``
  plans the whole walk once instead;
- every ``controller.dt``: ``WalkTasks.update_tasks_from_trajectory`` and one ``KinematicsSolver``
  solve, the leg joints sent as position-servo targets; nothing is measured (no feedback);
- MuJoCo at ``sim.dt``, settled first exactly like :func:`wbc_dcm.sim.simulate`, with the scenario's
  pushes (so its push map is measured in the same plant, beside the closed loop's); the same fall test.

Units SI, world frame (x forward, z up). The DCM reference is PlaCo's planned CoM plus its planned
velocity over omega; the truth is the plant's.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .config import Scenario
from .errors import ConfigError
from .lipm import omega as lipm_omega
from .robot import RobotSpec, build_placo, standing_com_height
HORIZON_STEPS = 10  # footsteps planned ahead at each replan (PlaCo's example)


def _parameters(sc: Scenario, spec: RobotSpec, com_height: float, whole: bool):
    import placo

    g = sc.gait
    p = placo.HumanoidParameters()
    ssp = (1.0 - g.double_support_ratio) * g.step_duration
    p.single_support_duration = ssp
    p.single_support_timesteps = 10
    p.double_support_ratio = g.double_support_ratio / (1.0 - g.double_support_ratio)  # of the SSP
    p.startend_double_support_ratio = g.initial_double_support / ssp
    p.planned_timesteps = 10_000 if whole else 48  # the whole walk in one plan, or the example's horizon
    p.walk_com_height = com_height
    p.walk_foot_height = g.swing_height
    p.walk_trunk_pitch = 0.0
    p.walk_foot_rise_ratio = 0.2
    p.foot_length, p.foot_width = spec.sole_size
    p.feet_spacing = g.step_width
    p.zmp_margin = 0.02
    p.foot_zmp_target_x = p.foot_zmp_target_y = 0.0
    p.walk_max_dtheta = 1.0
    p.walk_max_dy = 0.1
    p.walk_max_dx_forward = abs(g.step_length) + 1e-3  # (the default 0.08 clips 0.10 m steps silently)
    p.walk_max_dx_backward = abs(g.step_length) + 1e-3
    return p


def walk(sc: Scenario, spec: RobotSpec, duration: float | None = None, replan_dt: float = 0.1) -> dict:
    """Run PlaCo's open-loop walk of ``sc.gait`` on ``spec``; return its summary (see below).

    Keys: ``fell``, ``fall_time``, ``fall_reason``, ``steps`` (touchdowns, counted as in the
    closed loop's log), ``distance`` (m, CoM x travel), ``max_dcm_error`` / ``rms_dcm_error`` /
    ``rms_com_error`` (m, the true DCM and CoM against PlaCo's plan), ``plan_time`` (s of wall time
    of the first plan, before the loop), ``replans`` and ``replan_us`` (mean wall time of one),
    ``sim_time``, ``wall_time`` (s, the loop, replans included) and ``real_time_factor``.
    """
    import placo

    from .plant import MujocoPlant
    from .sim import CONTACT_FORCE, SETTLE, fall_cause, touchdowns

    if sc.terrain.kind != "flat":
        raise ConfigError("the PlaCo reference walker runs flat ground only")
    if sc.gait.direction != 0.0 or sc.gait.first_swing != "right":
        raise ConfigError("the PlaCo reference walker walks straight along +x, right foot first")
    com_height = sc.gait.com_height or standing_com_height(spec)
    w = lipm_omega(com_height)
    if replan_dt < 0:
        raise ConfigError(f"replan_dt must be >= 0 s, got {replan_dt}")
    robot = build_placo(spec)
    params = _parameters(sc, spec, com_height, whole=replan_dt == 0)
    solver = placo.KinematicsSolver(robot)
    solver.enable_velocity_limits(True)
    n_sub = max(1, round(sc.controller.dt / sc.sim.dt))  # physics steps per control tick
    dt = n_sub * sc.sim.dt
    solver.dt = dt
    tasks = placo.WalkTasks()
    tasks.initialize_tasks(solver, robot)
    tasks.reach_initial_pose(np.eye(4), params.feet_spacing, com_height, 0.0)

    planner = placo.FootstepsPlannerRepetitive(params)
    T_l = placo.flatten_on_floor(robot.get_T_world_left())
    T_r = placo.flatten_on_floor(robot.get_T_world_right())
    wpg = placo.WalkPatternGenerator(robot, params)
    planner.configure(sc.gait.step_length, 0.0, 0.0, sc.gait.n_steps)  # the whole walk: its length and end
    whole = planner.plan(placo.HumanoidRobot_Side.right, T_l, T_r)
    t_walk = sum(wpg.support_default_duration(s)
                 for s in placo.FootstepsPlanner.make_supports(whole, 0.0, True, params.has_double_support(), True))
    planned_distance = 0.5 * (whole[-1].frame[0, 3] + whole[-2].frame[0, 3] - whole[0].frame[0, 3] - whole[1].frame[0, 3])
    if replan_dt > 0:
        planner.configure(sc.gait.step_length, 0.0, 0.0, min(HORIZON_STEPS, sc.gait.n_steps))
    t0 = time.perf_counter()
    footsteps = planner.plan(placo.HumanoidRobot_Side.right, T_l, T_r)  # the side that flies first
    supports = placo.FootstepsPlanner.make_supports(footsteps, 0.0, True, params.has_double_support(), True)
    traj = wpg.plan(supports, robot.com_world(), 0.0)
    plan_time = time.perf_counter() - t0

    rng = np.random.default_rng(sc.seed)  # (unused noise: the walker reads no sensor)
    plant = MujocoPlant(spec, sc.noise, rng, pushes=sc.pushes, dt=sc.sim.dt)  # the scenario's pushes act on it too
    plant.start(robot.state.q, robot.model, SETTLE)
    truth0 = plant.truth_series([plant.sample()])
    z0 = float(truth0["com"][0, 2])
    T_end = duration if duration is not None else t_walk + sc.gait.final_settle
    names = list(spec.leg_joints)
    rows, ref = [], []
    fell, fall_time, fall_reason = False, None, ""
    wall0 = time.perf_counter()
    t, last_replan, replans, replan_wall = 0.0, 0.0, 0, 0.0
    g = sc.gait
    while plant.t < T_end - 1e-9:
        if replan_dt > 0 and t - last_replan > replan_dt and t < traj.t_end and wpg.can_replan_supports(traj, t):
            r0 = time.perf_counter()
            # in the single support of swing s (1-based), the plan restarts from its stance foot and
            # the landing of swing s: n_steps - s swings are left
            s = math.floor((t - g.initial_double_support) / g.step_duration) + 1
            planner.configure(g.step_length, 0.0, 0.0, min(HORIZON_STEPS, g.n_steps - s))
            supports = wpg.replan_supports(planner, traj, t, last_replan)
            last_replan = t
            traj = wpg.replan(supports, traj, t)
            replans += 1
            replan_wall += time.perf_counter() - r0
        tt = min(t, traj.t_end)
        tasks.update_tasks_from_trajectory(traj, tt)
        robot.update_kinematics()
        solver.solve(True)
        if not traj.support_is_both(tt):
            robot.update_support_side(str(traj.support_side(tt)))
            robot.ensure_on_floor()
        plant.step(np.array([robot.get_joint(n) for n in names]), n_sub)
        t += dt
        row = plant.sample()
        rows.append(row)
        c, v = traj.get_p_world_CoM(min(t, traj.t_end)), traj.get_v_world_CoM(min(t, traj.t_end))
        ref.append((c[0], c[1], c[0] + v[0] / w, c[1] + v[1] / w))
        reason = fall_cause(plant, row, z0)
        if reason:
            fell, fall_time, fall_reason = True, float(row[0]), reason
            break
    tr = plant.truth_series(rows)
    wall = time.perf_counter() - wall0  # the truth's reconstruction included, as in sim.simulate
    ref_a = np.array(ref)
    dcm = tr["com"][:, :2] + tr["com_vel"][:, :2] / w
    e_dcm = np.linalg.norm(dcm - ref_a[:, 2:], axis=1)
    e_com = np.linalg.norm(tr["com"][:, :2] - ref_a[:, :2], axis=1)
    log = {"t": tr["t"], "fz": tr["fz"], "feet_pos": tr["feet_pos"]}
    touch = touchdowns(log, truth0["fz"][0] > CONTACT_FORCE)
    push_end = max((p.time + p.duration for p in sc.pushes), default=None)
    sim_t = float(tr["t"][-1])
    return {
        "fell": fell,
        "fall_time": fall_time,
        "fall_reason": fall_reason,
        "steps": int(len(touch)),
        "steps_after_push": None if push_end is None else int(np.count_nonzero(touch[:, 0] > push_end)),
        "distance": float(tr["com"][-1, 0] - tr["com"][0, 0]),
        "planned_distance": float(planned_distance),
        "max_dcm_error": float(e_dcm.max()),
        "rms_dcm_error": float(np.sqrt(np.mean(e_dcm**2))),
        "rms_com_error": float(np.sqrt(np.mean(e_com**2))),
        "plan_time": plan_time,
        "replans": replans,
        "replan_us": replan_wall / replans * 1e6 if replans else None,
        "sim_time": sim_t,
        "wall_time": wall,
        "real_time_factor": sim_t / wall,
    }
