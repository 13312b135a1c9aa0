"""CLI hooks of the viewer, called from :mod:`wbc_dcm.cli` (which owns the parser and the run loop).

- :func:`add_run_viz_args` adds ``--viz --realtime --paused --port --host --allow-remote --record``
  to ``wbc-dcm run``; :func:`check_args` checks them before any work (a ``--host`` other than
  loopback needs ``--allow-remote``; ``--record`` must be a writable ``.html`` file; ``--paused``
  needs the page's controls: ``--viz`` on loopback).
- :func:`frame_sink` turns those options into ``(on_frame, close)`` for :func:`wbc_dcm.sim.simulate`:
  ``--viz`` starts a :class:`~wbc_dcm.viz.viewer.Viewer` (server on ``--host``, default 127.0.0.1)
  and prints ``viewer: http://HOST:PORT/static/`` (the address it listens on) on one stdout line,
  and, for a host other than loopback, a warning on stderr naming the interfaces it listens on; ``--realtime`` sleeps
  in ``on_frame`` so simulated time tracks wall time; on loopback the page has live controls (pause,
  resume, speed, push: :mod:`wbc_dcm.viz.live`), ``--paused`` holds the run at its first frame until
  the page's Resume; ``--record FILE.html`` records the frames and
  ``close()`` writes the self-contained replay (whole or not at all). ``close()`` stops the server and
  its process; it is idempotent and also runs at exit, on SIGTERM (turned into ``SystemExit(143)``
  while a server runs, unless the caller handles SIGTERM itself, as ``wbc-dcm run`` does)
  and after Ctrl-C (KeyboardInterrupt unwinds to the caller, which should call ``close()`` in a
  ``finally``).
- :func:`register_replay` adds ``wbc-dcm replay RUN_DIR [--viz | --record walk.html]``, built from
  ``RUN_DIR/log.npz`` alone.
"""

from __future__ import annotations

import argparse
import atexit
import math
import shlex
import signal
import sys
import time
from pathlib import Path

from .live import PAUSE_POLL, LiveControls, Pacer, describe, replay_override


def add_run_viz_args(parser) -> None:
    """``--viz``, ``--realtime``, ``--paused``, ``--port P``, ``--host H``, ``--allow-remote``,
    ``--record FILE.html`` (for ``wbc-dcm run``)."""
    g = parser.add_argument_group("viewer (Meshcat)")
    g.add_argument("--viz", action="store_true",
                   help="stream the run to a Meshcat page; prints its URL (server on --host, 127.0.0.1 by default)")
    g.add_argument("--realtime", action="store_true", help="pace the simulation to wall-clock time (with --viz)")
    g.add_argument("--paused", action=_VizToo, nargs=0, default=False,
                   help="--viz, waiting at the first frame until Resume is pressed on the page (loopback only)")
    g.add_argument("--port", type=int, default=None,
                   help="web port of the viewer (default: first free from 7000; a given port in use is an error)")
    _add_host_args(g)
    g.add_argument("--record", metavar="FILE.html", help="also write a self-contained HTML replay of the run")


class _VizToo(argparse.Action):
    """A flag that also sets ``--viz`` (``--paused`` is about the page)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, True)
        namespace.viz = True


def _add_host_args(g) -> None:
    g.add_argument("--host", default="127.0.0.1",
                   help="IP address the viewer listens on (default 127.0.0.1; '' and localhost mean 127.0.0.1; "
                        "any other than loopback needs --allow-remote)")
    g.add_argument("--allow-remote", action="store_true",
                   help="allow a --host other than loopback (e.g. 0.0.0.0: every interface), which lets anyone "
                        "who can reach this machine watch")


def check_args(args) -> str:
    """Check the viewer options before any work; returns the address to listen on. ConfigError
    (one line) for a bad port, a ``--record`` that is not a writable .html file, a host that is
    not an IP address, or one other than loopback without ``--allow-remote``."""
    from wbc_dcm.errors import ConfigError
    from wbc_dcm.outputs import check_file_target

    from .server import bind_address, is_loopback

    port = getattr(args, "port", None)
    if port is not None and not (0 < port < 65536):
        raise ConfigError(f"--port: must be in 1..65535, got {port}")
    rec = getattr(args, "record", None)
    if rec is not None:
        if not str(rec).lower().endswith((".html", ".htm")):
            raise ConfigError(f"--record: expected a .html file name, got {rec!r}")
        check_file_target(rec, "--record")
    address = bind_address(getattr(args, "host", None))
    viz = getattr(args, "viz", False)
    if viz and not is_loopback(address) and not getattr(args, "allow_remote", False):
        raise ConfigError(f"--host {address}: not a loopback address, so the viewer would be open to the network; "
                          "add --allow-remote if that is meant")
    if getattr(args, "paused", False) and not (viz and is_loopback(address)):
        raise ConfigError("--paused: needs the page's Resume button, which only --viz on a loopback --host has")
    return address


def _warn_if_remote(address: str, url: str) -> None:
    from .server import is_loopback, listening_on

    if not is_loopback(address):
        print(f"wbc-dcm: warning: the viewer at {url} listens on {listening_on(address)}: anyone who can reach "
              "it can watch", file=sys.stderr, flush=True)


def _save_html(viewer, path) -> str:
    """The viewer's HTML replay at ``path``, whole or not at all."""
    from wbc_dcm.outputs import atomic_file

    with atomic_file(path) as tmp:
        viewer.save_html(tmp)
    return str(path)


class _SignalGuard:
    """SIGTERM -> SystemExit(143) while a server runs (so ``finally`` blocks and atexit close it)."""

    def __init__(self):
        self.old = None
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return  # the caller handles SIGTERM itself (wbc-dcm run: a SignalGuard that stops the loop)
        try:
            self.old = signal.signal(signal.SIGTERM, self._handler)
        except ValueError:  # not the main thread
            self.old = None

    @staticmethod
    def _handler(signum, frame):
        raise SystemExit(128 + signum)

    def restore(self) -> None:
        if self.old is not None:
            try:
                signal.signal(signal.SIGTERM, self.old)
            except ValueError:
                pass
            self.old = None


def _terrain(scenario):
    try:
        from wbc_dcm.terrain import make_terrain

        return make_terrain(scenario.terrain, scenario.seed)
    except Exception:  # noqa: BLE001  (the view degrades to a floor; the run reports real errors)
        return None


def frame_sink(args, spec, scenario, out=None):
    """``(on_frame or None, close)`` for ``wbc-dcm run`` from the ``--viz/--realtime/--record`` options.

    ``on_frame(frame: dict)`` draws/records one frame (see :mod:`wbc_dcm.viz.viewer`); with
    ``--realtime`` it sleeps so that ``frame["t"]`` tracks wall time since the first frame.
    With ``--viz`` on loopback the page has live controls (:mod:`wbc_dcm.viz.live`): ``on_frame``
    applies them (the speed starts at 1x with ``--realtime``, else as fast as it runs; it waits
    while paused) and returns the pushes the page asked for, which :func:`wbc_dcm.sim.simulate`
    adds to the plant (each printed as it comes). ``close()`` writes the HTML (``--record``),
    prints the ``--set`` that replays a run the page pushed, stops the server; returns the HTML
    path or None. Without ``--viz`` and ``--record`` returns ``(None, close)`` and starts nothing.
    """
    address = check_args(args)
    viz, record = bool(getattr(args, "viz", False)), getattr(args, "record", None)
    realtime = bool(getattr(args, "realtime", False))
    out = out if out is not None else sys.stdout
    if not viz and not record:
        if realtime:
            return _pacer(), lambda: None
        return None, lambda: None
    from .viewer import Viewer

    guard = _SignalGuard() if viz else None
    try:
        viewer = Viewer(spec, host=address, port=getattr(args, "port", None), open_server=viz,
                        terrain=_terrain(scenario), record=bool(record), controls=viz)
    except BaseException:
        if guard:
            guard.restore()
        raise
    if viz:
        print(f"viewer: {viewer.url}", file=out, flush=True)
        _warn_if_remote(address, viewer.url)
    live = None
    if viewer.controls:
        live = LiveControls(speed=1.0 if realtime else math.inf)
        live.paused = bool(getattr(args, "paused", False))
    pace = _pacer() if realtime and live is None else None
    state = {"closed": False}

    def on_frame(frame: dict) -> list:
        if live is None:
            viewer.update(frame)
            if pace is not None:
                pace(frame)
            return []
        t = float(frame["t"])
        controls = viewer.exchange(live.status(t))  # the status goes with this frame's batch
        viewer.update(frame)
        pushes = _applied(live, controls, t, out)
        while live.paused:  # the simulation waits here: pausing is pacing, it never knows
            time.sleep(PAUSE_POLL)
            pushes += _applied(live, viewer.exchange(live.status(t), wait=True), t, out)
        live.pacer.pace(t)
        return pushes

    def close():
        if state["closed"]:
            return None
        state["closed"] = True
        path = None
        try:
            if record:
                path = _save_html(viewer, record)
                print(f"replay -> {path}", file=out, flush=True)
            if live is not None and live.pushes:
                own = tuple(getattr(scenario, "pushes", ()) or ())
                print(f"the page pushed {len(live.pushes)} time(s); to replay this run, run it again with "
                      f"--set {shlex.quote(replay_override(own + tuple(live.pushes)))}", file=out, flush=True)
        finally:
            viewer.close()
            if guard:
                guard.restore()
        return path

    atexit.register(lambda: viewer.close())
    return on_frame, close


def _applied(live: LiveControls, controls: list, t: float, out) -> list:
    """Apply the page's ``controls`` at simulated time ``t``; the pushes among them, each printed."""
    pushes = live.apply_all(controls, t)
    for p in pushes:
        print(f"push from the page: {describe(p)}", file=out, flush=True)
    return pushes


def _pacer():
    """``pace(frame)``: sleep so that simulated time ``frame["t"]`` tracks wall time."""
    pacer = Pacer(1.0)
    return lambda frame: pacer.pace(float(frame["t"]))


# ---- wbc-dcm replay -----------------------------------------------------------------------------


def register_replay(subparsers) -> None:
    """Add ``wbc-dcm replay RUN_DIR [--viz | --record walk.html] [--port P] [--host H]``."""
    p = subparsers.add_parser(
        "replay",
        help="replay a run from its log.npz: an offline HTML file or the live viewer",
        description="Replay RUN_DIR/log.npz (no re-simulation): --record writes one self-contained HTML file "
                    "(robot, terrain, markers, time slider and play button) that opens offline; --viz streams "
                    "it to a Meshcat page at wall-clock speed. Default: --record RUN_DIR/replay.html.",
        epilog="examples:\n  wbc-dcm replay runs/push --record walk.html\n  wbc-dcm replay runs/push --viz",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with log.npz (or the log.npz itself)")
    p.add_argument("--viz", action="store_true", help="stream the replay to a Meshcat page (prints its URL)")
    p.add_argument("--record", metavar="FILE.html", help="write the HTML replay here")
    p.add_argument("--port", type=int, default=None, help="web port (default: first free from 7000)")
    _add_host_args(p)
    p.add_argument("--robot", help="robot to draw (default: the log's `robot`, else biped12)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per simulated second (default 30)")
    p.add_argument("--speed", type=float, default=1.0, help="--viz playback speed (default 1 = real time)")
    p.add_argument("--loop", action="store_true", help="--viz: replay until Ctrl-C")
    p.set_defaults(func=cmd_replay)


MAX_FPS = 240.0  # replay frames per simulated second: 8x the default 30, more than any display shows
MAX_SPEED = 100.0  # --viz playback speed: a 20 s run in 0.2 s


def cmd_replay(args) -> int:
    from wbc_dcm.config import check_number

    from .replay import frames_from_log, load_log, robot_from_log, terrain_from_log, write_replay

    record = args.record
    if not args.viz and not record:
        base = Path(args.run_dir)
        record = args.record = str((base if base.is_dir() else base.parent) / "replay.html")
    check_number("--fps", args.fps, 0.0, MAX_FPS, lo_open=True)
    check_number("--speed", args.speed, 0.0, MAX_SPEED, lo_open=True)
    log = load_log(args.run_dir)  # (before check_args, which creates --record's folder)
    address = check_args(args)
    if record and not args.viz:
        path = write_replay(log, record, robot=args.robot, fps=args.fps)
        n = len(log["t"])
        print(f"replay of {n} samples ({float(log['t'][-1]):.2f} s) -> {path}")
        return 0
    from .viewer import Viewer

    spec = robot_from_log(log, args.robot)
    guard = _SignalGuard()
    sole = log.get("sole_size")
    try:
        with Viewer(spec, host=address, port=args.port, terrain=terrain_from_log(log), record=bool(record),
                    fps=args.fps, sole_size=sole) as v:
            print(f"viewer: {v.url}", flush=True)
            _warn_if_remote(address, v.url)
            first = True
            while first or args.loop:
                pace = _pacer()
                for f in frames_from_log(log, args.fps, geometry=v.robot):
                    v.update(f)
                    pace({"t": f["t"] / args.speed})
                if first and record:
                    print(f"replay -> {_save_html(v, record)}", flush=True)
                first = False
            v.flush()
            if not args.loop:
                print("replay done; Ctrl-C to stop the viewer", flush=True)
                while True:
                    time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    finally:
        guard.restore()
    return 0
