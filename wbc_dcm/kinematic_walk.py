"""Kinematic walking (``wbc-dcm ik``): the planner's CoM reference and swing-foot trajectories
tracked by the task stack, no physics.

Per control tick (``dt`` s): CoM target = planned CoM x-y (:mod:`wbc_dcm.dcm_planner`) at the LIPM
height ``z_c`` (scenario ``gait.com_height``, or the robot's nominal) above the mean stance height;
each foot either rests on its current footstep or follows :func:`wbc_dcm.swing.swing_position`
between footsteps (zero velocity at lift-off and touchdown, apex ``gait.swing_height``); trunk
upright, heading along ``gait.direction``. One :meth:`TaskStack.solve` per tick (``tasks/walking.toml``),
plus any extra tasks (``tasks``: a task file's ``[tasks.NAME]`` tables or :class:`TaskDef` s, e.g.
``tasks/walking_hands.toml`` on ``talos_arms``), whose moving targets follow
:meth:`TaskStack.update_targets` and whose errors (in the task stack's model) are recorded.

Before ``t = 0`` the robot moves from :func:`~wbc_dcm.robot.build_placo`'s standing posture to the
plan's initial stance over ``PREP`` seconds (not recorded). World frame, SI units.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .dcm_planner import plan_from_gait
from .footsteps import plan_footsteps
from .lipm import omega as lipm_omega
from .robot import RobotSpec, build_placo
from .swing import swing_position
from .task_stack import TaskDef, TaskStack, load_tasks

PREP = 1.0  # s, move from the standing posture to the plan's initial stance


def _blend(s: float) -> float:
    """Quintic 0 -> 1 on [0, 1], zero slope at both ends (yaw during a swing, the preparation)."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _T(p, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def foot_targets(gait_plan, swing_height: float, t: float) -> dict[str, tuple[np.ndarray, float]]:
    """``{"left_foot": (position (3,), yaw), "right_foot": ...}`` at time ``t``."""
    out = {}
    for side in ("left", "right"):
        fs = [f for f in gait_plan.footsteps if f.side == side and f.t_start <= t]
        cur = fs[-1] if fs else next(f for f in gait_plan.footsteps if f.side == side)
        out[f"{side}_foot"] = (np.asarray(cur.position, float), cur.yaw)
    sw = gait_plan.swing_at(t)
    if sw is not None:
        a, b = gait_plan.footsteps[sw.src], gait_plan.footsteps[sw.dst]
        s = (t - sw.t_lift) / (sw.t_land - sw.t_lift)
        out[f"{sw.side}_foot"] = (swing_position(a.position, b.position, swing_height, s),
                                  a.yaw + (b.yaw - a.yaw) * _blend(s))
    return out


def run_ik(scenario, robot_spec: RobotSpec, dt: float | None = None,
           tasks: str | Path | list[TaskDef] | None = None) -> dict[str, np.ndarray]:
    """Kinematic walk of ``scenario`` on ``robot_spec``; returns arrays sampled every ``dt`` s.

    Keys: ``t`` (N,); ``q`` (N, nq) Pinocchio configurations; ``joints`` (N, 12) leg joint angles
    (rad, ``robot_spec.leg_joints`` order) and ``joint_names``; ``com``/``com_ref`` (N, 3);
    ``left_foot``/``left_foot_ref``, ``right_foot``/``right_foot_ref`` (N, 3) sole positions;
    ``com_error``, ``left_foot_error``, ``right_foot_error`` (N,) m; ``footsteps`` (K, 3);
    ``single_support`` (N,) bool (a foot swings). With ``tasks`` (a task file, path or shipped
    name, or :class:`TaskDef` s added to the walking stack): ``task_names`` and, per error of
    :meth:`TaskStack.errors` they give (``NAME``, ``NAME_rot``), ``task_error_<key>`` (N,) m / rad.
    """
    gait = scenario.gait
    dt = float(dt if dt is not None else scenario.controller.dt)
    z_c = gait.com_height or robot_spec.com_height
    gp = plan_footsteps(gait, sole_size=robot_spec.sole_size)
    plan = plan_from_gait(gp, lipm_omega(z_c))
    t_end = scenario.duration or (gp.t_end + gait.final_settle)

    robot = build_placo(robot_spec)
    stack = TaskStack.from_toml("walking", robot, name=robot_spec.name)
    extra = load_tasks(tasks, stack) if isinstance(tasks, (str, Path)) else stack.add_tasks(tasks or [])
    trunk_R = _T(np.zeros(3), gait.direction)[:3, :3]

    def targets(t):
        feet = foot_targets(gp, gait.swing_height, t)
        c_xy, _ = plan.com(t)
        ground = 0.5 * (feet["left_foot"][0][2] + feet["right_foot"][0][2])
        return np.array([c_xy[0], c_xy[1], ground + z_c]), {k: _T(p, y) for k, (p, y) in feet.items()}

    # preparation: blend from the standing posture to the plan's initial stance
    com_s = robot.com_world().copy()
    feet_s = {f: robot.get_T_world_frame(f).copy() for f in ("left_foot", "right_foot")}
    com0, feet0 = targets(0.0)
    n_prep = int(round(PREP / dt))
    for k in range(n_prep + 20):
        s = _blend(k / n_prep)
        feet = {}
        for f in feet_s:
            T = feet0[f].copy()
            T[:3, 3] = feet_s[f][:3, 3] + s * (feet0[f][:3, 3] - feet_s[f][:3, 3])
            feet[f] = T
        stack.update_targets(0.0)
        stack.set_targets(com=com_s + s * (com0 - com_s), trunk_R=trunk_R, check=False, **feet)  # (rotations by construction)
        stack.solve(k - n_prep - 20)

    n = int(math.floor(t_end / dt)) + 1
    ts = np.arange(n) * dt
    rec = {k: np.zeros((n, 3)) for k in ("com", "com_ref", "left_foot", "left_foot_ref", "right_foot", "right_foot_ref")}
    qs = np.zeros((n, robot.model.nq))
    task_err: dict[str, np.ndarray] = {}
    for i, t in enumerate(ts):
        com, feet = targets(float(t))
        stack.update_targets(float(t))
        stack.set_targets(com=com, trunk_R=trunk_R, check=False, **feet)
        qs[i] = stack.solve(i)
        robot.update_kinematics()
        rec["com"][i], rec["com_ref"][i] = robot.com_world(), com
        for f, T in feet.items():
            rec[f][i], rec[f + "_ref"][i] = robot.get_T_world_frame(f)[:3, 3], T[:3, 3]
        if extra:
            errs = stack.errors()
            for k in (k for k in errs if k in extra or k.removesuffix("_rot") in extra):
                task_err.setdefault(k, np.zeros(n))[i] = errs[k]

    idx = [robot.model.joints[robot.model.getJointId(j)].idx_q for j in robot_spec.leg_joints]
    out = dict(t=ts, q=qs, joints=qs[:, idx], joint_names=np.array(robot_spec.leg_joints), **rec,
               footsteps=np.array([f.position for f in gp.footsteps]),
               single_support=np.array([gp.swing_at(float(t)) is not None for t in ts]))
    if extra:
        out["task_names"] = np.array(extra)
        out.update({f"task_error_{k}": v for k, v in task_err.items()})
    for k in ("com", "left_foot", "right_foot"):
        out[k + "_error"] = np.linalg.norm(rec[k] - rec[k + "_ref"], axis=1)
    return out
