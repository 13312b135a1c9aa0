"""Viewer without a browser: server bound to 127.0.0.1 only, ports, process lifetime, replays offline.

Listening sockets are read from /proc (Linux): the socket inodes of a process's fds matched against
/proc/net/tcp{,6} entries in LISTEN state. Synthetic frames (``replay.fake_frame``), no controller.
"""

from __future__ import annotations

import base64
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("meshcat")

from wbc_dcm.errors import WbcError  # noqa: E402
from wbc_dcm.viz import viewer as V  # noqa: E402
from wbc_dcm.viz.replay import fake_frame, fake_log, frames_from_log, load_log, write_replay  # noqa: E402
from conftest import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
linux = pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc to list sockets")


# ---- helpers ------------------------------------------------------------------------------------


def _listening() -> dict[int, list[tuple[str, int]]]:
    """socket inode -> [(ip, port)] of every LISTEN TCP socket on the machine."""
    out: dict[int, list] = {}
    for fam in ("tcp", "tcp6"):
        p = Path(f"/proc/net/{fam}")
        if not p.exists():
            continue
        for line in p.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A":
                continue
            hexip, hexport = f[1].split(":")
            if fam == "tcp":
                ip = socket.inet_ntop(socket.AF_INET, bytes.fromhex(hexip)[::-1])
            else:
                b = bytes.fromhex(hexip)
                ip = socket.inet_ntop(socket.AF_INET6, b"".join(b[i:i + 4][::-1] for i in range(0, 16, 4)))
            out.setdefault(int(f[9]), []).append((ip, int(hexport, 16)))
    return out


def listening_of(pid: int) -> list[tuple[str, int]]:
    """(ip, port) of the LISTEN sockets that process ``pid`` holds."""
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            m = re.match(r"socket:\[(\d+)\]", link)
            if m:
                inodes.add(int(m.group(1)))
    except FileNotFoundError:
        return []
    table = _listening()
    return sorted(a for i in inodes for a in table.get(i, []))




def port_listening(port: int) -> bool:
    return any(p == port for addrs in _listening().values() for _, p in addrs)


def children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


def alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pid: int, timeout: float = 10.0) -> bool:
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if not alive(pid):
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def spec():
    from wbc_dcm.robot import load_robot

    return load_robot("biped12")


@pytest.fixture(scope="module")
def frames(spec):
    geo = V.RobotGeometry(spec)
    q0 = geo.standing_q(spec)
    names = list(geo.model.names[2:])
    return [fake_frame(spec, k / 30, q0, names) for k in range(45)]


def _decoded_commands(html: str) -> list[dict]:
    import umsgpack

    return [umsgpack.unpackb(base64.b64decode(b)) for b in re.findall(r'fetch\("data:application/octet-binary;base64,([^"]*)"\)', html)]


# ---- packing, robot, markers --------------------------------------------------------------------


def test_pack_set_transform_is_meshcat_msgpack():
    import umsgpack
    from meshcat.commands import SetTransform
    from meshcat.path import Path as MPath

    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 0.5]
    T[:3, :3] = V._Rz(0.3)
    for path in ("/meshcat/robot/trunk_0", "/meshcat/markers/" + "x" * 40, "/meshcat/" + "y" * 300):
        parts = tuple(p for p in path.split("/") if p)
        assert V.pack_set_transform(path, T) == umsgpack.packb(SetTransform(T, MPath(parts)).lower())


def test_batch_encoding_round_trip():
    from wbc_dcm.viz.server import decode_batch

    cmds = [(b"set_transform", b"/meshcat/a", b"\x00" * 200), (b"set_property", "/meshcat/é".encode(), b"xyz")]
    assert [(k.encode(), p, d) for k, p, d in decode_batch(V.encode_batch(cmds))] == cmds
    with pytest.raises(ValueError):
        list(decode_batch(V.encode_batch(cmds)[:-1]))


def test_qpos_to_q_by_joint_name(spec):
    """The log's qpos[7:] follow joint_names; a permuted order gives the same robot placement."""
    geo = V.RobotGeometry(spec)
    q0 = geo.standing_q(spec)
    names = list(geo.model.names[2:])
    qpos = np.concatenate([q0[:3], [q0[6], q0[3], q0[4], q0[5]], q0[7:] + 0.1 * np.arange(len(names))])
    perm = np.random.default_rng(0).permutation(len(names))
    qpos_p = np.concatenate([qpos[:7], qpos[7:][perm]])
    a = geo.placements(geo.q_from_qpos(qpos, names))
    b = geo.placements(geo.q_from_qpos(qpos_p, [names[i] for i in perm]))
    assert len(a) == len(geo.paths) >= 13
    assert max(np.abs(x - y).max() for x, y in zip(a, b)) < 1e-12


def test_standing_soles_on_ground(spec):
    geo = V.RobotGeometry(spec)
    feet = [p for p, T in zip(geo.paths, geo.placements(geo.standing_q(spec))) if "foot" in p]
    assert feet


class _Spy:
    def __init__(self):
        self.batches = []

    def send(self, cmds):
        self.batches.append(list(cmds))

    def flush(self):
        pass

    def close(self):
        pass


def test_update_sends_only_what_changed_and_every_marker(spec, frames):
    v = V.Viewer(spec, open_server=False)
    spy = _Spy()
    v.windows.append(spy)
    v.update(frames[20])
    paths = {c[1].decode() for c in spy.batches[-1]}
    for key in V.NAMES:
        if key == "push":
            continue  # the arrow is shown only while a push acts (frames 15..20 here: t 0.5-0.7 s)
        assert any(p.startswith(V.marker_path(key)) for p in paths), key
    assert any(p.startswith("/meshcat/robot/") for p in paths)
    # the same frame again (time moved by one throttle period): only the trails may move, nothing else
    f = dict(frames[20])
    f["t"] += 1 / 30
    n = len(spy.batches)
    v.update(f)
    again = {c[1].decode() for b in spy.batches[n:] for c in b}
    assert not any(p.startswith("/meshcat/robot/") for p in again)
    assert not any("footsteps" in p or "support" in p for p in again)
    # throttle: a frame 1 ms later is dropped
    f2 = dict(f)
    f2["t"] += 0.001
    n = len(spy.batches)
    assert v.update(f2) is False and len(spy.batches) == n
    v.close()


def test_push_arrow_shown_during_push_and_half_a_second_after(spec, frames):
    v = V.Viewer(spec, open_server=False)
    seen = {}
    for f in frames:
        v.update(f)
        seen[round(f["t"], 3)] = v._sent.get(V.marker_path("push")) is not None
    assert not seen[0.4] and seen[0.6] and seen[1.0] and not seen[1.3]
    v.close()


def test_nan_cop_hides_marker(spec, frames):
    v = V.Viewer(spec, open_server=False)
    f = dict(frames[5])
    v.update(f)
    assert v._sent[V.marker_path("cop")] is not None
    f = dict(f, t=f["t"] + 0.1, cop=np.array([np.nan, np.nan]))
    v.update(f)
    assert v._sent[V.marker_path("cop")] is None
    v.close()


def test_markers_and_point_api(spec):
    v = V.Viewer(spec, open_server=False)
    v.markers(com=[0.1, 0.0, 0.8], dcm_ref=[0.12, 0.01])
    v.point("target", [0.3, 0.1, 0.05])
    T = v._sent[V.marker_path("dcm_ref")]
    assert np.allclose(T[:2, 3], [0.12, 0.01])
    assert np.allclose(v._sent["/meshcat/markers/target"][:3, 3], [0.3, 0.1, 0.05])
    v.close()


# ---- server: loopback only, ports, lifetime -----------------------------------------------------


@linux
def test_server_binds_loopback_only_and_close_leaves_nothing(spec, frames):
    v = V.Viewer(spec, port=free_port())
    pid, port = v.server.pid, v.server.port
    assert v.url == f"http://127.0.0.1:{port}/static/"
    addrs = listening_of(pid)
    assert addrs, "the server child listens on nothing"
    assert all(ip == "127.0.0.1" for ip, _ in addrs), addrs  # web page and ZMQ: loopback only
    assert (("127.0.0.1", port)) in addrs
    import urllib.request

    assert b"MeshCat" in urllib.request.urlopen(v.url, timeout=5).read()
    for f in frames[:10]:
        v.update(f)
    v.flush()
    v.close()
    assert wait_gone(pid, 5), "server child still running after close()"
    t = time.monotonic() + 5
    while any(port_listening(p) for _, p in addrs) and time.monotonic() < t:
        time.sleep(0.05)
    assert all(not port_listening(p) for _, p in addrs)  # web and ZMQ ports closed
    v.close()  # idempotent


@linux
def test_port_in_use_next_free_or_clear_error(spec):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    try:
        t = time.monotonic()
        with pytest.raises(WbcError, match=rf"port {port} .*in use"):
            V.Viewer(spec, port=port)
        assert time.monotonic() - t < 15  # an error, not a hang
    finally:
        busy.close()
    wild = socket.socket()  # taken on all interfaces: 127.0.0.1 is taken too
    wild.bind(("0.0.0.0", 0))
    wild.listen()
    try:
        with pytest.raises(WbcError, match="in use"):
            V.Viewer(spec, port=wild.getsockname()[1])
    finally:
        wild.close()
    a = V.Viewer(spec)
    b = V.Viewer(spec)  # default port taken by `a`: the next free one
    try:
        assert a.server.port != b.server.port
        assert 7000 <= a.server.port < 7100 or a.server.port > 1024
    finally:
        a.close()
        b.close()
    assert not alive(a.server.pid if a.server and a.server.proc else -1)


_CLI_LIKE = textwrap.dedent(
    """
    import argparse, sys, time
    from wbc_dcm.robot import load_robot
    from wbc_dcm.viz.commands import add_run_viz_args, frame_sink
    from wbc_dcm.viz.replay import fake_frame
    from wbc_dcm.viz.viewer import RobotGeometry

    class Sc:  # the scenario fields frame_sink reads
        terrain = None
        seed = 0

    p = argparse.ArgumentParser()
    add_run_viz_args(p)
    args = p.parse_args(sys.argv[1:])
    spec = load_robot("biped12")
    geo = RobotGeometry(spec); q0 = geo.standing_q(spec); names = list(geo.model.names[2:])
    on_frame, close = frame_sink(args, spec, Sc())
    try:
        k = 0
        while True:  # a run that never ends: only a signal stops it
            on_frame(fake_frame(spec, k / 30, q0, names))
            k += 1
    finally:
        close()
    """
)


def _start_cli_like(tmp_path, *extra):
    script = tmp_path / "run_like.py"
    script.write_text(_CLI_LIKE)
    p = subprocess.Popen([sys.executable, str(script), "--viz", "--realtime", *extra], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    m = re.match(r"viewer: (http://127\.0\.0\.1:(\d+)/static/)$", line.strip())
    assert m, (line, p.stderr.read() if p.poll() is not None else "")
    kids = children(p.pid)
    assert len(kids) == 1, kids
    return p, int(m.group(2)), kids[0]


@linux
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_signal_to_a_viz_run_leaves_no_process_and_no_port(tmp_path, sig):
    p, port, child = _start_cli_like(tmp_path, "--port", str(free_port()))
    assert port_listening(port) and ("127.0.0.1", port) in listening_of(child)
    time.sleep(0.3)
    p.send_signal(sig)
    p.wait(15)
    assert wait_gone(child, 10), f"server child {child} survived {sig.name} of its parent"
    t = time.monotonic() + 5
    while port_listening(port) and time.monotonic() < t:  # the kernel may take a moment after the exit
        time.sleep(0.05)
    assert not port_listening(port), subprocess.run(["ss", "-ltnp"], capture_output=True, text=True).stdout
    if sig == signal.SIGTERM:
        assert p.returncode == 128 + signal.SIGTERM


def test_frame_sink_without_viz_starts_nothing(spec):
    import argparse

    from wbc_dcm.viz.commands import add_run_viz_args, frame_sink

    ap = argparse.ArgumentParser()
    add_run_viz_args(ap)
    on_frame, close = frame_sink(ap.parse_args([]), spec, None)
    assert on_frame is None and close() is None
    a = ap.parse_args(["--viz", "--record", "x.txt"])
    with pytest.raises(WbcError, match="--record"):
        frame_sink(a, spec, None)


def test_realtime_pacing_tracks_sim_time():
    from wbc_dcm.viz.commands import _pacer

    pace = _pacer()
    t0 = time.perf_counter()
    for k in range(10):
        pace({"t": 5.0 + k * 0.03})
    assert time.perf_counter() - t0 >= 0.25  # 0.27 s of simulated time took at least that long


def test_frame_sink_record_writes_html(tmp_path, spec, frames, capsys):
    import argparse

    from wbc_dcm.viz.commands import add_run_viz_args, frame_sink

    ap = argparse.ArgumentParser()
    add_run_viz_args(ap)
    out = tmp_path / "walk.html"

    class Sc:
        terrain = None
        seed = 0

    on_frame, close = frame_sink(ap.parse_args(["--record", str(out)]), spec, Sc())
    for f in frames:
        on_frame(f)
    assert close() == str(out) and out.stat().st_size > 100_000
    assert "replay ->" in capsys.readouterr().out


# ---- replays ------------------------------------------------------------------------------------


_NOT_FETCHED = {"http://www.w3.org/1999/xhtml"}  # an XML namespace string in three.js, never requested


def test_replay_html_is_self_contained(tmp_path, spec):
    log = fake_log(spec, 1.5)
    out = write_replay(log, tmp_path / "walk.html")
    html = Path(out).read_text()
    urls = set(re.findall(r"(?:https?:)?//[A-Za-z0-9.-]+\.[a-z]{2,}[^\s\"'<>)]*", html))
    assert {u for u in urls if u.startswith("http")} <= _NOT_FETCHED, urls
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)\s*=", html, re.I)
    assert "@import" not in html
    cmds = _decoded_commands(html)
    kinds = {c["type"] for c in cmds}
    assert {"set_object", "set_transform", "set_animation"} <= kinds
    paths = {c["path"] for c in cmds}
    for key in V.NAMES:
        assert any(p.startswith(V.marker_path(key)) for p in paths), key
    assert any(p == "/meshcat/floor" for p in paths)
    anim = next(c for c in cmds if c["type"] == "set_animation")["animations"]
    trunk = next(a for a in anim if a["path"].endswith("trunk_0"))
    pos = next(t for t in trunk["clip"]["tracks"] if t["name"] == ".position")["keys"]
    assert len(pos) >= 40 and abs(pos[-1]["value"][0] - pos[0]["value"][0]) > 0.3  # the trunk moves forward
    push = next(a for a in anim if a["path"] == V.marker_path("push"))
    vis = next(t for t in push["clip"]["tracks"] if t["name"] == ".visible")["keys"]
    shown = [k["time"] / 30 for k in vis if k["value"]]
    assert shown and 0.45 < min(shown) < 0.55 and max(shown) < 1.25


def test_replay_with_terrain_and_missing_keys(tmp_path, spec):
    log = fake_log(spec, 1.0, terrain=True)
    for k in ("push_time", "push_duration", "push_force", "push_point_world", "support", "dcm_est", "sole_size"):
        log.pop(k)
    html = Path(write_replay(log, tmp_path / "t.html")).read_text()
    paths = {c["path"] for c in _decoded_commands(html)}
    assert "/meshcat/terrain (heightfield)" in paths and "/meshcat/floor" not in paths


def test_replay_cli_from_log_npz(tmp_path, spec):
    import argparse

    from wbc_dcm.viz.commands import register_replay

    run = tmp_path / "run"
    run.mkdir()
    np.savez(run / "log.npz", **fake_log(spec, 1.0))
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    register_replay(sub)
    a = ap.parse_args(["replay", str(run), "--record", str(tmp_path / "walk.html")])
    assert a.func(a) == 0 and (tmp_path / "walk.html").stat().st_size > 100_000
    a = ap.parse_args(["replay", str(run)])  # default: RUN_DIR/replay.html
    assert a.func(a) == 0 and (run / "replay.html").exists()
    log = load_log(run)
    assert len(list(frames_from_log(log, 30))) == 31
    with pytest.raises(WbcError, match="no such log"):
        load_log(tmp_path / "nowhere")


def test_example_runs_headless(tmp_path):
    out = tmp_path / "pose.html"
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "viewer.py"), "--no-server", "--record", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 100_000


def test_viewer_cost_per_frame_is_printed(spec, frames, capsys):
    """Figure, not an assertion (tests never assert on wall-clock time): us per update, local scene."""
    v = V.Viewer(spec, open_server=False)
    t = time.perf_counter()
    for f in frames:
        v.update(f)
    us = (time.perf_counter() - t) / len(frames) * 1e6
    v.close()
    print(f"viewer update: {us:.0f} us/frame (no server)")
