"""Parameter studies behind the paper's comparisons: push-recovery map, EKF on/off, DCM-MPC against
the ZMP MPC baseline, terrain seeds.

Each study runs many closed-loop simulations (in parallel processes, one core each) and returns
plain dicts; ``wbc-dcm study NAME`` prints them and writes ``study.json`` (+ a plot).

Push map: for each push direction (+y, -y, +x, -x) and phase of the right single support (25, 50,
75 %), the largest impulse (N s) such that it and every smaller impulse of the ladder are recovered
(no fall, no controller error, still walking 4 s after the push), with and without step adaptation,
beside the LIPM capturability bounds (0-step: the DCM stays over the stance sole; 1-step: one
step within the step limits after the shortest allowed swing).
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

DIRECTIONS = {"+y": (0.0, 1.0), "-y": (0.0, -1.0), "+x": (1.0, 0.0), "-x": (-1.0, 0.0)}
LADDER = (5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 60)


def _run_one(job: tuple) -> dict:
    scenario, overrides, robot = job
    from .config import load_scenario
    from .robot import load_robot
    from .sim import simulate

    sc = load_scenario(scenario, list(overrides) + ([f'robot="{robot}"'] if robot else []))
    s = simulate(sc, load_robot(sc.robot)).summary
    keys = ("fell", "fall_time", "error", "steps", "distance", "max_dcm_error", "rms_dcm_error", "rms_com_error",
            "estimation_rmse", "cop_centerline_dev", "min_cop_margin", "adaptations", "real_time_factor")
    return {k: s.get(k) for k in keys}


def run_parallel(jobs: list[tuple], workers: int | None = None) -> list[dict]:
    """Summaries of ``(scenario, overrides, robot)`` jobs, in order, on ``workers`` processes (at
    most one per job; default one per core)."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        from .errors import ConfigError

        raise ConfigError(f"--workers: must be a whole number >= 1, got {workers!r}")
    workers = max(1, min(len(jobs), workers or os.cpu_count() or 1))
    if workers == 1:
        return [_run_one(j) for j in jobs]
    with ProcessPoolExecutor(workers, max_tasks_per_child=1) as ex:
        return list(ex.map(_run_one, jobs))


def _push_time(gait, phase: float) -> float:
    """Time at ``phase`` of the right single support that contains the scenario's push time."""
    for s in gait.swings:
        if s.side == "left" and s.t_lift <= 9.0 < s.t_land:
            return s.t_lift + phase * (s.t_land - s.t_lift)
    raise ValueError("no left swing at 9 s")


def capturability(robot, direction: tuple, phase: float, sc=None) -> dict:
    """LIPM bounds (N s) on a push in ``direction`` at ``phase`` of the right single support."""
    from .config import load_scenario
    from .lipm import foot_corners
    from .plan_export import make_plan

    sc = sc or load_scenario("push")
    gait, plan = make_plan(sc, robot)
    t = _push_time(gait, phase)
    sw = gait.swing_at(t)
    f = gait.footsteps[sw.stance].position[:2]
    d = np.asarray(direction, float)
    xi0 = plan.dcm(t)[0]
    import pinocchio as pin

    from .robot import pin_model

    mass = float(pin.computeTotalMass(pin_model(robot)))
    corners = foot_corners(f, gait.footsteps[sw.stance].yaw, *robot.sole_size)
    edge = float(np.max(corners @ d))  # farthest CoP along d
    w = plan.omega
    j0 = max(0.0, mass * w * (edge - xi0 @ d))
    st = sc.controller.step
    T_min = max(st.min_duration - (t - sw.t_lift), 0.15) + gait.ds_split * gait.t_ds
    half = 0.5 * (robot.sole_size[0] if abs(d[0]) > 0.5 else robot.sole_size[1])
    side = 1.0 if sw.side == "left" else -1.0
    if abs(d[0]) > 0.5:
        reach = st.max_length
    else:
        reach = st.max_width if d[1] * side > 0 else -st.min_width  # no crossing toward the stance side
    # capture after one step: the DCM at touchdown (CoP on the far edge meanwhile) over the new sole
    e = math.exp(w * T_min)
    delta = (f @ d + reach + half - edge) / e - (xi0 @ d - edge)
    j1 = max(j0, mass * w * delta)
    return {"time": float(t), "zero_step": float(j0), "one_step": float(j1)}


def push_map(robot_name: str = "biped12", phases=(0.25, 0.5, 0.75), directions=None, ladder=LADDER,
             settle: float = 4.0, workers: int | None = None, overrides=()) -> dict:
    """Largest recovered impulse per direction, phase and adaptation setting (see module docstring);
    ``overrides``: extra ``key=value`` settings of every run."""
    from .config import load_scenario
    from .robot import load_robot

    robot = load_robot(robot_name)
    sc = load_scenario("push")
    from .plan_export import make_plan

    gait, _ = make_plan(sc, robot)
    directions = directions or list(DIRECTIONS)
    configs = [(dname, ph, adapt) for dname in directions for ph in phases for adapt in (True, False)]
    best = {c: 0.0 for c in configs}
    alive = set(configs)
    level = 0
    runs = 0
    while alive and level < len(ladder):
        J = ladder[level]
        jobs, keys = [], []
        for c in sorted(alive):
            dname, ph, adapt = c
            d = DIRECTIONS[dname]
            t = _push_time(gait, ph)
            F = J / sc.push.duration
            ov = [f"push.time={t}", f"push.force=[{F * d[0]}, {F * d[1]}, 0.0]", f"duration={t + settle}",
                  f"controller.step_adaptation={'true' if adapt else 'false'}", *overrides]
            jobs.append(("push", ov, robot_name))
            keys.append(c)
        for c, s in zip(keys, run_parallel(jobs, workers)):
            runs += 1
            if s["fell"] or s["error"]:
                alive.discard(c)
            else:
                best[c] = float(J)
        level += 1
    table = []
    for dname in directions:
        for ph in phases:
            cap = capturability(robot, DIRECTIONS[dname], ph, sc)
            table.append({"direction": dname, "phase": ph, "with_adaptation": best[(dname, ph, True)],
                          "without_adaptation": best[(dname, ph, False)],
                          "lipm_zero_step": round(cap["zero_step"], 1), "lipm_one_step": round(cap["one_step"], 1),
                          "push_time": round(cap["time"], 3)})
    return {"robot": robot_name, "ladder": list(ladder), "runs": runs, "table": table}


def mpc_comparison(seeds=(0, 1, 2), workers: int | None = None) -> dict:
    """The DCM-MPC against the cart-table ZMP MPC baseline (paper Figure 10), in the same loop: flat
    walking over ``seeds`` (tracking, CoP) and the push map at mid right support (both adaptation
    settings)."""
    kinds = ("dcm", "zmp")
    jobs = [("flat", [f"seed={s}", f'controller.mpc.kind="{k}"'], None) for k in kinds for s in seeds]
    res = run_parallel(jobs, workers)
    out: dict = {"seeds": list(seeds)}
    for i, k in enumerate(kinds):
        rows = res[i * len(seeds) : (i + 1) * len(seeds)]
        flat = {m: float(np.mean([r[m] for r in rows])) for m in ("max_dcm_error", "rms_dcm_error", "rms_com_error",
                                                                 "cop_centerline_dev", "real_time_factor")}
        flat["fell"] = sum(bool(r["fell"] or r["error"]) for r in rows)
        pm = push_map(phases=(0.5,), workers=workers, overrides=[f'controller.mpc.kind="{k}"'])
        out[k] = {"flat": flat, "push_map": pm["table"], "runs": len(rows) + pm["runs"]}
    return out


def ekf_comparison(scenario: str = "flat", seeds=(0, 1, 2), workers: int | None = None) -> dict:
    """EKF on vs off (raw measurements): DCM estimation error, tracking, CoP centre-line deviation."""
    jobs = [(scenario, [f"seed={s}", f"controller.ekf={'true' if on else 'false'}"], None) for on in (True, False)
            for s in seeds]
    res = run_parallel(jobs, workers)
    out = {}
    for i, on in enumerate((True, False)):
        rows = res[i * len(seeds) : (i + 1) * len(seeds)]
        out["ekf" if on else "raw"] = {
            k: float(np.mean([r[k] for r in rows])) if all(r[k] is not None for r in rows) else None
            for k in ("estimation_rmse", "max_dcm_error", "rms_dcm_error", "cop_centerline_dev", "min_cop_margin")
        } | {"fell": sum(bool(r["fell"] or r["error"]) for r in rows), "runs": len(rows)}
    return {"scenario": scenario, "seeds": list(seeds), **out}


def terrain_sweep(seeds=(1, 2, 3), workers: int | None = None) -> dict:
    """Terrain seeds with and without step adaptation (known terrain)."""
    jobs = [("terrain", [f"seed={s}", f"controller.step_adaptation={'true' if a else 'false'}"], None)
            for s in seeds for a in (True, False)]
    res = run_parallel(jobs, workers)
    rows = []
    for (sc, ov, _), r in zip(jobs, res):
        rows.append({"seed": int(ov[0].split("=")[1]), "step_adaptation": ov[1].endswith("true"), **r})
    return {"rows": rows}


def write(out: Path, name: str, data: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
