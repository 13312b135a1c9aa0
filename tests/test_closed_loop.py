"""Short closed-loop runs in MuJoCo: the biped walks, the run is deterministic, bad states raise."""

import json

import numpy as np
import pytest

from conftest import run_cli
from wbc_dcm.config import load_scenario
from wbc_dcm.robot import load_robot
from wbc_dcm.sim import simulate


@pytest.fixture(scope="module")
def flat_short():
    sc = load_scenario("flat", ["gait.n_steps=6"])
    return simulate(sc, load_robot("biped12"))


def test_short_flat_walk_stays_upright_and_advances(flat_short):
    s, log = flat_short.summary, flat_short.log
    assert not s["fell"], s["fall_reason"]
    # 6 swings, the last closing the feet: 0.5 m planned; touchdowns counted from the true sole forces
    assert s["steps"] >= 6
    assert 0.4 < s["distance"] < 0.8
    assert s["max_dcm_error"] < 0.08
    assert s["estimation_rmse"] < 0.05
    assert np.degrees(log["tilt"]).max() < 10
    # every logged array is finite where it must be
    for k in ("qpos", "com", "dcm", "dcm_est", "dcm_ref", "cop_ref", "cop_cmd"):
        assert np.all(np.isfinite(log[k])), k
    assert log["qpos"].shape[1] == 7 + 12
    assert np.allclose(np.linalg.norm(log["qpos"][:, 3:7], axis=1), 1.0)
    assert len(log["t"]) >= 100 * log["t"][-1] - 1  # at least 100 Hz


def test_the_standing_start_is_calm(flat_short):
    """Before the first lift-off (1.58 s) the CoP command moves smoothly, and over the first 0.5 s
    (before the weight shifts) both soles stay loaded. With the EKF's old initial velocity spread
    (0.2 m/s) the command alternated +-95 mm from tick to tick over the first 35 ms and both soles
    left the ground (measured: 145 mm jumps, fz 0)."""
    log = flat_short.log
    t = log["t"]
    assert log["fz"][t < 0.5].min() > 250.0  # measured 333 N: each sole carries nearly half the weight
    assert np.abs(np.diff(log["cop_cmd"][t < 1.5], axis=0)).max() < 0.01  # measured 3.7 mm per tick
    assert flat_short.summary["min_cop_margin"] > 0.02  # measured 39.6 mm


def test_touchdowns_follow_the_footsteps(flat_short):
    log = flat_short.log
    td = log["touchdowns"]
    fs = log["footsteps_planned"]
    landed = fs[2:]  # the controller's footsteps after each measured landing
    for row in landed:
        d = np.min(np.linalg.norm(td[:, 1:3] - row[1:3], axis=1))
        assert d < 0.03, row  # a true touchdown within 3 cm of where the controller put the foot


def test_same_seed_same_log_bit_for_bit():
    sc = load_scenario("flat", ["duration=1.5"])
    a = simulate(sc, load_robot("biped12")).log
    b = simulate(sc, load_robot("biped12")).log
    for k in ("qpos", "com", "dcm_est", "cop_cmd"):
        assert np.array_equal(a[k], b[k]), k
    c = simulate(load_scenario("flat", ["duration=1.5", "seed=7"]), load_robot("biped12")).log
    assert not np.array_equal(a["dcm_est"], c["dcm_est"])  # the seed drives the sensor noise


def test_the_zmp_baseline_repeats_bit_for_bit_in_one_process():
    """A sweep worker runs many scenarios in one process: a run must not depend on what ran before
    it. The ZMP baseline's QP (proxsuite's iterate depended on where its arrays sat in memory) is
    run three times, the heap moved on between runs."""
    sc = load_scenario("flat", ["duration=1.0", 'controller.mpc.kind="zmp_fixed"'])
    rng, held, logs = np.random.default_rng(0), [], []
    for _ in range(3):
        held.append([bytearray(int(rng.integers(1, 5000))) for _ in range(20)])
        logs.append(simulate(sc, load_robot("biped12")).log)
    for log in logs[1:]:
        for k in ("qpos", "cop_cmd", "com_cmd"):
            assert np.array_equal(logs[0][k], log[k]), k


def test_nan_measurement_raises_state_error():
    from wbc_dcm.controller import WalkingController
    from wbc_dcm.errors import StateError
    from wbc_dcm.plant import MujocoPlant

    sc = load_scenario("flat")
    spec = load_robot("biped12")
    ctrl = WalkingController(sc, spec)
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(0))
    plant.start(ctrl.initial_q(), ctrl.robot.model, 0.0)
    m = plant.measure()
    m.q[3] = np.nan
    with pytest.raises(StateError, match="encoder|q"):
        ctrl.step(m)
    with pytest.raises(StateError):
        plant.step(np.full(12, np.nan))


def test_cli_run_writes_log_summary_plots(tmp_path):
    out = tmp_path / "run"
    code, stdout, err = run_cli("run", "flat", "--duration", "2", "--out", str(out), "--quiet")
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    for k in ("fell", "fall_time", "steps", "distance", "mass", "push", "max_dcm_error", "min_cop_margin",
              "estimation_rmse", "wall_time", "real_time_factor"):
        assert k in s, k
    assert s["fell"] is False and s["push"] is None and 70 < s["mass"] < 76
    log = np.load(out / "log.npz")
    for k in ("t", "qpos", "com", "dcm", "dcm_est", "dcm_ref", "cop", "cop_ref", "touchdowns",
              "footsteps_planned", "footsteps_executed"):
        assert k in log.files, k
    assert log["com"].shape[1] == 3 and log["dcm"].shape[1] == 2 and log["touchdowns"].shape[1] == 4
    assert (out / "plots.png").stat().st_size > 20000
    assert "upright" in stdout and "steps" in stdout


def test_cli_run_bad_input_exits_2(tmp_path):
    code, _, err = run_cli("run", "flat", "--duration", "-1", "--out", str(tmp_path / "x"))
    assert code == 2 and "--duration" in err
    code, _, err = run_cli("run", "flat", "--set", "controller.dt=0.0015", "--out", str(tmp_path / "x"))
    assert code == 2 and "controller.dt" in err


def test_fall_is_detected_and_reported():
    """A 200 N s shove must stop the run early with a reason: a detected fall, or the estimator
    refusing a state that is no longer walking (never a silent continuation)."""
    sc = load_scenario("push", ["push.time=2.5", "push.force=[0, 20000, 0]", "duration=5"])
    s = simulate(sc, load_robot("biped12")).summary
    assert s["stop_time"] is not None and 2.5 <= s["stop_time"] < 5
    assert (s["fell"] and s["fall_reason"] and s["fall_time"] == s["stop_time"]) or s["error"]


def _run_controller(sc, spec, ticks: int, settle: float = 0.3):
    """A controller and its plant run by hand for ``ticks`` ticks (to look at its parts)."""
    from wbc_dcm.controller import WalkingController
    from wbc_dcm.plant import MujocoPlant

    ctrl = WalkingController(sc, spec)
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(sc.seed))
    plant.start(ctrl.initial_q(), ctrl.robot.model, settle)
    reports = []
    for _ in range(ticks):
        reports.append(ctrl.step(plant.measure()))
        plant.step(reports[-1].ctrl, round(sc.controller.tick / sc.sim.dt))
    return ctrl, plant, reports


def test_weight_tuning_changes_the_mpc_weights_within_bounds():
    """controller.weight_tuning = true runs the paper's EKF over (q, s) (eqs. 29-30) in the loop."""
    sc = load_scenario("flat", ["controller.weight_tuning=true"])
    ctrl, _, _ = _run_controller(sc, load_robot("biped12"), 700)  # 3.5 s
    balance = ctrl.parts()["balance"]
    q, s = balance.tuner.weights
    assert (q, s) != (sc.controller.mpc.q, sc.controller.mpc.s)
    assert 0.1 <= q <= 100.0 and 0.01 <= s <= 10.0
    assert (balance.mpc.q, balance.mpc.s) == (q, s)


def test_true_cop_matches_the_contact_forces():
    """The logged true CoP (sole force-torque sensors, MujocoPlant.truth_series) equals the CoP of
    MuJoCo's contact forces on the flat floor, in double and in single support."""
    import mujoco

    from wbc_dcm.controller import WalkingController
    from wbc_dcm.plant import MujocoPlant

    sc = load_scenario("flat")
    spec = load_robot("biped12")
    ctrl = WalkingController(sc, spec)
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(0))
    plant.start(ctrl.initial_q(), ctrl.robot.model, 0.3)
    checked = 0
    for k in range(400):  # standing, then the first weight shift and lift-off under the controller
        out = ctrl.step(plant.measure())
        plant.step(out.ctrl, 5)
        if k % 40:
            continue
        m, d = plant.model, plant.data
        fn, pos = [], []
        f6 = np.zeros(6)
        for i in range(d.ncon):
            mujoco.mj_contactForce(m, d, i, f6)
            fn.append(f6[0])
            pos.append(d.contact.pos[i][:2])
        ref = np.average(np.array(pos), axis=0, weights=np.array(fn))
        cop = plant.truth_series([plant.sample()])["cop"][0]
        assert np.linalg.norm(cop - ref) < 2e-3, (k, cop, ref)
        checked += 1
    assert checked == 10


def test_zmp_mpc_baseline_runs_in_the_same_loop():
    """controller.mpc.kind = "zmp" swaps the DCM-MPC for the cart-table ZMP MPC (paper Fig. 10)."""
    base = ["gait.n_steps=4", "duration=5"]
    z = simulate(load_scenario("flat", base + ['controller.mpc.kind="zmp"']), load_robot("biped12"))
    d = simulate(load_scenario("flat", base), load_robot("biped12"))
    assert not z.summary["fell"], z.summary["fall_reason"]
    from wbc_dcm.balance import DcmMpcBalance, ZmpMpcBalance
    from wbc_dcm.controller import WalkingController

    spec = load_robot("biped12")
    assert isinstance(WalkingController(load_scenario("flat", ['controller.mpc.kind="zmp"']), spec).balance, ZmpMpcBalance)
    assert isinstance(WalkingController(load_scenario("flat"), spec).balance, DcmMpcBalance)
    assert z.summary["max_dcm_error"] < 0.08
    # its own command, continuous between its solves (every 4th tick, state integrated between)
    assert not np.allclose(z.log["cop_cmd"], d.log["cop_cmd"], atol=1e-4)
    assert np.abs(np.diff(z.log["cop_cmd"], axis=0)).max() < 0.02
    code, _, err = run_cli("run", "flat", "--set", 'controller.mpc.kind="lqr"', "--duration", "1")
    assert code == 2 and "controller.mpc.kind" in err


def test_estimator_faster_than_the_control_period():
    """controller.estimator_dt = dt / 2: every step reads the sensors and runs the EKF; every
    second one decides (MPC, task stack), and the one in between holds its joint targets."""
    from wbc_dcm.controller import WalkingController
    from wbc_dcm.plant import MujocoPlant

    sc = load_scenario("flat", ["controller.dt=0.01", "controller.estimator_dt=0.005"])
    assert sc.controller.tick == 0.005
    spec = load_robot("biped12")
    ctrl = WalkingController(sc, spec)
    assert ctrl.estimator.dt == 0.005 and ctrl.ticks_per_decision == 2
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(0))
    plant.start(ctrl.initial_q(), ctrl.robot.model, 0.3)
    calls = {"ekf": 0, "stack": 0}
    ekf_step, stack_solve = ctrl.estimator.step, ctrl.stack.solve

    def counted(name, f):
        def g(*a, **k):
            calls[name] += 1
            return f(*a, **k)
        return g

    ctrl.estimator.step, ctrl.stack.solve = counted("ekf", ekf_step), counted("stack", stack_solve)
    outs = []
    for _ in range(240):  # 1.2 s: standing, the weight shift, the first lift-off
        out = ctrl.step(plant.measure())
        plant.step(out.ctrl, 5)
        outs.append(out)
    assert calls == {"ekf": 240, "stack": 120}
    for a, b in zip(outs[0::2], outs[1::2]):
        assert b.ctrl is a.ctrl and b.cop_cmd is a.cop_cmd  # held between control periods
        assert not np.array_equal(a.dcm_est, b.dcm_est)  # a new estimate every tick
    r = simulate(load_scenario("flat", ["controller.dt=0.01", "controller.estimator_dt=0.005", "gait.n_steps=4"]), spec)
    assert not r.summary["fell"], r.summary["fall_reason"]
    assert np.allclose(np.diff(r.log["t"]), 0.005)  # logged every tick


def test_talos_walks_a_short_flat_gait_with_its_robot_settings():
    """Talos with the gains its model gives (no gain in its robot.toml) and its 6 cm lateral dead band."""
    sc = load_scenario("flat", ['robot="talos"', "gait.n_steps=6"])
    assert sc.controller.compliance_ff == "auto" and sc.controller.step_adaptation
    s = simulate(sc, load_robot("talos")).summary
    assert not s["fell"], s["fall_reason"]
    assert s["steps"] >= 6 and 0.35 < s["distance"] < 0.7
    assert s["adaptations"] == 0  # on flat ground its band holds the adaptation back


def test_a_tipping_sole_does_not_set_the_attitude():
    """The -25 N s push of the ladder puts the stance sole's CoP on its outer edge, and the sole
    tips: with ``estimator.attitude_edge_margin`` its footstep orientation stops correcting the
    attitude filter, and the estimated DCM follows the true one better over the 0.35 s after the
    push (lateral error, mean 26 against 38 mm measured on seed 0)."""
    errs = {}
    for margin in (0.0, 0.02):
        sc = load_scenario("push", ["push.force=[0, -2500, 0]", "duration=9.4",
                                    f"controller.estimator.attitude_edge_margin={margin}"])
        log = simulate(sc, load_robot(sc.robot)).log
        t = np.asarray(log["t"])
        m = (t > 9.05) & (t < 9.4)
        errs[margin] = float(np.mean(np.abs(np.asarray(log["dcm_est"])[m, 1] - np.asarray(log["dcm"])[m, 1])))
    assert errs[0.02] < 0.8 * errs[0.0], errs


@pytest.fixture(scope="module")
def twelve_steps():
    """12 flat steps on seeds 0-3: each sole's last footstep as the controller believes it (side,
    x, y, z, yaw rows of ``footsteps_planned``) and the true sole at the end of the walk."""
    out = []
    for seed in range(4):
        log = simulate(load_scenario("flat", [f"seed={seed}", "gait.n_steps=12"]), load_robot("biped12")).log
        table, k = log["footsteps_planned"], len(log["t"]) - 1
        for side in (0, 1):
            out.append((table[table[:, 0] == side][-1], log["feet_pos"][k, side], log["feet_yaw"][k, side]))
    return out


def test_the_believed_heading_follows_the_true_one(twelve_steps):
    """The gyro's yaw bias (calibrated on the standing start, :mod:`wbc_dcm.attitude`) no longer
    turns the controller's world away from the true one: after 12 flat steps each sole's footstep
    heading against the sole's true heading, mean over seeds 0-3 measured 0.13 degrees (0.06, 0.07,
    0.21, 0.19); without the calibration 0.29 (0.35, 0.21, 0.03, 0.56)."""
    errs = [abs(np.degrees(believed[4] - yaw)) for believed, _, yaw in twelve_steps]
    assert np.mean(errs) < 0.2, errs


def test_the_believed_footsteps_stand_where_the_soles_do(twelve_steps):
    """A settling landing is measured from the old stance sole only while that sole carries at
    least the landed one's load (:meth:`WalkingController._follow_landing`): after 12 flat steps
    each sole's footstep against the true sole, mean distance over seeds 0-3 measured 1.99 mm
    (seed 2's 3.6 / 3.4 the largest); measured through the whole settle window, 2.53 (seed 2: 5.4 / 5.2)."""
    errs = [1e3 * float(np.linalg.norm(believed[1:3] - true[:2])) for believed, true, _ in twelve_steps]
    assert np.mean(errs) < 2.25, errs


def test_a_landing_that_settles_into_the_final_stance_replans():
    """The last landing's settle window (``controller.swing.settle_time``, up to 2 s) may end in the
    final stance, where one CoP is left: the replan then starts from the last transfer (it raised
    "a DCM plan needs at least two steps" at 5.5 s)."""
    s = simulate(load_scenario("flat", ["controller.swing.settle_time=1.0", "gait.n_steps=4"]), load_robot("biped12")).summary
    assert s["error"] is None and not s["fell"] and s["steps"] == 4, s
