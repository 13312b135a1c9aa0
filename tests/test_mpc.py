"""Tests of the DCM-MPC (wbc_dcm.mpc): dynamics, eq. 25, constraints, warm start, failures."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from wbc_dcm.errors import SolverError
from wbc_dcm.mpc import DcmMpc, condensed_matrices, dcm_zoh, unconstrained_gain

OMEGA = float(np.sqrt(9.81 / 0.78))
DT = 0.04
N = 25


def box(centre, half=(0.11, 0.06)):
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    c = np.asarray(centre, dtype=float)
    b = np.array([c[0] + half[0], -c[0] + half[0], c[1] + half[1], -c[1] + half[1]])
    return a, b


def stage_boxes(centres):
    pairs = [box(c) for c in centres]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def consistent_reference(xi0, cop_ref):
    """xi_ref_0..N generated from cop_ref by the exact ZOH dynamics."""
    f, g = dcm_zoh(OMEGA, DT)
    xi = np.empty((len(cop_ref) + 1, 2))
    xi[0] = xi0
    for k, p in enumerate(cop_ref):
        xi[k + 1] = f * xi[k] + g * p
    return xi


def walking_cop(n=N, shift=0):
    """A CoP reference alternating between two feet every 10 stages."""
    k = np.arange(n) + shift
    side = np.where((k // 10) % 2 == 0, -1.0, 1.0)
    return np.stack([0.05 * (k // 10), 0.07 * side], axis=1)


def test_zoh_matches_exact_integration():
    rng = np.random.default_rng(1)
    xi0 = rng.normal(0.0, 0.05, 2)
    cop = rng.normal(0.0, 0.05, (N, 2))
    # fine explicit RK4 integration of xi_dot = omega (xi - p) with piecewise-constant p
    sub = 400
    h = DT / sub
    xi = xi0.copy()
    traj = [xi.copy()]
    for p in cop:
        for _ in range(sub):
            f = lambda x: OMEGA * (x - p)  # noqa: E731
            k1 = f(xi)
            k2 = f(xi + 0.5 * h * k1)
            k3 = f(xi + 0.5 * h * k2)
            k4 = f(xi + h * k3)
            xi = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        traj.append(xi.copy())
    mpc = DcmMpc(OMEGA, DT, N)
    np.testing.assert_allclose(mpc.predict(xi0, cop), np.array(traj), atol=1e-9)
    f, g = dcm_zoh(OMEGA, DT)
    assert f == pytest.approx(np.exp(OMEGA * DT)) and g == pytest.approx(1 - np.exp(OMEGA * DT))
    px, hx = condensed_matrices(OMEGA, DT, 3)
    np.testing.assert_allclose(px, [f, f**2, f**3])
    np.testing.assert_allclose(hx, [[g, 0, 0], [f * g, g, 0], [f * f * g, f * g, g]])


@pytest.mark.parametrize("q,s", [(1.0, 0.1), (10.0, 1.0), (1.0, 5.0)])
def test_unconstrained_equals_eq25(q, s):
    rng = np.random.default_rng(2)
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    mpc = DcmMpc(OMEGA, DT, N, q=q, s=s)
    k = unconstrained_gain(OMEGA, DT, N, q, s)
    for _ in range(5):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.03, 2)
        expected = cop_ref + k[:, None] * (xi0 - xi_ref[0])[None, :]
        np.testing.assert_allclose(mpc.unconstrained(xi0, xi_ref, cop_ref), expected, atol=1e-10)
        # the QP (proxsuite, polygons far away) gives the same
        far = stage_boxes(np.zeros((N, 2)))
        A, b = far[0], far[1] + 10.0
        mpc_qp = DcmMpc(OMEGA, DT, N, q=q, s=s, skip_qp_when_inactive=False)
        sol = mpc_qp.solve(xi0, xi_ref, cop_ref, A, b)
        assert sol.status == "PROXQP_SOLVED"
        np.testing.assert_allclose(sol.cop, expected, atol=1e-5)


@pytest.mark.parametrize("skip", [True, False])
def test_consistent_reference_returns_cop_ref(skip):
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.01, -0.04]), cop_ref)
    A, b = stage_boxes(cop_ref)
    mpc = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=skip)
    sol = mpc.solve(xi_ref[0], xi_ref, cop_ref, A, b)
    np.testing.assert_allclose(sol.cop, cop_ref, atol=1e-5)
    np.testing.assert_allclose(sol.xi_pred, xi_ref, atol=1e-4)
    # (N, 2) reference form (xi_ref_1..N) is accepted and equivalent
    sol2 = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=skip).solve(xi_ref[0], xi_ref[1:], cop_ref, A, b)
    np.testing.assert_allclose(sol2.cop, sol.cop, atol=1e-6)


@pytest.mark.parametrize("skip", [True, False])
def test_constraints_respected_when_reference_violates(skip):
    # Reference CoP 5 cm outside the sole laterally, and a DCM offset that asks for even more.
    foot = np.array([0.0, -0.07])
    cop_ref = np.tile(foot + [0.0, -0.11], (N, 1))
    xi_ref = consistent_reference(cop_ref[0], cop_ref)
    A, b = stage_boxes(np.tile(foot, (N, 1)))
    mpc = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=skip)
    sol = mpc.solve(xi_ref[0] + [0.0, -0.05], xi_ref, cop_ref, A, b)
    assert sol.status == "PROXQP_SOLVED"
    viol = np.einsum("kmi,ki->km", A, sol.cop) - b
    assert viol.max() <= 1e-5
    # the binding edge is the outer (right) edge of the sole, y = -0.13
    assert sol.cop[0, 1] == pytest.approx(-0.13, abs=1e-4)
    # and it differs from the unconstrained law, which leaves the sole
    assert mpc.unconstrained(xi_ref[0] + [0.0, -0.05], xi_ref, cop_ref)[0, 1] < -0.2


def test_dcm_offset_pushes_dcm_back():
    rng = np.random.default_rng(3)
    cop_ref = np.zeros((N, 2))
    xi_ref = np.zeros((N + 1, 2))
    A, b = stage_boxes(np.zeros((N, 2)))
    mpc = DcmMpc(OMEGA, DT, N)
    for _ in range(10):
        e = rng.uniform(-0.03, 0.03, 2)  # within the CoP slack of the sole (no saturation)
        sol = mpc.solve(e, xi_ref, cop_ref, A, b)
        # xi_dot = omega (xi - p): a CoP beyond the DCM error, on its side, pulls the DCM back
        assert np.all(np.sign(sol.cop[0]) == np.sign(e))
        assert np.all(np.abs(sol.cop[0]) > np.abs(e))
        assert np.all(np.abs(sol.xi_pred[1]) < np.abs(e))
        assert np.linalg.norm(sol.xi_pred[-1]) < 0.2 * np.linalg.norm(e)


def test_warm_start_equals_cold_start_in_closed_loop():
    cop_nom = walking_cop(N + 40)
    xi = np.array([0.0, -0.02])
    warm = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False)
    cold = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False)
    exact = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False, eps_abs=1e-11)
    f, _ = dcm_zoh(OMEGA, DT)
    iters_warm, iters_cold = [], []
    n_active = 0
    xi_nom = np.array([0.0, -0.02])
    for k in range(30):
        cop_ref = cop_nom[k : k + N]
        xi_ref = consistent_reference(xi_nom, cop_ref)
        xi_nom = xi_ref[1]
        A, b = stage_boxes(cop_ref)
        if k == 8:
            xi = xi + [0.0, 0.06]  # push: makes constraints bind for a while
        sw = warm.solve(xi, xi_ref, cop_ref, A, b)
        cold.reset()
        sc = cold.solve(xi, xi_ref, cop_ref, A, b)
        exact.reset()
        se = exact.solve(xi, xi_ref, cop_ref, A, b)
        # same optimum; the cold start stops farther from it at the same eps_abs (measured 0.75 mm)
        np.testing.assert_allclose(sw.cop, se.cop, atol=2e-5)
        np.testing.assert_allclose(sc.cop, se.cop, atol=2e-3)
        n_active += bool(np.any(np.einsum("kmi,ki->km", A, se.cop) > b - 1e-6))
        iters_warm.append(sw.iterations)
        iters_cold.append(sc.iterations)
        p = sw.cop[0]
        xi = p + f * (xi - p)
    assert n_active >= 5
    assert sum(iters_warm) < sum(iters_cold)


def test_shortcut_matches_proxsuite():
    rng = np.random.default_rng(4)
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)
    fast = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=True)
    slow = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False)
    statuses = set()
    for _ in range(20):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.02, 2)
        a, c = fast.solve(xi0, xi_ref, cop_ref, A, b), slow.solve(xi0, xi_ref, cop_ref, A, b)
        statuses.add(a.status)
        np.testing.assert_allclose(a.cop, c.cop, atol=2e-5)
    assert statuses == {"UNCONSTRAINED_OPTIMAL", "PROXQP_SOLVED"}


def test_padding_and_weight_change():
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)  # 4 rows, padded to 8 internally
    mpc = DcmMpc(OMEGA, DT, N, n_poly_rows=8, skip_qp_when_inactive=False)
    xi0 = xi_ref[0] + [0.0, 0.01]
    s1 = mpc.solve(xi0, xi_ref, cop_ref, A, b)
    np.testing.assert_allclose(s1.cop, mpc.unconstrained(xi0, xi_ref, cop_ref), atol=1e-5)
    mpc.set_weights(q=1.0, s=10.0)
    s2 = mpc.solve(xi0, xi_ref, cop_ref, A, b)
    np.testing.assert_allclose(s2.cop, mpc.unconstrained(xi0, xi_ref, cop_ref), atol=1e-5)
    # a heavier CoP weight reacts less to the same DCM error
    assert abs(s2.cop[0, 1] - cop_ref[0, 1]) < abs(s1.cop[0, 1] - cop_ref[0, 1])


def test_rate_term_smooths():
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)
    xi0 = xi_ref[0] + [0.0, 0.02]
    plain = DcmMpc(OMEGA, DT, N).solve(xi0, xi_ref, cop_ref, A, b)
    smooth = DcmMpc(OMEGA, DT, N, r_rate=5.0).solve(xi0, xi_ref, cop_ref, A, b, cop_prev=cop_ref[0])
    assert abs(smooth.cop[0, 1] - cop_ref[0, 1]) < abs(plain.cop[0, 1] - cop_ref[0, 1])


def test_infeasible_polygon_raises():
    cop_ref = np.zeros((N, 2))
    xi_ref = np.zeros((N + 1, 2))
    A, b = stage_boxes(np.zeros((N, 2)))
    b = b.copy()
    b[5, 0] = -0.2  # p_x <= -0.2 and p_x >= -0.11: empty
    for skip in (True, False):
        with pytest.raises(SolverError, match="mpc"):
            DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=skip).solve(np.zeros(2), xi_ref, cop_ref, A, b)


def test_bad_inputs_raise():
    mpc = DcmMpc(OMEGA, DT, N)
    A, b = stage_boxes(np.zeros((N, 2)))
    with pytest.raises(SolverError, match="non-finite"):
        mpc.solve(np.array([np.nan, 0.0]), np.zeros((N + 1, 2)), np.zeros((N, 2)), A, b)
    with pytest.raises(SolverError, match="shape"):
        mpc.solve(np.zeros(2), np.zeros((N - 3, 2)), np.zeros((N, 2)), A, b)


@pytest.mark.parametrize("r_rate,with_prev", [(0.0, False), (0.0, True), (3.0, False), (3.0, True)])
def test_shortcut_equals_closed_form_prediction_and_cost(r_rate, with_prev):
    """The shortcut's single linear map gives unconstrained(), predict() and the cost J (with the
    controller's weight ratio; at q/s = 10 both sides carry ~1e-12 rounding error at the horizon
    end, measured against an extended-precision solution)."""
    rng = np.random.default_rng(6)
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.3, -0.05]), cop_ref + [0.3, 0.0])
    A, b = stage_boxes(cop_ref + [0.3, 0.0])
    b = b + 1.0  # nothing binds
    mpc = DcmMpc(OMEGA, DT, N, q=1.0, s=2.0, r_rate=r_rate)
    for _ in range(5):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.02, 2)
        cp = cop_ref[0] + [0.3, 0.0] + rng.normal(0.0, 0.01, 2) if with_prev else None
        sol = mpc.solve(xi0, xi_ref, cop_ref + [0.3, 0.0], A, b, cop_prev=cp)
        assert sol.status == "UNCONSTRAINED_OPTIMAL" and sol.iterations == 0
        cop = mpc.unconstrained(xi0, xi_ref, cop_ref + [0.3, 0.0], cop_prev=cp)
        np.testing.assert_allclose(sol.cop, cop, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sol.xi_pred, mpc.predict(xi0, cop), rtol=0, atol=1e-12)
        j = mpc._cost(xi0, xi_ref[1:], cop_ref + [0.3, 0.0], cop, cp)
        assert sol.cost == pytest.approx(j, rel=1e-10, abs=1e-14)
        assert sol.xi_pred[0].tolist() == xi0.tolist()
    # after a weight or omega change the map is rebuilt
    mpc.set_weights(q=2.0, s=0.5)
    mpc.set_omega(OMEGA * 1.01)
    sol = mpc.solve(xi0, xi_ref, cop_ref + [0.3, 0.0], A, b, cop_prev=cp)
    np.testing.assert_allclose(sol.cop, mpc.unconstrained(xi0, xi_ref, cop_ref + [0.3, 0.0], cop_prev=cp), atol=1e-12)


def test_non_finite_inputs_raise_with_the_shortcut():
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)
    b = b + 1.0
    mpc = DcmMpc(OMEGA, DT, N, r_rate=1.0)
    bad_xi = xi_ref.copy()
    bad_xi[7, 1] = np.inf
    bad_cop = cop_ref.copy()
    bad_cop[3, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the error, not a floating-point warning on the way
        with pytest.raises(SolverError, match="non-finite DCM state or reference"):
            mpc.solve(xi_ref[0], bad_xi, cop_ref, A, b)
        with pytest.raises(SolverError, match="non-finite DCM state or reference"):
            mpc.solve(xi_ref[0], xi_ref, bad_cop, A, b)
        with pytest.raises(SolverError, match="non-finite DCM state or reference"):
            mpc.solve(np.array([0.0, -np.inf]), xi_ref, cop_ref, A, b)
        with pytest.raises(SolverError, match="non-finite cop_prev"):
            mpc.solve(xi_ref[0], xi_ref, cop_ref, A, b, cop_prev=np.array([np.nan, 0.0]))
        with pytest.raises(SolverError, match="non-finite cop_prev"):
            mpc.solve(xi_ref[0], xi_ref, cop_ref, A, b, cop_prev=np.array([np.inf, 0.0]))
    for arr in ("A", "b"):
        for val in (np.inf, -np.inf, np.nan):
            A2, b2 = A.copy(), b.copy()
            (A2 if arr == "A" else b2)[4, 1, ...] = val
            with pytest.raises(SolverError, match="non-finite support polygon"):
                mpc.solve(xi_ref[0], xi_ref, cop_ref, A2, b2)
    # a bad first reference DCM is ignored with the (N+1, 2) form, as xi0 stands for it
    first_bad = xi_ref.copy()
    first_bad[0] = np.nan
    assert mpc.solve(xi_ref[0], first_bad, cop_ref, A, b).status == "UNCONSTRAINED_OPTIMAL"
