"""``wbc-dcm bench``: timing figures (microseconds, real-time factors). Printed, never asserted."""

from __future__ import annotations

import json
import time

import numpy as np


def _per_call_us(fn, n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def bench_plan(scenario: str = "flat") -> dict:
    """Full plan and 10-step replan times of a scenario's gait."""
    from .config import load_scenario
    from .dcm_planner import replan
    from .plan_export import make_plan
    from .robot import load_robot

    sc = load_scenario(scenario)
    robot = load_robot(sc.robot)
    gait, plan = make_plan(sc, robot)
    i = 5
    t = float(gait.step_t0[i] + 0.3)
    xi = plan.dcm(t)[0] + 0.01
    c = plan.com(t)[0]
    cops, dur, t0 = gait.cops[i : i + 10], gait.durations[i : i + 10], float(gait.step_t0[i])
    w, tds, split = plan.omega, gait.t_ds, gait.ds_split
    grid = t + 0.02 * np.arange(1, 31)
    rp = replan(t, xi, cops, dur, w, tds, split, t_first=t0)
    return {
        "plan_us": _per_call_us(lambda: make_plan(sc, robot), 20),
        "replan_us": _per_call_us(lambda: replan(t, xi, cops, dur, w, tds, split, t_first=t0), 2000),
        "replan_com_us": _per_call_us(lambda: replan(t, xi, cops, dur, w, tds, split, t_first=t0, com=c), 2000),
        "eval_horizon_us": _per_call_us(lambda: rp.dcm(grid), 2000),
    }


def run(args) -> int:
    results: dict = {}
    only = set(args.only or [])
    if not only or "plan" in only:
        results.update(bench_plan(args.scenario))
    if args.json:
        print(json.dumps(results))
    else:
        for k, v in results.items():
            print(f"{k:>20s}  {v:10.1f}")
    return 0
