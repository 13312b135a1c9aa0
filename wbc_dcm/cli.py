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
  wbc-dcm bench --json
"""


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (its default also exits 2, but prints the usage)."""

    def error(self, message: str):  # noqa: D401
        self.exit(2, f"wbc-dcm: error: {message}\n")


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

    p = sub.add_parser(
        "plan",
        help="plan footsteps and the DCM/CoP/CoM reference of a scenario (no robot motion)",
        description="Plan the footsteps and the DCM reference (paper eqs. 8-14) of a scenario; write an .npz.",
        epilog="example:\n  wbc-dcm plan --scenario flat --out plan.npz --plot plan.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_scenario_args(p)
    p.add_argument("--out", "-o", default="plan.npz", help="output .npz (default plan.npz)")
    p.add_argument("--plot", help="also draw the plan into this image (png)")
    p.add_argument("--dt", type=float, default=0.005, help="sampling period of the export, s (default 0.005)")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser(
        "robots",
        help="list and validate the shipped robots",
        description="List the robots (DoF, mass, leg segments, CoM height) and validate each robot.toml.",
    )
    p.set_defaults(func=cmd_robots)

    for register in _EXTRA:
        register(sub)
    return parser


def _register_bench(sub) -> None:
    from . import bench

    p = sub.add_parser(
        "bench",
        help="print timing figures (us per call, real-time factors)",
        description="Timing figures of the planner and (when available) the closed loop. Printed, never asserted.",
        epilog="examples:\n  wbc-dcm bench\n  wbc-dcm bench --only plan --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scenario", default="flat", help="scenario to time (default flat)")
    p.add_argument("--only", action="append", choices=["plan", "loop"], help="restrict to a part (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=bench.run)


_EXTRA: list = [_register_bench]  # subcommands defined next to their code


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


if __name__ == "__main__":
    sys.exit(main())
