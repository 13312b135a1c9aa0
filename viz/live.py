"""Live controls of a running simulation from the viewer's page: pause, resume, speed and pushes.

The path of a control, through the viewer's own server only (no port beyond the one it serves the
page on, and that one on loopback):

1. the page (``viz/controls.html``, served by :mod:`wbc_dcm.viz.server` in place of Meshcat's
   ``index.html``) sends a JSON message over a WebSocket at ``/wbc/control`` on the page's port;
2. the server child checks it (:func:`parse_control`) and queues it; the queue goes back to the
   parent in the reply to the parent's next ZMQ request (a frame's batch, or a poll while paused):
   :func:`encode_reply` / :func:`decode_reply`;
3. the parent (:class:`LiveControls`, driven by :func:`wbc_dcm.viz.commands.frame_sink`) applies it:
   pause, resume and speed are pacing of ``on_frame`` (the simulation never knows: it waits inside
   ``on_frame``); a push becomes a :class:`~wbc_dcm.config.PushConfig` that ``on_frame`` returns
   and :func:`wbc_dcm.sim.simulate` adds to the plant at the current simulated time;
4. the parent sends the state back with every frame (:meth:`LiveControls.status`: ``t``,
   ``paused``, ``speed``, the page's pushes, the bodies a push may name); the server forwards it to
   the page, which shows it.

Messages from the page (JSON objects; anything else is refused with the reason):
``{"cmd": "pause"}``, ``{"cmd": "resume"}``, ``{"cmd": "speed", "value": V}`` (V one of
:data:`SPEEDS` or ``"max"``: as fast as the simulation runs), ``{"cmd": "push", "direction": DEG,
"impulse": J, "body": NAME}``: an impulse of J N s horizontally along DEG degrees from +x towards
+y (0 = +x forward, 90 = +y left, 180 = -x, 270 = -y), applied as the force J / PUSH_DURATION for
:data:`PUSH_DURATION` s at the origin of NAME (one of :data:`PUSH_BODIES`, default
``right_hip_roll``, the paper's push), from the simulated time the parent receives it.

Only a viewer listening on loopback has controls: one opened to the network (``--allow-remote``)
serves Meshcat's page as it is, without the ``/wbc/control`` socket (view-only). The control socket
also refuses a page whose ``Host`` or ``Origin`` is not this loopback address and port (another
site in the same browser, or a DNS name rebound to 127.0.0.1).

Every push from the page lands in the plant's pushes, so in ``log.npz``'s ``pushes`` and
``summary.json``'s ``pushes`` with its time; :func:`replay_override` writes the ``--set`` value
that replays the run from its scenario plus that list.
"""

from __future__ import annotations

import json
import math
import time

from wbc_dcm.config import MAX_PUSH_FORCE, PushConfig

SPEEDS = (0.25, 0.5, 1.0, 2.0)  # simulated s per wall s the page offers, besides "max"
FASTEST = "max"  # the page's name for: as fast as the simulation runs (no pacing)
PUSH_DURATION = 0.01  # s, a page push's force acts this long: the scenario pushes' default (PushConfig)
DEFAULT_BODY = "right_hip_roll"
# bodies a page push may name: the generic <side>_<leg joint kind> names, which every robot resolves
PUSH_BODIES = ("right_hip_roll", "left_hip_roll", "right_hip_pitch", "left_hip_pitch", "right_knee", "left_knee")
MAX_IMPULSE = MAX_PUSH_FORCE * PUSH_DURATION  # N s: the largest force a scenario push may have, for 10 ms
FORCE_DIGITS = 6  # decimals of a page push's force (N): 90 deg gives [0, F, 0], not [6e-14, F, 0]
MAX_MESSAGE = 1024  # bytes: a control message is under 200; a longer one is not one
PAUSE_POLL = 0.05  # s between two polls of the page while paused: a press takes effect within 0.1 s
MAX_SLEEP = 1.0  # s, the longest single sleep of the pacer (a signal or a page press is never held up longer)
COMMANDS = ("pause", "resume", "speed", "push")


class ControlError(ValueError):
    """A message from the page that is not a control (the server answers the page with the reason)."""


def _number(msg: dict, key: str) -> float:
    v = msg.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ControlError(f"{key}: expected a finite number, got {v!r}")
    return float(v)


def parse_control(text: str | bytes) -> dict:
    """The control in a page's message, normalised (see the module docstring), or ControlError."""
    if len(text) > MAX_MESSAGE:
        raise ControlError(f"message of {len(text)} bytes; a control is at most {MAX_MESSAGE}")
    try:
        msg = json.loads(text)
    except (ValueError, UnicodeDecodeError):
        raise ControlError("not JSON") from None
    if not isinstance(msg, dict) or msg.get("cmd") not in COMMANDS:
        raise ControlError(f"expected an object with cmd one of {', '.join(COMMANDS)}")
    cmd = msg["cmd"]
    if cmd in ("pause", "resume"):
        return {"cmd": cmd}
    if cmd == "speed":
        v = msg.get("value")
        if v == FASTEST:
            return {"cmd": cmd, "value": FASTEST}
        if isinstance(v, bool) or not isinstance(v, (int, float)) or float(v) not in SPEEDS:
            raise ControlError(f"speed: expected one of {', '.join(map(str, SPEEDS))} or {FASTEST!r}, got {v!r}")
        return {"cmd": cmd, "value": float(v)}
    direction, impulse = _number(msg, "direction"), _number(msg, "impulse")
    if not 0.0 < impulse <= MAX_IMPULSE:
        raise ControlError(f"impulse: expected (0, {MAX_IMPULSE:g}] N s, got {impulse:g}")
    body = msg.get("body", DEFAULT_BODY)
    if body not in PUSH_BODIES:
        raise ControlError(f"body: expected one of {', '.join(PUSH_BODIES)}, got {body!r}")
    return {"cmd": cmd, "direction": direction, "impulse": impulse, "body": body}


def encode_reply(controls: list[dict]) -> bytes:
    """The server child's reply to a ZMQ request: ``ok``, then the queued controls as a JSON list."""
    return b"ok" + (b"\n" + json.dumps(controls).encode() if controls else b"")


def decode_reply(reply: bytes) -> list[dict]:
    """The controls in a reply of :func:`encode_reply` (an error reply carries none)."""
    head, _, body = reply.partition(b"\n")
    return json.loads(body) if head == b"ok" and body else []


def push_from_control(msg: dict, t: float) -> PushConfig:
    """The :class:`PushConfig` of a page's ``push`` control received at simulated time ``t``."""
    a = math.radians(msg["direction"])
    f = msg["impulse"] / PUSH_DURATION
    force = tuple(round(f * c, FORCE_DIGITS) + 0.0 for c in (math.cos(a), math.sin(a), 0.0))  # (+ 0.0: no -0.0)
    return PushConfig(body=msg["body"], time=t, duration=PUSH_DURATION, force=force)


def speed_value(v) -> float:
    """A control's speed as a number (``"max"``: infinity)."""
    return math.inf if v == FASTEST else float(v)


class Pacer:
    """Sleeps in :meth:`pace` so that simulated time runs ``speed`` times wall time (``inf``: never
    sleeps), from the last :meth:`restart` (a change of speed, a resume)."""

    def __init__(self, speed: float = 1.0, clock=time.perf_counter, sleep=time.sleep):
        self.speed = speed
        self._clock, self._sleep = clock, sleep
        self._anchor: tuple[float, float] | None = None

    def restart(self) -> None:
        self._anchor = None

    def pace(self, t: float) -> None:
        now = self._clock()
        if self._anchor is None or not math.isfinite(self.speed):
            self._anchor = (now, t)
            return
        wall0, t0 = self._anchor
        lag = (t - t0) / self.speed - (now - wall0)
        if lag > 0:
            self._sleep(min(lag, MAX_SLEEP))


class LiveControls:
    """The parent's side of the page's controls: pacing state and the pushes the page made.

    ``apply(msg, t)`` applies one control (a dict of :func:`parse_control`) received at simulated
    time ``t``, returning the :class:`PushConfig` of a push (None otherwise); ``pushes`` lists them
    all; :meth:`status` is what the page shows."""

    def __init__(self, speed: float = math.inf, clock=time.perf_counter, sleep=time.sleep):
        self.pacer = Pacer(speed, clock, sleep)
        self.paused = False
        self.pushes: list[PushConfig] = []

    @property
    def speed(self) -> float:
        return self.pacer.speed

    def apply(self, msg: dict, t: float) -> PushConfig | None:
        cmd = msg["cmd"]
        if cmd == "pause":
            self.paused = True
        elif cmd == "resume":
            if self.paused:
                self.pacer.restart()
            self.paused = False
        elif cmd == "speed":
            self.pacer.speed = speed_value(msg["value"])
            self.pacer.restart()
        elif cmd == "push":
            p = push_from_control(msg, t)
            self.pushes.append(p)
            return p
        return None

    def apply_all(self, msgs, t: float) -> list[PushConfig]:
        return [p for p in (self.apply(m, t) for m in msgs) if p is not None]

    def status(self, t: float) -> dict:
        return {
            "t": t,
            "paused": self.paused,
            "speed": FASTEST if not math.isfinite(self.speed) else self.speed,
            "pushes": [{"time": p.time, "impulse": _impulse(p), "direction": _direction(p), "body": p.body}
                       for p in self.pushes],
            "bodies": list(PUSH_BODIES),
        }


def _impulse(p: PushConfig) -> float:
    return math.hypot(*p.force) * p.duration


def _direction(p: PushConfig) -> float:
    """deg from +x towards +y, in [0, 360)."""
    return math.degrees(math.atan2(p.force[1], p.force[0])) % 360.0


def describe(p: PushConfig) -> str:
    """One line for the terminal: ``20 N s towards 90 deg on right_hip_roll at t=1.534 s``."""
    return f"{_impulse(p):g} N s towards {_direction(p):g} deg on {p.body} at t={p.time:.3f} s"


def _toml(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(float(v))  # shortest round-trip form: the replay's times and forces are the same floats


def replay_override(pushes) -> str:
    """The ``--set`` value ``push=[{...}, ...]`` (TOML) holding ``pushes`` (PushConfigs) in time order:
    with it, ``wbc-dcm run SCENARIO --set VALUE`` (a list replaces the scenario's own pushes, so
    give them all: the scenario's and the page's) replays the run."""
    rows = []
    for p in sorted(pushes, key=lambda p: p.time):
        fields = {"body": p.body, "point": p.point, "time": p.time, "duration": p.duration, "force": p.force}
        rows.append("{" + ", ".join(f"{k} = {_toml(v)}" for k, v in fields.items()) + "}")
    return "push=[" + ", ".join(rows) + "]"
