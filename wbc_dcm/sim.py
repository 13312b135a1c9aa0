"""The closed loop, short and boring: read sensors, step the controller, apply commands, step physics, log.

:func:`simulate` runs a scenario and returns a :class:`RunResult` (log arrays + summary); the CLI's
``wbc-dcm run`` writes them to ``log.npz``, ``summary.json`` and ``plots.png``. The physics runs at
``sim.dt`` (1 kHz), the controller's step every ``controller.tick`` (``controller.estimator_dt``,
or ``controller.dt`` when that is 0); the log is sampled at that rate (200 Hz by default). The
runner alone reads the plant's truth (for the log and fall detection).

A fall is a trunk tilt over 30 degrees, a CoM height under 75 % of its start, or any body other
than the feet touching the ground; the run stops there.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .config import Scenario
from .controller import WalkingController
from .errors import WbcError
from .robot import RobotSpec
from .terrain import make_terrain

FALL_TILT = math.radians(30.0)
FALL_HEIGHT = 0.75
SETTLE = 0.5  # s of physics, holding the standing posture, before t = 0 (see MujocoPlant.settle)


@dataclass
class RunResult:
    log: dict
    summary: dict
    gait: object = None
    terrain: object = None
    extras: dict = field(default_factory=dict)


class Progress:
    """A one-line progress bar on stderr, only on a TTY and when not quiet."""

    def __init__(self, total: float, enabled: bool):
        self.total = total
        self.enabled = enabled and sys.stderr.isatty()
        self.last = -1.0

    def update(self, t: float, extra: str = "") -> None:
        if not self.enabled or t - self.last < 0.25:
            return
        self.last = t
        frac = min(t / self.total, 1.0) if self.total > 0 else 1.0
        n = int(30 * frac)
        sys.stderr.write(f"\r[{'#' * n}{'.' * (30 - n)}] {t:6.2f}/{self.total:.2f} s {extra}   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def simulate(
    sc: Scenario,
    spec: RobotSpec,
    duration: float | None = None,
    progress: bool = False,
    on_frame: Callable | None = None,
    frame_period: float = 1 / 30,
) -> RunResult:
    """Run ``sc`` on ``spec``; ``on_frame(frame: dict)`` (the viewer) is called every ``frame_period``."""
    from .plant import MujocoPlant

    rng = np.random.default_rng(sc.seed)
    terrain = make_terrain(sc.terrain, sc.seed)
    ctrl = WalkingController(sc, spec, terrain=terrain)
    plant = MujocoPlant(spec, sc.noise, rng, terrain=terrain, push=sc.push, dt=sc.sim.dt)
    jm = plant.mj.joint_map(ctrl.robot.model)
    qpos0 = jm.pin_q_to_mj_qpos(ctrl.initial_q())
    plant.reset(qpos0)
    plant.settle(SETTLE)
    T_end = duration if duration is not None else (sc.duration if sc.duration > 0 else ctrl.plan.t_end + sc.gait.final_settle)
    n_sub = int(round(sc.controller.tick / sc.sim.dt))  # physics steps per controller.step
    truth0 = plant.truth()
    z0 = truth0.com[2]
    # per tick: the plant's state sample (the truth is rebuilt from it after the run: see
    # MujocoPlant.truth_series) and what the controller decided
    samples: list = []
    decided: list = []
    bar = Progress(T_end, progress)
    fell, fall_time, fall_reason = False, None, ""
    error, stop_time = None, None
    wall0 = time.perf_counter()
    next_frame = 0.0
    push_since_frame = False
    w = ctrl.omega
    sole = np.asarray(spec.sole_size, dtype=float)
    joint_names = np.array(plant.mj.joint_names)
    dt_sim = sc.sim.dt
    push_on = plant.push is not None
    try:
        while plant.t < T_end - 1e-9:
            meas = plant.measure()
            out = ctrl.step(meas)
            plant.step(out.ctrl, n_sub)
            smp = plant.sample()
            t = float(smp[0])
            samples.append(smp)  # the truth (CoM, feet, CoP, ...) is made of these after the run
            # pushed during any physics step of this tick (steps at t - (j + 1/2) dt, j < n_sub)
            pushing = push_on and any(plant.push_active(t - (j + 0.5) * dt_sim) for j in range(n_sub))
            push_since_frame = push_since_frame or pushing
            decided.append((out.dcm_est, out.dcm_ref, out.cop_ref, out.cop_cmd, out.cop_meas, out.com_ref,
                            out.com_est, out.support, pushing))  # (support padded to 8 x 2 in _log_arrays)
            if on_frame is not None and t >= next_frame:
                next_frame += frame_period
                on_frame(_frame(plant, smp, decided[-1], out, w, push_since_frame, sc, ctrl, joint_names, sole))
                push_since_frame = False
            reason = fall_cause(plant, smp, z0)
            if reason:
                fell, fall_time, fall_reason, stop_time = True, t, reason, t
                break
            if bar.enabled:
                bar.update(t, f"steps {len(ctrl.touchdowns)}")
    except WbcError as e:
        error = f"t={plant.t:.3f} s: {e}"
        stop_time = plant.t
    finally:
        bar.close()
    arr = _log_arrays(plant, samples, decided, w)
    wall = time.perf_counter() - wall0  # the truth's reconstruction included
    arr["touchdowns"] = _touchdowns(arr, {s: truth0.fz[s] > 20.0 for s in ("left_foot", "right_foot")})
    from .plan_export import footstep_array

    arr["footsteps_nominal"] = footstep_array(ctrl.gait)
    arr["footsteps_planned"] = ctrl.footstep_table()
    arr["footsteps_executed"] = _executed(ctrl)
    arr["joint_names"] = joint_names
    arr["omega"] = np.float64(w)
    arr["sole_size"] = sole
    arr["robot"] = np.array(spec.name)
    arr["scenario"] = np.array(sc.name)
    if sc.push.enabled:
        arr["push_time"] = np.float64(sc.push.time)
        arr["push_duration"] = np.float64(sc.push.duration)
        arr["push_force"] = np.asarray(sc.push.force, dtype=float)
        arr["push_body"] = np.array(plant.push_body_name)
        arr["push_point"] = np.asarray(sc.push.point, dtype=float)
    if terrain is not None:
        arr["terrain_heights"] = terrain.heights
        arr["terrain_cell"] = np.float64(terrain.cell)
        arr["terrain_origin"] = np.asarray(terrain.origin, dtype=float)
    summary = _summary(sc, arr, fell, fall_time, fall_reason, wall, plant, error)
    summary["stop_time"] = stop_time
    summary["adaptations"] = len(ctrl.adaptations)
    summary["adaptation_failures"] = len(ctrl.adapt_failures)
    return RunResult(arr, summary, gait=ctrl.gait, terrain=terrain, extras={"controller": ctrl})


def fall_cause(plant, row, z0: float) -> str:
    """Why the robot of a :meth:`MujocoPlant.sample` ``row`` has fallen ("" if it has not); ``z0``:
    the CoM height at the start (m). The criteria are the module docstring's."""
    tilt, com_z, touching = plant.fall_state(row)
    if tilt > FALL_TILT:
        return f"trunk tilt {math.degrees(tilt):.0f} deg"
    if com_z < FALL_HEIGHT * z0:
        return f"CoM height {com_z:.2f} m < 75 % of {z0:.2f} m"
    if touching:
        return f"body {plant.model.body(touching[0]).name} touched the ground"
    return ""


_DECIDED = ("dcm_est", "dcm_ref", "cop_ref", "cop_cmd", "cop_meas", "com_ref", "com_est", "support", "push_active")


def _log_arrays(plant, samples: list, decided: list, w: float) -> dict:
    """The per-tick log: the plant's samples turned into the truth, beside the controller's outputs."""
    if samples:
        tr = plant.truth_series(samples)
    else:
        nq = plant.model.nq
        tr = {"t": np.empty(0), "qpos": np.empty((0, nq)), "com": np.empty((0, 3)), "com_vel": np.empty((0, 3)),
              "feet_pos": np.empty((0, 2, 3)), "feet_R": np.empty((0, 2, 3, 3)), "fz": np.empty((0, 2)),
              "tilt": np.empty(0), "cop": np.empty((0, 2)), "push_point": np.empty((0, 3))}
    arr = {k: tr[k] for k in ("t", "qpos", "com", "com_vel", "cop", "tilt", "fz", "feet_pos")}
    arr.update(dcm=tr["com"][:, :2] + tr["com_vel"][:, :2] / w,
               feet_yaw=np.arctan2(tr["feet_R"][:, :, 1, 0], tr["feet_R"][:, :, 0, 0]),
               push_point_world=tr["push_point"])
    for i, k in enumerate(_DECIDED):
        if k == "support":  # (V, 2) vertices per tick, nan-padded to 8
            sup = arr[k] = np.full((len(decided), 8, 2), np.nan)
            for j, row in enumerate(decided):
                sup[j, : len(row[i])] = row[i]
        else:
            arr[k] = np.array([row[i] for row in decided])
    return arr


def _touchdowns(log: dict, contact0: dict) -> np.ndarray:
    """(N, 4): time and the true sole-centre x, y, z of each touchdown: a sole loaded over 20 N after
    at least 0.1 s below that (no bounce counted); ``contact0``: side -> loaded at t = 0."""
    out = []
    for i, side in enumerate(("left_foot", "right_foot")):
        prev, lift = contact0[side], 0.0
        for t, fz, p in zip(log["t"].tolist(), log["fz"][:, i].tolist(), log["feet_pos"][:, i]):
            c = fz > 20.0
            if not c and prev:
                lift = t
            if c and not prev and t - lift >= 0.1:
                out.append([t, *p.tolist()])
            prev = c
    out.sort()
    return np.array(out, dtype=float).reshape(-1, 4)


def _frame(plant, smp, row, out, w: float, pushed: bool, sc, ctrl, joint_names, sole) -> dict:
    """One viewer frame: this tick's log row (the same keys as log.npz), the unpadded support
    polygon, and what the viewer draws besides (see viz.viewer)."""
    frame = {k: v[0] for k, v in _log_arrays(plant, [smp], [row], w).items()}
    frame.update(
        support=np.asarray(out.support),
        push_active=pushed,  # a 10 ms push falls between 30 Hz frames: pushed at any tick since the last
        joint_names=joint_names,
        footsteps_planned=ctrl.footstep_table(),
        footsteps_executed=_executed(ctrl),
        push_force=np.asarray(sc.push.force, dtype=float) if pushed else np.zeros(3),
        push_point=frame["push_point_world"],
        sole_size=sole,
    )
    return frame


def _executed(ctrl) -> np.ndarray:
    """(n, 5): side (0 left, 1 right), time, x, y, z of each touchdown as the controller measured it."""
    rows = [[0.0 if s == "left" else 1.0, t, *p] for t, s, p in ctrl.touchdowns]
    return np.array(rows, dtype=float).reshape(-1, 5)


def cop_metrics(log: dict, sole_size) -> tuple[float, float]:
    """Minimum margin (m) of the true CoP inside the true support polygon (soles with > 20 N), and
    the mean lateral distance of the true CoP from the stance sole's centre line in single support
    (the paper's Figure 11)."""
    from .lipm import halfspaces, margin, support_polygon

    m_min = math.inf
    dev = []
    cache: dict = {}
    for cop, fz, pos, yaw in zip(log["cop"], log["fz"], log["feet_pos"], log["feet_yaw"]):
        if not np.all(np.isfinite(cop)):
            continue
        feet = [(pos[i], yaw[i]) for i in range(2) if fz[i] > 20.0]
        if not feet:
            continue
        key = tuple(round(float(v), 3) for p, y in feet for v in (p[0], p[1], y))  # 1 mm / 1 mrad
        if key not in cache:
            cache[key] = halfspaces(support_polygon(feet, *sole_size))
        A, b = cache[key]
        m_min = min(m_min, float(margin(cop, A, b)[0]))
        if len(feet) == 1:
            p, y = feet[0]
            dev.append(abs(-math.sin(y) * (cop[0] - p[0]) + math.cos(y) * (cop[1] - p[1])))
    return (m_min if math.isfinite(m_min) else float("nan")), (float(np.mean(dev)) if dev else float("nan"))


def _summary(sc, log, fell, fall_time, fall_reason, wall, plant, error) -> dict:
    t = log["t"]
    sim_t = float(t[-1]) if len(t) else 0.0
    dcm_err = np.linalg.norm(log["dcm"] - log["dcm_ref"], axis=1) if len(t) else np.zeros(1)
    est_err = np.linalg.norm(log["dcm_est"] - log["dcm"], axis=1) if len(t) else np.zeros(1)
    com_err = np.linalg.norm(log["com"][:, :2] - log["com_ref"][:, :2], axis=1) if len(t) else np.zeros(1)
    margin_min, centre_dev = cop_metrics(log, plant.spec.sole_size) if len(t) else (float("nan"), float("nan"))
    push = None
    if sc.push.enabled:
        f = np.asarray(sc.push.force)
        push = {"body": plant.push_body_name, "time": sc.push.time, "duration": sc.push.duration, "force": list(f),
                "impulse": float(np.linalg.norm(f) * sc.push.duration)}
    return {
        "scenario": sc.name,
        "robot": plant.spec.name,
        "seed": sc.seed,
        "fell": bool(fell),
        "fall_time": fall_time,
        "fall_reason": fall_reason,
        "error": error,
        "steps": int(len(log["touchdowns"])),
        "distance": float(log["com"][-1, 0] - log["com"][0, 0]) if len(t) else 0.0,
        "mass": float(plant.total_mass),
        "push": push,
        "max_dcm_error": float(dcm_err.max()),
        "rms_dcm_error": float(np.sqrt(np.mean(dcm_err**2))),
        "rms_com_error": float(np.sqrt(np.mean(com_err**2))),
        "min_cop_margin": margin_min,
        "cop_centerline_dev": centre_dev,
        "estimation_rmse": float(np.sqrt(np.mean(est_err**2))),
        "sim_time": sim_t,
        "wall_time": float(wall),
        "real_time_factor": float(sim_t / wall) if wall > 0 else None,
        "ekf": sc.controller.ekf,
        "step_adaptation": sc.controller.step_adaptation,
    }
