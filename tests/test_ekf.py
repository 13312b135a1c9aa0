"""Tests of wbc_dcm.ekf: EKF vs raw estimator on a simulated variable-height LIPM, convergence,
Jacobians, guards, and the MPC weight tuner (eqs. 29-30)."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_dcm.ekf import DcmEkf, RawEstimator, WeightTuner
from wbc_dcm.errors import StateError
from wbc_dcm.mpc import DcmMpc, unconstrained_gain

G = 9.81
Z0 = 0.78
DT = 0.001


def lipm_truth(duration=3.0, dt=DT, z_ground=0.0):
    """An exact variable-height LIPM trajectory: CoM chosen smooth, CoP = c - cddot/omega^2."""
    t = np.arange(0.0, duration, dt)
    wy, wx, wz = 2 * np.pi * 0.625, 2 * np.pi * 1.25, 2 * np.pi * 1.25
    c = np.stack([0.12 * t + 0.01 * np.sin(wx * t), 0.05 * np.sin(wy * t), Z0 + 0.01 * np.sin(wz * t)], 1)
    v = np.stack([0.12 + 0.01 * wx * np.cos(wx * t), 0.05 * wy * np.cos(wy * t), 0.01 * wz * np.cos(wz * t)], 1)
    a = np.stack([-0.01 * wx**2 * np.sin(wx * t), -0.05 * wy**2 * np.sin(wy * t), -0.01 * wz**2 * np.sin(wz * t)], 1)
    w2 = G / (c[:, 2] - z_ground)
    p = c[:, :2] - a[:, :2] / w2[:, None]
    dcm = c[:, :2] + v[:, :2] / np.sqrt(w2)[:, None]
    return t, c, v, a, p, dcm


def measurements(rng, c, a, p):
    n = len(c)
    c_kin = c + rng.normal(0.0, 2.5e-3, (n, 3)) + np.array([0.002, -0.001, 0.0])  # noise + model bias
    p_ft = p + rng.normal(0.0, 8e-3, (n, 2))
    valid = rng.random(n) > 0.1
    a_imu = a + rng.normal(0.0, 0.1, (n, 3))
    p_cmd = p + 0.005 * np.sin(np.arange(n) * DT * 7.0)[:, None]  # command != realised CoP
    return c_kin, p_ft, valid, a_imu, p_cmd


def run(est, meas, c0, v0=None):
    c_kin, p_ft, valid, a_imu, p_cmd = meas
    est.reset(c0, com_vel0=v0)
    out = []
    for k in range(len(c_kin)):
        e = est.step(c_kin[k], p_ft[k], bool(valid[k]), a_imu[k], p_cmd[k - 1] if k else p_cmd[0])
        out.append(e.dcm)
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ekf_beats_raw_estimator(seed):
    rng = np.random.default_rng(seed)
    t, c, v, a, p, dcm = lipm_truth()
    meas = measurements(rng, c, a, p)
    skip = 300  # ignore the first 0.3 s transient
    ekf = run(DcmEkf(DT), meas, c[0], v[0])
    raw = run(RawEstimator(DT), meas, c[0], v[0])
    rmse_ekf = np.sqrt(np.mean(np.sum((ekf[skip:] - dcm[skip:]) ** 2, axis=1)))
    rmse_raw = np.sqrt(np.mean(np.sum((raw[skip:] - dcm[skip:]) ** 2, axis=1)))
    assert rmse_ekf < 0.6 * rmse_raw
    assert rmse_ekf < 0.01  # under 1 cm with 2.5 mm kinematic noise and a 2 mm bias


def test_ekf_estimates_velocity_and_cop():
    rng = np.random.default_rng(5)
    t, c, v, a, p, dcm = lipm_truth(2.0)
    c_kin, p_ft, valid, a_imu, p_cmd = measurements(rng, c, a, p)
    ekf = DcmEkf(DT)
    ekf.reset(c[0], v[0])
    ev, ep = [], []
    for k in range(len(t)):
        e = ekf.step(c_kin[k], p_ft[k], bool(valid[k]), a_imu[k], p_cmd[k])
        ev.append(e.com_vel)
        ep.append(e.cop)
    ev, ep = np.array(ev)[300:], np.array(ep)[300:]
    assert np.sqrt(np.mean((ev[:, :2] - v[300:, :2]) ** 2)) < 0.03
    assert np.sqrt(np.mean((ep - p[300:]) ** 2)) < 0.006  # below the 8 mm F/T noise


def test_ekf_converges_from_wrong_initial_state():
    rng = np.random.default_rng(7)
    t, c, v, a, p, dcm = lipm_truth(1.5)
    meas = measurements(rng, c, a, p)
    wrong_c = c[0] + np.array([0.03, -0.03, 0.02])
    wrong_v = v[0] + np.array([0.2, -0.2, 0.0])
    est = run(DcmEkf(DT), meas, wrong_c, wrong_v)
    err = np.linalg.norm(est - dcm, axis=1)
    assert err[0] > 0.04
    assert np.max(err[800:]) < 0.02
    assert np.mean(err[800:]) < 0.008


def test_ekf_tracks_ground_height():
    # CoM 0.78 m above a ground at z = 0.05: omega must use the height above ground.
    rng = np.random.default_rng(8)
    t, c, v, a, p, dcm = lipm_truth(1.5, z_ground=0.05)
    c = c + [0.0, 0.0, 0.05]
    meas = measurements(rng, c, a, p)
    est = run(DcmEkf(DT, z_ground=0.05), meas, c[0], v[0])
    assert np.sqrt(np.mean(np.sum((est[300:] - dcm[300:]) ** 2, axis=1))) < 0.01


def test_jacobians_match_finite_differences():
    ekf = DcmEkf(0.005, z_ground=0.02)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = np.concatenate([rng.normal(0, 0.1, 2), [0.8 + rng.normal(0, 0.02)], rng.normal(0, 0.3, 3), rng.normal(0, 0.1, 2)])
        p_cmd = rng.normal(0, 0.1, 2)
        eps = 1e-6
        A_fd = np.empty((8, 8))
        H_fd = np.empty((7, 8))
        for i in range(8):
            d = np.zeros(8)
            d[i] = eps
            A_fd[:, i] = (ekf.f(x + d, p_cmd, 0.3) - ekf.f(x - d, p_cmd, 0.3)) / (2 * eps)
            H_fd[:, i] = (ekf.h(x + d) - ekf.h(x - d)) / (2 * eps)
        np.testing.assert_allclose(ekf.process_jacobian(x), A_fd, atol=1e-7)
        np.testing.assert_allclose(ekf.measurement_jacobian(x), H_fd, atol=1e-6)


def test_nan_raises_state_error():
    for est in (DcmEkf(DT), RawEstimator(DT)):
        est.reset(np.array([0.0, 0.0, Z0]))
        with pytest.raises(StateError, match="non-finite"):
            est.step(np.array([np.nan, 0.0, Z0]), np.zeros(2), True, np.zeros(3), np.zeros(2))
    ekf = DcmEkf(DT)
    ekf.reset(np.array([0.0, 0.0, Z0]))
    with pytest.raises(StateError, match="non-finite"):
        ekf.step(np.array([0.0, 0.0, Z0]), np.zeros(2), True, np.array([0.0, np.inf, 0.0]), np.zeros(2))
    # an invalid F/T CoP may be NaN: it is not used
    e = ekf.step(np.array([0.0, 0.0, Z0]), np.array([np.nan, np.nan]), False, np.zeros(3), np.zeros(2))
    assert np.isfinite(e.dcm).all()
    with pytest.raises(StateError, match="height"):  # ground reported above the CoM
        ekf.step(np.array([0.0, 0.0, Z0]), np.zeros(2), True, np.zeros(3), np.zeros(2), z_ground=0.9)


def test_weight_tuner_jacobian_matches_finite_differences():
    omega, dt, n = np.sqrt(G / Z0), 0.04, 25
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
    # the law is eq. 25 and depends on q/s only (rank-1 Jacobian)
    k = unconstrained_gain(omega, dt, n, 2.0, 0.3)
    np.testing.assert_allclose(tuner.law(e)[:, 0], k * e[0], atol=1e-12)
    np.testing.assert_allclose(tuner.jacobian(e) @ theta, 0.0, atol=1e-10)


def test_weight_tuner_bounded_and_finite_in_closed_loop():
    omega, dt, n = np.sqrt(G / Z0), 0.04, 20
    mpc = DcmMpc(omega, dt, n, q=1.0, s=0.1)
    tuner = WeightTuner.for_mpc(mpc, q_bounds=(0.2, 20.0), s_bounds=(0.02, 2.0))
    rng = np.random.default_rng(11)
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    A = np.tile(a, (n, 1, 1))
    b = np.tile([0.11, 0.11, 0.06, 0.06], (n, 1))
    xi = np.zeros(2)
    f = np.exp(omega * dt)
    history = []
    for k in range(400):
        sol = mpc.solve(xi, np.zeros((n + 1, 2)), np.zeros((n, 2)), A, b)
        p = sol.cop[0] + rng.normal(0.0, 0.005, 2)  # CoP realisation error
        xi_next = p + f * (xi - p) + rng.normal(0.0, 0.002, 2)  # model error
        if k % 50 == 0:
            xi_next = xi_next + rng.normal(0.0, 0.02, 2)  # pushes
        q, s = tuner.update(xi, xi_next)
        mpc.set_weights(q=q, s=s)
        history.append((q, s))
        xi = xi_next
    h = np.array(history)
    assert np.isfinite(h).all()
    assert np.all(h[:, 0] >= 0.2) and np.all(h[:, 0] <= 20.0)
    assert np.all(h[:, 1] >= 0.02) and np.all(h[:, 1] <= 2.0)
    assert np.ptp(h[:, 0] / h[:, 1]) > 0.0  # it actually adapts
    assert np.linalg.norm(xi) < 0.1  # and the loop stayed stable
    with pytest.raises(StateError):
        tuner.update(np.array([np.nan, 0.0]), np.zeros(2))


def test_step_equals_textbook_ekf_from_the_model_methods():
    """step() (inlined, Python floats for the small parts) equals a plain EKF written with f, h and
    the Jacobian methods: predict, update with the 7 or 5 available measurements, Joseph form."""
    rng = np.random.default_rng(12)
    t, c, v, a, p, dcm = lipm_truth(1.0, z_ground=0.03)
    c = c + [0.0, 0.0, 0.03]
    c_kin, p_ft, valid, a_imu, p_cmd = measurements(rng, c, a, p)
    ekf = DcmEkf(DT, z_ground=0.03)
    ekf.reset(c[0], v[0])
    x, P = ekf.x.copy(), ekf.P.copy()
    r_all = np.array([2.5e-3**2] * 3 + [8e-3**2] * 2 + [0.1**2] * 2)
    for k in range(len(t)):
        e = ekf.step(c_kin[k], p_ft[k], bool(valid[k]), a_imu[k], p_cmd[k], z_ground=0.03)
        A = ekf.process_jacobian(x)
        x = ekf.f(x, p_cmd[k], a_imu[k, 2])
        P = A @ P @ A.T + ekf.Q
        rows = [0, 1, 2, 3, 4, 5, 6] if valid[k] else [0, 1, 2, 5, 6]
        H = ekf.measurement_jacobian(x)[rows]
        y = np.concatenate([c_kin[k], p_ft[k], a_imu[k, :2]])[rows]
        r = r_all[rows]
        S = H @ P @ H.T + np.diag(r)
        K = np.linalg.solve(S, H @ P).T
        x = x + K @ (y - ekf.h(x)[rows])
        IKH = np.eye(8) - K @ H
        P = IKH @ P @ IKH.T + (K * r) @ K.T
        P = 0.5 * (P + P.T)
        w = np.sqrt(G / (x[2] - 0.03))
        np.testing.assert_allclose(e.com, x[:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.com_vel, x[3:6], rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.cop, x[6:8], rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.dcm, x[:2] + x[3:5] / w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.P, P, rtol=0, atol=1e-15)
        assert e.omega == pytest.approx(w, rel=1e-13)
        assert e.P is not ekf.P  # a copy
    assert not valid.all()


def test_raw_estimator_is_a_low_passed_finite_difference():
    rng = np.random.default_rng(13)
    t, c, v, a, p, dcm = lipm_truth(0.3)
    c_kin, p_ft, valid, a_imu, p_cmd = measurements(rng, c, a, p)
    raw = RawEstimator(DT, tau_vel=0.02)
    beta = 1.0 - np.exp(-DT / 0.02)
    vel = np.zeros(3)
    for k in range(len(t)):
        e = raw.step(c_kin[k], p_ft[k], bool(valid[k]), a_imu[k], p_cmd[k])
        if k:
            vel = vel + beta * ((c_kin[k] - c_kin[k - 1]) / DT - vel)
        np.testing.assert_array_equal(e.com, c_kin[k])
        np.testing.assert_allclose(e.com_vel, vel, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.dcm, c_kin[k, :2] + vel[:2] / np.sqrt(G / c_kin[k, 2]), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(e.cop, p_ft[k] if valid[k] else p_cmd[k])
        assert e.P is None
    raw.reset(c[0], com_vel0=[0.1, 0.0, 0.0])
    e = raw.step(c[0], p_ft[0], False, a_imu[0], p_cmd[0])
    np.testing.assert_allclose(e.com_vel, [0.1 * (1 - beta), 0.0, 0.0], rtol=0, atol=1e-15)  # no motion: decays from the reset value


def test_step_input_forms_and_errors():
    """Lists, (n, 1) arrays and int arrays are accepted as before; each non-finite input is named."""
    ekf = DcmEkf(DT)
    ekf.reset(np.array([0.0, 0.0, Z0]))
    ref = DcmEkf(DT)
    ref.reset(np.array([0.0, 0.0, Z0]))
    e1 = ekf.step([0.01, 0.0, Z0], [0.0, 0.0], True, [0, 0, 0], [0.0, 0.0])
    e2 = ref.step(np.array([[0.01], [0.0], [Z0]]), np.zeros((2, 1)), True, np.zeros(3, dtype=int), np.zeros(2))
    np.testing.assert_array_equal(e1.dcm, e2.dcm)
    np.testing.assert_array_equal(e1.P, e2.P)
    good = dict(c_kin=np.array([0.0, 0.0, Z0]), p_ft=np.zeros(2), a_imu=np.zeros(3), p_cmd=np.zeros(2))
    for name in good:
        for bad in (np.nan, np.inf, -np.inf):
            args = {k: v.copy() for k, v in good.items()}
            args[name][1] = bad
            with pytest.raises(StateError, match=f"non-finite {name}"):
                ekf.step(args["c_kin"], args["p_ft"], True, args["a_imu"], args["p_cmd"])
    with pytest.raises(StateError, match="non-finite z_ground"):
        ekf.step(good["c_kin"], good["p_ft"], True, good["a_imu"], good["p_cmd"], z_ground=np.float64(np.nan))
