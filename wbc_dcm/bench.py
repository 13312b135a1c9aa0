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


def bench_plan(scenario: str = "flat", overrides=()) -> dict:
    """Full plan and 10-step replan times of a scenario's gait."""
    from .config import load_scenario
    from .dcm_planner import replan
    from .plan_export import make_plan
    from .robot import load_robot

    sc = load_scenario(scenario, list(overrides))
    robot = load_robot(sc.robot)
    gait, plan = make_plan(sc, robot)
    i = min(5, len(gait.cops) - 2)  # a step in the middle of the walk (the last one before the final stance)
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


def bench_stack() -> dict:
    """Task-stack solve (us) per robot on a moving CoM/foot target, and ``wbc-dcm ik``'s real-time factor."""
    import numpy as np

    from .config import load_scenario
    from .kinematic_walk import run_ik
    from .robot import build_placo, list_robots, load_robot
    from .task_stack import TaskStack

    out = {}
    for name in list_robots():
        spec = load_robot(name)
        robot = build_placo(spec)
        stack = TaskStack.from_toml("walking", robot, name=name)
        c0 = robot.com_world().copy()
        T0 = robot.get_T_world_frame("left_foot").copy()
        k = [0]

        def tick():
            k[0] += 1
            a = 0.02 * np.sin(0.01 * k[0])
            T = T0.copy()
            T[2, 3] += abs(a)
            stack.set_targets(com=c0 + [a, a, 0.0], left_foot=T)
            stack.solve(k[0])

        out[f"wbc_{name}_us"] = _per_call_us(tick, 500)
        sc = load_scenario("flat", [f'robot="{name}"'])
        t0 = time.perf_counter()
        res = run_ik(sc, spec)
        out[f"ik_{name}_rtf"] = float(res["t"][-1]) / (time.perf_counter() - t0)
    return out


class _Timer:
    """Wraps a bound method and accumulates its wall time."""

    def __init__(self, obj, name: str):
        self.fn = getattr(obj, name)
        self.total = 0.0
        self.calls = 0
        setattr(obj, name, self)

    def __call__(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.total += time.perf_counter() - t0
            self.calls += 1

    @property
    def us(self) -> float:
        return self.total / max(self.calls, 1) * 1e6


def bench_loop(scenario: str = "flat", duration: float = 6.0, overrides=()) -> dict:
    """Closed-loop timing: per-call us of the controller's parts (sensing, EKF, balance and its MPC,
    CoP realisation, task stack, step adaptation) and of the plant (physics step, measure, sample); real-time factors."""
    from .config import load_scenario
    from .robot import load_robot
    from . import sim as sim_mod
    from .controller import WalkingController
    from .plant import MujocoPlant

    sc = load_scenario(scenario, [*overrides, f"duration={duration}"])
    spec = load_robot(sc.robot)
    timers: dict = {}
    made: dict = {}
    orig_ctrl_init, orig_plant_init = WalkingController.__init__, MujocoPlant.__init__

    def ctrl_init(self, *a, **k):
        orig_ctrl_init(self, *a, **k)
        made["controller"] = self
        parts = self.parts()
        timers["controller"] = _Timer(self, "step")
        timers["sensors"] = _Timer(parts["sensing"], "process")
        timers["ekf"] = _Timer(parts["estimator"], "step")
        timers["balance"] = _Timer(parts["balance"], "command")
        timers["mpc"] = _Timer(parts["mpc"], "solve")
        timers["cop_loop"] = _Timer(parts["realisation"], "realise")
        timers["wbc"] = _Timer(parts["stack"], "solve")
        if parts["adaptation"] is not None:
            timers["step_adapt"] = _Timer(parts["adaptation"].qp, "solve")

    def plant_init(self, *a, **k):
        orig_plant_init(self, *a, **k)
        made["plant"] = self
        timers["physics_call"] = _Timer(self, "step")
        timers["measure"] = _Timer(self, "measure")
        timers["sample"] = _Timer(self, "sample")  # the runner's per-tick state row (the truth is built after the run)

    WalkingController.__init__, MujocoPlant.__init__ = ctrl_init, plant_init
    try:
        res = sim_mod.simulate(sc, spec)
    finally:
        WalkingController.__init__, MujocoPlant.__init__ = orig_ctrl_init, orig_plant_init
    sim_t = res.summary["sim_time"]
    n_sub = round(sc.controller.tick / sc.sim.dt)
    # bare physics: the same model holding its standing posture for the same simulated time
    import mujoco

    ctrl = made["controller"]
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(0), dt=sc.sim.dt)
    plant.start(ctrl.initial_q(), ctrl.robot.model, 0.0)
    target = plant.data.ctrl.copy()
    steps = int(round(sim_t / sc.sim.dt))
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(plant.model, plant.data)
        plant.data.ctrl[:] = target
    bare = time.perf_counter() - t0
    adapt = timers.get("step_adapt")
    policy = ctrl.parts()["adaptation"]
    if policy is not None and (adapt is None or adapt.calls == 0):
        # no adaptation fired on this walk: time the QP on a pushed state of the same gait instead
        gait = ctrl.gait
        sw = gait.swings[3]
        u, p = gait.positions[sw.dst, :2], gait.positions[sw.stance, :2]
        adapt = _Timer(policy.qp, "solve")
        for _ in range(200):
            adapt(0.3, p + np.array([0.05, 0.12 * sw.side.sign]), p, 0.0, sw.side.value, u, 0.4, np.array([0.0, 0.02]))
    return {
        "ekf_us": timers["ekf"].us,
        "mpc_us": timers["mpc"].us,
        "balance_us": timers["balance"].us,  # the MPC, its reference and polygons
        "cop_loop_us": timers["cop_loop"].us,  # the CoP realisation (controller.cop_mode): CoP loop, load control, CoM target
        "wbc_us": timers["wbc"].us,
        "sensors_us": timers["sensors"].us,
        "physics_us": timers["physics_call"].us / n_sub,
        "controller_us": timers["controller"].us,  # a whole WalkingController.step (the above included)
        "measure_us": timers["measure"].us,
        "sample_us": timers["sample"].us,
        "tick_us": res.summary["wall_time"] / max(timers["controller"].calls, 1) * 1e6,  # control period, all in
        "step_adapt_us": adapt.us if adapt is not None and adapt.calls else None,
        "loop_rtf": res.summary["real_time_factor"],
        "physics_rtf": sim_t / bare,
        "loop_over_physics": res.summary["wall_time"] / bare,
        "sim_time": sim_t,
    }


def bench_reference(scenario: str = "flat", repeat: int = 1, overrides=()) -> dict:
    """PlaCo's own pattern generator, open loop in the same plant (:mod:`wbc_dcm.placo_walk`): as its
    example runs it (replanned every 0.1 s) and planned once (task stack and physics only); the
    fastest of ``repeat`` runs of each."""
    from .config import load_scenario
    from .placo_walk import walk
    from .robot import load_robot

    sc = load_scenario(scenario, list(overrides))
    spec = load_robot(sc.robot)
    replanned = _fastest(lambda: walk(sc, spec, replan_dt=0.1), repeat, "real_time_factor")
    once = _fastest(lambda: walk(sc, spec, replan_dt=0.0), repeat, "real_time_factor")
    return {
        # how it walks (open loop, so the same on any machine): touchdowns, m, m
        "reference_steps": replanned["steps"],
        "reference_distance": replanned["distance"],
        "reference_max_dcm_error": replanned["max_dcm_error"],
        "reference_rtf": replanned["real_time_factor"],
        "reference_replan_us": replanned["replan_us"],
        "reference_once_rtf": once["real_time_factor"],
    }


def _fastest(fn, repeat: int, key: str) -> dict:
    """The result of ``repeat`` calls of ``fn`` with the largest ``key``: on a shared machine the
    fastest run is the one least slowed by others (run-to-run spread seen here: 2x)."""
    return max((fn() for _ in range(max(1, repeat))), key=lambda r: r[key])


def bench_mpc(repeat: int = 200) -> dict:
    """The DCM-MPC timed with its constraints binding (see :mod:`wbc_dcm.mpc_timing`) at 30, 60 and
    120 stages, and one physics step for scale: ``mpc_bound_us`` is the 30-stage figure."""
    from .mpc_timing import time_bound_solve

    out = {}
    for n in (30, 60, 120):
        r = time_bound_solve(horizon=n, repeat=repeat)
        suffix = "" if n == 30 else f"_{n}"
        for k, v in r.items():
            out[k + suffix] = v
    return out


def run(args) -> int:
    """``wbc-dcm bench``: the parts asked for (``--only``), on the scenario with ``--set``,
    ``--robot`` and ``--seed`` applied."""
    results: dict = {}
    only = set(args.only or [])
    repeat = args.repeat
    overrides = list(args.overrides or [])
    if args.robot:
        overrides.append(f'robot="{args.robot}"')
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if not only or "plan" in only:
        results.update(bench_plan(args.scenario, overrides))
    if not only or "stack" in only:
        results.update(bench_stack())
    if not only or "mpc" in only:
        results.update(bench_mpc())
    if not only or "loop" in only:
        results.update(_fastest(lambda: bench_loop(args.scenario, args.duration, overrides), repeat, "loop_rtf"))
        if "mpc_bound_us" in results:
            results["mpc_bound_over_physics"] = results["mpc_bound_us"] / results["physics_us"]
    if not only or "reference" in only:
        results.update(bench_reference(args.scenario, repeat, overrides))
        if "loop_rtf" in results:  # > 1: the closed loop runs faster than PlaCo's own walking loop
            results["loop_vs_reference"] = results["loop_rtf"] / results["reference_rtf"]
    if args.json:
        print(json.dumps(results))
    else:
        for k, v in results.items():
            print(f"{k:>24s}  {v:10.2f}" if isinstance(v, float) else f"{k:>24s}  {v}")
    return 0
