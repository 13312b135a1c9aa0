"""``wbc-dcm reproduce``: the measures it adds, its output folder, and the quick report in a real browser.

The quick report runs ONCE for the module (``reproduce --quick``: seed 0, the push maps at mid
support on a two-rung ladder, one terrain seed, every section); its page is opened in headless Chromium (Debian's
/usr/bin/chromium through Playwright, never a downloaded browser; skipped with the reason when
either is missing).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from wbc_dcm import report as R

CHROMIUM = os.environ.get("WBC_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]
SECTION_TITLES = ("1. The paper's three simulations", "2. The ZMP baselines", "3. The real ZMP with and without the EKF",
                  "4. CoP realisation", "5. Push-recovery map", "6. Terrain seeds", "7. Every headline figure", "8. Timing")
IMAGES = ("fig7", "fig8", "fig9", "fig10", "fig11", "fig_cop", "fig_push_map", "fig_terrain")


# ---- the measures, against independent computations -------------------------------------------------


def _walk_log(n=400, dt=0.005, yaw=0.3):
    """A synthetic log: the left sole loaded throughout, the right one on alternate 0.5 s."""
    t = np.arange(n) * dt
    right = (np.floor(t / 0.5) % 2).astype(bool)
    fz = np.stack([np.full(n, 300.0), np.where(right, 300.0, 0.0)], axis=1)
    feet = np.zeros((n, 2, 3))
    feet[:, 0] = [0.3, 0.07, 0.0]
    feet[:, 1] = [0.4, -0.07, 0.0]
    rng = np.random.default_rng(3)
    cop = np.stack([0.3 + 0.02 * rng.standard_normal(n), 0.07 + 0.01 * rng.standard_normal(n)], axis=1)
    return {"t": t, "fz": fz, "feet_pos": feet, "feet_yaw": np.full((n, 2), yaw), "cop": cop,
            "cop_cmd": cop - np.array([0.004, -0.002])}


def test_cop_tracking_splits_single_and_double_support_and_leaves_out_contact_changes():
    from wbc_dcm.sim import CONTACT_CHANGE, support_masks

    log = _walk_log()
    out = R.cop_tracking(log)
    # the error is a constant (+4 mm, -2 mm) wherever it is measured
    for ph in ("ss", "ds"):
        assert out[f"cop_{ph}_mean_x"] == pytest.approx(0.004) and out[f"cop_{ph}_rms_x"] == pytest.approx(0.004)
        assert out[f"cop_{ph}_mean_y"] == pytest.approx(-0.002) and out[f"cop_{ph}_rms_y"] == pytest.approx(0.002)
    ss, ds = support_masks(log)
    t = log["t"]
    changes = np.arange(0.5, t[-1], 0.5)
    near = np.min(np.abs(t[:, None] - changes[None, :]), axis=1) <= CONTACT_CHANGE
    assert not np.any((ss | ds) & near)
    assert np.array_equal(ss | ds, ~near)  # every other sample is in one of them (one or two soles loaded)
    right = log["fz"][:, 1] > 0
    assert np.array_equal(ds, right & ~near)


def test_centre_line_offset_is_the_summary_measure():
    from wbc_dcm.sim import centre_line_offset, cop_metrics

    log = _walk_log()
    off = centre_line_offset(log)
    single = log["fz"][:, 1] == 0
    assert np.all(np.isnan(off[~single])) and np.all(np.isfinite(off[single]))
    # the sole's lateral axis, yawed: independent of the formula's arrangement
    lateral = np.array([-math.sin(0.3), math.cos(0.3)])
    expect = (log["cop"][single] - log["feet_pos"][single, 0, :2]) @ lateral
    assert np.allclose(off[single], expect)
    assert np.nanmean(np.abs(off)) == pytest.approx(cop_metrics(log, (0.22, 0.12))[1])


def test_differences_name_only_what_exceeds_the_seed_spread():
    up = [{"fell": False, "max_dcm_error": e} for e in (0.030, 0.034, 0.032)]
    down = [{"fell": True, "max_dcm_error": e} for e in (0.50, 0.61, 0.55)]
    close = [{"fell": False, "max_dcm_error": e} for e in (0.031, 0.036, 0.033)]
    text = R.Report._differences({("push", "dcm"): up, ("push", "zmp_fixed"): down, ("push", "zmp"): close})
    assert "dcm against zmp_fixed: falls 0 against 1" in text and "max DCM error" in text
    assert "against zmp:" not in text  # 3.1-3.6 cm against 3.0-3.4 cm: inside the spread
    assert R.Report._differences({("flat", "dcm"): up, ("flat", "zmp"): close}).startswith("No case")
    one = R.Report._differences({("flat", "dcm"): up[:1], ("flat", "zmp"): down[:1]})
    assert "one seed" in one


# ---- the command's checks, before any work -----------------------------------------------------------


def test_force_refuses_a_folder_that_is_not_a_report(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    code, _, err = run_cli("reproduce", "--quick", "--out", str(tmp_path / "mine"), "--force")
    assert code == 2 and "not a report folder" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "mine" / "thesis.tex").exists()
    code, _, err = run_cli("reproduce", "--quick", "--workers", "0", "--out", str(tmp_path / "r"))
    assert code == 2 and "--workers" in err and not (tmp_path / "r").exists()


# ---- the quick report ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "report"
    code, stdout, err = run_cli("reproduce", "--quick", "--out", str(out), "--workers", "2")
    assert code == 0, err[-3000:]
    return out, stdout


def test_quick_report_is_whole_and_self_contained(quick):
    out, stdout = quick
    assert sorted(p.name for p in out.parent.iterdir()) == ["report"]  # no temporary folder left beside it
    assert re.search(r"\[\d\d:\d\d\] every run done", stdout)  # progress printed as it went
    page = (out / "report.html").read_text()
    srcs = re.findall(r"<img[^>]* src='([^']*)'", page)
    assert len(srcs) == len(IMAGES) and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "http://" not in page and "https://" not in page  # nothing fetched
    md = (out / "report.md").read_text()
    for name in IMAGES:
        assert f"]({name}.png)" in md and (out / f"{name}.png").stat().st_size > 1000
    for title in SECTION_TITLES:
        assert f"## {title}" in md
    data = json.loads((out / "report.json").read_text())
    assert {"sims", "zmp", "ekf", "cop", "push_map", "terrain", "timing"} <= set(data)
    # the tables come from the runs: the flat run's summary in the JSON is the table's row
    flat = data["sims"]["flat"]
    assert f"| flat | `wbc-dcm run flat` | " in md and f"| {flat['steps']} | {flat['distance']:.2f} m |" in md


def test_quick_report_push_map_is_within_the_ladder_and_bounds_ordered(quick):
    out, _ = quick
    data = json.loads((out / "report.json").read_text())
    ours = data["push_map"]["dcm"]
    assert len(ours["table"]) == 4 * len(R.QUICK.phases)  # directions x phases
    for row in ours["table"]:
        assert row["with_adaptation"] in (0.0, *map(float, R.QUICK.ladder))
        assert row["lipm_one_step"] >= row["lipm_zero_step"] >= 0.0
    assert len(data["push_map"]["placo"]["table"]) == 4 * len(R.QUICK.phases)


@pytest.fixture(scope="module")
def page(quick):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no browser: {CHROMIUM} is missing (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install '.[browser]')")
    out, _ = quick
    profile = out.parent / "chromium-profile"
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, args=FLAGS, headless=True,
                                                   viewport={"width": 1280, "height": 900})
        try:
            pg = ctx.new_page()
            pg.goto((out / "report.html").as_uri())
            pg.wait_for_load_state("load")
            yield pg
        finally:
            ctx.close()
            shutil.rmtree(profile, ignore_errors=True)


@pytest.mark.browser
def test_quick_report_in_a_browser(page):
    headings = page.eval_on_selector_all("h2", "hs => hs.map(h => h.textContent)")
    for title in SECTION_TITLES:
        assert any(h.startswith(title) for h in headings), title
    sizes = page.eval_on_selector_all("img", "ims => ims.map(i => [i.complete, i.naturalWidth, i.naturalHeight])")
    assert len(sizes) == len(IMAGES)
    assert all(done and w > 0 and h > 0 for done, w, h in sizes)
    commands = page.eval_on_selector_all(
        "#headline table tbody tr", "rs => rs.map(r => { const c = r.cells[r.cells.length - 1].querySelector('code'); "
        "return c ? c.textContent : ''; })")
    assert len(commands) >= 20
    assert all(c.startswith("wbc-dcm ") for c in commands), [c for c in commands if not c.startswith("wbc-dcm ")]
