"""``wbc-dcm`` command line: one subcommand per job, shared config loading and error handling.

Any :class:`~wbc_dcm.errors.WbcError` (bad scenario, unknown key, unknown robot, infeasible gait,
solver failure) ends the command with exit status 2 and one line on stderr, never a traceback.
Inputs and output paths are checked before any work (``plan_export.preflight``, ``outputs``); a
run's folder is written transactionally (:mod:`wbc_dcm.outputs`): a run stopped by a signal exits
128 + the signal number, its partial results in ``NAME.incomplete/``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .errors import ConfigError, WbcError
from .outputs import atomic_file, check_file_target, write_json

EXAMPLES = """\
examples:
  wbc-dcm plan --scenario flat --out plan.npz --plot plan.png
  wbc-dcm plan --scenario flat --set gait.step_length=0.15 --set gait.n_steps=10 --out plan.npz
  wbc-dcm robots
  wbc-dcm ik --scenario flat --robot talos --out ik.npz --plot ik.png
  wbc-dcm run flat                       # headless walk, summary printed, results in runs/
  wbc-dcm run push --set "push.force=[0, 2500, 0]" --out runs/push25
  wbc-dcm run push --viz --realtime      # open the printed URL to watch
  wbc-dcm run flat --record walk.html    # self-contained replay file
  wbc-dcm replay runs/flat-...           # replay a run's log.npz (--viz or --record)
  wbc-dcm bench --json
"""


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (its default also exits 2, but prints the usage)."""

    def error(self, message: str):  # noqa: D401
        self.exit(2, f"wbc-dcm: error: {message}\n")


def _subcommand(sub, name: str, func, help: str, description: str, epilog: str | None = None):
    """One subcommand with its help, description and examples (shown verbatim)."""
    p = sub.add_parser(name, help=help, description=description, epilog=epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.set_defaults(func=func)
    return p


def _add_scenario_args(p: argparse.ArgumentParser, positional: bool = False, required: bool = True) -> None:
    if positional:
        p.add_argument("scenario", help="shipped scenario name (flat, push, terrain) or path to a .toml")
    else:
        p.add_argument("--scenario", "-s", required=required, help="shipped scenario name or path to a .toml")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a dotted scenario key with a TOML value, e.g. gait.step_length=0.15 (repeatable)",
    )
    p.add_argument("--robot", help="robot name (robots/<name>/robot.toml) or path; default: the scenario's")
    p.add_argument("--seed", type=int, help="override the scenario's seed")


def _scenario(args):
    from .config import load_scenario

    overrides = list(args.overrides)
    if getattr(args, "robot", None) is not None:
        if not args.robot.strip():
            raise ConfigError("--robot: empty name")
        overrides.append(f"robot={_toml_str(args.robot)}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    return load_scenario(args.scenario, overrides)


def _toml_str(s: str) -> str:
    """``s`` as a TOML basic string (JSON's string escapes are TOML's)."""
    import json

    return json.dumps(s)


def _robot(sc):
    from .robot import load_robot

    return load_robot(sc.robot)


# ---- outputs ------------------------------------------------------------------------------------


PLOT_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg")  # what --plot writes (matplotlib's Agg, PDF, SVG)


def _plot_target(path: str | None, what: str = "--plot") -> Path | None:
    """``--plot FILE`` checked before any work: a known image type, in a writable folder."""
    if not path:
        return None
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in PLOT_FORMATS:
        raise ConfigError(f"{what}: {path!r} must end in one of .{', .'.join(PLOT_FORMATS)}")
    return check_file_target(path, what)


def _save_npz(path: Path, data: dict) -> None:
    """``data`` as an .npz at exactly ``path`` (numpy appends .npz to a name; not to an open file), whole or not at all."""
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **data)


def _save_plot(path: Path, draw, *args) -> None:
    with atomic_file(path) as tmp:
        draw(tmp, *args)


# ---- subcommands --------------------------------------------------------------------------------


def cmd_plan(args) -> int:
    from .config import check_number
    from .plan_export import DT_RANGE, export

    sc = _scenario(args)
    robot = _robot(sc)
    check_number("--dt", args.dt, *DT_RANGE)
    out = check_file_target(args.out, "--out")
    plot = _plot_target(args.plot)
    data = export(sc, robot, dt=args.dt)
    _save_npz(out, data)
    n = len(data["swings"])
    print(
        f"plan {sc.name} on {robot.name}: {n} steps, {data['t'][-1]:.2f} s, omega {float(data['omega']):.3f} 1/s, "
        f"CoM height {float(data['com_height']):.3f} m, {len(data['t'])} samples -> {out}"
    )
    if plot:
        from .plots import plot_plan

        _save_plot(plot, plot_plan, data, robot.sole_size)
        print(f"plot -> {plot}")
    return 0


def _default_run_dir(sc) -> Path:
    import re
    import time as _time

    name = re.sub(r"[^\w.-]", "_", sc.name) or "run"  # a scenario's name as one safe folder name
    return Path("runs") / f"{name}-{_time.strftime('%Y%m%d-%H%M%S')}"


SUMMARY_KEYS = ("fell", "fall_time", "steps", "distance", "max_dcm_error", "rms_dcm_error", "rms_com_error",
                "estimation_rmse", "min_cop_margin", "cop_centerline_dev", "real_time_factor")


def cmd_run(args) -> int:
    """Closed-loop run into a transactional folder (see wbc_dcm.outputs): every check first, then
    the simulation under a SignalGuard, then the files, then the rename."""
    from .outputs import RunFolder, SignalGuard
    from .plan_export import preflight

    sc = _scenario(args)
    robot = _robot(sc)
    _, duration = preflight(sc, robot, args.duration)
    tasks = None
    if args.tasks:
        from .task_stack import read_tasks

        tasks = read_tasks(args.tasks)  # checked before any work starts
    _check_viz_args(args)
    # the run's modules are imported before the guard: an import the signal interrupts may be one a
    # library wraps in ``except Exception`` (matplotlib's of its 3-D axes), which would swallow the
    # Interrupted and let the run go on (measured: a SIGTERM 1.5 s into a loaded run)
    from . import plots, sim  # noqa: F401
    folder = RunFolder(args.out or _default_run_dir(sc), force=args.force).prepare()
    with SignalGuard() as guard:
        try:
            return _run_into(folder, guard, args, sc, robot, duration, tasks)
        except BaseException as e:
            guard.defer()
            if folder.tmp is None:  # already committed or abandoned
                raise
            reason = guard.reason or (str(e).splitlines()[0] if isinstance(e, WbcError) and str(e)
                                      else f"{type(e).__name__}: {e}")
            where = folder.abandon(reason, {"scenario": sc.name, "robot": robot.name, "seed": sc.seed})
            if guard.signum is not None:
                print(f"wbc-dcm: {reason}; what the run had -> {where}/", file=sys.stderr)
                return guard.exit_status
            print(f"incomplete -> {where}/", file=sys.stderr)
            raise


def _run_into(folder, guard, args, sc, robot, duration: float, tasks) -> int:
    from .plots import plot_run
    from .sim import simulate

    on_frame, close = (None, lambda: None)
    if getattr(args, "viz", False) or getattr(args, "record", None) or getattr(args, "realtime", False):
        from .viz.commands import frame_sink

        on_frame, close = frame_sink(args, robot, sc)
    try:
        res = simulate(sc, robot, duration=duration, progress=not args.quiet, on_frame=on_frame, tasks=tasks)
    finally:
        guard.defer()  # from here a first signal is recorded, not raised: each file is written whole
        close()
    s = res.summary
    _save_npz(folder.file("log.npz"), res.log)
    if guard.signum is None:
        _save_plot(folder.file("plots.png"), plot_run, res.log, s)
    status = (f"FELL at {s['fall_time']:.2f} s: {s['fall_reason']}" if s["fell"]
              else f"STOPPED: {s['error']}" if s.get("error") else "upright")
    print(f"{sc.name} on {robot.name} (seed {sc.seed}): {status}")
    for k in SUMMARY_KEYS[2:]:
        v = s.get(k)
        print(f"  {k:20s} {v:.4f}" if isinstance(v, float) else f"  {k:20s} {v}")
    if s.get("push"):
        p = s["push"]
        print(f"  push                 {p['impulse']:.1f} N s on {p['body']} at {p['time']:.2f} s")
    if guard.signum is not None:
        at = s.get("stop_time")
        reason = (f"{guard.reason} at t={at:.3f} s" if guard.during_work and at is not None
                  else f"{guard.reason} while the results were written")
        where = folder.abandon(reason, s)
        print(f"wbc-dcm: {reason}; what the run had -> {where}/", file=sys.stderr)
        return guard.exit_status
    if s.get("error"):
        where = folder.abandon(s["error"], s)
        print(f"incomplete -> {where}/ (log.npz, summary.json, plots.png)")
        print(f"wbc-dcm: error: {s['error']}", file=sys.stderr)
        return 2
    write_json(folder.file("summary.json"), s)
    out = folder.commit()
    note = "" if out == folder.target else f"; {folder.target} holds an earlier run"
    print(f"results -> {out}/ (log.npz, summary.json, plots.png){note}")
    if guard.signum is not None:  # came after the last file: the run is whole
        print(f"wbc-dcm: {guard.reason} after the results were written", file=sys.stderr)
        return guard.exit_status
    return 0


def _check_viz_args(args) -> None:
    """The viewer's options (host, port, --record file) checked before any work."""
    if getattr(args, "viz", False) or getattr(args, "record", None) or getattr(args, "realtime", False):
        from .viz.commands import check_args

        check_args(args)


def cmd_ik(args) -> int:
    from .kinematic_walk import run_ik
    from .plan_export import preflight

    sc = _scenario(args)
    robot = _robot(sc)
    preflight(sc, robot)
    out = check_file_target(args.out, "--out")
    plot = _plot_target(args.plot)
    tasks = None
    if args.tasks:
        from .task_stack import read_tasks

        read_tasks(args.tasks)  # checked before any work starts
        tasks = args.tasks
    res = run_ik(sc, robot, tasks=tasks)
    _save_npz(out, res)
    ce, le, re = (float(np.max(res[k])) for k in ("com_error", "left_foot_error", "right_foot_error"))
    print(f"ik {sc.name} on {robot.name}: {len(res['t'])} ticks, max CoM error {1e3 * ce:.3f} mm, "
          f"max foot error {1e3 * max(le, re):.3f} mm -> {out}")
    ss = res["single_support"]
    for name in res.get("task_names", ()):
        rot = f", {1e3 * res[f'task_error_{name}_rot'][ss].max():.3f} mrad" if f"task_error_{name}_rot" in res else ""
        print(f"  task {name}: max error over single support {1e3 * res[f'task_error_{name}'][ss].max():.3f} mm{rot}")
    if plot:
        from .plots import plot_ik

        _save_plot(plot, plot_ik, res)
        print(f"plot -> {plot}")
    return 0


def cmd_robots(args) -> int:
    from .robot import robots_report

    print(robots_report([args.robot] if args.robot is not None else None))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="wbc-dcm",
        description="Robust humanoid walking based on the divergent component of motion (DCM).",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = _subcommand(
        sub, "plan", cmd_plan,
        help="plan footsteps and the DCM/CoP/CoM reference of a scenario (no robot motion)",
        description="Plan the footsteps and the DCM reference (paper eqs. 8-14) of a scenario; write an .npz.",
        epilog="example:\n  wbc-dcm plan --scenario flat --out plan.npz --plot plan.png",
    )
    _add_scenario_args(p)
    p.add_argument("--out", "-o", default="plan.npz", help="output .npz (default plan.npz)")
    p.add_argument("--plot", help="also draw the plan into this image (png)")
    p.add_argument("--dt", type=float, default=0.005, help="sampling period of the export, s (default 0.005)")

    p = _subcommand(sub, "robots", cmd_robots, help="list and validate the shipped robots (or one robot.toml)",
                    description="List the robots (DoF, mass, leg segments, CoM height) and validate each robot.toml; "
                    "with --robot, only that one.",
                    epilog="examples:\n  wbc-dcm robots\n  wbc-dcm robots --robot path/to/robot.toml")
    p.add_argument("--robot", help="validate and list only this robot (name, folder or robot.toml)")

    p = _subcommand(
        sub, "run", cmd_run,
        help="run a scenario in closed loop (MuJoCo), headless by default; print a summary",
        description="Closed-loop walk: noisy sensors -> EKF -> DCM-MPC -> task stack -> MuJoCo. Writes log.npz, "
        "summary.json and plots.png into --out (default: a new folder under runs/).",
        epilog="examples:\n  wbc-dcm run flat\n  wbc-dcm run push --set \"push.force=[0, 2500, 0]\" --out runs/push25\n"
        "  wbc-dcm run flat --set controller.ekf=false --duration 8",
    )
    _add_scenario_args(p, positional=True)
    p.add_argument("--duration", type=float, help="simulated seconds (default: the whole scenario)")
    p.add_argument("--out", "-o", help="output folder (default runs/<scenario>-<time>); if it holds a run "
                   "already, the results go to OUT-1, OUT-2 ... (printed)")
    p.add_argument("--force", action="store_true", help="replace the run in --out (once this one is complete)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.add_argument("--tasks", help="extra tasks the task stack carries while walking: a shipped task file name "
                   "(e.g. walking_hands) or a path to a .toml of [tasks.NAME] tables")
    try:
        from .viz.commands import add_run_viz_args

        add_run_viz_args(p)
    except ImportError:
        pass

    p = _subcommand(
        sub, "ik", cmd_ik,
        help="kinematic walk (task stack only, no physics): joint trajectories and tracking errors",
        description="Kinematic walking from the planner's CoM reference and swing-foot trajectories, no physics.",
        epilog="example:\n  wbc-dcm ik --scenario flat --robot talos --out ik.npz --plot ik.png",
    )
    _add_scenario_args(p)
    p.add_argument("--out", "-o", default="ik.npz", help="output .npz (default ik.npz)")
    p.add_argument("--plot", help="also plot the tracking into this image (png)")
    p.add_argument("--tasks", help="extra tasks on the walking stack: a tasks file (path) or a shipped name "
                   "(tasks/NAME.toml, e.g. walking_hands on --robot talos_arms)")

    for register in _EXTRA:
        register(sub)
    return parser


def cmd_bench(args) -> int:
    from . import bench
    from .config import check_number

    _scenario(args)  # bad input named before any timing
    if not 1 <= args.repeat <= MAX_BENCH_REPEAT:
        raise ConfigError(f"--repeat: must be in 1..{MAX_BENCH_REPEAT}, got {args.repeat}")
    check_number("--duration", args.duration, 0.0, BENCH_MAX_DURATION, lo_open=True)
    return bench.run(args)


MAX_BENCH_REPEAT = 20  # fastest of N: 3 already tames the shared machine's 2x spread
BENCH_MAX_DURATION = 60.0  # s of simulated loop per repeat: 10x the default 6 s


def _register_bench(sub) -> None:
    p = _subcommand(
        sub, "bench", cmd_bench,
        help="print timing figures (us per call, real-time factors)",
        description="Timing figures of the planner and the closed loop. Printed, never asserted.",
        epilog="examples:\n  wbc-dcm bench\n  wbc-dcm bench --only plan --json",
    )
    _add_scenario_args(p, required=False)
    p.set_defaults(scenario="flat")
    p.add_argument("--only", action="append", choices=["plan", "stack", "mpc", "loop", "reference"],
                   help="restrict to a part (repeatable); mpc: the MPC with binding constraints (mpc_bound_us)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds of the loop benchmark (default 6)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs of the loop and the reference; the fastest is reported (default 3: a shared machine's spread)")


def cmd_study(args) -> int:
    from . import studies
    from .sweep import check_workers, parse_seeds

    check_workers(args.workers)
    if args.name != "push-map" and args.robot is not None:
        raise ConfigError(f"study {args.name}: --robot applies to push-map only (this study fixes its runs)")
    if args.name != "ekf" and args.scenario is not None:
        raise ConfigError(f"study {args.name}: --scenario applies to ekf only (this study fixes its scenarios)")
    if args.robot is not None:
        from .robot import load_robot

        load_robot(args.robot)  # a bad robot named before the many runs start
    if args.overrides:
        from .config import load_scenario

        load_scenario("push", list(args.overrides))  # likewise each override
    out = Path(args.out)
    rows = out / f"{args.name}.parquet"
    kw = dict(workers=args.workers, scheduler=args.scheduler, out=rows, progress=not args.quiet,
              overrides=list(getattr(args, "overrides", None) or []))
    if args.seeds:
        kw["seeds"] = parse_seeds(args.seeds)
    if args.scenario is not None:
        from .config import find_scenario

        find_scenario(args.scenario)  # a bad name before the runs start
        kw["scenario"] = args.scenario
    if args.name == "push-map":
        data = studies.push_map(args.robot or "biped12", **kw)
    else:
        data = {"mpc": studies.mpc_comparison, "ekf": studies.ekf_comparison, "terrain": studies.terrain_sweep}[args.name](**kw)
    print(studies.report(args.name, data))
    path = studies.write(out, args.name, data)
    print(f"-> {path} (rows: {rows})")
    if data.get("reused_rows"):
        print(f"note: {data['reused_rows']} runs were not run again: their rows were already in {rows} "
              "(give another --out after changing the code)", file=sys.stderr)
    if data.get("reused_other_builds"):
        from .sweep import other_builds_text

        print(f"warning: of the reused rows {other_builds_text(data['reused_other_builds'])}: their figures are "
              "not this code's", file=sys.stderr)
    return 0


def _register_study(sub) -> None:
    from .sweep import add_cluster_options

    p = _subcommand(
        sub, "study", cmd_study,
        help="parameter studies over seeds: push-recovery map, EKF on/off, DCM- vs ZMP-MPC, terrain seeds (on a Dask cluster)",
        description="Run a study of many closed-loop simulations over seeds on the sweep engine (a LocalCluster of\n"
        "--workers processes, or --scheduler ADDRESS); print its table, save it as OUT/NAME.json beside its rows\n"
        "(OUT/NAME.parquet). Rerun with the same --out to finish an interrupted study.",
        epilog="examples:\n  wbc-dcm study push-map\n  wbc-dcm study push-map --seeds 0-4 --workers 2\n  wbc-dcm study ekf\n"
        "  wbc-dcm study ekf --scenario terrain --seeds 1-4\n  wbc-dcm study mpc\n  wbc-dcm study terrain --seeds 1-16",
    )
    p.add_argument("name", choices=["push-map", "ekf", "mpc", "terrain"])
    p.add_argument("--robot", help="robot (push-map only; default biped12)")
    p.add_argument("--scenario", help="scenario of the ekf study (default flat; e.g. terrain, with --seeds 1-4)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a dotted scenario key in every run (repeatable)")
    p.add_argument("--seeds", metavar="A-B", help="seeds: A-B inclusive, N, or a comma list (default 0-2; terrain 1-3)")
    p.add_argument("--out", default="runs/studies", help="folder for NAME.json and the rows NAME.parquet (default runs/studies)")
    add_cluster_options(p)
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def _register_replay(sub) -> None:
    from .viz.commands import register_replay

    register_replay(sub)


def _register_sweep(sub) -> None:
    from .sweep import register

    register(sub, _subcommand)


def _register_reproduce(sub) -> None:
    from .report import register

    register(sub, _subcommand)


_EXTRA: list = [_register_bench, _register_replay, _register_study, _register_sweep, _register_reproduce]  # subcommands defined next to their code


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except WbcError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"wbc-dcm: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("wbc-dcm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`: stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
