"""The live view's controls without a browser: message checks, pacing, the server's control socket
(loopback only, own page only), view-only off loopback, and a page push replayed from the scenario.

A Python WebSocket client (tornado's) stands in for the page here; tests/test_browser.py presses the
real buttons in Chromium.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import math
import urllib.request

import numpy as np
import pytest

pytest.importorskip("meshcat")

from wbc_dcm.config import PushConfig, load_scenario  # noqa: E402
from wbc_dcm.errors import ConfigError  # noqa: E402
from wbc_dcm.viz import live as L  # noqa: E402
from wbc_dcm.viz.replay import fake_frame  # noqa: E402
from wbc_dcm.viz.viewer import RobotGeometry, Viewer  # noqa: E402
from conftest import free_port  # noqa: E402


@pytest.fixture(scope="module")
def spec():
    from wbc_dcm.robot import load_robot

    return load_robot("biped12")




# ---- messages -----------------------------------------------------------------------------------


def test_parse_control_normalises_the_page_messages():
    assert L.parse_control('{"cmd": "pause"}') == {"cmd": "pause"}
    assert L.parse_control(b'{"cmd": "resume", "extra": 1}') == {"cmd": "resume"}
    assert L.parse_control('{"cmd": "speed", "value": 0.5}') == {"cmd": "speed", "value": 0.5}
    assert L.parse_control('{"cmd": "speed", "value": 2}') == {"cmd": "speed", "value": 2.0}
    assert L.parse_control('{"cmd": "speed", "value": "max"}') == {"cmd": "speed", "value": "max"}
    assert L.parse_control('{"cmd": "push", "direction": 90, "impulse": 20}') == {
        "cmd": "push", "direction": 90.0, "impulse": 20.0, "body": "right_hip_roll"}
    assert L.parse_control('{"cmd": "push", "direction": -45.5, "impulse": 3, "body": "left_knee"}')["body"] == "left_knee"


@pytest.mark.parametrize("text, why", [
    ("pause", "not JSON"),
    ("[1, 2]", "cmd one of"),
    ('{"cmd": "reset"}', "cmd one of"),
    ('{"cmd": "speed", "value": 3}', "speed"),
    ('{"cmd": "speed", "value": true}', "speed"),
    ('{"cmd": "push", "direction": 0, "impulse": 0}', "impulse"),
    ('{"cmd": "push", "direction": 0, "impulse": -5}', "impulse"),
    ('{"cmd": "push", "direction": 0, "impulse": 1e9}', "impulse"),
    ('{"cmd": "push", "direction": 0, "impulse": NaN}', "impulse"),
    ('{"cmd": "push", "direction": "up", "impulse": 10}', "direction"),
    ('{"cmd": "push", "direction": 0, "impulse": true}', "impulse"),
    ('{"cmd": "push", "direction": 0, "impulse": 10, "body": "world"}', "body"),
    ('{"cmd": "pause", "pad": "' + "x" * 2000 + '"}', "at most"),
])
def test_parse_control_refuses_what_is_not_a_control(text, why):
    with pytest.raises(L.ControlError, match=why):
        L.parse_control(text)


@pytest.mark.parametrize("direction, unit", [(0, (1, 0)), (90, (0, 1)), (180, (-1, 0)), (270, (0, -1)),
                                             (-90, (0, -1)), (45, (math.sqrt(0.5), math.sqrt(0.5)))])
def test_page_push_is_the_impulse_over_ten_milliseconds_along_the_direction(direction, unit):
    p = L.push_from_control({"cmd": "push", "direction": direction, "impulse": 20.0, "body": "right_hip_roll"}, 1.25)
    assert p.time == 1.25 and p.duration == L.PUSH_DURATION == 0.01 and p.body == "right_hip_roll"
    assert p.point == (0.0, 0.0, 0.0)
    assert np.allclose(p.force, [2000.0 * unit[0], 2000.0 * unit[1], 0.0], atol=1e-6)  # J = F dt
    assert all(math.copysign(1.0, f) > 0 for f in p.force if f == 0.0)  # +0.0, never -0.0 in a summary
    if direction % 90 == 0:
        assert sorted(abs(f) for f in p.force) == [0.0, 0.0, 2000.0]  # exact zeros on the axes


def test_reply_carries_the_queued_controls():
    msgs = [{"cmd": "pause"}, {"cmd": "push", "direction": 90.0, "impulse": 20.0, "body": "right_hip_roll"}]
    assert L.encode_reply([]) == b"ok"
    assert L.decode_reply(L.encode_reply(msgs)) == msgs
    assert L.decode_reply(b"ok") == [] and L.decode_reply(b"error: truncated batch") == []


# ---- pacing -----------------------------------------------------------------------------------


class FakeClock:
    def __init__(self):
        self.now, self.slept = 100.0, []

    def __call__(self):
        return self.now

    def sleep(self, s):
        self.slept.append(s)
        self.now += s


@pytest.mark.parametrize("speed", [0.25, 0.5, 1.0, 2.0])
def test_pacer_runs_simulated_time_at_speed_times_wall_time(speed):
    c = FakeClock()
    p = L.Pacer(speed, clock=c, sleep=c.sleep)
    wall0 = c.now
    for k in range(31):  # one simulated second of 30 Hz frames, the loop itself taking no time
        p.pace(k / 30)
    assert c.now - wall0 == pytest.approx(1.0 / speed, rel=1e-9)


def test_pacer_as_fast_as_possible_never_sleeps_and_a_resume_does_not_catch_up():
    c = FakeClock()
    live = L.LiveControls(speed=math.inf, clock=c, sleep=c.sleep)
    for k in range(30):
        live.pacer.pace(k / 30)
    assert c.slept == []
    live.apply({"cmd": "speed", "value": 1.0}, 1.0)
    live.pacer.pace(1.0)
    live.apply({"cmd": "pause"}, 1.0)
    assert live.paused
    c.now += 60.0  # paused a minute
    live.apply({"cmd": "resume"}, 1.0)
    assert not live.paused
    live.pacer.pace(1.0)
    live.pacer.pace(1.5)  # half a simulated second at 1x: half a second of wall time, not none
    assert c.slept and sum(c.slept) == pytest.approx(0.5)


def test_live_controls_state_and_status():
    live = L.LiveControls()
    assert live.status(0.0)["speed"] == "max" and not live.status(0.0)["paused"]
    live.apply({"cmd": "speed", "value": 0.25}, 0.1)
    assert live.speed == 0.25
    assert live.apply({"cmd": "pause"}, 0.2) is None
    p = live.apply({"cmd": "push", "direction": 270.0, "impulse": 12.0, "body": "left_hip_roll"}, 0.3)
    assert isinstance(p, PushConfig) and live.pushes == [p]
    s = live.status(0.3)
    json.dumps(s)  # what goes to the page is JSON
    assert s["paused"] and s["speed"] == 0.25 and s["bodies"] == list(L.PUSH_BODIES)
    assert s["pushes"] == [{"time": 0.3, "impulse": pytest.approx(12.0), "direction": pytest.approx(270.0),
                            "body": "left_hip_roll"}]


def test_replay_override_is_a_set_value_that_loads_back_the_same_pushes():
    own = PushConfig(body="right_hip_roll", point=(0.0, 0.05, 0.0), time=9.0, duration=0.01, force=(0.0, 2500.0, 0.0))
    page = L.push_from_control({"cmd": "push", "direction": 270.0, "impulse": 12.0, "body": "left_knee"},
                               2.36999999999985)
    text = L.replay_override([own, page])
    sc = load_scenario("flat", [text])
    assert sc.pushes == (page, own)  # in time order, every float the same


# ---- the server's control socket ---------------------------------------------------------------------


def _ws(url: str, messages=(), headers=None, replies: int = 0):
    """Connect to the control socket of the page at ``url``, send ``messages``, read ``replies``."""
    from tornado.httpclient import HTTPRequest
    from tornado.websocket import websocket_connect

    async def go():
        host = url.split("/")[2]
        ws = await websocket_connect(HTTPRequest(f"ws://{host}/wbc/control", headers=headers or {}))
        for m in messages:
            await ws.write_message(m)
        got = [json.loads(await ws.read_message()) for _ in range(replies)]
        ws.close()
        return got

    return asyncio.run(go())


def test_page_controls_reach_the_python_side_through_the_viewers_server(spec):
    with Viewer(spec, port=free_port(), controls=True) as v:
        assert v.controls
        page = urllib.request.urlopen(v.url, timeout=5).read().decode()
        assert 'id="wbc-controls"' in page and "MeshCat.Viewer" in page  # Meshcat's page with the controls
        assert urllib.request.urlopen(v.url + "index.html", timeout=5).read().decode() == page
        v.exchange({"t": 0.5, "paused": False}, wait=True)
        got = _ws(v.url, ['{"cmd": "pause"}', "not json", '{"cmd": "push", "direction": 90, "impulse": 20}'],
                  replies=2)
        assert got[0] == {"t": 0.5, "paused": False}  # a page that opens late gets the last status
        assert "not JSON" in got[1]["error"]  # refused, with the reason, and not forwarded
        controls = v.exchange({"t": 0.6, "paused": True}, wait=True)
        assert controls == [{"cmd": "pause"}, {"cmd": "push", "direction": 90.0, "impulse": 20.0,
                                               "body": "right_hip_roll"}]
        assert v.exchange({"t": 0.6}, wait=True) == []  # each control once


def test_control_socket_refuses_other_sites_and_rebound_names(spec):
    from tornado.httpclient import HTTPClientError

    with Viewer(spec, port=free_port(), controls=True) as v:
        host = v.url.split("/")[2]
        assert _ws(v.url, headers={"Origin": f"http://{host}"}) == []  # its own page
        for headers in ({"Origin": "http://evil.example"},  # another site open in the same browser
                        {"Host": "evil.example:" + host.split(":")[1]},  # a DNS name rebound to 127.0.0.1
                        {"Host": "evil.example", "Origin": "http://evil.example"}):
            with pytest.raises(HTTPClientError, match="403"):
                _ws(v.url, ['{"cmd": "pause"}'], headers=headers)
        assert v.exchange({"t": 0.0}, wait=True) == []


def test_viewer_off_loopback_is_view_only(spec):
    """Binding 0.0.0.0 (what ``--host 0.0.0.0 --allow-remote`` does), on a free port, for a moment."""
    from tornado.httpclient import HTTPClientError

    with Viewer(spec, host="0.0.0.0", port=free_port(), controls=True) as v:
        assert not v.controls and not v.server.controls
        url = v.url.replace("0.0.0.0", "127.0.0.1")
        page = urllib.request.urlopen(url, timeout=5).read().decode()
        assert "MeshCat.Viewer" in page and "wbc-controls" not in page and "/wbc/control" not in page
        with pytest.raises(HTTPClientError, match="404"):
            _ws(url, ['{"cmd": "push", "direction": 90, "impulse": 20}'])
        assert v.exchange({"t": 0.0}, wait=True) == []
    with Viewer(spec, port=free_port()) as v:  # a viewer not asked for controls (notebooks, replays): none
        assert not v.controls
        assert "wbc-controls" not in urllib.request.urlopen(v.url, timeout=5).read().decode()


def _sink_args(*argv):
    from wbc_dcm.viz.commands import add_run_viz_args

    ap = argparse.ArgumentParser()
    add_run_viz_args(ap)
    return ap.parse_args(list(argv))


class _Sc:  # the scenario fields frame_sink reads
    terrain = None
    seed = 0
    pushes = (PushConfig(time=9.0, force=(0.0, 1500.0, 0.0)),)


def test_paused_implies_viz_and_needs_loopback():
    from wbc_dcm.viz.commands import check_args

    a = _sink_args("--paused")
    assert a.viz and a.paused
    check_args(a)
    with pytest.raises(ConfigError, match="--paused"):
        check_args(_sink_args("--paused", "--host", "0.0.0.0", "--allow-remote"))


def test_frame_sink_returns_the_page_pushes_and_prints_the_replay(spec):
    from wbc_dcm.viz.commands import frame_sink

    out = io.StringIO()
    geo = RobotGeometry(spec)
    q0, names = geo.standing_q(spec), list(geo.model.names[2:])
    on_frame, close = frame_sink(_sink_args("--viz", "--port", str(free_port())), spec, _Sc(), out=out)
    try:
        url = out.getvalue().split()[1]
        assert on_frame(fake_frame(spec, 0.0, q0, names)) == []
        _ws(url, ['{"cmd": "push", "direction": 180, "impulse": 15, "body": "left_hip_roll"}'])
        got = []
        for k in range(1, 6):  # pipelined: the push comes back with the reply to a later frame
            got += [(k, p) for p in on_frame(fake_frame(spec, k / 30, q0, names))]
        assert len(got) == 1
        k, p = got[0]
        assert p.time == k / 30 and p.body == "left_hip_roll" and p.force == (-1500.0, 0.0, 0.0)
    finally:
        close()
    text = out.getvalue()
    assert "push from the page: 15 N s towards 180 deg on left_hip_roll" in text
    line = next(ln for ln in text.splitlines() if "to replay this run" in ln)
    import shlex

    value = shlex.split(line.split("--set ", 1)[1])[0]
    assert load_scenario("flat", [value]).pushes == (p, _Sc.pushes[0])  # the page's and the scenario's own


# ---- the simulation side -----------------------------------------------------------------------------


def test_a_push_returned_by_on_frame_acts_and_the_run_replays_from_the_scenario_plus_the_list():
    """on_frame returns one page push at the first frame past 0.6 s: it lands in the plant (summary,
    log, push_active) at that frame's time, and the scenario plus ``replay_override`` of its pushes
    reproduces the run exactly (same floats, same physics)."""
    from wbc_dcm.sim import simulate

    sc = load_scenario("flat")
    assert sc.pushes == ()
    seen = []

    def on_frame(frame):
        if not seen and frame["t"] >= 0.6:
            seen.append(frame["t"])
            return [L.push_from_control({"cmd": "push", "direction": 90.0, "impulse": 20.0, "body": "right_hip_roll"},
                                        frame["t"])]
        return None

    live = simulate(sc, duration=1.0, on_frame=on_frame)
    (t0,) = seen
    (push,) = live.summary["pushes"]
    assert push["time"] == t0 and push["impulse"] == pytest.approx(20.0) and push["force"] == [0.0, 2000.0, 0.0]
    assert push["body"] == "right_hip_roll_link"
    assert np.array_equal(live.log["pushes"], [[t0, 0.01, 0.0, 2000.0, 0.0, 0.0, 0.0, 0.0]])
    t, active = live.log["t"], live.log["push_active"]
    assert np.all(active[(t >= t0 - 1e-9) & (t < t0 + 0.01 - 1e-9)]) and not np.any(active[t < t0 - 1e-9])
    # the push moved the robot: the CoM's lateral speed 5 ms after it ended is up by about J / m (20 N s on
    # biped12's 74.8 kg: measured 0.91 J / m; the soles' friction takes the rest)
    m = live.summary["mass"]
    i = int(np.searchsorted(t, t0 + 0.015))
    j = int(np.searchsorted(t, t0))
    dv = live.log["com_vel"][i, 1] - live.log["com_vel"][j, 1]
    assert 0.5 * 20.0 / m < dv < 1.5 * 20.0 / m
    replay = simulate(load_scenario("flat", [L.replay_override([PushConfig(**{
        "body": "right_hip_roll", "time": push["time"], "duration": push["duration"],
        "force": tuple(push["force"])})])]), duration=1.0)
    for k in ("t", "qpos", "com", "dcm_est", "push_active", "pushes"):
        assert np.array_equal(live.log[k], replay.log[k]), k
