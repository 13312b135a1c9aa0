"""The closed loop, short and boring: read sensors, step the controller, apply commands, step physics, log.

:func:`simulate` runs a scenario and returns a :class:`RunResult` (log arrays + summary); the CLI's
``wbc-dcm run`` writes them to ``log.npz``, ``summary.json`` and ``plots.png``. The physics runs at
``sim.dt`` (1 kHz), the controller's step every ``controller.tick`` (``controller.estimator_dt``,
or ``controller.dt`` when that is 0); the log is sampled at that rate (200 Hz by default). The
runner alone reads the plant's truth (for the log and fall detection), through the :class:`Plant`
protocol.

A fall is a trunk tilt over 30 degrees, a CoM height under 75 % of its start, or any body other
than the feet touching the ground; the run stops there.

Log keys (per tick, world frame, SI; each row one instant: the truth when the controller reads its
sensors, beside what it made of them): the truth ``t``, ``qpos`` (MuJoCo order), ``com``,
``com_vel``, ``dcm``, ``cop`` (from the sole wrenches), ``tilt``, ``fz`` (K, 2) and ``feet_pos``
(K, 2, 3), ``feet_yaw`` of the left and right soles; the controller's ``dcm_est``, ``com_est``;
the current reference ``dcm_ref``, ``cop_ref``, ``com_ref`` (re-anchored at every replan) and the
plan made before walking, ``dcm_plan``, ``com_plan``; the commands ``cop_cmd`` (the balance
part's CoP, as it returns it) and ``com_cmd`` (the task stack's CoM target); ``cop_meas`` (the
CoP the controller measured), ``support`` (K, 8, 2) the support polygon (nan-padded),
``mpc_active`` (K,) polygon rows active at the balance optimum, ``push_active`` (K,).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from .config import Scenario
from .controller import ControlReport, WalkingController
from .errors import WbcError
from .lipm import halfspaces, margin, support_polygon
from .robot import RobotSpec, load_robot
from .sensors import Measurement
from .progress import Progress
from .task_stack import PeakPoseErrors
from .terrain import Terrain, make_terrain

FALL_TILT = math.radians(30.0)
FALL_HEIGHT = 0.75
SETTLE = 0.5  # s of physics, holding the standing posture, before t = 0 (see MujocoPlant.settle)
CONTACT_FORCE = 20.0  # N: a sole carrying more is in contact (noise-free truth; ~3 % of biped12's weight)
LIFT_MIN = 0.1  # s a sole must stay unloaded before a new load counts as a touchdown (no bounce counted)


class Plant(Protocol):
    """What the runner uses of a plant (:class:`wbc_dcm.plant.MujocoPlant` is the one shipped)."""

    joint_names: list[str]  # joints of qpos[7:]
    total_mass: float  # kg
    push_body_name: str  # the pushed body ("" without a push)

    @property
    def t(self) -> float: ...

    def start(self, q: np.ndarray, model, settle: float) -> None:
        """Reset to the Pinocchio configuration ``q`` of ``model``, hold it ``settle`` s, restart the clock."""

    def measure(self) -> Measurement: ...

    def step(self, ctrl: np.ndarray, n: int) -> None:
        """Hold the joint targets ``ctrl`` for ``n`` physics steps."""

    def sample(self) -> np.ndarray:
        """The state now as one flat row (its truth is made by :meth:`truth_series`)."""

    def truth_series(self, rows) -> dict: ...

    def fall_state(self, row) -> tuple[float, float, list[str]]:
        """Trunk tilt (rad), CoM height (m), names of the bodies other than the feet touching the ground."""

    def add_push(self, push) -> object:
        """Apply the :class:`~wbc_dcm.config.PushConfig` ``push`` too (listed in ``pushes``)."""

    def push_active(self, t: float) -> bool: ...

    def push_force(self, t: float) -> np.ndarray:
        """The force (3,) of the push that began last by ``t`` (the viewer's arrow)."""

    def frame_pose(self, name: str) -> np.ndarray:
        """True world pose (4x4) of a frame of the robot now (for the extra tasks' errors)."""


@dataclass
class RunResult:
    """A finished run: ``log`` (arrays by name, see the module docstring), ``summary`` (the
    ``summary.json`` dict), the nominal ``gait`` plan and the ``terrain``."""

    log: dict
    summary: dict
    gait: object = None
    terrain: object = None
    extras: dict = field(default_factory=dict)


class TickState:
    """What ``on_tick`` sees each control tick (read-only), the log's row of that tick: ``t``, the
    time of the ``measurement`` the controller read, its ``report``
    (:class:`~wbc_dcm.controller.ControlReport`), and ``truth``, the plant's true state at ``t`` (a
    dict of the log's truth keys, built on first access)."""

    __slots__ = ("t", "measurement", "report", "_plant", "_row", "_truth")

    def __init__(self, t: float, measurement: Measurement, report: ControlReport, plant: Plant, row: np.ndarray):
        self.t, self.measurement, self.report = t, measurement, report
        self._plant, self._row, self._truth = plant, row, None

    @property
    def truth(self) -> dict:
        if self._truth is None:
            self._truth = {k: v[0] for k, v in self._plant.truth_series([self._row]).items()}
        return self._truth


def _height_map(terrain: Terrain | None) -> Terrain | None:
    """The controller's read-only copy of a known terrain (it never holds the plant's own)."""
    if terrain is None:
        return None
    heights = terrain.heights.copy()
    heights.flags.writeable = False
    return Terrain(heights, terrain.cell, terrain.origin)


def simulate(
    sc: Scenario,
    robot: RobotSpec | str | None = None,
    *,
    terrain: Terrain | None = None,
    duration: float | None = None,
    progress: bool = False,
    on_tick: Callable[[TickState], None] | None = None,
    on_frame: Callable[[dict], None] | None = None,
    frame_period: float = 1 / 30,
    tasks=None,
) -> RunResult:
    """Run scenario ``sc`` on ``robot`` (a :class:`RobotSpec`, a robot name or ``robot.toml`` path;
    None: the scenario's own) over ``terrain`` (default: the scenario's), for ``duration`` s (default:
    the scenario's, or the whole plan and its settle). ``on_tick(state: TickState)`` is called every
    control tick; ``on_frame(frame: dict)`` (the viewer) every ``frame_period`` of simulated time; it
    may return PushConfigs, each added to the plant then with its ``time`` set to that time (the
    viewer's push button), logged and summarised like the scenario's pushes.
    ``tasks``: extra tasks of the task stack (see :class:`~wbc_dcm.controller.WalkingController`);
    the summary's ``task_errors`` gives each one's largest error on the plant over single support."""
    from .plant import MujocoPlant

    spec = robot if isinstance(robot, RobotSpec) else load_robot(robot or sc.robot)
    rng = np.random.default_rng(sc.seed)
    terrain = make_terrain(sc.terrain, sc.seed) if terrain is None else terrain
    ctrl = WalkingController(sc, spec, height_map=_height_map(terrain), tasks=tasks)
    peak = PeakPoseErrors(ctrl.stack, ctrl.extra_tasks) if ctrl.extra_tasks else None
    plant: Plant = MujocoPlant(spec, sc.noise, rng, terrain=terrain, pushes=sc.pushes, dt=sc.sim.dt)
    plant.start(ctrl.initial_q(), ctrl.robot.model, SETTLE)
    T_end = duration if duration is not None else (sc.duration if sc.duration > 0 else ctrl.walk_end + sc.gait.final_settle)
    n_sub = int(round(sc.controller.tick / sc.sim.dt))  # physics steps per controller step
    row0 = plant.sample()
    z0 = float(plant.truth_series([row0])["com"][0, 2])
    samples: list = []  # per tick the plant's state row; the truth is made of them after the run
    reports: list[ControlReport] = []
    pushes: list[bool] = []
    bar = Progress(T_end, progress)
    fell, fall_time, fall_reason = False, None, ""
    error, stop_time = None, None
    wall0 = time.perf_counter()
    next_frame = 0.0
    pushed_since_frame = False
    try:
        while plant.t < T_end - 1e-9:
            now = plant.sample()  # the truth when the sensors are read (see _log)
            meas = plant.measure()
            report = ctrl.step(meas)
            samples.append(now)
            reports.append(report)
            plant.step(report.ctrl, n_sub)
            row = plant.sample()  # the state after the tick: fall detection, the viewer
            t = plant.t
            # pushed during any physics step of this tick (steps at t - (j + 1/2) dt, j < n_sub)
            pushing = any(plant.push_active(t - (j + 0.5) * sc.sim.dt) for j in range(n_sub))
            pushes.append(pushing)
            if on_tick is not None:  # the log's row: the instant of the reading
                on_tick(TickState(meas.t, meas, report, plant, now))
            if peak is not None and report.swing_side:  # the extra tasks' errors on the plant, single support
                peak.add({f: plant.frame_pose(f) for f in peak.frames})
            pushed_since_frame |= pushing
            if on_frame is not None and t >= next_frame:
                next_frame += frame_period
                for p in on_frame(_frame(plant, row, report, pushed_since_frame, sc, spec, ctrl.omega)) or ():
                    plant.add_push(dataclasses.replace(p, time=t))  # the viewer's push button: from now
                pushed_since_frame = False
            reason = fall_cause(plant, row, z0)
            if reason:
                fell, fall_time, fall_reason, stop_time = True, t, reason, t
                break
            if bar.enabled:
                bar.update(t, f"steps {len(report.touchdowns)}")
    except WbcError as e:
        error = f"t={plant.t:.3f} s: {e}"
        stop_time = plant.t
    finally:
        bar.close()
    log = _log(plant, samples, reports, pushes, ctrl)
    wall = time.perf_counter() - wall0  # the truth's reconstruction included
    truth0 = plant.truth_series([row0])
    log["touchdowns"] = touchdowns(log, truth0["fz"][0] > CONTACT_FORCE)
    from .plan_export import footstep_array

    last = reports[-1] if reports else None
    log["footsteps_nominal"] = footstep_array(ctrl.gait.nominal)
    log["footsteps_planned"] = last.footsteps if last else ctrl.gait.table()
    landings = last.touchdowns if last else np.zeros((0, 8))
    log["footsteps_executed"] = landings[:, :5]  # side, t, x, y, z as the controller measured them
    log.update(_landings(log, landings, sc.controller.swing.settle_time))
    log["adaptations"] = last.adaptations if last else np.zeros((0, 5))
    log["joint_names"] = np.array(plant.joint_names)
    log["omega"] = np.float64(ctrl.omega)
    log["sole_size"] = np.asarray(spec.sole_size, dtype=float)
    log["robot"] = np.array(spec.name)
    log["scenario"] = np.array(sc.name)
    log["pushes"] = np.array([[p.config.time, p.config.duration, *p.config.force, *p.config.point]
                              for p in plant.pushes], dtype=float).reshape(-1, 8)
    log["push_bodies"] = np.array([p.body_name for p in plant.pushes], dtype=str)
    if plant.pushes:  # the first push, as single keys (the viewer's replay reads them)
        first = plant.pushes[0].config
        log["push_time"] = np.float64(first.time)
        log["push_duration"] = np.float64(first.duration)
        log["push_force"] = np.asarray(first.force, dtype=float)
        log["push_body"] = np.array(plant.push_body_name)
        log["push_point"] = np.asarray(first.point, dtype=float)
    if terrain is not None:
        log["terrain_heights"] = terrain.heights
        log["terrain_cell"] = np.float64(terrain.cell)
        log["terrain_origin"] = np.asarray(terrain.origin, dtype=float)
    summary = _summary(sc, spec, log, fell, fall_time, fall_reason, wall, plant, error)
    # a figure that cannot be computed (no single support, no sample) is None, never NaN (not JSON)
    summary = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in summary.items()}
    summary["stop_time"] = stop_time
    summary["adaptations"] = len(log["adaptations"])
    if peak is not None:
        summary["task_errors"] = dict(peak.worst)
    summary["adaptation_failures"] = last.adaptation_failures if last else 0
    return RunResult(log, summary, gait=ctrl.gait.nominal, terrain=terrain)


def fall_cause(plant: Plant, row, z0: float) -> str:
    """Why the robot of a :meth:`Plant.sample` ``row`` has fallen ("" if it has not); ``z0``: the
    CoM height at the start (m). The criteria are the module docstring's."""
    tilt, com_z, touching = plant.fall_state(row)
    if tilt > FALL_TILT:
        return f"trunk tilt {math.degrees(tilt):.0f} deg"
    if com_z < FALL_HEIGHT * z0:
        return f"CoM height {com_z:.2f} m < 75 % of {z0:.2f} m"
    if touching:
        return f"body {touching[0]} touched the ground"
    return ""


_REPORTED = ("dcm_est", "dcm_ref", "cop_ref", "com_ref", "cop_cmd", "com_cmd", "cop_meas")


def _log(plant: Plant, samples: list, reports: list, pushes: list, ctrl: WalkingController) -> dict:
    """The per-tick log: the plant's samples turned into the truth, beside the controller's reports.

    Row ``k`` is one instant, ``t[k]``: the truth when the controller read its sensors, and what the
    controller made of that reading (its estimate, reference and commands); ``push_active[k]``: a
    push acts during the tick that follows. Truth sampled after the tick's physics instead, 5 ms after
    the reading, would put a tick's offset into every truth-against-controller figure (in double
    support, where the CoP crosses between the soles at up to 0.7 m/s, 3.5 mm)."""
    tr = plant.truth_series(samples)
    w = ctrl.omega
    log = {k: tr[k] for k in ("t", "qpos", "com", "com_vel", "cop", "tilt", "fz", "feet_pos")}
    log.update(dcm=tr["com"][:, :2] + tr["com_vel"][:, :2] / w,
               feet_yaw=np.arctan2(tr["feet_R"][:, :, 1, 0], tr["feet_R"][:, :, 0, 0]),
               push_point_world=tr["push_point"])
    K = len(reports)
    for k in _REPORTED:
        log[k] = np.array([getattr(r, k) for r in reports]).reshape(K, 3 if k == "com_cmd" else 2)
    log["com_est"] = np.array([r.com_est for r in reports]).reshape(K, 3)
    log["mpc_active"] = np.array([r.active for r in reports], dtype=int)
    support = log["support"] = np.full((K, 8, 2), np.nan)
    for j, r in enumerate(reports):
        support[j, : len(r.support)] = r.support
    log["push_active"] = np.array(pushes, dtype=bool)
    xi, _ = ctrl.nominal.dcm(log["t"])  # the plan made before walking
    log["dcm_plan"] = xi.reshape(K, 2)
    log["com_plan"] = ctrl.nominal.com(log["t"])[0].reshape(K, 2)
    return log


def _landings(log: dict, touchdowns: np.ndarray, settle: float) -> dict:
    """Each step's landing: ``landing_t`` (N,) the controller's touchdown times, ``landing_cmd``
    (N, 3) where it aimed the foot, ``landing_exec`` (N, 3) where the true sole came to rest
    (``settle`` s later, or at the end of the log)."""
    t = log["t"]
    k = np.minimum(np.searchsorted(t, touchdowns[:, 1] + settle), max(len(t) - 1, 0))
    side = touchdowns[:, 0].astype(int)
    exec_ = log["feet_pos"][k, side] if len(t) else np.zeros((0, 3))
    return {"landing_t": touchdowns[:, 1].copy(), "landing_cmd": touchdowns[:, 5:8].copy(),
            "landing_exec": np.asarray(exec_, dtype=float).reshape(-1, 3)}


def touchdowns(log: dict, contact0) -> np.ndarray:
    """(N, 4): time and the true sole-centre x, y, z of each touchdown: a sole loaded over
    ``CONTACT_FORCE`` after at least ``LIFT_MIN`` below it; ``contact0`` (2,): loaded at t = 0."""
    out = []
    for i in range(2):
        prev, lift = bool(contact0[i]), 0.0
        for t, fz, p in zip(log["t"].tolist(), log["fz"][:, i].tolist(), log["feet_pos"][:, i]):
            c = fz > CONTACT_FORCE
            if not c and prev:
                lift = t
            if c and not prev and t - lift >= LIFT_MIN:
                out.append([t, *p.tolist()])
            prev = c
    out.sort()
    return np.array(out, dtype=float).reshape(-1, 4)


def _frame(plant: Plant, row, report: ControlReport, pushed: bool, sc, spec, w: float) -> dict:
    """One viewer frame: this tick's log row (the same keys as log.npz; ``w`` the LIPM's omega),
    the unpadded support polygon, and what the viewer draws besides (see viz.viewer)."""
    tr = {k: v[0] for k, v in plant.truth_series([row]).items()}
    return {
        "t": float(tr["t"]), "qpos": tr["qpos"], "com": tr["com"], "cop": tr["cop"],
        "dcm": tr["com"][:2] + tr["com_vel"][:2] / w,
        **{k: getattr(report, k) for k in _REPORTED}, "com_est": report.com_est,
        "support": np.asarray(report.support),
        "push_active": pushed,  # a 10 ms push falls between 30 Hz frames: pushed at any tick since the last
        "joint_names": np.array(plant.joint_names),
        "footsteps_planned": report.footsteps,
        "footsteps_executed": report.touchdowns[:, :5],
        "push_force": plant.push_force(tr["t"]) if pushed else np.zeros(3),
        "push_point": tr["push_point"],
        "sole_size": np.asarray(spec.sole_size, dtype=float),
    }


def centre_line_offset(log: dict) -> np.ndarray:
    """Signed lateral distance (m, + to the sole's left) of the true CoP from the stance sole's
    centre line, per sample; nan outside single support (soles carrying more than
    ``CONTACT_FORCE``) and where the CoP is unknown. Its mean magnitude is the paper's Fig. 11
    measure (``cop_centerline_dev``, :func:`cop_metrics`)."""
    cop, fz = np.asarray(log["cop"], float), np.asarray(log["fz"], float)
    pos, yaw = np.asarray(log["feet_pos"], float), np.asarray(log["feet_yaw"], float)
    loaded = fz > CONTACT_FORCE
    single = loaded.sum(axis=1) == 1
    i = np.argmax(loaded, axis=1)  # the loaded sole where there is one
    k = np.arange(len(cop))
    p, y = pos[k, i, :2], yaw[k, i]
    off = -np.sin(y) * (cop[:, 0] - p[:, 0]) + np.cos(y) * (cop[:, 1] - p[:, 1])
    return np.where(single, off, np.nan)


def cop_metrics(log: dict, sole_size) -> tuple[float, float]:
    """Minimum margin (m) of the true CoP inside the true support polygon (soles carrying more than
    ``CONTACT_FORCE``), and the mean lateral distance of the true CoP from the stance sole's centre
    line in single support (the paper's Figure 11)."""
    m_min = math.inf
    cache: dict = {}
    for cop, fz, pos, yaw in zip(log["cop"], log["fz"], log["feet_pos"], log["feet_yaw"]):
        if not np.all(np.isfinite(cop)):
            continue
        feet = [(pos[i], yaw[i]) for i in range(2) if fz[i] > CONTACT_FORCE]
        if not feet:
            continue
        key = tuple(round(float(v), 3) for p, y in feet for v in (p[0], p[1], y))  # 1 mm / 1 mrad
        if key not in cache:
            cache[key] = halfspaces(support_polygon(feet, *sole_size))
        A, b = cache[key]
        m_min = min(m_min, float(margin(cop, A, b)[0]))
    off = centre_line_offset(log)
    dev = np.abs(off[np.isfinite(off)])
    return (m_min if math.isfinite(m_min) else float("nan")), (float(np.mean(dev)) if len(dev) else float("nan"))


CONTACT_CHANGE = 0.04  # s around each contact change left out of the CoP tracking figures (impacts)


def support_masks(log: dict, guard: float = CONTACT_CHANGE) -> tuple[np.ndarray, np.ndarray]:
    """(single, double): per sample, one sole / both soles loaded (true contact forces over
    ``CONTACT_FORCE``), more than ``guard`` s from any contact change."""
    t = np.asarray(log["t"], float)
    loaded = np.asarray(log["fz"], float) > CONTACT_FORCE
    if len(t) < 2:
        return np.zeros(len(t), bool), np.zeros(len(t), bool)
    changes = t[1:][np.any(loaded[1:] != loaded[:-1], axis=1)]
    if len(changes):
        i = np.searchsorted(changes, t)
        before = np.abs(t - changes[np.clip(i - 1, 0, len(changes) - 1)])
        after = np.abs(changes[np.clip(i, 0, len(changes) - 1)] - t)
        far = np.minimum(before, after) > guard
    else:
        far = np.ones(len(t), bool)
    n = loaded.sum(axis=1)
    return (n == 1) & far, (n == 2) & far


def cop_tracking(log: dict) -> dict:
    """How the true CoP follows the balance part's first CoP (``cop_cmd``, the quantity eq. 22
    constrains), from the sole forces' truth, with ``CONTACT_CHANGE`` around each contact change
    left out: in single support the rms and mean (x, y) of true minus commanded, in the world
    (``cop_error_ss_rms``, ``cop_error_ss_mean``) and relative to the stance sole, the true CoP to
    the true sole and the command to the sole the controller believes, which leaves out its
    odometry and heading drift (``cop_error_ss_rms_sole``, ``cop_error_ss_mean_sole``); the rms in
    double support (``cop_error_ds_rms``); and the 1st percentile of how far the true CoP is inside
    the stance sole in single support (``cop_inside_sole_p1``), all in m."""
    contact = log["fz"] > CONTACT_FORCE
    ok = np.all(np.isfinite(log["cop"]), axis=1)
    ss, ds = support_masks(log)
    ss, ds = ss & ok, ds & ok
    err = log["cop"] - log["cop_cmd"]
    out = {k: None for k in ("cop_error_ss_rms", "cop_error_ss_mean", "cop_error_ss_rms_sole", "cop_error_ss_mean_sole",
                             "cop_error_ds_rms", "cop_inside_sole_p1")}
    if ss.any():
        side = np.where(contact[ss, 0], 0, 1)
        true_sole = log["feet_pos"][ss, side, :2]
        believed = np.nanmean(log["support"][ss], axis=1)  # a sole's polygon: its centre is the sole's
        sole_err = (log["cop"][ss] - true_sole) - (log["cop_cmd"][ss] - believed)
        yaw = log["feet_yaw"][ss, side]
        local = log["cop"][ss] - true_sole
        fwd = np.abs(np.cos(yaw) * local[:, 0] + np.sin(yaw) * local[:, 1])
        lat = np.abs(-np.sin(yaw) * local[:, 0] + np.cos(yaw) * local[:, 1])
        L, W = log["sole_size"]
        out.update(cop_error_ss_rms=np.sqrt(np.mean(err[ss] ** 2, axis=0)).tolist(),
                   cop_error_ss_mean=np.mean(err[ss], axis=0).tolist(),
                   cop_error_ss_rms_sole=np.sqrt(np.mean(sole_err**2, axis=0)).tolist(),
                   cop_error_ss_mean_sole=np.mean(sole_err, axis=0).tolist(),
                   cop_inside_sole_p1=float(np.percentile(np.minimum(L / 2 - fwd, W / 2 - lat), 1)))
    if ds.any():
        out["cop_error_ds_rms"] = float(np.sqrt(np.mean(np.sum(err[ds] ** 2, axis=1))))
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _summary(sc, spec, log, fell, fall_time, fall_reason, wall, plant: Plant, error) -> dict:
    """``summary.json``: outcome, tracking (against the current reference and against the plan
    made before walking, see the README), estimation, CoP, timing."""
    t = log["t"]
    n = len(t)
    sim_t = float(plant.t)  # simulated time: the end of the last tick (the log's rows are the ticks' starts)

    def err(a, b):
        return np.linalg.norm(log[a][:, :2] - log[b][:, :2], axis=1) if n else np.zeros(0)

    dcm_ref, dcm_plan = err("dcm", "dcm_ref"), err("dcm", "dcm_plan")
    com_ref, com_plan = err("com", "com_ref"), err("com", "com_plan")
    margin_min, centre_dev = cop_metrics(log, spec.sole_size) if n else (float("nan"), float("nan"))
    miss = np.linalg.norm(log["landing_exec"][:, :2] - log["landing_cmd"][:, :2], axis=1)
    pushes = [{"body": p.body_name, "time": p.config.time, "duration": p.config.duration,
               "force": list(map(float, p.config.force)),
               "impulse": float(np.linalg.norm(p.config.force) * p.config.duration)} for p in plant.pushes]
    return {
        "scenario": sc.name,
        "robot": spec.name,
        "seed": sc.seed,
        "fell": bool(fell),
        "fall_time": fall_time,
        "fall_reason": fall_reason,
        "error": error,
        "steps": int(len(log["touchdowns"])),
        "steps_after_push": (int(np.count_nonzero(log["touchdowns"][:, 0] > max(p["time"] + p["duration"] for p in pushes)))
                             if pushes else None),  # touchdowns after the last push ended
        "distance": float(log["com"][-1, 0] - log["com"][0, 0]) if n else 0.0,
        "mass": float(plant.total_mass),
        "push": pushes[0] if pushes else None,  # the first push
        "pushes": pushes,
        "max_dcm_error": float(dcm_ref.max()) if n else float("nan"),
        "rms_dcm_error": _rms(dcm_ref),
        "max_dcm_error_plan": float(dcm_plan.max()) if n else float("nan"),
        "rms_dcm_error_plan": _rms(dcm_plan),
        "rms_com_error": _rms(com_ref),
        "rms_com_error_plan": _rms(com_plan),
        "landing_miss_mean": float(np.mean(miss)) if len(miss) else None,  # m, aimed vs true landing
        "landing_miss_max": float(np.max(miss)) if len(miss) else None,
        "min_cop_margin": margin_min,
        "cop_centerline_dev": centre_dev,
        "estimation_rmse": _rms(np.linalg.norm(log["dcm_est"] - log["dcm"], axis=1)) if n else float("nan"),
        "mpc_active_ticks": int(np.count_nonzero(log["mpc_active"])) if n else 0,  # ticks the CoP constraint bound
        **(cop_tracking(log) if n else {}),
        "sim_time": sim_t,
        "wall_time": float(wall),
        "real_time_factor": float(sim_t / wall) if wall > 0 else None,
        "ekf": sc.controller.ekf,
        "step_adaptation": sc.controller.step_adaptation,
    }
