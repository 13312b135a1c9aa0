"""``wbc-dcm`` command line: one subcommand per job, shared config loading and error handling.

Any :class:`~wbc_dcm.errors.WbcError` (bad scenario, unknown key, unknown robot, infeasible gait,
solver failure) ends the command with exit status 2 and one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .errors import ConfigError, WbcError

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


def _add_scenario_args(p: argparse.ArgumentParser, positional: bool = False) -> None:
    if positional:
        p.add_argument("scenario", help="shipped scenario name (flat, push, terrain) or path to a .toml")
    else:
        p.add_argument("--scenario", "-s", required=True, help="shipped scenario name or path to a .toml")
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
    if getattr(args, "robot", None):
        overrides.append(f"robot={_toml_str(args.robot)}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    return load_scenario(args.scenario, overrides)


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _robot(sc):
    from .robot import load_robot

    return load_robot(sc.robot)


# ---- subcommands --------------------------------------------------------------------------------


def cmd_plan(args) -> int:
    from .plan_export import export

    if not (args.dt > 0):
        raise ConfigError(f"--dt: must be > 0, got {args.dt}")
    sc = _scenario(args)
    robot = _robot(sc)
    data = export(sc, robot, dt=args.dt)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **data)
    n = len(data["swings"])
    print(
        f"plan {sc.name} on {robot.name}: {n} steps, {data['t'][-1]:.2f} s, omega {float(data['omega']):.3f} 1/s, "
        f"CoM height {float(data['com_height']):.3f} m, {len(data['t'])} samples -> {out}"
    )
    if args.plot:
        from .plots import plot_plan

        plot_plan(args.plot, data, robot.sole_size)
        print(f"plot -> {args.plot}")
    return 0


def _run_dir(args, sc) -> Path:
    if args.out:
        return Path(args.out)
    import time as _time

    base = Path("runs") / f"{sc.name}-{_time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        out, i = Path(f"{base}-{i}"), i + 1
    return out


SUMMARY_KEYS = ("fell", "fall_time", "steps", "distance", "max_dcm_error", "rms_dcm_error", "rms_com_error",
                "estimation_rmse", "min_cop_margin", "cop_centerline_dev", "real_time_factor")


def cmd_run(args) -> int:
    import json

    from .plots import plot_run
    from .sim import simulate

    sc = _scenario(args)
    robot = _robot(sc)
    if args.duration is not None and not (args.duration > 0):
        raise ConfigError(f"--duration: must be > 0, got {args.duration}")
    from .config import validate

    validate(sc, sole_size=robot.sole_size)
    out = _run_dir(args, sc)
    on_frame, close = (None, lambda: None)
    if getattr(args, "viz", False) or getattr(args, "record", None) or getattr(args, "realtime", False):
        from .viz.commands import frame_sink

        on_frame, close = frame_sink(args, robot, sc)
    try:
        res = simulate(sc, robot, duration=args.duration, progress=not args.quiet, on_frame=on_frame)
    finally:
        close()
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "log.npz", **res.log)
    (out / "summary.json").write_text(json.dumps(res.summary, indent=2) + "\n")
    plot_run(out / "plots.png", res.log, res.summary)
    s = res.summary
    status = (f"FELL at {s['fall_time']:.2f} s: {s['fall_reason']}" if s["fell"]
              else f"STOPPED: {s['error']}" if s.get("error") else "upright")
    print(f"{sc.name} on {robot.name} (seed {sc.seed}): {status}")
    for k in SUMMARY_KEYS[2:]:
        v = s.get(k)
        print(f"  {k:20s} {v:.4f}" if isinstance(v, float) else f"  {k:20s} {v}")
    if s.get("push"):
        p = s["push"]
        print(f"  push                 {p['impulse']:.1f} N s on {p['body']} at {p['time']:.2f} s")
    print(f"results -> {out}/ (log.npz, summary.json, plots.png)")
    if s.get("error"):
        print(f"wbc-dcm: error: {s['error']}", file=sys.stderr)
        return 2
    return 0


def cmd_ik(args) -> int:
    from .kinematic_walk import run_ik

    sc = _scenario(args)
    robot = _robot(sc)
    from .config import validate

    validate(sc, sole_size=robot.sole_size)
    res = run_ik(sc, robot)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **res)
    ce, le, re = (float(np.max(res[k])) for k in ("com_error", "left_foot_error", "right_foot_error"))
    print(f"ik {sc.name} on {robot.name}: {len(res['t'])} ticks, max CoM error {1e3 * ce:.3f} mm, "
          f"max foot error {1e3 * max(le, re):.3f} mm -> {out}")
    if args.plot:
        from .plots import plot_ik

        plot_ik(args.plot, res)
        print(f"plot -> {args.plot}")
    return 0


def cmd_robots(args) -> int:
    from .robot import robots_report

    print(robots_report())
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

    _subcommand(sub, "robots", cmd_robots, help="list and validate the shipped robots",
                description="List the robots (DoF, mass, leg segments, CoM height) and validate each robot.toml.")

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
    p.add_argument("--out", "-o", help="output folder (default runs/<scenario>-<time>)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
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

    for register in _EXTRA:
        register(sub)
    return parser


def _register_bench(sub) -> None:
    from . import bench

    p = _subcommand(
        sub, "bench", bench.run,
        help="print timing figures (us per call, real-time factors)",
        description="Timing figures of the planner and the closed loop. Printed, never asserted.",
        epilog="examples:\n  wbc-dcm bench\n  wbc-dcm bench --only plan --json",
    )
    p.add_argument("--scenario", default="flat", help="scenario to time (default flat)")
    p.add_argument("--only", action="append", choices=["plan", "stack", "loop", "reference"], help="restrict to a part (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds of the loop benchmark (default 6)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs of the loop and the reference; the fastest is reported (default 3: a shared machine's spread)")


def cmd_study(args) -> int:
    from . import studies
    from .sweep import parse_seeds

    out = Path(args.out)
    rows = out / f"{args.name}.parquet"
    kw = dict(workers=args.workers, scheduler=args.scheduler, out=rows, progress=not args.quiet,
              overrides=list(getattr(args, "overrides", None) or []))
    if args.seeds:
        kw["seeds"] = parse_seeds(args.seeds)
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
    return 0


def _register_study(sub) -> None:
    p = _subcommand(
        sub, "study", cmd_study,
        help="parameter studies over seeds: push-recovery map, EKF on/off, DCM- vs ZMP-MPC, terrain seeds (on a Dask cluster)",
        description="Run a study of many closed-loop simulations over seeds on the sweep engine (a LocalCluster of\n"
        "--workers processes, or --scheduler ADDRESS); print its table, save it as OUT/NAME.json beside its rows\n"
        "(OUT/NAME.parquet). Rerun with the same --out to finish an interrupted study.",
        epilog="examples:\n  wbc-dcm study push-map\n  wbc-dcm study push-map --seeds 0-4 --workers 2\n  wbc-dcm study ekf\n"
        "  wbc-dcm study mpc\n  wbc-dcm study terrain --seeds 1-16",
    )
    p.add_argument("name", choices=["push-map", "ekf", "mpc", "terrain"])
    p.add_argument("--robot", help="robot (push-map only; default biped12)")
    p.add_argument("--seeds", metavar="A-B", help="seeds: A-B inclusive, N, or a comma list (default 0-2; terrain 1-3)")
    p.add_argument("--out", default="runs/studies", help="folder for NAME.json and the rows NAME.parquet (default runs/studies)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, help="processes of the local cluster (default: one per core)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def _register_replay(sub) -> None:
    from .viz.commands import register_replay

    register_replay(sub)


def _register_sweep(sub) -> None:
    from .sweep import register

    register(sub)


_EXTRA: list = [_register_bench, _register_replay, _register_study, _register_sweep]  # subcommands defined next to their code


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
