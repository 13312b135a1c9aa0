"""The viewer in a real browser: headless Chromium (Debian's /usr/bin/chromium) driven by Playwright.

Never downloads a browser (no ``playwright install``): skipped, with the reason, when
/usr/bin/chromium or the ``playwright`` package is missing. Synthetic frames and a short fake log,
so nothing here depends on the walking controller. Screenshots go to pytest's tmp dir.
"""

from __future__ import annotations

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
