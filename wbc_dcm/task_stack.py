"""A small typed task stack over ``placo.HumanoidRobot`` + ``placo.KinematicsSolver``.

One :meth:`TaskStack.solve` per control tick: from the robot's current configuration, one QP step
toward the targets (PlaCo's kinematic IK), returning the new configuration ``q`` (Pinocchio order:
``[x y z qx qy qz qw, joints...]``). Targets are in the world frame (z up, x forward), SI units:
CoM position (m), foot poses as 4x4 ``T_world_frame`` of the sole frames, trunk orientation as a
3x3 rotation. ``priority="hard"`` makes a task an equality constraint, ``"soft"`` a weighted cost.

    stack = TaskStack(build_placo(spec))
    stack.add_foot("left_foot"); stack.add_foot("right_foot")
    stack.add_com(weight=100.0); stack.add_trunk_orientation(weight=10.0); stack.add_posture(weight=1e-3)
    stack.set_targets(com=[0.0, 0.02, 0.78])
    q = stack.solve(tick)

A failed QP (PlaCo raises, or a non-finite result) raises :class:`~wbc_dcm.errors.SolverError`
naming the robot, the tick and the cause; the robot's configuration is left as it was. No MuJoCo.

Weights: soft tasks trade off in their own units (CoM m, orientation rad, posture rad). The posture
term biases the others at their fixed point; with CoM 100, trunk 10, posture 1e-3 a 0.7 rad posture
offset costs < 0.1 mm of CoM error (CoM 10 gave 0.8 mm).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import placo

from .errors import ConfigError, SolverError
from .resources import data_dir

_PRIORITIES = ("soft", "hard")


def _rot_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(R) - 1.0))))


class TaskStack:
    """CoM, feet, trunk orientation and posture tasks plus joint limits, on one PlaCo solver.

    ``robot``: a ``placo.HumanoidRobot`` (e.g. from :func:`wbc_dcm.robot.build_placo`) in the
    configuration to start from; its joint values at construction are the default posture target.
    ``dt`` (s) is the control period used by the velocity limits.
    """

    def __init__(self, robot: placo.HumanoidRobot, *, name: str | None = None, dt: float = 0.005,
                 joint_limits: bool = True, velocity_limits: bool = False):
        self.robot = robot
        self.name = name or robot.model.name
        self.solver = placo.KinematicsSolver(robot)
        self.solver.mask_fbase(False)
        self.solver.dt = dt
        self.solver.enable_joint_limits(joint_limits)
        self.solver.enable_velocity_limits(velocity_limits)
        self.tasks: dict[str, object] = {}
        self._com_axes: dict[str, str] = {}
        robot.update_kinematics()
        self._posture = {n: robot.get_joint(n) for n in robot.joint_names()}

    # ---- composing ---------------------------------------------------------------------------

    def _configure(self, task, name: str, priority: str, *weights: float) -> None:
        if priority not in _PRIORITIES:
            raise ConfigError(f"task {name!r}: priority must be one of {_PRIORITIES}, got {priority!r}")
        if name in self.tasks:
            raise ConfigError(f"task {name!r} added twice")
        task.configure(name, priority, *weights)
        self.tasks[name] = task

    def add_com(self, weight: float = 100.0, priority: str = "soft", axes: str = "xyz", name: str = "com"):
        """CoM position task (world, m) on ``axes`` (``"xyz"``, ``"xy"`` or ``"z"``); target = now."""
        task = self.solver.add_com_task(self.robot.com_world())
        if axes != "xyz":
            task.mask.set_axises(axes)
        self._com_axes[name] = axes
        self._configure(task, name, priority, weight)
        return task

    def add_foot(self, frame: str, weight: float = 1.0, priority: str = "hard", orientation_weight: float = 1.0):
        """Full pose task of a sole frame (``"left_foot"`` / ``"right_foot"``); target = now."""
        task = self.solver.add_frame_task(frame, self.robot.get_T_world_frame(frame))
        self._configure(task, frame, priority, weight, orientation_weight)
        return task

    def add_trunk_orientation(self, weight: float = 10.0, priority: str = "soft", frame: str = "trunk"):
        """Orientation of the trunk frame in the world; target = now."""
        task = self.solver.add_orientation_task(frame, self.robot.get_T_world_frame(frame)[:3, :3])
        self._configure(task, "trunk_orientation", priority, weight)
        return task

    def add_posture(self, weight: float = 1e-3, posture: dict[str, float] | None = None, priority: str = "soft"):
        """Joint-space regularisation toward ``posture`` (rad; default: joints at construction)."""
        task = self.solver.add_joints_task()
        self._posture = dict(posture) if posture is not None else self._posture
        task.set_joints(self._posture)
        self._configure(task, "posture", priority, weight)
        return task

    # ---- targets -----------------------------------------------------------------------------

    def set_targets(self, com=None, left_foot=None, right_foot=None, trunk_R=None, posture=None, **frames) -> None:
        """Update targets: ``com`` (3,) world m (all CoM tasks; masks pick axes), foot poses 4x4,
        ``trunk_R`` 3x3, ``posture`` {joint: rad}; other frame tasks by name as 4x4 keywords."""
        if com is not None:
            c = np.asarray(com, float)
            for n in self._com_axes:
                self.tasks[n].target_world = c
        for frame, T in (("left_foot", left_foot), ("right_foot", right_foot), *frames.items()):
            if T is not None:
                self.tasks[frame].T_world_frame = np.asarray(T, float)
        if trunk_R is not None:
            self.tasks["trunk_orientation"].R_world_frame = np.asarray(trunk_R, float)
        if posture is not None:
            self._posture.update(posture)
            self.tasks["posture"].set_joints(self._posture)

    def set_q(self, q) -> None:
        """Set the configuration to solve from (Pinocchio order, e.g. the estimator's)."""
        self.robot.state.q = np.asarray(q, float)

    # ---- solving -----------------------------------------------------------------------------

    def solve(self, tick: int = 0) -> np.ndarray:
        """One QP step from the current configuration; returns the new ``q`` (also kept in robot).

        On failure (SolverError) the robot keeps the configuration it was solved from."""
        robot = self.robot
        q_prev = robot.state.q.copy()  # (PlaCo raises before it integrates; a non-finite result needs it)
        try:
            robot.update_kinematics()
            self.solver.solve(True)
        except Exception as e:  # placo raises RuntimeError on an infeasible / failed QP
            raise SolverError(f"task stack of robot {self.name!r}: QP failed at tick {tick}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        q = robot.state.q.copy()
        if not math.isfinite(sum(q.tolist())):  # 1 us; np.isfinite(q).all() costs 3-6 us here
            robot.state.q = q_prev
            raise SolverError(f"task stack of robot {self.name!r}: non-finite configuration at tick {tick}")
        return q

    def errors(self) -> dict[str, float]:
        """Task name -> error at the current configuration: CoM (m, masked axes), foot position (m),
        ``<foot>_rot`` and ``trunk_orientation`` (rad), posture (rad, norm over joints)."""
        r = self.robot
        r.update_kinematics()
        out = {}
        for name, task in self.tasks.items():
            if name in self._com_axes:
                e = np.asarray(task.target_world) - r.com_world()
                idx = ["xyz".index(a) for a in self._com_axes[name]]
                out[name] = float(np.linalg.norm(e[idx]))
            elif isinstance(task, placo.FrameTask):
                T_t, T = np.asarray(task.T_world_frame), r.get_T_world_frame(name)
                out[name] = float(np.linalg.norm(T_t[:3, 3] - T[:3, 3]))
                out[name + "_rot"] = _rot_angle(T_t[:3, :3].T @ T[:3, :3])
            elif name == "trunk_orientation":
                out[name] = _rot_angle(np.asarray(task.R_world_frame).T @ r.get_T_world_frame("trunk")[:3, :3])
            elif name == "posture":
                out[name] = float(np.linalg.norm([r.get_joint(j) - a for j, a in self._posture.items()]))
        return out

    # ---- configuration file ------------------------------------------------------------------

    @classmethod
    def from_toml(cls, path_or_name: str | Path, robot: placo.HumanoidRobot, name: str | None = None) -> "TaskStack":
        """Build from a task file: a path, or a name in ``data_dir("tasks")`` (``"walking"``)."""
        p = Path(path_or_name)
        if p.suffix != ".toml" and len(p.parts) == 1:
            p = data_dir("tasks") / f"{path_or_name}.toml"
        try:
            raw = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"task file {p}: {e}") from None
        allowed = {"solver", "com", "com_height", "left_foot", "right_foot", "trunk_orientation", "posture"}
        for k, v in raw.items():
            if k not in allowed:
                raise ConfigError(f"{p}: [{k}] unknown table (allowed: {', '.join(sorted(allowed))})")
            if not isinstance(v, dict):
                raise ConfigError(f"{p}: [{k}] must be a table")

        def get(table, key, default, kind):
            v = raw.get(table, {}).get(key, default)
            if kind == "number":
                ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            else:
                ok = isinstance(v, kind)
            if not ok:
                raise ConfigError(f"{p}: [{table}].{key} must be {getattr(kind, '__name__', kind)}, got {v!r}")
            return float(v) if kind == "number" else v

        s = cls(robot, name=name, dt=get("solver", "dt", 0.005, "number"),
                joint_limits=get("solver", "joint_limits", True, bool),
                velocity_limits=get("solver", "velocity_limits", False, bool))
        for side in ("left_foot", "right_foot"):
            if side in raw:
                s.add_foot(side, weight=get(side, "weight", 1.0, "number"),
                           priority=get(side, "priority", "hard", str),
                           orientation_weight=get(side, "orientation_weight", 1.0, "number"))
        for t in ("com", "com_height"):
            if t in raw:
                s.add_com(weight=get(t, "weight", 100.0, "number"), priority=get(t, "priority", "soft", str),
                          axes=get(t, "axes", "z" if t == "com_height" else "xyz", str), name=t)
        if "trunk_orientation" in raw:
            s.add_trunk_orientation(weight=get("trunk_orientation", "weight", 10.0, "number"),
                                    priority=get("trunk_orientation", "priority", "soft", str))
        if "posture" in raw:
            s.add_posture(weight=get("posture", "weight", 1e-3, "number"),
                          priority=get("posture", "priority", "soft", str))
        return s
