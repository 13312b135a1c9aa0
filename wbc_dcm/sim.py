"""The closed loop, short and boring: read sensors, step the controller, apply commands, step physics, log.

:func:`simulate` runs a scenario and returns a :class:`RunResult` (log arrays + summary); the CLI's
``wbc-dcm run`` writes them to ``log.npz``, ``summary.json`` and ``plots.png``. The physics runs at
``sim.dt`` (1 kHz), the controller every ``controller.dt``; the log is sampled at the control rate
(200 Hz by default). The runner alone reads the plant's truth (for the log and fall detection).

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
    n_sub = int(round(sc.controller.dt / sc.sim.dt))
    truth0 = plant.truth()
    z0 = truth0.com[2]
    keys = ("t", "qpos", "com", "com_vel", "dcm", "dcm_est", "dcm_ref", "cop", "cop_ref", "cop_cmd", "cop_meas",
            "com_ref", "com_est", "tilt", "fz", "feet_pos", "feet_yaw", "support", "push_active", "push_point_world")
    rows: list = []
    zero3 = np.zeros(3)
    touchdowns = []
    prev_contact = {s: truth0.fz[s] > 20.0 for s in truth0.fz}
    lift_t = {s: 0.0 for s in truth0.fz}
    bar = Progress(T_end, progress)
    fell, fall_time, fall_reason = False, None, ""
    error, stop_time = None, None
    wall0 = time.perf_counter()
    next_frame = 0.0
    push_since_frame = False
    w = ctrl.omega
    push_body = plant.push_body
    sole = np.asarray(spec.sole_size, dtype=float)
    joint_names = np.array(plant.mj.joint_names)
    nan_support = np.full((8, 2), np.nan)
    dt_sim = sc.sim.dt
    push_on = plant.push is not None
    push_t0 = sc.push.time if push_on else 0.0
    push_t1 = push_t0 + sc.push.duration if push_on else 0.0
    try:
        while plant.t < T_end - 1e-9:
            meas = plant.measure()
            out = ctrl.step(meas)
            plant.step(out.ctrl, n_sub)
            tr = plant.truth()
            dcm_true = tr.com[:2] + tr.com_vel[:2] / w
            sup = nan_support.copy()
            sup[: len(out.support)] = out.support
            (pl, Rl), (pr, Rr) = tr.feet["left_foot"], tr.feet["right_foot"]
            feet_pos = np.array((pl, pr))
            feet_yaw = [math.atan2(Rl[1, 0], Rl[0, 0]), math.atan2(Rr[1, 0], Rr[0, 0])]
            # pushed during any physics step of this tick (steps at tr.t - (j + 1/2) dt, j < n_sub)
            pushing = push_on and any(push_t0 <= tr.t - (j + 0.5) * dt_sim < push_t1 for j in range(n_sub))
            push_since_frame = push_since_frame or pushing
            row = (tr.t, tr.qpos, tr.com, tr.com_vel, dcm_true, out.dcm_est, out.dcm_ref, tr.cop, out.cop_ref,
                   out.cop_cmd, out.cop_meas, out.com_ref, out.com_est, tr.tilt,
                   (tr.fz["left_foot"], tr.fz["right_foot"]), feet_pos, feet_yaw, sup, pushing,
                   _push_point(plant, sc) if push_body >= 0 else zero3)
            rows.append(row)  # in the order of ``keys``; columns become the log arrays at the end
            for s in tr.fz:  # a touchdown: > 20 N after at least 0.1 s in the air (no bounce counted)
                c = tr.fz[s] > 20.0
                if not c and prev_contact[s]:
                    lift_t[s] = tr.t
                if c and not prev_contact[s] and tr.t - lift_t[s] >= 0.1:
                    touchdowns.append([tr.t, *tr.feet[s][0]])
                prev_contact[s] = c
            if on_frame is not None and tr.t >= next_frame:
                next_frame += frame_period
                frame = dict(zip(keys, row))
                frame["push_active"] = push_since_frame  # a 10 ms push falls between 30 Hz frames
                push_since_frame = False
                frame.update(
                    joint_names=joint_names,
                    support=np.asarray(out.support),
                    footsteps_planned=ctrl.footstep_table(),
                    footsteps_executed=_executed(ctrl),
                    push_force=np.asarray(sc.push.force, dtype=float) if frame["push_active"] else np.zeros(3),
                    push_point=frame["push_point_world"],
                    sole_size=sole,
                )
                on_frame(frame)
            reason = ""
            if tr.tilt > FALL_TILT:
                reason = f"trunk tilt {math.degrees(tr.tilt):.0f} deg"
            elif tr.com[2] < FALL_HEIGHT * z0:
                reason = f"CoM height {tr.com[2]:.2f} m < 75 % of {z0:.2f} m"
            elif tr.non_foot_contacts:
                reason = f"body {plant.model.body(tr.non_foot_contacts[0]).name} touched the ground"
            if reason:
                fell, fall_time, fall_reason, stop_time = True, tr.t, reason, tr.t
                break
            bar.update(tr.t, f"steps {len(touchdowns)}")
    except WbcError as e:
        error = f"t={plant.t:.3f} s: {e}"
        stop_time = plant.t
    finally:
        bar.close()
    wall = time.perf_counter() - wall0
    arr = {k: np.array([r[i] for r in rows]) for i, k in enumerate(keys)}
    arr["touchdowns"] = np.array(touchdowns).reshape(-1, 4)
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
        arr["push_body"] = np.array(sc.push.body)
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


def _executed(ctrl) -> np.ndarray:
    """(n, 5): side (0 left, 1 right), time, x, y, z of each touchdown as the controller measured it."""
    rows = [[0.0 if s == "left" else 1.0, t, *p] for t, s, p in ctrl.touchdowns]
    return np.array(rows, dtype=float).reshape(-1, 5)


def _push_point(plant, sc) -> np.ndarray:
    d = plant.data
    b = plant.push_body
    return d.xpos[b] + d.xmat[b].reshape(3, 3) @ np.asarray(sc.push.point, dtype=float)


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
        push = {"body": sc.push.body, "time": sc.push.time, "duration": sc.push.duration, "force": list(f),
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
