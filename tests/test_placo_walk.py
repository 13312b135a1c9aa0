"""The reference walker (PlaCo's pattern generator, open loop) runs in the same plant and walks."""

import pytest

from wbc_dcm.config import load_scenario
from wbc_dcm.errors import ConfigError
from wbc_dcm.placo_walk import walk
from wbc_dcm.robot import load_robot


@pytest.fixture(scope="module")
def biped():
    return load_robot("biped12")


def test_placo_reference_walks_a_short_gait_with_replanning(biped):
    sc = load_scenario("flat", ["gait.n_steps=6"])
    r = walk(sc, biped, replan_dt=0.1)
    assert not r["fell"], r["fall_reason"]
    # 6 swings of 0.1 m, the last closing the feet: 0.5 m planned, walked open loop
    assert r["planned_distance"] == pytest.approx(0.5, abs=1e-9)
    assert 0.35 < r["distance"] < 0.65
    assert r["steps"] >= 6
    assert r["replans"] > 10 and r["replan_us"] > 0
    # the whole walk ran: 1.4 s start, 6 x 0.8 s, the end double support, the final settle
    assert r["sim_time"] > 1.4 + 6 * 0.8 + 1.5
    assert 0.0 < r["rms_dcm_error"] <= r["max_dcm_error"] < 0.2


def test_placo_reference_planned_once_matches_the_footsteps(biped):
    sc = load_scenario("flat", ["gait.n_steps=4"])
    r = walk(sc, biped, replan_dt=0.0)
    assert not r["fell"], r["fall_reason"]
    assert r["replans"] == 0 and r["replan_us"] is None
    assert r["planned_distance"] == pytest.approx(0.3, abs=1e-9)
    assert 0.2 < r["distance"] < 0.4


@pytest.mark.parametrize("sets, match", [
    (["terrain.kind=\"random\""], "flat ground"),
    (["gait.first_swing=\"left\""], "right foot first"),
])
def test_placo_reference_refuses_what_it_cannot_walk(biped, sets, match):
    with pytest.raises(ConfigError, match=match):
        walk(load_scenario("flat", sets), biped)


def test_placo_reference_walks_under_the_scenarios_push(biped):
    """The open-loop reference takes the scenario's pushes (its push map is measured beside ours):
    a hard shove fells it, the same walk unpushed does not."""
    base = ["gait.n_steps=8", "duration=8"]
    calm = walk(load_scenario("push", base + ["push.enabled=false"]), biped)
    shoved = walk(load_scenario("push", base + ["push.time=4.2", "push.force=[0, 8000, 0]"]), biped)
    assert not calm["fell"] and calm["steps_after_push"] is None
    assert shoved["fell"] and 4.2 < shoved["fall_time"] < 8


def test_placo_reference_refuses_a_negative_replan_period(biped):
    with pytest.raises(ConfigError, match="replan_dt"):
        walk(load_scenario("flat", ["gait.n_steps=2"]), biped, replan_dt=-1.0)


def test_bench_prints_the_issue_keys_and_the_reference():
    """``wbc-dcm bench --json``: one JSON object with the documented keys (figures, not asserted)."""
    import json
    import math

    from conftest import run_cli

    rc, out, err = run_cli("bench", "--only", "loop", "--only", "reference", "--json", "--duration", "1",
                           "--repeat", "1")
    assert rc == 0, err
    d = json.loads(out)
    for k in ("ekf_us", "mpc_us", "cop_loop_us", "wbc_us", "physics_us", "loop_rtf", "physics_rtf", "loop_over_physics",
              "reference_rtf", "reference_once_rtf", "reference_replan_us", "loop_vs_reference"):
        assert isinstance(d[k], float) and math.isfinite(d[k]) and d[k] > 0, k
    assert d["loop_vs_reference"] == d["loop_rtf"] / d["reference_rtf"]
    # the reference walks the whole flat gait open loop: 22 swings, about 2.1 m
    assert d["reference_steps"] >= 22 and 1.8 < d["reference_distance"] < 2.4


def test_bench_refuses_a_bad_repeat():
    from conftest import run_cli

    rc, out, err = run_cli("bench", "--only", "loop", "--repeat", "0")
    assert rc == 2 and "--repeat" in err and len(err.strip().splitlines()) == 1
