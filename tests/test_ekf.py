"""Tests of wbc_dcm.ekf and wbc_dcm.attitude against the simulator's truth.

A short closed-loop walk in MuJoCo (the plant's noise and biases of the flat scenario) records,
tick by tick, what the estimator was given and the truth at the same instant; the EKF's CoM and
DCM and the attitude filter's orientation are compared with the truth, and the recorded inputs are
replayed through the raw estimator and the other pendulum model. Besides: the Jacobians against
finite differences, guards, and the paper's weight tuner (eqs. 29-30) limited to what it provably
does (its Jacobian is that of the unconstrained MPC law, its weights stay in their bounds).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.attitude import AttitudeFilter
from wbc_dcm.config import EstimatorConfig, load_scenario
from wbc_dcm.ekf import DcmEkf, RawEstimator, WeightTuner
from wbc_dcm.errors import StateError
from wbc_dcm.lipm import GRAVITY
from wbc_dcm.mpc import unconstrained_gain

SEEDS = (0, 1, 2)
DURATION = 6.0  # s: the 1.4 s standing start and about six steps
SKIP = 0.5  # s of start-up transient left out of the error figures


def _walk(spec, seed: int) -> dict:
    """A closed-loop flat walk of DURATION s; per tick the estimator's inputs and output, the
    attitude filter's and the true trunk orientation, and the true CoM and its velocity at the
    measurement's instant."""
    from wbc_dcm.controller import WalkingController
    from wbc_dcm.plant import MujocoPlant
    from wbc_dcm.sim import SETTLE

    sc = load_scenario("flat", [f"seed={seed}"])
    ctrl = WalkingController(sc, spec)
    plant = MujocoPlant(spec, sc.noise, np.random.default_rng(sc.seed), dt=sc.sim.dt)
    plant.start(ctrl.initial_q(), ctrl.robot.model, SETTLE)
    rec = {k: [] for k in ("t", "inputs", "com", "dcm", "att", "att_true", "com_true", "vel_true")}
    est_step = ctrl.estimator.step

    def step(*args, **kwargs):
        e = est_step(*args, **kwargs)
        rec["inputs"].append((args, kwargs))
        rec["com"].append(e.com)
        rec["dcm"].append(e.dcm)
        return e

    ctrl.estimator.step = step
    n_sub = round(sc.controller.tick / sc.sim.dt)
    row = plant._row
    while plant.t < DURATION:
        smp = plant.sample()  # the truth now, when the sensors are read
        rec["t"].append(plant.t)
        rec["com_true"].append(smp[row["com"]])
        rec["vel_true"].append(smp[row["com_vel"]])
        rec["att_true"].append(pin.Quaternion(*plant._quat_view).normalized().toRotationMatrix())  # (w, x, y, z)
        out = ctrl.step(plant.measure())
        rec["att"].append(ctrl.sensing.attitude.R)
        plant.step(out.ctrl, n_sub)
    out = {k: np.array(v) for k, v in rec.items() if k != "inputs"}
    out.update(inputs=rec["inputs"], omega=ctrl.omega, dt=ctrl.estimator.dt, gyro_bias=plant.gyro_bias.copy(),
               config=sc.controller.estimator)
    out["dcm_true"] = out["com_true"][:, :2] + out["vel_true"][:, :2] / ctrl.omega
    return out


@pytest.fixture(scope="module")
def walks(biped):
    return {s: _walk(biped, s) for s in SEEDS}


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def _replay(w: dict, est) -> np.ndarray:
    """The DCM estimates of ``est`` fed the recorded inputs (reset as the controller does)."""
    (c0, p_ft, valid, _, p_cmd), kw0 = w["inputs"][0]
    est.reset(c0, com_vel0=np.zeros(3), cop0=p_ft if valid else p_cmd, **kw0)
    return np.array([est.step(*args, **kwargs).dcm for args, kwargs in w["inputs"]])


# ---------------------------------------------------------------------------- against the truth
@pytest.mark.parametrize("seed", SEEDS)
def test_ekf_tracks_the_simulators_truth(walks, seed):
    """Measured (seeds 0-2, 0.5-6 s of a flat walk): DCM rms 8.3-15.8 mm, CoM rms 5.2-10.5 mm;
    both mostly the attitude filter's tilt error carried over the 0.8 m legs (0.3-0.7 deg: 5-10 mm)."""
    w = walks[seed]
    m = w["t"] > SKIP
    assert _rms(w["dcm"][m] - w["dcm_true"][m]) < 0.022
    assert _rms(w["com"][m] - w["com_true"][m]) < 0.015


def test_ekf_removes_the_raw_estimators_jitter_on_the_same_data(walks, biped):
    """The recorded inputs through the raw estimator (finite differences): the tick-to-tick
    change of its DCM error is measured 20-22x the EKF's (0.37-0.40 mm); its rms error 1.6-1.8x the
    EKF's (both inherit the attitude filter's slow tilt error through the kinematic CoM)."""
    for w in walks.values():
        m = w["t"] > SKIP
        ekf = _replay(w, DcmEkf(w["dt"], w["config"]))
        np.testing.assert_allclose(ekf, w["dcm"], rtol=0, atol=1e-12)  # the replay is the closed loop's
        raw = _replay(w, RawEstimator(w["dt"], w["config"]))
        jitter = [_rms(np.diff(e[m] - w["dcm_true"][m], axis=0)) for e in (ekf, raw)]
        assert jitter[0] < 0.0008
        assert jitter[1] > 10.0 * jitter[0]


def test_pendulum_models_agree_on_flat_ground(walks):
    """On flat ground CoP height and anchor height coincide and c_z'' averages out: the two
    pendulum models' DCM errors (replayed on the same data, 4.5-5.2 mm rms) differ little (measured
    1.4-2.7 %)."""
    for w in walks.values():
        m = w["t"] > SKIP
        errs = [_rms(_replay(w, DcmEkf(w["dt"], dataclasses.replace(w["config"], pendulum=p)))[m] - w["dcm_true"][m])
                for p in ("variable", "fixed")]
        assert abs(errs[0] - errs[1]) < 0.04 * errs[1]


@pytest.mark.parametrize("seed", SEEDS)
def test_attitude_filter_against_the_true_trunk_orientation(walks, seed):
    """Gyro + accelerometer + the standing sole (controller.estimator.attitude_kinematic): the tilt
    error and the yaw error at the end of the 6 s walk, against the plant's true trunk orientation.
    The yaw follows the feet, not the gyro's unobserved vertical bias (bias_z t, 0.23-0.44 deg on
    these seeds, is what gyro and accelerometer alone drift by)."""
    w = walks[seed]
    m = w["t"] > SKIP
    z_err = np.arccos(np.clip(np.einsum("ki,ki->k", w["att"][:, 2], w["att_true"][:, 2]), -1, 1))  # R^T e_z
    assert np.degrees(np.sqrt(np.mean(z_err[m] ** 2))) < 0.35  # measured 0.18-0.20 deg on seeds 0-2
    R_err = np.einsum("kji,kjl->kil", w["att_true"], w["att"])  # true^T estimate, trunk frame
    yaw_err = np.arctan2(R_err[-1, 1, 0], R_err[-1, 0, 0])
    assert abs(yaw_err) < np.radians(0.3)  # measured 0.06-0.12 deg


# ---------------------------------------------------------------------------- the model
@pytest.mark.parametrize("pendulum", ["variable", "fixed"])
def test_jacobians_match_finite_differences(pendulum):
    ekf = DcmEkf(0.005, EstimatorConfig(pendulum=pendulum), z_ground=0.02)
    ekf.cop_z = 0.035
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = np.concatenate([rng.normal(0, 0.1, 2), [0.8 + rng.normal(0, 0.02)], rng.normal(0, 0.3, 3), rng.normal(0, 0.1, 2)])
        p_cmd, a_z = rng.normal(0, 0.1, 2), rng.normal(0, 1.0)
        eps = 1e-6
        A_fd = np.empty((8, 8))
        H_fd = np.empty((7, 8))
        for i in range(8):
            d = np.zeros(8)
            d[i] = eps
            A_fd[:, i] = (ekf.f(x + d, p_cmd, a_z) - ekf.f(x - d, p_cmd, a_z)) / (2 * eps)
            H_fd[:, i] = (ekf.h(x + d, a_z) - ekf.h(x - d, a_z)) / (2 * eps)
        np.testing.assert_allclose(ekf.process_jacobian(x, a_z), A_fd, atol=1e-8)
        np.testing.assert_allclose(ekf.measurement_jacobian(x, a_z), H_fd, atol=1e-6)


def test_pendulum_frequencies():
    """variable: (g + c_z'') / (c_z - p_z) with the CoP's height; fixed: g / (c_z - z_ground)."""
    var, fix = DcmEkf(0.005, EstimatorConfig(pendulum="variable")), DcmEkf(0.005, EstimatorConfig(pendulum="fixed"))
    for ekf in (var, fix):
        ekf.reset(np.array([0.0, 0.0, 0.8]), z_ground=0.02, cop_z=0.05)
    assert var.omega2(0.8, 0.5) == pytest.approx((GRAVITY + 0.5) / 0.75, rel=1e-14)
    assert fix.omega2(0.8, 0.5) == pytest.approx(GRAVITY / 0.78, rel=1e-14)
    assert var.omega2(0.8, -30.0) == pytest.approx(0.5 * GRAVITY / 0.75, rel=1e-14)  # a jolt: clipped
    # the DCM uses the static frequency at the support height
    assert var.estimate().omega == pytest.approx(np.sqrt(GRAVITY / 0.75), rel=1e-14)


def test_guards():
    for est in (DcmEkf(0.005), RawEstimator(0.005)):
        est.reset(np.array([0.0, 0.0, 0.8]))
        for name, args in (("c_kin", ([np.nan, 0.0, 0.8], np.zeros(2), True, np.zeros(3), np.zeros(2))),
                           ("a_imu", ([0.0, 0.0, 0.8], np.zeros(2), True, [0.0, np.inf, 0.0], np.zeros(2))),
                           ("p_cmd", ([0.0, 0.0, 0.8], np.zeros(2), True, np.zeros(3), [np.nan, 0.0]))):
            if name == "a_imu" and isinstance(est, RawEstimator):
                continue  # the raw estimator does not read the IMU
            with pytest.raises(StateError, match=f"non-finite {name}"):
                est.step(*args)
        # an invalid F/T CoP may be NaN: it is not used
        e = est.step(np.array([0.0, 0.0, 0.8]), np.array([np.nan, np.nan]), False, np.zeros(3), np.zeros(2))
        assert np.isfinite(e.dcm).all()
        with pytest.raises(StateError, match="height"):  # ground reported above the CoM
            est.step(np.array([0.0, 0.0, 0.8]), np.zeros(2), True, np.zeros(3), np.zeros(2), z_ground=0.9)


def test_raw_estimator_is_a_low_passed_finite_difference():
    rng = np.random.default_rng(13)
    dt, tau = 0.005, 0.02
    raw = RawEstimator(dt, EstimatorConfig(raw_tau_vel=tau))
    beta = 1.0 - np.exp(-dt / tau)
    c = np.array([0.0, 0.0, 0.8]) + np.cumsum(rng.normal(0, 1e-3, (50, 3)), axis=0)
    raw.reset(c[0])
    vel = np.zeros(3)
    for k in range(1, len(c)):
        e = raw.step(c[k], np.zeros(2), False, np.zeros(3), np.array([0.01, 0.02]))
        vel = vel + beta * ((c[k] - c[k - 1]) / dt - vel)
        np.testing.assert_allclose(e.com_vel, vel, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.dcm, c[k, :2] + vel[:2] / np.sqrt(GRAVITY / c[k, 2]), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(e.cop, [0.01, 0.02])


# ---------------------------------------------------------------------------- attitude filter
def test_attitude_filter_levels_a_still_tilted_trunk_and_learns_the_gyro_bias():
    """A still trunk at 3 deg roll, 2 deg pitch, with a gyro bias: started level, the filter
    reaches the tilt and the bias's horizontal part; the yaw error is the vertical bias's integral."""
    dt, bias = 0.005, np.array([2e-3, -1.5e-3, 1e-3])
    R_true = pin.rpy.rpyToMatrix(np.radians(3.0), np.radians(2.0), 0.4)
    f = AttitudeFilter(dt, kp=0.5, ki=0.05, acc_gate=2.0)
    f.reset(np.array([0.0, 0.0, GRAVITY]), yaw=0.4)  # wrongly level
    acc = R_true.T @ [0.0, 0.0, GRAVITY]
    T = 120.0
    for _ in range(int(T / dt)):
        f.update(bias, acc)
    assert np.degrees(np.arccos(min(1.0, f.R[2] @ R_true[2]))) < 0.01  # world z seen from the trunk
    up = R_true.T[:, 2]  # world z in the trunk frame: the unobservable bias direction
    np.testing.assert_allclose(f.bias - (f.bias @ up) * up, bias - (bias @ up) * up, atol=2e-5)
    R_err = f.R @ R_true.T  # world frame
    assert np.arctan2(R_err[1, 0], R_err[0, 0]) == pytest.approx(float(bias @ up) * T, rel=0.05)


def test_attitude_filter_starts_from_the_feet_when_it_uses_them():
    """Started with the standing feet's view of the trunk (R_kin), a filter that uses the feet
    begins there, not on the (here 1 degree off) accelerometer, and stays there while the feet
    hold it; without the feet it levels on the accelerometer."""
    R_true = pin.rpy.rpyToMatrix(np.radians(0.5), np.radians(-1.0), 0.2)
    acc = pin.rpy.rpyToMatrix(np.radians(1.0), 0.0, 0.0).T @ R_true.T @ [0.0, 0.0, GRAVITY]  # 1 degree off
    feet = AttitudeFilter(0.005, kp=0.1, ki=0.03, acc_gate=2.0, kinematic=1.0)
    feet.reset(acc, yaw=0.2, R_kin=R_true)
    np.testing.assert_allclose(feet.R, R_true, atol=1e-12)
    for _ in range(20):  # 0.1 s standing still
        feet.update(np.zeros(3), acc, R_true)
    assert np.degrees(np.arccos(min(1.0, feet.R[2] @ R_true[2]))) < 0.05  # (the accelerometer pulls at kp only)
    alone = AttitudeFilter(0.005, kp=0.1, ki=0.03, acc_gate=2.0, kinematic=0.0)
    alone.reset(acc, yaw=0.2, R_kin=R_true)
    assert np.degrees(np.arccos(min(1.0, alone.R[2] @ R_true[2]))) == pytest.approx(1.0, abs=0.01)


def test_attitude_filter_rejects_a_reading_it_cannot_level_on():
    f = AttitudeFilter(0.005, 0.1, 0.01, 2.0)
    with pytest.raises(StateError, match="level"):
        f.reset(np.array([0.0, 0.0, 0.1]), 0.0)


# ---------------------------------------------------------------------------- weight tuner
def test_weight_tuner_jacobian_is_the_unconstrained_laws():
    """Eqs. 29-30 against finite differences of the unconstrained law (eq. 25), which depends on
    q / s only (the Jacobian has rank 1: q dp/dq + s dp/ds = 0)."""
    omega, dt, n = np.sqrt(GRAVITY / 0.78), 0.04, 25
    tuner = WeightTuner(omega, dt, n, q0=2.0, s0=0.3)
    e = np.array([0.02, -0.01])
    theta = tuner.theta.copy()
    eps = 1e-6
    J_fd = np.empty((2, 2))
    for i in range(2):
        d = np.zeros(2)
        d[i] = eps
        J_fd[:, i] = (tuner.law(e, theta + d)[0] - tuner.law(e, theta - d)[0]) / (2 * eps)
    np.testing.assert_allclose(tuner.jacobian(e), J_fd, rtol=1e-5, atol=1e-9)
    k = unconstrained_gain(omega, dt, n, 2.0, 0.3)
    np.testing.assert_allclose(tuner.law(e)[:, 0], k * e[0], atol=1e-12)
    np.testing.assert_allclose(tuner.jacobian(e) @ theta, 0.0, atol=1e-10)


def test_weight_tuner_keeps_its_bounds():
    omega, dt, n = np.sqrt(GRAVITY / 0.78), 0.04, 20
    tuner = WeightTuner(omega, dt, n, q0=1.0, s0=0.1, q_bounds=(0.2, 20.0), s_bounds=(0.02, 2.0))
    rng = np.random.default_rng(11)
    for _ in range(200):  # large, random DCM errors push the weights against their bounds
        q, s = tuner.update(rng.normal(0, 0.05, 2), rng.normal(0, 0.05, 2))
        assert 0.2 <= q <= 20.0 and 0.02 <= s <= 2.0
    with pytest.raises(StateError):
        tuner.update(np.array([np.nan, 0.0]), np.zeros(2))


def test_estimator_settings_are_config_fields():
    from wbc_dcm.errors import ConfigError

    sc = load_scenario("flat", ["controller.estimator.sigma_acc=0.5", 'controller.estimator.pendulum="fixed"'])
    assert sc.controller.estimator.sigma_acc == 0.5 and sc.controller.estimator.pendulum == "fixed"
    assert load_scenario("flat").controller.estimator.sigma_acc == 0.3
    with pytest.raises(ConfigError, match="controller.estimator.sigma_acc"):
        load_scenario("flat", ["controller.estimator.sigma_acc=-1"])
    with pytest.raises(ConfigError, match="controller.estimator.pendulum"):
        load_scenario("flat", ['controller.estimator.pendulum="round"'])


def _standing_start(seed: int, duration: float, still: bool) -> tuple[float, float]:
    """A trunk swaying on still feet (1, 0.5, 0.3 degrees of roll, pitch, yaw at 0.6 Hz) with a gyro
    bias drawn as ``noise.gyro_bias`` (2 mrad/s), gyro noise 5e-3 rad/s and 1e-3 rad on the feet's
    view ``R_kin``, for ``duration`` s at 200 Hz. Returns the filter's error on the vertical bias and
    the bias itself (mrad/s)."""
    rng = np.random.default_rng(seed)
    dt, bias = 0.005, rng.normal(0.0, 2e-3, 3)
    amp, w = np.radians([1.0, 0.5, 0.3]), 2 * np.pi * 0.6

    def R_at(t):
        return pin.rpy.rpyToMatrix(0.0, 0.0, 0.3) @ pin.rpy.rpyToMatrix(*(amp * np.sin(w * t)))

    f = AttitudeFilter(dt, kp=0.3, ki=0.03, acc_gate=2.0, kinematic=1.0)
    f.reset(np.array([0.0, 0.0, GRAVITY]), 0.3, R_at(0.0))
    for k in range(round(duration / dt)):
        t0, t1 = k * dt, (k + 1) * dt
        gyro = pin.log3(R_at(t0).T @ R_at(t1)) / dt + bias + rng.normal(0.0, 5e-3, 3)
        acc = R_at(t1).T @ [0.0, 0.0, GRAVITY] + rng.normal(0.0, 0.05, 3)
        f.update(gyro, acc, R_at(t1) @ pin.exp3(rng.normal(0.0, 1e-3, 3)), still=still)
    up = f.R[2]
    return 1e3 * float((f.bias - bias) @ up), 1e3 * float(bias @ up)


def test_attitude_filter_calibrates_the_vertical_gyro_bias_on_a_standing_start():
    """On still feet the gyro's integral against the feet's view of the trunk gives its vertical
    (yaw) bias, which gravity cannot: after the 1.4 s standing start of the scenarios, measured
    0.1-0.6 mrad/s off on these seeds (biases 0.6-3.3 mrad/s; 0.8 at most over seeds 0-19); the
    Mahony integral alone has learnt almost none of it (its error is 98-99 % of the bias)."""
    for seed in range(5):
        err, bias = _standing_start(seed, 1.4, still=True)
        assert abs(err) < 0.8, (seed, err, bias)
        err_alone, _ = _standing_start(seed, 1.4, still=False)
        assert abs(err_alone) > 0.9 * abs(bias), (seed, err_alone, bias)
