"""The viewer in a real browser: headless Chromium (Debian's /usr/bin/chromium) driven by Playwright.

Never downloads a browser (no ``playwright install``): skipped, with the reason, when
/usr/bin/chromium or the ``playwright`` package is missing. Synthetic frames and a short fake log
for the scene, so those tests do not depend on the walking controller; the live controls' tests
press pause, resume, speed and push in the page of a short ``wbc-dcm run flat --paused`` (the real
loop), and check a viewer open to the network has none. Screenshots go to pytest's tmp dir.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = os.environ.get("WBC_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.browser
if not Path(CHROMIUM).exists():
    pytest.skip(f"no browser: {CHROMIUM} is missing (apt-get install chromium)", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install '.[browser]')")

from wbc_dcm.viz import viewer as V  # noqa: E402
from wbc_dcm.viz.replay import fake_frame, fake_log, write_replay  # noqa: E402
from conftest import free_port  # noqa: E402


@pytest.fixture(scope="module")
def spec():
    from wbc_dcm.robot import load_robot

    return load_robot("biped12")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    profile = tmp_path_factory.mktemp("chromium-profile")  # fresh user-data-dir
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, args=FLAGS, headless=True,
                                                   viewport={"width": 1280, "height": 720})
        try:
            yield ctx
        finally:
            ctx.close()
    shutil.rmtree(profile, ignore_errors=True)


_POS = "(n) => { const o = viewer.scene.getObjectByName(n); return o ? [o.position.x, o.position.y, o.position.z, o.visible] : null; }"


def _pixel_variance(png: bytes) -> float:
    from io import BytesIO

    from PIL import Image

    a = np.asarray(Image.open(BytesIO(png)).convert("RGB"), float)
    return float(a.var(axis=(0, 1)).sum())


def test_live_stream_scene_follows_the_frames(browser, spec, tmp_path):
    geo = V.RobotGeometry(spec)
    q0 = geo.standing_q(spec)
    names = list(geo.model.names[2:])
    with V.Viewer(spec) as v:
        page = browser.new_page()
        page.goto(v.url)
        page.wait_for_function("typeof viewer !== 'undefined' && viewer.scene.getObjectByName('trunk_0') !== undefined",
                               timeout=20000)
        f0 = fake_frame(spec, 0.55, q0, names)  # during the push
        v.update(f0)
        v.flush()
        key = V.NAMES["dcm"]
        page.wait_for_function(f"(() => {{ const o = viewer.scene.getObjectByName({key!r}); "
                               f"return o && Math.abs(o.position.x - {f0['dcm'][0]}) < 1e-6; }})()", timeout=10000)
        for k in V.NAMES:  # every marker exists, under its legend name
            assert page.evaluate(_POS, V.NAMES[k]) is not None, k
        for n in ("trunk_0", "left_foot_link_0", "right_shank_link_0", "planned_0", "executed_0", "support_0",
                  "dcm_trail_3", "com_trail_3", "floor"):
            assert page.evaluate(_POS, n) is not None, n
        seen = {k: page.evaluate(_POS, V.NAMES[k]) for k in ("dcm", "dcm_ref", "dcm_est", "cop", "cop_ref", "com")}
        assert np.allclose(seen["dcm"][:2], f0["dcm"], atol=1e-6)
        assert np.allclose(seen["com"][:3], f0["com"], atol=1e-6)
        assert np.allclose(seen["cop_ref"][:2], f0["cop_ref"], atol=1e-6)
        assert page.evaluate(_POS, V.NAMES["push"])[3] is True  # shown while the push acts
        trunk0 = page.evaluate(_POS, "trunk_0")
        png = page.screenshot(path=str(tmp_path / "live.png"))
        assert _pixel_variance(png) > 100.0, "blank screenshot"
        for k in range(1, 31):  # stream one more second
            f = fake_frame(spec, 0.55 + k / 30, q0, names)
            v.update(f)
            time.sleep(0.01)
        v.flush()
        page.wait_for_function(f"(() => {{ const o = viewer.scene.getObjectByName({key!r}); "
                               f"return Math.abs(o.position.x - {f['dcm'][0]}) < 1e-6; }})()", timeout=10000)
        trunk1 = page.evaluate(_POS, "trunk_0")
        assert trunk1[0] - trunk0[0] > 0.2  # the robot moved forward as the frames said (0.25 m/s)
        com = page.evaluate(_POS, V.NAMES["com"])
        assert np.allclose(com[:3], f["com"], atol=1e-6)
        assert page.evaluate(_POS, V.NAMES["push"])[3] is False  # gone 0.5 s after the push
        n_exe = len(f["footsteps_executed"])
        assert page.evaluate(_POS, f"executed_{n_exe - 1}")[3] is True
        page.screenshot(path=str(tmp_path / "live2.png"))
        page.close()


def test_recorded_html_plays_offline(browser, spec, tmp_path):
    out = write_replay(fake_log(spec, 2.0), tmp_path / "walk.html")
    remote = []
    page = browser.new_page()

    def on_request(req):
        if not req.url.startswith(("file:", "data:", "blob:", "about:")):
            remote.append(req.url)

    page.on("request", on_request)
    page.goto(Path(out).as_uri())
    page.wait_for_function("typeof viewer !== 'undefined' && viewer.animator.actions.length > 0 && "
                           "viewer.scene.getObjectByName('trunk_0') !== undefined", timeout=30000)
    assert page.evaluate("viewer.animator.duration") > 1.9
    time.sleep(0.5)  # measured: let it play a moment, then pause before seeking
    page.evaluate("viewer.animator.pause()")

    def at(t):
        page.evaluate(f"viewer.animator.seek({t})")
        page.evaluate("viewer.render()")
        return page.evaluate(_POS, "trunk_0"), page.evaluate(_POS, V.NAMES["push"])

    (a, push_a), (b, push_b) = at(0.2), at(1.8)
    assert b[0] - a[0] > 0.3, (a, b)  # the trunk moves between two slider times
    assert push_a[3] is False
    (c, push_c) = at(0.6)
    assert push_c[3] is True  # the push arrow is animated too
    png = page.screenshot(path=str(tmp_path / "replay.png"))
    assert _pixel_variance(png) > 100.0
    page.evaluate("viewer.animator.reset(); viewer.animator.play()")  # the play button's action
    time.sleep(1.0)
    assert page.evaluate("viewer.animator.time") > 0.3
    assert not remote, f"the replay fetched {remote}"
    page.close()


# ---- the live view's controls (wbc-dcm run --viz), pressed in the page ------------------------------

SMALL = {"width": 640, "height": 360}  # the live runs share 2 cores with the software renderer: a small canvas
_STATE = "document.getElementById('wbc-state').textContent"
_TIME = "Number(document.getElementById('wbc-time').dataset.t)"
_COUNT_FRAMES = ("window.__frames = 0; "
                 "viewer.connection.addEventListener('message', () => { window.__frames += 1; })")




def _wait(page, expr: str, timeout: float = 60.0) -> None:
    page.wait_for_function(expr, timeout=timeout * 1000, polling=100)  # (not per animation frame: slow here)


def _live_run(tmp_path, *extra):
    """``wbc-dcm run flat --paused ...`` (held at its first frame until the page's Resume): the process,
    its page's URL and its output folder."""
    import subprocess
    import sys

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "wbc_dcm.cli", "run", "flat", "--paused", "--quiet", "--out", str(out),
                          "--port", str(free_port()), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if not line.startswith("viewer: "):
        p.kill()
        pytest.fail(f"no viewer line: {line!r} {p.communicate()[1][-2000:]}")
    return p, line.split()[1], out


def _finish(p, timeout: float = 180.0) -> str:
    try:
        stdout, stderr = p.communicate(timeout=timeout)
    except BaseException:
        p.kill()
        p.communicate()
        raise
    assert p.returncode == 0, stderr[-2000:]
    return stdout


def test_live_pause_stops_simulated_time_and_resume_restarts_it(browser, tmp_path):
    p, url, out = _live_run(tmp_path, "--realtime", "--duration", "2")
    page = browser.new_page()
    try:
        page.set_viewport_size(SMALL)
        page.goto(url)
        _wait(page, f"{_STATE} === 'paused'")  # --paused: held at the first frame
        page.evaluate(_COUNT_FRAMES)
        t0 = page.evaluate(_TIME)
        assert 0.0 < t0 < 0.05
        time.sleep(1.0)
        assert page.evaluate(_TIME) == t0 and page.evaluate("window.__frames") == 0
        page.select_option("#wbc-speed", "0.5")  # (half speed: time to press Pause well before the end)
        _wait(page, "document.getElementById('wbc-speed').value === '0.5'")
        page.click("#wbc-pause")  # Resume
        _wait(page, f"{_STATE} === 'running' && {_TIME} > {t0} + 0.2")
        assert page.evaluate("window.__frames") > 0
        page.click("#wbc-pause")  # Pause
        _wait(page, f"{_STATE} === 'paused'")
        time.sleep(0.3)  # (a frame sent before the pause may still be on its way: the scene has its own socket)
        t1, n1, trunk1 = page.evaluate(_TIME), page.evaluate("window.__frames"), page.evaluate(_POS, "trunk_0")
        assert t0 + 0.2 < t1 < 2.0
        time.sleep(1.0)
        assert page.evaluate(_TIME) == t1  # simulated time stands still
        assert page.evaluate("window.__frames") == n1  # and no frame arrives
        assert page.evaluate(_POS, "trunk_0") == trunk1
        page.select_option("#wbc-speed", "max")
        _wait(page, "document.getElementById('wbc-speed').value === 'max'")
        page.click("#wbc-pause")  # Resume, as fast as it runs, to the end
        _wait(page, f"{_STATE}.startsWith('ended')")
        assert page.evaluate(_TIME) > t1
        _finish(p)
    finally:
        page.close()
        if p.poll() is None:
            p.kill()
            p.communicate()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sim_time"] == pytest.approx(2.0, abs=0.01) and summary["pushes"] == []


def test_live_push_button_lands_in_the_summary_and_the_log(browser, tmp_path):
    p, url, out = _live_run(tmp_path, "--duration", "1.5")
    page = browser.new_page()
    try:
        page.set_viewport_size(SMALL)
        page.goto(url)
        _wait(page, f"{_STATE} === 'paused'")
        assert page.locator("#wbc-push-body option").count() == 6  # the bodies a push may name
        t_page = float(page.get_attribute("#wbc-time", "data-t"))
        page.select_option("#wbc-push-direction", "270")  # -y
        page.fill("#wbc-push-impulse", "12")
        page.select_option("#wbc-push-body", "right_hip_roll")
        page.click("#wbc-push")
        _wait(page, "document.querySelectorAll('#wbc-pushes li').length === 1")
        assert page.inner_text("#wbc-pushes li") == f"12.0 N s towards 270 deg on right_hip_roll at t = {t_page:.3f} s"
        page.select_option("#wbc-speed", "max")
        _wait(page, "document.getElementById('wbc-speed').value === 'max'")
        page.click("#wbc-pause")  # Resume
        stdout = _finish(p)
    finally:
        page.close()
        if p.poll() is None:
            p.kill()
            p.communicate()
    (push,) = json.loads((out / "summary.json").read_text())["pushes"]
    assert push["time"] == t_page  # the time the page showed (the same float: both print shortest round-trip)
    assert push["body"] == "right_hip_roll_link" and push["duration"] == 0.01
    assert push["force"] == [0.0, -1200.0, 0.0] and push["impulse"] == pytest.approx(12.0)
    log = np.load(out / "log.npz")
    assert np.array_equal(log["pushes"], [[t_page, 0.01, 0.0, -1200.0, 0.0, 0.0, 0.0, 0.0]])
    t = log["t"]
    assert log["push_active"][(t >= t_page - 1e-9) & (t < t_page + 0.01 - 1e-9)].all()  # the ticks it acts on
    assert "push from the page: 12 N s towards 270 deg on right_hip_roll" in stdout
    assert "--set 'push=[{body = \"right_hip_roll\"" in stdout  # how to replay it


def test_viewer_open_to_the_network_shows_no_controls(browser, spec):
    """``--viz --host 0.0.0.0 --allow-remote`` (bound for a moment, on a free port): view-only."""
    import argparse
    import io

    from wbc_dcm.viz.commands import add_run_viz_args, frame_sink

    ap = argparse.ArgumentParser()
    add_run_viz_args(ap)
    port = free_port()
    args = ap.parse_args(["--viz", "--host", "0.0.0.0", "--allow-remote", "--port", str(port)])

    class Sc:
        terrain = None
        seed = 0
        pushes = ()

    geo = V.RobotGeometry(spec)
    q0, names = geo.standing_q(spec), list(geo.model.names[2:])
    on_frame, close = frame_sink(args, spec, Sc(), out=io.StringIO())
    page = browser.new_page()
    try:
        assert on_frame(fake_frame(spec, 0.0, q0, names)) == []
        page.set_viewport_size(SMALL)
        page.goto(f"http://127.0.0.1:{port}/static/")
        _wait(page, "typeof viewer !== 'undefined' && viewer.scene.getObjectByName('trunk_0') !== undefined")
        assert page.evaluate("document.querySelector('[id^=\"wbc-\"]')") is None  # no control at all
        opened = page.evaluate("""() => new Promise((done) => {
            const ws = new WebSocket('ws://' + location.host + '/wbc/control');
            ws.onopen = () => { ws.close(); done('open'); };
            ws.onerror = () => done('refused');
        })""")
        assert opened == "refused"  # no control socket to send to
        assert on_frame(fake_frame(spec, 1 / 30, q0, names)) == []
    finally:
        page.close()
        close()
