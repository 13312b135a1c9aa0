"""Scenario loading, --set overrides, bad-input handling (exit 2, one line) and the plan export."""

import math

import numpy as np
import pytest

from conftest import run_cli
from wbc_dcm.config import load_scenario


def test_shipped_scenarios_have_the_papers_gait():
    for name in ("flat", "push", "terrain"):
        sc = load_scenario(name)
        g = sc.gait
        assert (g.step_duration, g.step_length, g.step_width) == (0.8, 0.10, 0.14)
        # the paper's 2.5 cm swing apex; the terrain scenario doubles it to clear +-5 cm ground
        assert g.swing_height == (0.05 if name == "terrain" else 0.025)
        assert g.n_steps >= 20
    push = load_scenario("push")
    assert push.push.enabled and push.push.time == 9.0 and push.push.duration == 0.01
    assert load_scenario("terrain").terrain.kind == "random"


def test_push_lands_mid_right_single_support(biped):
    from wbc_dcm.plan_export import make_plan

    sc = load_scenario("push")
    gait, plan = make_plan(sc, biped)
    swing = gait.swing_at(sc.push.time)
    assert swing is not None and swing.side == "left"  # right leg is the support
    assert gait.footsteps[swing.stance].side == "right"
    assert 0.5 * (swing.t_lift + swing.t_land) == pytest.approx(sc.push.time)
    assert gait.t_end > sc.push.time + 10


def test_set_overrides_are_toml_parsed():
    sc = load_scenario("flat", ["gait.step_length=0.15", "push.force=[0, 1500, 0]", "controller.ekf=false", "robot=talos"])
    assert sc.gait.step_length == 0.15 and sc.push.force == (0.0, 1500.0, 0.0)
    assert sc.controller.ekf is False and sc.robot == "talos"
    sc = load_scenario("flat", ["gait.n_steps=3"])
    assert isinstance(sc.gait.n_steps, int)


def test_controller_settings_robot_under_scenario_under_set(tmp_path):
    """ControllerConfig defaults < robot.toml [controller] < scenario file < --set."""
    sc = load_scenario("flat", ['robot="talos"'])
    assert sc.controller.compliance_ff == 0.35 and sc.controller.step.dead_band == (0.08, 0.06)
    assert sc.controller.step.max_length == 0.35  # not in either table: the default
    sc = load_scenario("terrain", ['robot="talos"'])  # the scenario's own dead band wins
    assert sc.controller.compliance_ff == 0.35 and sc.controller.step.dead_band == (0.12, 0.08)
    sc = load_scenario("flat", ['robot="talos"', "controller.compliance_ff=0.3"])
    assert sc.controller.compliance_ff == 0.3 and sc.controller.step.dead_band == (0.08, 0.06)
    # a scenario file of its own with a robot given by path
    from wbc_dcm.robot import load_robot

    robot_dir = tmp_path / "r"
    robot_dir.mkdir()
    src = load_robot("biped12").toml_path
    text = src.read_text().replace('urdf = "biped12.urdf"', f'urdf = "{src.parent / "biped12.urdf"}"')
    (robot_dir / "robot.toml").write_text(text.replace("compliance_ff = 0.2", "compliance_ff = 0.25"))
    scen = tmp_path / "s.toml"
    scen.write_text(f'robot = "{robot_dir}"\n[controller]\ncop_gain = 5.0\n')
    sc = load_scenario(str(scen))
    assert sc.controller.compliance_ff == 0.25 and sc.controller.cop_gain == 5.0
    scen.write_text(f'robot = "{robot_dir}"\n[controller]\ncompliance_ff = 0.1\n')
    assert load_scenario(str(scen)).controller.compliance_ff == 0.1


@pytest.mark.parametrize(
    "override, key, words",
    [
        ("gait.step_lenght=0.1", "gait.step_lenght", "valid keys"),
        ("gait.step_duration=-0.8", "gait.step_duration", ">="),
        ("gait.step_duration=nan", "gait.step_duration", "finite"),
        ("gait.step_duration=inf", "gait.step_duration", "finite"),
        ("gait.n_steps=0", "gait.n_steps", ">= 1"),
        ("gait.n_steps=2.5", "gait.n_steps", "integer"),
        ("gait.step_duration=\"fast\"", "gait.step_duration", "number"),
        ("controller.ekf=1", "controller.ekf", "true or false"),
        ("gait.first_swing=\"middle\"", "gait.first_swing", "one of"),
        ("push.force=[1, 2]", "push.force", "3 numbers"),
        ("gait=3", "gait", "table"),
        ("gait.step_width=0.1", "gait.step_width", "foot width"),
        ("controller.estimator_dt=0.003", "controller.estimator_dt", "divides"),
        ("controller.estimator_dt=0.0005", "controller.estimator_dt", "multiple of sim.dt"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, override, key, words):
    code, out, err = run_cli("plan", "--scenario", "flat", "--set", override, "--out", str(tmp_path / "p.npz"))
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert key in lines[0] and words in lines[0]
    assert not (tmp_path / "p.npz").exists()


def test_unknown_scenario_and_bad_file(tmp_path):
    code, _, err = run_cli("plan", "--scenario", "nowhere")
    assert code == 2 and "nowhere" in err and "flat" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[gait\nstep = ")
    code, _, err = run_cli("plan", "--scenario", str(bad))
    assert code == 2 and "invalid TOML" in err
    code, _, err = run_cli("plan", "--scenario", "flat", "--robot", "no_such_robot")
    assert code == 2 and "no_such_robot" in err


def test_scenario_name_beats_a_folder_of_that_name(tmp_path):
    (tmp_path / "flat").mkdir()  # e.g. the output folder of an earlier run
    code, _, err = run_cli("plan", "--scenario", "flat", "--out", str(tmp_path / "p.npz"), cwd=tmp_path)
    assert code == 0, err


def test_robot_name_beats_a_folder_of_that_name(tmp_path):
    (tmp_path / "talos").mkdir()  # e.g. a run's output folder
    code, _, err = run_cli("plan", "--scenario", "flat", "--robot", "talos", "--out", str(tmp_path / "p.npz"),
                           cwd=tmp_path)
    assert code == 0, err


def test_scenario_path_works(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('robot = "biped12"\n[gait]\nn_steps = 3\nstep_length = 0.05\n')
    sc = load_scenario(str(p))
    assert sc.name == "mine" and sc.gait.n_steps == 3


def test_help_has_examples():
    code, out, _ = run_cli("--help")
    assert code == 0 and "examples:" in out and "wbc-dcm plan --scenario flat" in out
    code, out, _ = run_cli("plan", "--help")
    assert code == 0 and "--set" in out and "example" in out


def test_plan_export_matches_equations(tmp_path):
    out = tmp_path / "plan.npz"
    code, stdout, err = run_cli("plan", "--scenario", "flat", "--out", str(out), "--plot", str(tmp_path / "p.png"))
    assert code == 0, err
    d = np.load(out)
    w = float(d["omega"])
    assert w == pytest.approx(math.sqrt(9.81 / float(d["com_height"])))
    t, dcm, cop = d["t"], d["dcm"], d["cop"]
    np.testing.assert_allclose(d["dcm_vel"], w * (dcm - cop), atol=1e-6)
    np.testing.assert_allclose(d["com_vel"], w * (dcm - d["com"]), atol=1e-6)
    r, t0, t1, eos = d["step_cop"], d["step_t0"], d["step_t1"], d["xi_eos"]
    assert len(r) == 22 + 2 and np.all(t1[:-1] == t0[1:]) and np.isinf(t1[-1])
    np.testing.assert_allclose(t1[1:-1] - t0[1:-1], 0.8)
    # eq. 9 recomputed from the exported r_i and t_i
    xi = r[-1].copy()
    for i in range(len(r) - 2, 0, -1):
        xi = r[i] + math.exp(-w * (t1[i] - t0[i])) * (xi - r[i])
        np.testing.assert_allclose(eos[i - 1], xi, atol=1e-9)
    # eq. 10 outside the blend windows, to 1e-6 m
    blend = d["blend"]
    inside = np.any((t[:, None] >= blend[None, :, 0]) & (t[:, None] <= blend[None, :, 1]), axis=1)
    i = np.searchsorted(t1, t, side="right")
    expected = np.where(
        (i < len(r) - 1)[:, None],
        r[i] + np.exp(w * (t - np.where(np.isfinite(t1[i]), t1[i], 0.0)))[:, None] * (eos[i] - r[i]),
        r[i],
    )
    assert (~inside).sum() > 0.5 * len(t)
    np.testing.assert_allclose(dcm[~inside], expected[~inside], atol=1e-6)
    assert (tmp_path / "p.png").stat().st_size > 10000
    assert d["footsteps"].shape[1] == 7
