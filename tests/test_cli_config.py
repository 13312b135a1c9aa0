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
    assert sc.controller.step.dead_band == (0.08, 0.06) and sc.controller.compliance_ff == "auto"
    assert sc.controller.step.max_length == 0.35  # not in either table: the default
    sc = load_scenario("terrain", ['robot="talos"'])  # the scenario's own dead band wins
    assert sc.controller.step.dead_band == (0.12, 0.08)
    sc = load_scenario("flat", ['robot="talos"', "controller.step.dead_band=[0.1, 0.07]"])
    assert sc.controller.step.dead_band == (0.1, 0.07)
    # a scenario file of its own with a robot given by path
    from wbc_dcm.robot import load_robot

    robot_dir = tmp_path / "r"
    robot_dir.mkdir()
    src = load_robot("biped12").toml_path
    text = src.read_text().replace('urdf = "biped12.urdf"', f'urdf = "{src.parent / "biped12.urdf"}"')
    (robot_dir / "robot.toml").write_text(text + "\n[controller]\ncompliance_ff = 0.25\n")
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
    assert code == 2 and "not valid TOML" in err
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


# ---- bad input past the door (issue 17): exit 2, one line, before any work ---------------------


def _main(capsys, *args):
    """``wbc-dcm ARGS`` in this process: (status, stdout, stderr)."""
    from wbc_dcm.cli import main

    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation, kinematic walk or sampling of a plan fails the test: the checks come first."""
    import wbc_dcm.dcm_planner
    import wbc_dcm.kinematic_walk
    import wbc_dcm.sim

    def refuse(*a, **k):
        raise AssertionError("work started before the input was checked")

    for obj, name in ((wbc_dcm.sim, "simulate"), (wbc_dcm.kinematic_walk, "run_ik"),
                      (wbc_dcm.dcm_planner.DcmPlan, "dcm"), (wbc_dcm.dcm_planner.DcmPlan, "com")):
        monkeypatch.setattr(obj, name, refuse)


PROBES = [
    (["run", "flat", "--out", "{file}/x"], "--out", "a file is in the way"),
    (["run", "flat", "--out", "{file}"], "--out", "is a file"),
    (["run", "flat", "--out", "/proc/wbc-dcm"], "--out", "cannot write in /proc"),
    (["ik", "--scenario", "flat", "--out", "{file}/ik.npz"], "--out", "a file is in the way"),
    (["plan", "--scenario", "flat", "--out", "{file}/p.npz"], "--out", "a file is in the way"),
    (["plan", "--scenario", "flat", "--out", "{dir}"], "--out", "is a folder"),
    (["plan", "--scenario", "flat", "--out", "{tmp}/p.npz", "--plot", "{tmp}/x.foo"], "--plot", ".png"),
    (["run", "flat", "--record", "{file}/walk.html"], "--record", "a file is in the way"),
    (["run", "flat", "--duration", "inf"], "--duration", "finite"),
    (["run", "flat", "--duration", "nan"], "--duration", "finite"),
    (["run", "flat", "--duration", "1e-9"], "--duration", "controller tick"),
    (["run", "flat", "--duration", "1e9"], "--duration", "<= 600"),
    (["run", "flat", "--set", "gait.n_steps=1000"], "gait.n_steps", "more than a run's 600 s"),
    (["run", "flat", "--set", "push.enabled=true", "--set", "push.time=50", "--duration", "1"], "push.time",
     "ends after the run"),
    (["run", "push", "--set", "push.time=23.795"], "push.time", "ends after the run"),  # the plan ends at 23.8 s
    (["plan", "--scenario", "flat", "--dt", "inf"], "--dt", "finite"),
    (["plan", "--scenario", "flat", "--dt", "1e-300"], "--dt", ">= 0.0001"),
    (["plan", "--scenario", "flat", "--dt", "1e-6"], "--dt", ">= 0.0001"),
    (["plan", "--scenario", "flat", "--set", "gait.n_steps=1000", "--set", "gait.step_duration=5", "--dt", "0.001"],
     "--dt", "more than 1000000"),
    (["plan", "--scenario", "flat", "--robot", ""], "--robot", "empty"),
    (["plan", "--scenario", "flat", "--set", "gait.n_steps=1e308"], "gait.n_steps", "got 1e+308"),
    (["plan", "--scenario", "flat", "--set", "gait.n_steps=" + "9" * 300], "gait.n_steps", "<= 1000"),
    (["plan", "--scenario", "flat", "--set", "push.force=[0, 1e999, 0]"], "push.force", "finite"),
    (["plan", "--scenario", "flat", "--set", "terrain.kind=\"random\"", "--set", "terrain.size=[100, 100]"],
     "terrain.size", "more than 1000000"),
    (["plan", "--scenario", "flat", "--set", "terrain.kind=\"random\"", "--set", "terrain.cell=0.005", "--set",
      "terrain.correlation=10"], "terrain.correlation", "costs"),
    (["study", "ekf", "--workers", "-1"], "--workers", "1..64"),
    (["study", "push-map", "--set", "gait.n_stepz=3"], "gait.n_stepz", "unknown key"),
    (["bench", "--set", "gait.n_step=3"], "gait.n_step", "unknown key"),
    (["run", "flat", "--viz", "--host", "0.0.0.0"], "--host 0.0.0.0", "--allow-remote"),
    (["run", "flat", "--viz", "--host", "nosuch.invalid"], "--host", "not an IP address"),
]


@pytest.mark.parametrize("args, key, words", PROBES, ids=[" ".join(p[0][:4]) + f" [{i}]" for i, p in enumerate(PROBES)])
def test_probes_exit_2_with_one_line_before_any_work(tmp_path, capsys, no_work, args, key, words):
    (tmp_path / "file").write_text("a file")
    (tmp_path / "dir").mkdir()
    before = sorted(p.name for p in tmp_path.iterdir())
    args = [a.format(file=tmp_path / "file", dir=tmp_path / "dir", tmp=tmp_path) for a in args]
    code, out, err = _main(capsys, *args, *(["--out", str(tmp_path / "run")] if args[0] == "run" and "--out" not in args
                                             else []))
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) < 300, err
    assert key in lines[0] and words in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no folder made


def test_non_utf8_scenario_and_robot_files(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'robot = "biped12"\n\xff\xfe[gait]\n')
    code, _, err = _main(capsys, "plan", "--scenario", bad, "--out", tmp_path / "p.npz")
    assert code == 2 and "not UTF-8" in err and str(bad) in err and len(err.strip().splitlines()) == 1
    robot = _robot_copy(tmp_path, lambda t: t + "\n# \xff")
    robot.write_bytes(robot.read_text().encode("latin-1"))
    code, _, err = _main(capsys, "robots", "--robot", robot)
    assert code == 2 and "not UTF-8" in err and len(err.strip().splitlines()) == 1


def _robot_copy(tmp_path, edit, name="r"):
    """biped12's robot.toml (URDF by absolute path) after ``edit(text)``, in tmp_path/name/."""
    from wbc_dcm.robot import load_robot

    src = load_robot("biped12").toml_path
    d = tmp_path / name
    d.mkdir()
    text = src.read_text().replace('urdf = "biped12.urdf"', f'urdf = "{src.parent / "biped12.urdf"}"')
    (d / "robot.toml").write_text(edit(text))
    return d / "robot.toml"


ROBOT_EDITS = [
    (("right_foot = \"right_foot\"", "right_foot = \"right_foot\"\nhead = \"no_such_link\""), "[frames.head] link 'no_such_link' not found"),
    (("trunk = \"trunk\"", "trunk = { parent = \"trunk\", colour = 1 }"), "[frames.trunk.colour] unknown key"),
    (("[legs]", "[legs]\nmiddle = []"), "[legs.middle] unknown key"),
    (("kp = 3000.0 ", "kp = -3000.0 "), "[actuators.kp] must be in (0, 100000], got -3000"),
    (("kp = 3000.0 ", "kp = 1e9 "), "[actuators.kp] must be in (0, 100000]"),
    (("kv = 100.0 ", "kv = -1.0 "), "[actuators.kv] must be in [0, 10000]"),
    (("damping = 0.5 ", f"damping = {'9' * 400} "), "[actuators.damping] must be a finite number"),
    (("kv = 100.0 ", "kv = 100.0\nforce_limit = 0.0"), "[actuators.force_limit] must be in (0"),
    (("com_height = 0.78 ", "com_height = 1e300 "), "com_height"),  # the plan's LIPM height: exit 2 at once
]


@pytest.mark.parametrize("edit, words", ROBOT_EDITS, ids=[w.split("]")[0] for _, w in ROBOT_EDITS])
def test_bad_robot_toml_exits_2_with_one_line(tmp_path, capsys, edit, words):
    old, new = edit
    robot = _robot_copy(tmp_path, lambda t: t.replace(old, new, 1))
    assert old in robot.read_text().replace(new, old) and new in robot.read_text()
    code, out, err = _main(capsys, "plan", "--scenario", "flat", "--robot", robot, "--out", tmp_path / "p.npz")
    assert code == 2, (out, err)
    assert words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "p.npz").exists()


def test_robots_validates_one_robot_toml(tmp_path, capsys):
    code, out, _ = _main(capsys, "robots", "--robot", "talos")
    assert code == 0 and out.splitlines()[1].startswith("talos") and len(out.splitlines()) == 2
    robot = _robot_copy(tmp_path, lambda t: t.replace('name = "biped12"', 'name = "mine"'))
    code, out, _ = _main(capsys, "robots", "--robot", robot)
    assert code == 0 and out.splitlines()[1].startswith("mine")


def test_plan_out_is_the_file_written(tmp_path, capsys):
    """numpy's savez appends .npz to a name without it; the plan lands at exactly --out."""
    code, out, err = _main(capsys, "plan", "--scenario", "flat", "--set", "gait.n_steps=3", "--out", tmp_path / "p.dat")
    assert code == 0, err
    assert out.strip().endswith(f"-> {tmp_path / 'p.dat'}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.dat"] and "t" in np.load(tmp_path / "p.dat").files


def test_viewer_host_policy():
    """Loopback only unless --allow-remote; '' is loopback; a name fails at once (no lookup); the
    printed URL is the address listened on; the warning names the interfaces."""
    import argparse
    import time

    from wbc_dcm.errors import ConfigError, WbcError
    from wbc_dcm.viz.commands import check_args
    from wbc_dcm.viz.server import MeshcatServer, bind_address, listening_on

    def ns(**kw):
        return argparse.Namespace(**{"viz": True, "port": None, "record": None, "host": "127.0.0.1",
                                     "allow_remote": False, **kw})

    assert check_args(ns(host="")) == "127.0.0.1" and check_args(ns(host="localhost")) == "127.0.0.1"
    assert check_args(ns(host="::1")) == "::1" and bind_address("[::1]") == "::1"
    with pytest.raises(ConfigError, match="--allow-remote"):
        check_args(ns(host="0.0.0.0"))
    with pytest.raises(ConfigError, match="--allow-remote"):
        check_args(ns(host="::"))
    assert check_args(ns(host="0.0.0.0", allow_remote=True)) == "0.0.0.0"
    t0 = time.monotonic()
    with pytest.raises(WbcError, match="not an IP address"):
        check_args(ns(host="nosuch.invalid"))
    assert time.monotonic() - t0 < 1.0  # refused without a resolver round trip
    import socket

    names = [n for _, n in socket.if_nameindex()]
    assert listening_on("0.0.0.0").startswith("every IPv4 interface") and all(n in listening_on("0.0.0.0") for n in names)
    assert listening_on("127.0.0.1") == "127.0.0.1 only (loopback)"
    server = MeshcatServer(host="127.0.0.2")  # loopback, but not the default: the URL names it
    try:
        assert server.web_url == f"http://127.0.0.2:{server.port}/static/"
    finally:
        server.close()


def _fake_log_file(tmp_path, name="log.npz", **changes):
    from wbc_dcm.robot import load_robot
    from wbc_dcm.viz.replay import fake_log

    log = fake_log(load_robot("biped12"), duration=0.5)
    log.update(changes)
    for k in [k for k, v in log.items() if v is None]:
        del log[k]
    np.savez(tmp_path / name, **log)
    return tmp_path / name, log


@pytest.mark.parametrize("change, words", [
    (lambda log: {"qpos": log["qpos"][:, :5]}, "'qpos' has 5 columns"),
    (lambda log: {"t": np.zeros(0)}, "'t' must be a non-empty"),
    (lambda log: {"qpos": np.full_like(log["qpos"], np.nan)}, "'qpos' has 101 of 101 rows not finite"),
    (lambda log: {"t": log["t"][::-1].copy()}, "'t' must be finite and non-decreasing"),
    (lambda log: {"com": log["com"][:, :2]}, "'com' has shape (101, 2)"),
    (lambda log: {"terrain_heights": np.zeros((3, 3))}, "not all of terrain_heights"),
])
def test_replay_refuses_a_bad_log_with_one_line(tmp_path, capsys, change, words):
    from wbc_dcm.robot import load_robot
    from wbc_dcm.viz.replay import fake_log

    path, _ = _fake_log_file(tmp_path, **change(fake_log(load_robot("biped12"), duration=0.5)))
    code, out, err = _main(capsys, "replay", path, "--record", tmp_path / "walk.html")
    assert code == 2, (out, err)
    assert words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "walk.html").exists()


def test_replay_title_is_escaped(tmp_path):
    from wbc_dcm.viz.replay import write_replay

    path, log = _fake_log_file(tmp_path)
    out = write_replay(log, tmp_path / "a<b>&c.html")
    html = (tmp_path / "a<b>&c.html").read_text()
    assert out == str(tmp_path / "a<b>&c.html")
    assert "<title>wbc-dcm replay: a&lt;b&gt;&amp;c</title>" in html
