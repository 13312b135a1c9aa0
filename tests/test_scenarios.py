"""Scenario scripts from Python: dict overrides, lists of pushes, validation on replace, the
package's face, per-tick callbacks."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from wbc_dcm import ConfigError, load_scenario, simulate


def test_dict_overrides_are_validated_like_set_strings():
    a = load_scenario("push", {"push": {"force": [0, 2000, 0]}, "gait": {"step_length": 0.12}})
    b = load_scenario("push", ["push.force=[0, 2000, 0]", "gait.step_length=0.12"])
    assert a == dataclasses.replace(b, source=a.source)
    assert load_scenario("push", {"push.time": 7.0}).push.time == 7.0  # dotted keys too
    with pytest.raises(ConfigError, match="gait.step_length"):
        load_scenario("flat", {"gait": {"step_length": 5.0}})
    with pytest.raises(ConfigError, match="gait.stride: unknown key"):
        load_scenario("flat", {"gait": {"stride": 0.1}})


def test_replace_validates():
    sc = load_scenario("push")
    with pytest.raises(ConfigError, match="push.duration"):
        dataclasses.replace(sc.push, duration=-1.0)
    with pytest.raises(ConfigError, match="controller.mpc.horizon"):
        dataclasses.replace(sc.controller.mpc, horizon=0)
    with pytest.raises(ConfigError, match="controller.dt"):
        dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, dt=0.0015))


def test_a_list_of_pushes(tmp_path):
    sc = load_scenario("push", {"push": [{"time": 6.0, "force": [0, 2000, 0]}, {"time": 10.0, "force": [0, -1500, 0]}]})
    assert [p.time for p in sc.pushes] == [6.0, 10.0] and sc.push.time == 6.0  # a list replaces the file's push
    assert load_scenario("flat").pushes == ()
    assert load_scenario("push", ["push.enabled=false"]).pushes == ()  # the [push] table keeps its switch
    f = tmp_path / "two.toml"
    f.write_text('robot = "biped12"\n[[push]]\ntime = 3.0\nforce = [0, 1000, 0]\n[[push]]\ntime = 5.0\nduration = 0.02\n')
    two = load_scenario(str(f))
    assert [(p.time, p.duration) for p in two.pushes] == [(3.0, 0.01), (5.0, 0.02)]
    with pytest.raises(ConfigError, match=r"push\[1\].duration"):
        load_scenario(str(f), {"push": [{"time": 3.0}, {"time": 4.0, "duration": -1}]})


def test_two_pushes_from_a_script_both_act_and_the_robot_stays_up():
    pushes = [{"time": 6.0, "force": [0.0, 2000.0, 0.0]}, {"time": 10.0, "force": [0.0, -1500.0, 0.0]}]
    sc = load_scenario("push", {"push": pushes, "duration": 12.0})
    ticks = []
    res = simulate(sc, on_tick=lambda state: ticks.append(state.t))
    s, log = res.summary, res.log
    assert not s["fell"] and s["error"] is None, s["fall_reason"]
    assert len(ticks) == len(log["t"]) and ticks[-1] == pytest.approx(12.0, abs=0.006)
    assert [p["impulse"] for p in s["pushes"]] == pytest.approx([20.0, 15.0]) and s["push"] == s["pushes"][0]
    for p in s["pushes"]:
        during = (log["t"] > p["time"]) & (log["t"] <= p["time"] + 0.015)
        assert log["push_active"][during].any()
    assert log["push_active"].sum() == 4  # 10 ms each, logged at 200 Hz: 2 ticks each
    np.testing.assert_array_equal(log["pushes"][:, 0], [6.0, 10.0])


def test_on_tick_sees_measurement_decision_and_truth():
    seen = {}

    def on_tick(state):
        if not seen:
            seen.update(t=state.t, q=state.measurement.q.copy(), cop_cmd=state.report.cop_cmd.copy(),
                        com=state.truth["com"].copy())

    res = simulate(load_scenario("flat", {"duration": 0.05}), on_tick=on_tick)
    assert seen["t"] == pytest.approx(res.log["t"][0])
    np.testing.assert_array_equal(seen["com"], res.log["com"][0])
    np.testing.assert_array_equal(seen["cop_cmd"], res.log["cop_cmd"][0])


def test_import_stays_light():
    code = ("import sys, wbc_dcm; from wbc_dcm import load_scenario, simulate, load_robot;"
            "print('mujoco' in sys.modules, 'meshcat' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
