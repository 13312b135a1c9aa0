"""A typed task stack over ``placo.HumanoidRobot`` + ``placo.KinematicsSolver``.

One :meth:`TaskStack.solve` per control tick: from the robot's current configuration, one QP step
toward the targets (PlaCo's kinematic IK), returning the new configuration ``q`` (Pinocchio order:
``[x y z qx qy qz qw, joints...]``). ``priority="hard"`` makes a task an equality constraint,
``"soft"`` a cost weighted by ``weight``.

Any PlaCo kinematics task is added by kind, :data:`KINDS`, with every parameter checked before
PlaCo sees it (frames and joints against the model, target shapes, rotations, weights, masks)::

    stack = TaskStack.from_toml("walking", build_placo(load_robot("talos_arms")))
    stack.add("relative_position", "left_hand", frame="left_hand", relative_to="trunk",
              target=[0.35, 0.20, -0.20], weight=10.0)
    stack.set_target("left_hand", [0.35, 0.25, -0.20])      # or target=lambda t: ... + update_targets(t)
    q0 = stack.converge()   # a start posture that already meets the new tasks
    q = stack.solve(tick)
    stack.errors()          # {"left_hand": m, "com": m, "left_foot": m, "left_foot_rot": rad, ...}

Frames and units (the convention, once). A task's ``frame`` is a frame of the robot's model: a
``robot.toml`` frame (``trunk``, ``left_foot``, ``left_hand`` ...) or any URDF link. Targets of the
absolute kinds are in the world frame (z up, x forward): positions m, rotations 3x3
``R_world_frame``, poses 4x4 ``T_world_frame``. Targets of the ``relative_*`` kinds are ``frame``
expressed in ``relative_to``: ``T_relative_to_frame`` (4x4), its rotation (3x3) or its translation
(m, in ``relative_to``'s axes). A hand held relative to the trunk frame moves with the walking body;
``tasks/walking_hands.toml`` holds both hands that way. ``mask`` (e.g. ``"xz"``) picks the axes of
the task frame (the world for absolute kinds, ``relative_to`` for relative ones) a position,
orientation, CoM or momentum task acts on. Errors: position parts m, orientation parts rad (the
rotation angle, ``|log3(R_target R^T)|``), joints rad (norm over the task's joints), momentum
N m s; a frame task's orientation part is reported under ``NAME_rot``.

Targets given at :meth:`TaskStack.add` (from Python or a TOML file) must be finite; per-tick
targets (:meth:`~TaskStack.set_target`) are checked for shape, and a non-finite one surfaces at
:meth:`~TaskStack.solve` as :class:`~wbc_dcm.errors.SolverError` naming the tick. A target for a
task that does not exist raises :class:`~wbc_dcm.errors.ConfigError` listing the tasks there are.

Task files (``tasks/*.toml``): :meth:`TaskStack.from_toml` reads a whole stack (``walking.toml``:
the fixed ``[solver] [left_foot] [right_foot] [com] [com_height] [trunk_orientation] [posture]``
tables) and any ``[tasks.NAME]`` tables; :func:`read_tasks` / :func:`load_tasks` read a file of
``[tasks.NAME]`` tables only, extra tasks for a stack that already exists. A ``[tasks.NAME]`` table
holds ``kind`` and the keyword arguments of :meth:`TaskStack.add` (arrays as TOML arrays, joint
dictionaries as tables).

Errors from other poses: :meth:`TaskStack.pose_error` computes a frame task's error from world
poses given to it (the plant's truth: ``MjRobot.frame_pose``; or any model), the same numbers as
:meth:`TaskStack.errors` at the same configuration; :class:`PeakPoseErrors` keeps their maxima.

A failed QP (PlaCo raises, or a non-finite result) raises SolverError naming the robot, the tick
and the cause; the robot's configuration is left as it was. No MuJoCo.

Weights: soft tasks trade off in their own units (CoM m, orientation rad, posture rad). The posture
term biases the others at their fixed point; with CoM 100, trunk 10, posture 1e-3 a 0.7 rad posture
offset costs < 0.1 mm of CoM error (CoM 10 gave 0.8 mm).
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import placo

from .errors import ConfigError, SolverError
from .resources import data_dir

PRIORITIES = ("soft", "hard")
ROTATION_TOL = 1e-6  # max |R^T R - I| of a rotation target: PlaCo would silently track a non-rotation
_I3 = np.eye(3)
DEFAULT_WEIGHT = 1.0  # a soft task's weight unless given (the walking stack's feet and hands set theirs)
REGULARIZATION_WEIGHT = 1e-4  # a regularization task's magnitude unless given (PlaCo's documented example)
CONVERGE_TICKS = 1000  # converge(): at most this many QP steps (Talos's hands reach 0.36 m away in ~50)
CONVERGE_TOL = 1e-7  # converge(): stop when a step moves q less than this (m / rad)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])

# What each kind's target is: its shape, and what it means (documentation and checks).
_VEC3, _ROT, _POSE, _SCALAR, _JOINTS, _NONE = "(3,)", "(3, 3) rotation", "(4, 4) pose", "a number", "{joint: rad}", "none"


@dataclass(frozen=True)
class Kind:
    """One PlaCo task kind: the frames it names, its target, and the parameters it accepts."""

    frames: tuple[str, ...]  # parameter names that are frames: (), ("frame",) or ("relative_to", "frame")
    target: str  # one of _VEC3 ... _NONE
    params: frozenset[str]  # optional parameters besides frames, target, priority, weight
    doc: str


_COMMON = frozenset({"target", "priority", "weight"})
KINDS: dict[str, Kind] = {
    "frame": Kind(("frame",), _POSE, frozenset({"orientation_weight"}), "pose of a frame, T_world_frame"),
    "position": Kind(("frame",), _VEC3, frozenset({"mask"}), "position of a frame (world, m)"),
    "orientation": Kind(("frame",), _ROT, frozenset({"mask"}), "orientation of a frame, R_world_frame"),
    "relative_frame": Kind(("relative_to", "frame"), _POSE, frozenset({"orientation_weight"}),
                           "pose of frame in relative_to, T_relative_to_frame"),
    "relative_position": Kind(("relative_to", "frame"), _VEC3, frozenset({"mask"}),
                              "position of frame in relative_to (m, relative_to's axes)"),
    "relative_orientation": Kind(("relative_to", "frame"), _ROT, frozenset({"mask"}),
                                 "orientation of frame in relative_to, R_relative_to_frame"),
    "com": Kind((), _VEC3, frozenset({"mask"}), "centre of mass (world, m)"),
    "axis_align": Kind(("frame",), _VEC3, frozenset({"axis"}),
                       "align `axis` (of the frame) with the target direction (world)"),
    "distance": Kind(("relative_to", "frame"), _SCALAR, frozenset(), "distance between two frames (m)"),
    "joints": Kind((), _JOINTS, frozenset(), "joint angles (rad)"),
    "centroidal_momentum": Kind((), _VEC3, frozenset({"mask"}), "angular momentum about the CoM (world, N m s)"),
    "regularization": Kind((), _NONE, frozenset({"joint_weights"}),
                           "cost weight * |dq|^2 (per-joint factors in joint_weights); always soft"),
}


def _rot_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(R) - 1.0))))


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


def _array(where: str, v, shape: tuple[int, ...], what: str, finite: bool) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where} must be {what}, got {v!r}") from None
    if a.shape != shape:
        raise ConfigError(f"{where} must be {what}, got shape {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise ConfigError(f"{where} must be finite, got {a.tolist()}")
    return a


def _rotation(where: str, R: np.ndarray, check: bool = True) -> np.ndarray:
    if not check or not np.all(np.isfinite(R)):
        return R  # (a non-finite per-tick target: SolverError at solve())
    if np.abs(R.T @ R - _I3).max() > ROTATION_TOL or np.linalg.det(R) < 0:
        raise ConfigError(f"{where} is not a rotation matrix (R^T R != I or det < 0)")
    return R


def check_target(kind: str, where: str, v, finite: bool = True, rotation: bool = True):
    """``v`` as the target of a task of ``kind``: an array of the kind's shape, a number, or
    ``{joint: rad}``; with ``finite``, finite values; with ``rotation``, rotations (of orientation
    and pose targets) orthonormal with det +1. ConfigError naming ``where`` otherwise."""
    t = KINDS[kind].target
    if t == _VEC3:
        a = _array(where, v, (3,), "a 3-vector", finite)
        if kind == "axis_align" and np.all(np.isfinite(a)) and not np.linalg.norm(a) > 0:
            raise ConfigError(f"{where} must be a non-zero direction")
        return a
    if t == _ROT:
        return _rotation(where, _array(where, v, (3, 3), "a 3x3 rotation matrix", finite), rotation)
    if t == _POSE:
        T = _array(where, v, (4, 4), "a 4x4 homogeneous transform", finite)
        if rotation and np.all(np.isfinite(T)) and not np.array_equal(T[3], _LAST_ROW):
            raise ConfigError(f"{where} must be a 4x4 homogeneous transform (last row 0 0 0 1)")
        _rotation(where, T[:3, :3], rotation)
        return T
    if t == _SCALAR:
        if not _is_number(v) or (finite and not (math.isfinite(v) and v >= 0)):
            raise ConfigError(f"{where} must be a distance >= 0 (m), got {v!r}")
        return float(v)
    if t == _JOINTS:
        if not isinstance(v, Mapping) or not v:
            raise ConfigError(f"{where} must be a non-empty table {{joint = rad}}, got {v!r}")
        out = {}
        for j, a in v.items():
            if not isinstance(j, str) or not _is_number(a) or (finite and not math.isfinite(a)):
                raise ConfigError(f"{where}.{j} must be an angle (rad), got {a!r}")
            out[j] = float(a)
        return out
    raise ConfigError(f"{where}: a {kind} task has no target")


def _check_mask(where: str, mask) -> str:
    if not isinstance(mask, str) or not mask or any(a not in "xyz" for a in mask) or len(set(mask)) != len(mask):
        raise ConfigError(f"{where} must be a non-empty set of distinct axes from 'xyz' (e.g. 'xy'), got {mask!r}")
    return mask


def _check_weight(where: str, w) -> float:
    if not _is_number(w) or not (math.isfinite(w) and w > 0):
        raise ConfigError(f"{where} must be a finite number > 0, got {w!r}")
    return float(w)


def check_params(kind: str, name: str, params: Mapping, where: str | None = None) -> dict:
    """Validate what does not need the robot: the kind, the parameter names, target shape (a
    callable target is left to :meth:`TaskStack.add`), priority, weights, mask, axis. Returns the
    parameters with arrays and floats normalised. ``where`` prefixes errors (default ``task NAME``)."""
    where = where or f"task {name!r}"
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: a task name must be a non-empty string, got {name!r}")
    if kind not in KINDS:
        raise ConfigError(f"{where}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
    k = KINDS[kind]
    allowed = set(k.frames) | _COMMON | k.params
    if k.target == _NONE:
        allowed.discard("target")
    for p in params:
        if p not in allowed:
            raise ConfigError(f"{where}: unknown parameter {p!r} for a {kind} task (allowed: {', '.join(sorted(allowed))})")
    out = dict(params)
    for f in k.frames:
        if not isinstance(params.get(f), str) or not params[f]:
            raise ConfigError(f"{where}: {f} must name a frame of the robot, got {params.get(f)!r}")
    if "priority" in params and params["priority"] not in PRIORITIES:
        raise ConfigError(f"{where}: priority must be one of {', '.join(PRIORITIES)}, got {params['priority']!r}")
    if kind == "regularization" and params.get("priority", "soft") != "soft":
        raise ConfigError(f"{where}: a regularization task is always soft")
    for w in ("weight", "orientation_weight"):
        if w in params:
            out[w] = _check_weight(f"{where}: {w}", params[w])
    if "mask" in params:
        _check_mask(f"{where}: mask", params["mask"])
    if kind == "axis_align":
        if "axis" not in params:
            raise ConfigError(f"{where}: an axis_align task needs axis (the frame's axis to align, e.g. [0, 0, 1])")
        out["axis"] = _array(f"{where}: axis", params["axis"], (3,), "a 3-vector", True)
        if not np.linalg.norm(out["axis"]) > 0:
            raise ConfigError(f"{where}: axis must be non-zero")
    if kind == "joints" and "target" not in params:
        raise ConfigError(f"{where}: a joints task needs target = {{joint = rad, ...}}")
    if "joint_weights" in params:
        jw = params["joint_weights"]
        if not isinstance(jw, Mapping):
            raise ConfigError(f"{where}: joint_weights must be a table {{joint = weight}}, got {jw!r}")
        out["joint_weights"] = {j: _check_weight(f"{where}: joint_weights.{j}", w) for j, w in jw.items()}
    if "target" in params and not callable(params["target"]):
        out["target"] = check_target(kind, f"{where}: target", params["target"])
    return out


@dataclass(frozen=True)
class TaskDef:
    """A task to add, independent of any robot: ``kind``, ``name`` and the keyword arguments of
    :meth:`TaskStack.add` (validated at construction, except what needs the robot's model)."""

    kind: str
    name: str
    params: Mapping = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "params", check_params(self.kind, self.name, self.params))


@dataclass
class Task:
    """A task in the stack: what :meth:`TaskStack.add` validated, and the PlaCo task behind it."""

    name: str
    kind: str
    frames: dict[str, str]  # "frame" / "relative_to" -> frame name
    priority: str
    mask: str
    placo: object
    target: object = None  # the current target (array, float or {joint: rad}; None for regularization)
    trajectory: Callable[[float], object] | None = None  # t (s) -> target, see TaskStack.update_targets


# the PlaCo attribute that holds each kind's target (``joints`` is set through ``set_joints``)
_PLACO_TARGET = {"frame": "T_world_frame", "position": "target_world", "com": "target_world",
                 "orientation": "R_world_frame", "relative_frame": "T_a_b", "relative_position": "target",
                 "relative_orientation": "R_a_b", "axis_align": "targetAxis_world", "distance": "distance",
                 "centroidal_momentum": "L_world"}


def _placo_target(task: Task, v) -> None:
    """Hand a checked target to the PlaCo task."""
    if task.kind == "joints":
        task.placo.set_joints(v)
    elif task.kind in _PLACO_TARGET:
        setattr(task.placo, _PLACO_TARGET[task.kind], v)


class TaskStack:
    """PlaCo tasks of any kind (:data:`KINDS`) plus joint limits, on one solver.

    ``robot``: a ``placo.HumanoidRobot`` (e.g. from :func:`wbc_dcm.robot.build_placo`) in the
    configuration to start from; its joint values at construction are the default posture target.
    ``dt`` (s) is the control period used by the velocity limits (and the momentum task).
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
        self.tasks: dict[str, Task] = {}
        robot.update_kinematics()
        self._joints = tuple(robot.joint_names())
        self._posture = {n: robot.get_joint(n) for n in self._joints}
        model = robot.model
        self._links = sorted({f.name for f in model.frames if f.type == pin.FrameType.BODY})

    # ---- composing ---------------------------------------------------------------------------

    def _unknown(self, what: str, name: str, known, which: str) -> ConfigError:
        close = difflib.get_close_matches(name, list(known), n=3)
        hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
        return ConfigError(f"{what} {name!r} is not in robot {self.name!r} ({which}){hint}")

    def _check_frame(self, where: str, frame: str) -> str:
        if frame not in self._links:  # (links only: the plant has a body of each)
            raise self._unknown(f"{where}: frame", frame, self._links, "frames: its robot.toml [frames] and URDF links")
        return frame

    def _check_joints(self, where: str, joints) -> None:
        for j in joints:
            if j not in self._joints:
                raise self._unknown(f"{where}: joint", j, self._joints, "joints: its leg and free joints")

    def _now(self, kind: str, f: dict, axis=None):
        """The current value of a kind's target (a task added without one holds where it is)."""
        r = self.robot
        if kind == "com":
            return r.com_world().copy()
        if kind == "centroidal_momentum":
            return np.zeros(3)
        T = r.get_T_world_frame(f["frame"]).copy()
        if "relative_to" in f:
            T = np.linalg.inv(r.get_T_world_frame(f["relative_to"])) @ T
        if kind in ("frame", "relative_frame"):
            return T
        if kind in ("position", "relative_position"):
            return T[:3, 3].copy()
        if kind in ("orientation", "relative_orientation"):
            return T[:3, :3].copy()
        if kind == "axis_align":
            return T[:3, :3] @ axis
        if kind == "distance":
            return float(np.linalg.norm(T[:3, 3]))
        raise AssertionError(kind)

    def add(self, kind: str, name: str, **params) -> Task:
        """Add a task of ``kind`` (:data:`KINDS`) named ``name``; returns it.

        Parameters by kind: ``frame`` (all frame kinds) and ``relative_to`` (relative kinds,
        distance): frame names of the model; ``target`` (default: the current value, so the task
        holds; ``joints`` needs one), or a callable ``t -> target`` evaluated by
        :meth:`update_targets`; ``priority`` ``"soft"`` (default) or ``"hard"``; ``weight`` > 0
        (default :data:`DEFAULT_WEIGHT`; the position part for frame kinds; for regularization the
        magnitude, default :data:`REGULARIZATION_WEIGHT`); ``orientation_weight`` (frame kinds,
        default :data:`DEFAULT_WEIGHT`); ``mask`` (position, orientation, CoM,
        momentum kinds); ``axis`` (axis_align, in the frame); ``joint_weights`` (regularization).
        All are checked here: ConfigError names the task and the parameter at fault.
        """
        where = f"task {name!r}"
        if name in self.tasks:
            raise ConfigError(f"{where} added twice (tasks: {', '.join(self.tasks)})")
        p = check_params(kind, name, params)
        k = KINDS[kind]
        frames = {f: self._check_frame(where, p[f]) for f in k.frames}
        if kind == "joints":
            self._check_joints(where, p["target"])
        if "joint_weights" in p:
            self._check_joints(where, p["joint_weights"])
        trajectory = p["target"] if callable(p.get("target")) else None
        if k.target == _NONE:
            target = None
        elif trajectory is not None:
            target = check_target(kind, f"{where}: target(0)", trajectory(0.0))
            if kind == "joints":
                self._check_joints(where, target)
        elif "target" in p:
            target = p["target"]
        else:
            target = self._now(kind, frames, p.get("axis"))
        s = self.solver
        a, b = frames.get("relative_to"), frames.get("frame")
        make = {
            "frame": lambda: s.add_frame_task(b, target),
            "position": lambda: s.add_position_task(b, target),
            "orientation": lambda: s.add_orientation_task(b, target),
            "relative_frame": lambda: s.add_relative_frame_task(a, b, target),
            "relative_position": lambda: s.add_relative_position_task(a, b, target),
            "relative_orientation": lambda: s.add_relative_orientation_task(a, b, target),
            "com": lambda: s.add_com_task(target),
            "axis_align": lambda: s.add_axisalign_task(b, p["axis"], target),
            "distance": lambda: s.add_distance_task(a, b, target),
            "joints": lambda: s.add_joints_task(),
            "centroidal_momentum": lambda: s.add_centroidal_momentum_task(target),
            "regularization": lambda: s.add_regularization_task(p.get("weight", REGULARIZATION_WEIGHT)),
        }
        t = make[kind]()
        priority, weight = p.get("priority", "soft"), p.get("weight", DEFAULT_WEIGHT)
        if kind in ("frame", "relative_frame"):
            t.configure(name, priority, weight, p.get("orientation_weight", DEFAULT_WEIGHT))
        elif kind != "regularization":
            t.configure(name, priority, weight)
        if "mask" in p:
            t.mask.set_axises(p["mask"])
        for j, w in p.get("joint_weights", {}).items():
            t.set_joint_weight(j, w)
        task = Task(name, kind, frames, priority, p.get("mask", "xyz"), t, target, trajectory)
        if kind == "joints":
            t.set_joints(target)
        self.tasks[name] = task
        return task

    def add_task(self, task: TaskDef) -> Task:
        """Add a :class:`TaskDef` (e.g. one of :func:`read_tasks`)."""
        return self.add(task.kind, task.name, **task.params)

    def add_tasks(self, tasks) -> list[str]:
        """Add :class:`TaskDef` s; returns their names, in order."""
        return [self.add_task(t).name for t in tasks]

    def remove(self, name: str) -> None:
        """Remove a task from the stack (and the solver)."""
        t = self._task(name)
        if t.kind in ("frame", "relative_frame"):
            self.solver.remove_task(t.placo.position())
            self.solver.remove_task(t.placo.orientation())
        else:
            self.solver.remove_task(t.placo)
        del self.tasks[name]

    # the walking stack's tasks, by their historical names

    def add_com(self, weight: float = 100.0, priority: str = "soft", axes: str = "xyz", name: str = "com"):
        """CoM position task (world, m) on ``axes`` (``"xyz"``, ``"xy"`` or ``"z"``); target = now."""
        return self.add("com", name, weight=weight, priority=priority, **({"mask": axes} if axes != "xyz" else {}))

    def add_foot(self, frame: str, weight: float = 1.0, priority: str = "hard", orientation_weight: float = 1.0):
        """Full pose task of a sole frame (``"left_foot"`` / ``"right_foot"``), named after it; target = now."""
        return self.add("frame", frame, frame=frame, weight=weight, priority=priority,
                        orientation_weight=orientation_weight)

    def add_trunk_orientation(self, weight: float = 10.0, priority: str = "soft", frame: str = "trunk"):
        """Orientation of the trunk frame in the world, named ``trunk_orientation``; target = now."""
        return self.add("orientation", "trunk_orientation", frame=frame, weight=weight, priority=priority)

    def add_posture(self, weight: float = 1e-3, posture: dict[str, float] | None = None, priority: str = "soft"):
        """Joint-space regularisation ``posture`` toward ``posture`` (rad; default: every joint at
        its value at construction)."""
        return self.add("joints", "posture", target=dict(posture) if posture is not None else dict(self._posture),
                        weight=weight, priority=priority)

    # ---- targets -----------------------------------------------------------------------------

    def _task(self, name: str) -> Task:
        t = self.tasks.get(name)
        if t is None:
            raise ConfigError(f"no task {name!r} in the task stack of robot {self.name!r} "
                              f"(tasks: {', '.join(self.tasks) or 'none'})")
        return t

    def set_target(self, name: str, target, check: bool = True) -> None:
        """New target of task ``name`` (shape by kind, see :data:`KINDS`; a ``joints`` task's
        dictionary updates the joints it names). ConfigError for an unknown task or a bad shape.

        ``check=False`` skips only the rotation check (R^T R = I, det +1: ~10 us a target on this
        machine, as long as a task stack solve's tenth), for rotations built as such every tick
        (the walking controller's feet and trunk); shapes are always checked."""
        t = self._task(name)
        where = f"task {name!r}: target"
        if t.kind == "regularization":
            raise ConfigError(f"{where}: a regularization task has no target")
        v = check_target(t.kind, where, target, finite=False, rotation=check)
        if t.kind == "joints":
            self._check_joints(f"task {name!r}", v)
            t.target = {**t.target, **v}
            v = t.target
        else:
            t.target = v
        _placo_target(t, v)

    def set_targets(self, com=None, trunk_R=None, *, check: bool = True, **targets) -> None:
        """Several targets at once, by task name (``left_foot=T``, ``left_hand=p``, ``posture={...}``).

        ``com`` sets every CoM task (their masks pick the axes); ``trunk_R`` is the
        ``trunk_orientation`` task's. A name (or ``com``) without its task raises ConfigError.
        ``check``: as :meth:`set_target`."""
        if com is not None:
            names = [n for n, t in self.tasks.items() if t.kind == "com"]
            if not names:
                raise ConfigError(f"set_targets(com=...): no CoM task in the task stack of robot {self.name!r} "
                                  f"(tasks: {', '.join(self.tasks) or 'none'})")
            for n in names:
                self.set_target(n, com)
        if trunk_R is not None:
            self.set_target("trunk_orientation", trunk_R, check)
        for name, v in targets.items():
            if v is not None:
                self.set_target(name, v, check)

    def update_targets(self, t: float) -> None:
        """Evaluate every task's target trajectory (a callable ``target``) at time ``t`` (s)."""
        for task in self.tasks.values():
            if task.trajectory is not None:
                self.set_target(task.name, task.trajectory(t))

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

    def converge(self, max_ticks: int = CONVERGE_TICKS, tol: float = CONVERGE_TOL) -> np.ndarray:
        """Solve with the targets held until one step moves the configuration by less than ``tol``
        (max over ``q``, m / rad), at most ``max_ticks`` steps; returns ``q``. A start posture that
        already meets new tasks: the walking controller's arms start at the hand targets instead of
        jumping to them in the first tick (0.36 m in 5 ms unloaded a foot of Talos, measured)."""
        q = self.robot.state.q.copy()
        for k in range(max_ticks):
            q_new = self.solve(k)
            if np.abs(q_new - q).max() < tol:
                break
            q = q_new
        return self.robot.state.q.copy()

    # ---- errors ------------------------------------------------------------------------------

    def errors(self) -> dict[str, float]:
        """Task name -> error at the current configuration, as PlaCo's QP sees it (masked axes):
        m for positions and the CoM, rad for orientations (a frame task's under ``NAME_rot``) and
        joints (norm over the task's joints), m for distances, N m s for momentum. Regularization
        tasks have none."""
        self.robot.update_kinematics()
        out = {}
        for name, t in self.tasks.items():
            if t.kind == "regularization":
                continue
            if t.kind in ("frame", "relative_frame"):
                parts = ((name, t.placo.position()), (name + "_rot", t.placo.orientation()))
            else:
                parts = ((name, t.placo),)
            for key, task in parts:
                task.update()
                out[key] = float(np.linalg.norm(task.b))
        return out

    def task_frames(self, name: str) -> tuple[str, ...]:
        """The frames whose world poses :meth:`pose_error` needs for task ``name`` (``()`` for a
        task that is not about frames: CoM, joints, momentum, regularization)."""
        return tuple(self._task(name).frames.values())

    def pose_error(self, name: str, poses: Mapping[str, np.ndarray]) -> dict[str, float]:
        """Error of a frame task from given world poses ``{frame: T_world_frame (4, 4)}`` (e.g. the
        plant's truth, or any other model's), against the task's current target:
        ``{name: m}`` for positions and distances, ``{name: rad}`` for orientations and axes,
        ``{name: m, name_rot: rad}`` for frame tasks. Masks as in the QP (axes of the task frame)."""
        t = self._task(name)
        if not t.frames:
            raise ConfigError(f"task {name!r} ({t.kind}) is not about frames: it has no pose error")
        T = np.asarray(poses[t.frames["frame"]], float)
        if "relative_to" in t.frames:
            T = np.linalg.inv(np.asarray(poses[t.frames["relative_to"]], float)) @ T
        idx = ["xyz".index(a) for a in t.mask]
        k, target = t.kind, t.target
        if k in ("position", "relative_position"):
            return {name: float(np.linalg.norm((target - T[:3, 3])[idx]))}
        if k in ("orientation", "relative_orientation"):
            return {name: float(np.linalg.norm(pin.log3(target @ T[:3, :3].T)[idx]))}
        if k in ("frame", "relative_frame"):
            return {name: float(np.linalg.norm(target[:3, 3] - T[:3, 3])),
                    name + "_rot": _rot_angle(target[:3, :3].T @ T[:3, :3])}
        if k == "axis_align":
            axis = T[:3, :3] @ t.placo.axis_frame
            c = axis @ target / (np.linalg.norm(axis) * np.linalg.norm(target))
            return {name: math.acos(max(-1.0, min(1.0, float(c))))}
        if k == "distance":
            return {name: abs(float(np.linalg.norm(T[:3, 3])) - target)}
        raise AssertionError(k)

    # ---- configuration files -----------------------------------------------------------------

    @classmethod
    def from_toml(cls, path_or_name: str | Path, robot: placo.HumanoidRobot, name: str | None = None,
                  dt: float | None = None) -> "TaskStack":
        """Build from a task file: a path, or a name in ``data_dir("tasks")`` (``"walking"``).

        The fixed tables of ``walking.toml`` first, then any ``[tasks.NAME]`` tables in file order."""
        p = tasks_path(path_or_name)
        raw = _read_toml(p)
        allowed = {"solver", "com", "com_height", "left_foot", "right_foot", "trunk_orientation", "posture", "tasks"}
        for k, v in raw.items():
            if k not in allowed:
                raise ConfigError(f"{p}: [{k}] unknown table (allowed: {', '.join(sorted(allowed))})")
            if not isinstance(v, dict):
                raise ConfigError(f"{p}: [{k}] must be a table")
        extra = _task_defs(p, raw.get("tasks", {}))

        def get(table, key, default, kind):
            v = raw.get(table, {}).get(key, default)
            if kind == "number":
                ok = _is_number(v) and math.isfinite(v)
            else:
                ok = isinstance(v, kind)
            if not ok:
                raise ConfigError(f"{p}: [{table}].{key} must be {getattr(kind, '__name__', kind)}, got {v!r}")
            return float(v) if kind == "number" else v

        s = cls(robot, name=name, dt=dt if dt is not None else get("solver", "dt", 0.005, "number"),
                joint_limits=get("solver", "joint_limits", True, bool),
                velocity_limits=get("solver", "velocity_limits", False, bool))
        try:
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
            s.add_tasks(extra)
        except ConfigError as e:
            raise ConfigError(f"{p}: {e}") from None
        return s


class PeakPoseErrors:
    """The largest :meth:`TaskStack.pose_error` of some tasks over the ticks it is given poses for,
    e.g. the plant's true frame poses over single support (``summary.json``'s ``task_errors``).

        peak = PeakPoseErrors(stack, ["left_hand", "right_hand"])
        ...every tick in single support:
        peak.add({f: mj.frame_pose(data, f) for f in peak.frames})
        peak.worst  # {"left_hand": m, "right_hand": m} (and NAME_rot, rad, for frame tasks)

    Errors are against each task's target at the time of :meth:`add` (moving targets included).
    """

    def __init__(self, stack: TaskStack, names):
        self.stack, self.names = stack, list(names)
        self.frames = sorted({f for n in self.names for f in stack.task_frames(n)})
        for n in self.names:
            if not stack.task_frames(n):
                raise ConfigError(f"task {n!r} ({stack.tasks[n].kind}) is not about frames: it has no pose error")
        self.worst: dict[str, float] = {}

    def add(self, poses: Mapping[str, np.ndarray]) -> None:
        """Take the errors at world poses ``{frame: T_world_frame}`` (at least :attr:`frames`)."""
        for n in self.names:
            for k, v in self.stack.pose_error(n, poses).items():
                self.worst[k] = max(self.worst.get(k, 0.0), v)


def tasks_path(path_or_name: str | Path) -> Path:
    """A task file: a path, or the name of a shipped one (``"walking"`` -> ``tasks/walking.toml``)."""
    p = Path(path_or_name)
    if isinstance(path_or_name, str) and p.suffix != ".toml" and len(p.parts) == 1:
        shipped = data_dir("tasks") / f"{path_or_name}.toml"
        if not shipped.is_file():
            known = sorted(f.stem for f in data_dir("tasks").glob("*.toml"))
            raise ConfigError(f"unknown task file {path_or_name!r} (shipped: {', '.join(known)}; or give a path)")
        return shipped
    return p


def _read_toml(p: Path) -> dict:
    from .config import read_toml

    return read_toml(p, f"task file {p}")


def _task_defs(p: Path, tables) -> list[TaskDef]:
    if not isinstance(tables, dict):
        raise ConfigError(f"{p}: [tasks] must hold [tasks.NAME] tables")
    out = []
    for name, tab in tables.items():
        where = f"{p}: [tasks.{name}]"
        if not isinstance(tab, dict):
            raise ConfigError(f"{where} must be a table")
        params = {k: v for k, v in tab.items() if k != "kind"}
        if "kind" not in tab:
            raise ConfigError(f"{where}: kind missing (kinds: {', '.join(KINDS)})")
        check_params(tab["kind"], name, params, where)
        out.append(TaskDef(tab["kind"], name, params))
    return out


def read_tasks(path_or_name: str | Path) -> list[TaskDef]:
    """The ``[tasks.NAME]`` tables of a task file (a path or a shipped name, e.g.
    ``"walking_hands"``), checked without a robot; ConfigError names the file and the key."""
    p = tasks_path(path_or_name)
    raw = _read_toml(p)
    for k in raw:
        if k != "tasks":
            raise ConfigError(f"{p}: [{k}] unknown table (a file of extra tasks holds [tasks.NAME] tables only)")
    if not raw.get("tasks"):
        raise ConfigError(f"{p}: no [tasks.NAME] table")
    return _task_defs(p, raw["tasks"])


def load_tasks(path_or_name: str | Path, stack: TaskStack) -> list[str]:
    """Add the tasks of a task file (:func:`read_tasks`) to ``stack``; returns their names."""
    p = tasks_path(path_or_name)
    defs = read_tasks(p)
    try:
        return stack.add_tasks(defs)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None
