"""Tests of the DCM-MPC (wbc_dcm.mpc): dynamics, eq. 25, the constrained QP against its KKT
conditions and against proxsuite, warm start, determinism, failures, and the bound timing state."""

from __future__ import annotations

import copy
import dataclasses
import pickle
import warnings

import numpy as np
import pytest
from proxsuite import proxqp

from wbc_dcm import mpc_timing
from wbc_dcm.errors import SolverError
from wbc_dcm.lipm import convex_hull, halfspaces
from wbc_dcm.mpc import (
    DcmMpc,
    MpcSolution,
    condensed_matrices,
    dcm_zoh,
    dual_active_set,
    pad_polygons,
    stage_slack,
    unconstrained_gain,
)

OMEGA = float(np.sqrt(9.81 / 0.78))
DT = 0.04
N = 25
SOLVERS = ("active_set", "proxsuite")


def box(centre, half=(0.11, 0.06)):
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    c = np.asarray(centre, dtype=float)
    b = np.array([c[0] + half[0], -c[0] + half[0], c[1] + half[1], -c[1] + half[1]])
    return a, b


def stage_boxes(centres):
    pairs = [box(c) for c in centres]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def consistent_reference(xi0, cop_ref, omega=OMEGA, dt=DT):
    """xi_ref_0..N generated from cop_ref by the exact ZOH dynamics."""
    f, g = dcm_zoh(omega, dt)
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


# ----------------------------------------------------------------- an independent QP and its KKT check
def cost_batch(Z, xi0, xi_ref, cop_ref, q, s, r, omega, dt, cop_prev=None):
    """J of CoP sequences Z (K, n, 2) by stepping the ZOH dynamics (eq. 18): the cost as written in
    the module docstring, computed without the condensed matrices."""
    f, g = dcm_zoh(omega, dt)
    xi = np.broadcast_to(np.asarray(xi0, dtype=float), Z[:, 0].shape)
    j = np.zeros(len(Z))
    for k in range(Z.shape[1]):
        xi = f * xi + g * Z[:, k]
        j += q * np.sum((xi - xi_ref[k]) ** 2, axis=1) + s * np.sum((Z[:, k] - cop_ref[k]) ** 2, axis=1)
        if r > 0 and k > 0:
            j += r * np.sum((Z[:, k] - Z[:, k - 1]) ** 2, axis=1)
    if r > 0 and cop_prev is not None:
        j += r * np.sum((Z[:, 0] - cop_prev) ** 2, axis=1)
    return j


def quadratic_form(cost, n):
    """H (2n, 2n), g (2n,) and J(0) of a quadratic J(z) from its values (exact for a quadratic: the
    polarisation identity on unit vectors, step 1)."""
    d = 2 * n
    eye = np.eye(d)
    j0 = cost(np.zeros((1, d)))[0]
    jp, jm = cost(eye), cost(-eye)
    g = 0.5 * (jp - jm)
    diag = jp + jm - 2.0 * j0
    iu = np.triu_indices(d, 1)
    pairs = eye[iu[0]] + eye[iu[1]]
    jpair = cost(pairs)
    H = np.diag(diag)
    off = jpair - jp[iu[0]] - jp[iu[1]] + j0
    H[iu] = off
    H[(iu[1], iu[0])] = off
    return H, g, j0


def independent_qp(xi0, xi_ref, cop_ref, q, s, r, omega, dt, cop_prev=None):
    """(H, g, J(0)) of the MPC's QP in z = [p0x, p0y, p1x, ...] from cost_batch."""
    n = len(cop_ref)
    xr = xi_ref[1:] if len(xi_ref) == n + 1 else xi_ref

    def cost(zs):
        return cost_batch(zs.reshape(len(zs), n, 2), xi0, xr, cop_ref, q, s, r, omega, dt, cop_prev)

    return quadratic_form(cost, n)


def constraint_matrix(A, b):
    """Dense C (n m, 2n), u (n m,) of the stage polygons (C block diagonal)."""
    n, m = A.shape[:2]
    C = np.zeros((n * m, 2 * n))
    for k in range(n):
        C[k * m:(k + 1) * m, 2 * k:2 * k + 2] = A[k]
    return C, b.ravel()


def proxsuite_reference(H, g, C, u):
    res = proxqp.dense.solve(H, g, None, None, C, np.full(len(u), -1e20), u, eps_abs=1e-11, eps_rel=0.0,
                             max_iter=100000)
    assert res.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED
    return np.asarray(res.x)


def assert_kkt(H, g, C, u, z, tol=1e-9, certificate=None):
    """Primal feasibility, complementarity, multipliers >= 0 and stationarity of z: the active rows
    (slack within tol) carry the multipliers that best cancel the gradient (least squares), or the
    multipliers of ``certificate`` (rows, lam) where the active rows are dependent (non-unique)."""
    slack = C @ z - u
    assert slack.max() <= tol, f"primal violation {slack.max():.2e}"
    act = slack > -tol
    grad = H @ z + g
    scale = 1.0 + np.abs(g).max()
    if certificate is not None:
        rows, lam = certificate
        assert act[rows].all()  # complementarity: multipliers only on rows at their bound
        act = np.zeros(len(u), dtype=bool)
        act[rows] = True
    if act.any():
        lam = np.linalg.lstsq(C[act].T, -grad, rcond=None)[0] if certificate is None else lam
        assert lam.min() >= -1e-7 * scale, f"negative multiplier {lam.min():.2e}"
        resid = grad + C[act].T @ lam
    else:
        resid = grad
    assert np.abs(resid).max() <= 1e-7 * scale, f"stationarity residual {np.abs(resid).max():.2e}"
    return int(act.sum())


def random_polygons(rng, centres, max_rows=8):
    """Random convex polygons (3-8 edges, 5-20 cm across) around each centre, padded with 0 p <= 1."""
    A = np.zeros((len(centres), max_rows, 2))
    b = np.ones((len(centres), max_rows))
    for k, c in enumerate(centres):
        while True:
            ang = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, max_rows + 1)))
            rad = rng.uniform(0.05, 0.10, len(ang))
            hull = convex_hull(c + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1))
            if 3 <= len(hull) <= max_rows:
                break
        a, bb = halfspaces(hull)
        A[k, : len(bb)], b[k, : len(bb)] = a, bb
    return A, b


def check_against_reference(mpc, args, cop_prev=None, tol=1e-9):
    """Solve with mpc and check the result on the independent QP: KKT, proxsuite's optimum, J."""
    xi0, xi_ref, cop_ref, A, b = args
    sol = mpc.solve(xi0, xi_ref, cop_ref, A, b, cop_prev=cop_prev)
    H, g, j0 = independent_qp(xi0, xi_ref, cop_ref, mpc.q, mpc.s, mpc.r_rate, mpc.omega, mpc.dt, cop_prev)
    C, u = constraint_matrix(A, b)
    z = sol.cop.ravel()
    n_act = assert_kkt(H, g, C, u, z, tol)
    np.testing.assert_allclose(z, proxsuite_reference(H, g, C, u), atol=2e-7)
    if mpc.solver == "active_set" and n_act:  # Goldfarb-Idnani's steps alone, from P0, agree
        law = mpc._law(cop_prev)
        gi = dual_active_set(law.hs_inv, mpc.unconstrained(xi0, xi_ref, cop_ref, cop_prev), A, b, block_rounds=0)
        np.testing.assert_allclose(gi.cop, sol.cop, atol=1e-12)
    assert sol.cost == pytest.approx(0.5 * z @ H @ z + g @ z + j0, rel=1e-9, abs=1e-12)
    return sol, n_act


# ----------------------------------------------------------------- dynamics and the unconstrained law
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
    far = stage_boxes(np.zeros((N, 2)))
    A, b = far[0], far[1] + 10.0
    for _ in range(5):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.03, 2)
        expected = cop_ref + k[:, None] * (xi0 - xi_ref[0])[None, :]
        np.testing.assert_allclose(mpc.unconstrained(xi0, xi_ref, cop_ref), expected, atol=1e-10)
        sol = mpc.solve(xi0, xi_ref, cop_ref, A, b)
        assert (sol.status, sol.iterations, sol.n_active) == ("UNCONSTRAINED_OPTIMAL", 0, 0)
        np.testing.assert_allclose(sol.cop, expected, atol=1e-10)
        # both QP solvers, without the shortcut, find the same point
        for solver in SOLVERS:
            qp = DcmMpc(OMEGA, DT, N, q=q, s=s, skip_qp_when_inactive=False, solver=solver)
            s2 = qp.solve(xi0, xi_ref, cop_ref, A, b)
            assert s2.n_active == 0
            np.testing.assert_allclose(s2.cop, expected, atol=1e-5 if solver == "proxsuite" else 1e-10)


@pytest.mark.parametrize("solver", SOLVERS)
def test_consistent_reference_returns_cop_ref(solver):
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.01, -0.04]), cop_ref)
    A, b = stage_boxes(cop_ref)
    mpc = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False, solver=solver)
    sol = mpc.solve(xi_ref[0], xi_ref, cop_ref, A, b)
    np.testing.assert_allclose(sol.cop, cop_ref, atol=1e-5)
    np.testing.assert_allclose(sol.xi_pred, xi_ref, atol=1e-4)
    # (N, 2) reference form (xi_ref_1..N) is accepted and equivalent
    sol2 = DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=False, solver=solver).solve(xi_ref[0], xi_ref[1:], cop_ref, A, b)
    np.testing.assert_allclose(sol2.cop, sol.cop, atol=1e-6)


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


# ----------------------------------------------------------------- the constrained QP
@pytest.mark.parametrize("solver", SOLVERS)
def test_constraints_respected_when_reference_violates(solver):
    # Reference CoP 5 cm outside the sole laterally, and a DCM offset that asks for even more.
    foot = np.array([0.0, -0.07])
    cop_ref = np.tile(foot + [0.0, -0.11], (N, 1))
    xi_ref = consistent_reference(cop_ref[0], cop_ref)
    A, b = stage_boxes(np.tile(foot, (N, 1)))
    mpc = DcmMpc(OMEGA, DT, N, solver=solver)
    xi0 = xi_ref[0] + [0.0, -0.05]
    sol, n_act = check_against_reference(mpc, (xi0, xi_ref, cop_ref, A, b), tol=1e-9 if solver == "active_set" else 1e-5)
    assert sol.status == ("ACTIVE_SET_SOLVED" if solver == "active_set" else "PROXQP_SOLVED")
    # the binding edge is the outer (right) edge of the sole, y = -0.13, at every stage
    np.testing.assert_allclose(sol.cop[:, 1], -0.13, atol=1e-6)
    assert sol.n_active == n_act == N
    # and it differs from the unconstrained law, which leaves the sole
    assert mpc.unconstrained(xi0, xi_ref, cop_ref)[0, 1] < -0.2


@pytest.mark.parametrize("seed", range(12))
def test_random_feasible_problems_satisfy_kkt_and_match_proxsuite(seed):
    """Random polygons (3-8 edges), references, DCM errors up to 15 cm, weights and horizons, with
    and without the rate term: the active-set optimum satisfies the KKT conditions of the QP built
    independently from J, and equals proxsuite's."""
    rng = np.random.default_rng(100 + seed)
    n = int(rng.choice([5, 17, 30]))
    dt = float(rng.choice([0.02, 0.04]))
    q, s = rng.uniform(0.5, 5.0), rng.uniform(0.1, 5.0)
    r = float(rng.choice([0.0, rng.uniform(0.5, 5.0)]))
    centres = np.cumsum(rng.normal(0.0, 0.02, (n, 2)), axis=0)
    A, b = random_polygons(rng, centres)
    cop_ref = centres + rng.normal(0.0, 0.03, (n, 2))
    xi_ref = consistent_reference(cop_ref[0], cop_ref, dt=dt) + rng.normal(0.0, 0.01, (n + 1, 2))
    cop_prev = cop_ref[0] + rng.normal(0.0, 0.02, 2) if r > 0 and seed % 2 else None
    mpc = DcmMpc(OMEGA, dt, n, q=q, s=s, r_rate=r)
    bound = 0
    for trial in range(4):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.08, 2)
        sol, n_act = check_against_reference(mpc, (xi0, xi_ref, cop_ref, A, b), cop_prev)
        assert sol.n_active == n_act
        bound += n_act > 0
    assert bound >= 2  # the constraints bind in most of these


@pytest.mark.parametrize("t,error", [(0.3, (0.0, -0.06)), (0.1, (0.0, -0.08)), (0.3, (0.07, -0.05)),
                                     (0.45, (0.0, -0.08)), (0.45, (0.08, 0.08)), (0.55, (0.0, -0.08)),
                                     (0.62, (0.0, -0.08)), (0.7, (0.08, 0.08)), (0.7, (0.0, 0.07)),
                                     (0.9, (0.08, 0.08))])
@pytest.mark.parametrize("horizon", [30, 60])
def test_walking_cases_satisfy_kkt_and_match_proxsuite(t, error, horizon):
    """Walking-shaped problems (mpc_timing's walk: 4-row soles, 6-row double-support hulls padded to
    8 rows) with DCM errors that hold the CoP on edges (and corners) for many stages."""
    pr = mpc_timing.walking_problem(horizon, t)
    pr = mpc_timing.walking_problem(horizon, t, pr.xi_ref[0] + np.asarray(error))
    rows = np.sum(np.any(pr.A != 0.0, axis=2), axis=1)
    assert set(rows.tolist()) <= {4, 6} and 4 in rows  # soles, and hulls where a DSP is in view
    mpc = mpc_timing.make_mpc(horizon)
    sol, n_act = check_against_reference(mpc, (pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b))
    assert sol.status == "ACTIVE_SET_SOLVED" and sol.n_active == n_act
    assert n_act >= 8
    # warm started from itself: no active-set change, the same bits
    again = mpc.solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    assert again.iterations == 0 and np.array_equal(again.cop, sol.cop)


def test_bound_state_of_the_timing_holds_the_cop_on_the_edge():
    """mpc_timing's state: the CoP on the sole's outer edge over the first 16 stages at 30 stages
    (the bench's mpc_bound_us claims at least 10), and on an edge at 60 and 120 stages too."""
    for horizon, stages in ((30, 16), (60, 21), (120, 21)):
        pr = mpc_timing.walking_problem(horizon)
        sol = mpc_timing.make_mpc(horizon).solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
        on_edge = np.any(stage_slack(pr.A, pr.b, sol.cop) > -mpc_timing.ACTIVE_TOL, axis=1)
        assert on_edge[:10].all() and on_edge.sum() == stages
        np.testing.assert_allclose(sol.cop[:10, 1], -0.07 - 0.06, atol=1e-9)  # the outer edge
    prox = mpc_timing.make_mpc(30, solver="proxsuite", eps_abs=1e-9)
    pr = mpc_timing.walking_problem(30)
    np.testing.assert_allclose(prox.solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b).cop,
                               mpc_timing.make_mpc(30).solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b).cop, atol=1e-7)


def test_time_bound_solve_reports_the_bound_state():
    r = mpc_timing.time_bound_solve(30, repeat=3)
    for key in ("mpc_bound_us", "mpc_unconstrained_us", "mpc_bound_moving_us", "mpc_bound_cold_us",
                "proxsuite_bound_us", "proxsuite_bound_moving_us"):
        assert np.isfinite(r[key]) and r[key] > 0
    assert r["mpc_bound_active"] == 16 and r["mpc_bound_stages"] == 16
    assert r["mpc_bound_iterations"] == 0  # the fixed state, warm started from its own optimum
    assert 1 <= r["mpc_bound_cold_iterations"] <= 4  # block rounds (the active set grows stage by stage)
    assert 10 <= r["mpc_bound_moving_active"] <= 16


@pytest.mark.parametrize("cut,error", [(0.0, (0.08, -0.08)), (0.01, (0.05, -0.10))])
def test_degenerate_corners_and_duplicate_rows(cut, error):
    """A DCM error into a sole corner with a third row there: through the vertex (cut 0: three rows
    meet, linearly dependent, plus a duplicated edge) or cutting the corner by 1 cm (the row is
    violated at the box corner while both edges are active: a pure dual step drops one). The
    optimum is still exact (certified by the solver's multipliers on the independent QP) and equal
    to proxsuite's."""
    foot = np.array([0.0, -0.07])
    a, bb = box(foot)
    diag = np.array([1.0, -1.0]) / np.sqrt(2.0)
    A1 = np.vstack([a, diag, a[0]])
    b1 = np.concatenate([bb, [diag @ (foot + [0.11 - cut, -0.06])], [bb[0]]])
    A = np.tile(A1, (N, 1, 1))
    b = np.tile(b1, (N, 1))
    cop_ref = np.tile(foot, (N, 1))
    xi_ref = consistent_reference(foot, cop_ref)
    mpc = DcmMpc(OMEGA, DT, N)
    xi0 = xi_ref[0] + np.asarray(error)
    sol = mpc.solve(xi0, xi_ref, cop_ref, A, b)
    res = dual_active_set(mpc._Hs_free_inv, mpc.unconstrained(xi0, xi_ref, cop_ref), A, b)
    np.testing.assert_array_equal(res.cop, sol.cop)
    # Goldfarb-Idnani's single-row steps alone (no block rounds) drop rows on the way, to the same point
    gi = dual_active_set(mpc._Hs_free_inv, mpc.unconstrained(xi0, xi_ref, cop_ref), A, b, block_rounds=0)
    assert gi.iterations > len(gi.active)
    np.testing.assert_allclose(gi.cop, sol.cop, atol=1e-12)
    H, g, _ = independent_qp(xi0, xi_ref, cop_ref, mpc.q, mpc.s, 0.0, OMEGA, DT)
    C, u = constraint_matrix(A, b)
    assert_kkt(H, g, C, u, sol.cop.ravel(), certificate=(res.active, res.multipliers))
    np.testing.assert_allclose(sol.cop.ravel(), proxsuite_reference(H, g, C, u), atol=2e-7)
    on_edge = np.sum(stage_slack(A, b, sol.cop)[0] > -1e-9)
    if cut == 0.0:  # the first stage at the corner: four rows meet there, two in the active set
        np.testing.assert_allclose(sol.cop[0], foot + [0.11, -0.06], atol=1e-9)
        assert on_edge == 4 and np.sum(res.active < A.shape[1]) == 2
    else:  # on the cut edge's lower end
        np.testing.assert_allclose(sol.cop[0], foot + [0.11 - cut, -0.06], atol=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_warm_start_equals_cold_start_in_closed_loop(solver):
    """At the stage rate (warm_start_shift = 1) and every tick (shift 0), through a push: the warm
    start finds the cold start's optimum, in fewer iterations; the active-set solver's warm and cold
    optima are bit-identical when they reach the same active set."""
    cop_nom = walking_cop(N + 40)
    for shift, sub in ((1, 1), (0, 4)):
        dt_tick = DT / sub
        warm = DcmMpc(OMEGA, DT, N, warm_start_shift=shift, solver=solver)
        cold = DcmMpc(OMEGA, DT, N, solver=solver)
        exact = DcmMpc(OMEGA, DT, N, solver="proxsuite", eps_abs=1e-11)
        f = float(np.exp(OMEGA * dt_tick))
        xi = np.array([0.0, -0.02])
        xi_nom = np.array([0.0, -0.02])
        iters_warm, iters_cold, bound = [], [], 0
        for tick in range(30 * sub):
            k = tick // sub
            cop_ref = cop_nom[k:k + N]
            if tick % sub == 0:
                xi_ref = consistent_reference(xi_nom, cop_ref)
                xi_nom = xi_ref[1]
            A, b = stage_boxes(cop_ref)
            if tick == 8 * sub:
                xi = xi + [0.0, 0.06]  # push: makes constraints bind for a while
            sw = warm.solve(xi, xi_ref, cop_ref, A, b)
            cold.reset()
            sc = cold.solve(xi, xi_ref, cop_ref, A, b)
            exact.reset()
            se = exact.solve(xi, xi_ref, cop_ref, A, b)
            np.testing.assert_allclose(sw.cop, se.cop, atol=2e-5)
            bound += se.n_active > 0
            if sc.status != "UNCONSTRAINED_OPTIMAL":
                iters_warm.append(sw.iterations)
                iters_cold.append(sc.iterations)
            if solver == "active_set":
                np.testing.assert_allclose(sc.cop, se.cop, atol=1e-7)
                if sw.n_active == sc.n_active:
                    assert np.array_equal(sw.cop, sc.cop)
            p = sw.cop[0]
            xi = p + f * (xi - p)
        assert bound >= 5 * sub
        assert sum(iters_warm) < sum(iters_cold)


def test_warm_started_closed_loop_through_support_changes():
    """0.6 s of 5 ms ticks of mpc_timing's bound walk from its bound state (the stages move across
    the sole / double-support hull boundary under the warm start, the hull's edges bind): every
    warm-started optimum equals proxsuite's, in few iterations."""
    problems = mpc_timing.moving_problems(30, ticks=120)
    warm = mpc_timing.make_mpc(30)
    prox = mpc_timing.make_mpc(30, solver="proxsuite", eps_abs=1e-10)
    hull_rows_active, iterations = 0, []
    for pr in problems:
        args = (pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
        sw, sp = warm.solve(*args), prox.solve(*args)
        np.testing.assert_allclose(sw.cop, sp.cop, atol=1e-7)
        assert sw.n_active == sp.n_active
        assert stage_slack(pr.A, pr.b, sw.cop).max() <= 1e-9
        iterations.append(sw.iterations)
        on = stage_slack(pr.A, pr.b, sw.cop) > -1e-9
        hull = np.any(pr.A[:, 4:] != 0.0, axis=(1, 2))  # the stages whose polygon is a 6-edge hull
        hull_rows_active += bool(on[hull].any())
    assert hull_rows_active >= 50  # (measured 74 of 120 ticks; 0.29 iterations a tick, at most 3)
    assert np.mean(iterations) <= 1.0 and max(iterations) <= 4


def test_iteration_budget_raises():
    pr = mpc_timing.walking_problem(30)
    args = (pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    mpc = mpc_timing.make_mpc(30, max_iter=2)
    with pytest.raises(SolverError, match=r"^mpc: .*max_iter=2") as e:
        mpc.solve(*args)
    assert "\n" not in str(e.value)
    assert mpc_timing.make_mpc(30, max_iter=3).solve(*args).iterations == 3  # three block rounds
    # the single-row steps count too: a state that needs more of them than the budget allows
    pr = mpc_timing.walking_problem(30, 0.1)
    args = (pr.xi_ref[0] + [0.08, 0.08], pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    its = mpc_timing.make_mpc(30).solve(*args).iterations
    with pytest.raises(SolverError, match="max_iter"):
        mpc_timing.make_mpc(30, max_iter=its - 1).solve(*args)


@pytest.mark.parametrize("solver", SOLVERS)
def test_infeasible_polygon_raises(solver):
    cop_ref = np.zeros((N, 2))
    xi_ref = np.zeros((N + 1, 2))
    A, b = stage_boxes(np.zeros((N, 2)))
    b = b.copy()
    b[5, 0] = -0.2  # p_x <= -0.2 and p_x >= -0.11: empty
    for skip in (True, False):
        with pytest.raises(SolverError, match="^mpc: .*infeasible"):
            DcmMpc(OMEGA, DT, N, skip_qp_when_inactive=skip, solver=solver).solve(np.zeros(2), xi_ref, cop_ref, A, b)
    # a padding row with a negative bound (0 p <= -1) is infeasible as well
    A2, b2 = stage_boxes(np.zeros((N, 2)))
    A2 = np.concatenate([A2, np.zeros((N, 1, 2))], axis=1)
    b2 = np.concatenate([b2, np.ones((N, 1))], axis=1)
    b2[3, 4] = -1.0
    with pytest.raises(SolverError, match="infeasible"):
        DcmMpc(OMEGA, DT, N, solver=solver).solve(np.zeros(2), xi_ref, cop_ref, A2, b2)


def test_deterministic():
    """Same inputs, bit-identical outputs: fresh instances, and one instance after reset()."""
    pr = mpc_timing.walking_problem(30, 0.62)
    pr = mpc_timing.walking_problem(30, 0.62, pr.xi_ref[0] + [0.05, 0.04])
    args = (pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    sols = [mpc_timing.make_mpc(30).solve(*args) for _ in range(2)]
    m = mpc_timing.make_mpc(30)
    m.solve(*args)
    m.reset()
    sols.append(m.solve(*args))
    for s in sols[1:]:
        assert pickle.dumps(s) == pickle.dumps(sols[0])


# ----------------------------------------------------------------- the solution, weights, inputs
def test_solution_is_a_plain_frozen_dataclass():
    pr = mpc_timing.walking_problem(30)
    mpc = mpc_timing.make_mpc(30)
    sol = mpc.solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    assert [f.name for f in dataclasses.fields(MpcSolution)] == ["cop", "xi_pred", "iterations", "status",
                                                                  "cost", "n_active"]
    assert set(vars(sol)) == {f.name for f in dataclasses.fields(MpcSolution)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.cop = None
    np.testing.assert_array_equal(sol.xi_pred, mpc.predict(pr.xi0, sol.cop))
    assert sol.cost == mpc.cost(pr.xi0, pr.xi_ref, pr.cop_ref, sol.cop)
    for c in (copy.deepcopy(sol), pickle.loads(pickle.dumps(sol))):
        np.testing.assert_array_equal(c.cop, sol.cop)
        assert (c.cost, c.n_active, c.status) == (sol.cost, sol.n_active, sol.status)


@pytest.mark.parametrize("r_rate,with_prev", [(0.0, False), (0.0, True), (3.0, False), (3.0, True)])
def test_shortcut_prediction_and_cost(r_rate, with_prev):
    """The shortcut returns unconstrained(), its predict() and J of the independent cost."""
    rng = np.random.default_rng(6)
    cop_ref = walking_cop() + [0.3, 0.0]
    xi_ref = consistent_reference(np.array([0.3, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)
    b = b + 1.0  # nothing binds
    mpc = DcmMpc(OMEGA, DT, N, q=1.0, s=2.0, r_rate=r_rate)
    for _ in range(5):
        xi0 = xi_ref[0] + rng.normal(0.0, 0.02, 2)
        cp = cop_ref[0] + rng.normal(0.0, 0.01, 2) if with_prev else None
        sol = mpc.solve(xi0, xi_ref, cop_ref, A, b, cop_prev=cp)
        assert sol.status == "UNCONSTRAINED_OPTIMAL" and sol.iterations == 0 and sol.n_active == 0
        cop = mpc.unconstrained(xi0, xi_ref, cop_ref, cop_prev=cp)
        np.testing.assert_array_equal(sol.cop, cop)
        np.testing.assert_allclose(sol.xi_pred, mpc.predict(xi0, cop), rtol=0, atol=1e-15)
        j = cost_batch(cop[None], xi0, xi_ref[1:], cop_ref, 1.0, 2.0, r_rate, OMEGA, DT, cp)[0]
        assert sol.cost == pytest.approx(j, rel=1e-10)
        assert sol.xi_pred[0].tolist() == xi0.tolist()
    # after a weight or omega change the Hessian is rebuilt
    mpc.set_weights(q=2.0, s=0.5)
    mpc.set_omega(OMEGA * 1.01)
    sol = mpc.solve(xi0, xi_ref, cop_ref, A, b, cop_prev=cp)
    H, g, _ = independent_qp(xi0, xi_ref, cop_ref, 2.0, 0.5, r_rate, OMEGA * 1.01, DT, cp)
    np.testing.assert_allclose(sol.cop.ravel(), -np.linalg.solve(H, g), atol=1e-10)


def test_weight_change_keeps_the_constrained_optimum_exact():
    pr = mpc_timing.walking_problem(30)
    mpc = mpc_timing.make_mpc(30)
    args = (pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    s1 = mpc.solve(*args)
    mpc.set_weights(q=1.0, s=10.0)  # warm started from the previous weights' active set
    s2, _ = check_against_reference(mpc, args)
    # a heavier CoP weight asks less of the CoP: fewer stages on the edge
    assert 0 < s2.n_active < s1.n_active


def test_rate_term_smooths():
    cop_ref = walking_cop()
    xi_ref = consistent_reference(np.array([0.0, -0.05]), cop_ref)
    A, b = stage_boxes(cop_ref)
    xi0 = xi_ref[0] + [0.0, 0.02]
    plain = DcmMpc(OMEGA, DT, N).solve(xi0, xi_ref, cop_ref, A, b)
    smooth = DcmMpc(OMEGA, DT, N, r_rate=5.0).solve(xi0, xi_ref, cop_ref, A, b, cop_prev=cop_ref[0])
    assert abs(smooth.cop[0, 1] - cop_ref[0, 1]) < abs(plain.cop[0, 1] - cop_ref[0, 1])


def test_dual_active_set_ignores_a_dependent_guess():
    """A guess with three rows at one stage (dependent) is dropped; the optimum is the same."""
    pr = mpc_timing.walking_problem(30)
    mpc = mpc_timing.make_mpc(30)
    sol = mpc.solve(pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b)
    cop0 = mpc.unconstrained(pr.xi0, pr.xi_ref, pr.cop_ref)
    res = dual_active_set(mpc._Hs_free_inv, cop0, pr.A, pr.b, guess=np.array([0, 1, 2]))
    np.testing.assert_array_equal(res.cop, sol.cop)
    assert len(res.active) == sol.n_active and (res.multipliers > 0).all()


def test_hot_start_factor_is_reused_only_where_it_fits():
    """The previous active set's factor (M^-1) gives the same bits as a cold solve; after a change of
    an active row's normal or of the weights it is not reused (the result is still exact)."""
    pr = mpc_timing.walking_problem(30)
    mpc = mpc_timing.make_mpc(30)
    hs_inv = mpc._Hs_free_inv
    cop0 = mpc.unconstrained(pr.xi0, pr.xi_ref, pr.cop_ref)
    cold = dual_active_set(hs_inv, cop0, pr.A, pr.b)
    hot = dual_active_set(hs_inv, cop0, pr.A, pr.b, cold.active, factor=cold.factor)
    assert hot.factor is cold.factor and hot.iterations == 0
    np.testing.assert_array_equal(hot.cop, cold.cop)
    # a moved state: the same rows stay active, the factor is reused, and equals a cold solve
    xi0 = pr.xi0 + [0.0, -0.002]
    cop1 = mpc.unconstrained(xi0, pr.xi_ref, pr.cop_ref)
    again, fresh = dual_active_set(hs_inv, cop1, pr.A, pr.b, cold.active, factor=cold.factor), dual_active_set(hs_inv, cop1, pr.A, pr.b)
    assert np.array_equal(again.active, cold.active) and again.factor is cold.factor
    np.testing.assert_array_equal(again.cop, fresh.cop)
    # the active rows' outer edge turned by 0.05 rad about its point at the centre line: not reused
    A, b = pr.A.copy(), pr.b.copy()
    k, j = np.divmod(cold.active, A.shape[1])
    c, s_ = np.cos(0.05), np.sin(0.05)
    A[k, j] = A[k, j] @ np.array([[c, s_], [-s_, c]])
    b[k, j] = np.einsum("ij,j->i", A[k, j], [pr.cop_ref[0, 0], -0.13])
    res = dual_active_set(hs_inv, cop0, A, b, cold.active, factor=cold.factor)
    assert res.factor is not cold.factor
    H, g, _ = independent_qp(pr.xi0, pr.xi_ref, pr.cop_ref, mpc.q, mpc.s, 0.0, mpc.omega, mpc.dt)
    C, u = constraint_matrix(A, b)
    assert_kkt(H, g, C, u, res.cop.ravel())
    np.testing.assert_array_equal(res.cop, dual_active_set(hs_inv, cop0, A, b).cop)
    # new weights: a new Hs^-1, a new factor
    mpc.set_weights(q=1.5)
    assert not cold.factor.fits(mpc._Hs_free_inv, pr.A.reshape(-1, 2), cold.active)


def test_pad_polygons():
    """Zero rows become loosened copies of the stage's first real row (for proxsuite; ZmpMpc)."""
    A, b = stage_boxes(np.zeros((3, 2)))
    Ap, bp = pad_polygons(A, b, 6)
    assert Ap.shape == (3, 6, 2) and bp.shape == (3, 6)
    np.testing.assert_array_equal(Ap[:, 4:], np.repeat(A[:, :1], 2, axis=1))
    np.testing.assert_array_equal(bp[:, 4:], np.repeat(b[:, :1] + 1.0, 2, axis=1))
    A2 = A.copy()
    A2[1, 0] = 0.0  # a zero row first: the first real row is copied
    Ap, bp = pad_polygons(A2, b, 4)
    np.testing.assert_array_equal(Ap[1, 0], A[1, 1])
    assert bp[1, 0] == b[1, 1] + 1.0
    with pytest.raises(SolverError, match="negative bound"):
        pad_polygons(np.zeros((1, 3, 2)), -np.ones((1, 3)), 3)
    with pytest.raises(SolverError, match="no support-polygon rows"):
        pad_polygons(np.zeros((1, 3, 2)), np.ones((1, 3)), 3)


def test_bad_inputs_raise():
    mpc = DcmMpc(OMEGA, DT, N)
    A, b = stage_boxes(np.zeros((N, 2)))
    with pytest.raises(SolverError, match="non-finite"):
        mpc.solve(np.array([np.nan, 0.0]), np.zeros((N + 1, 2)), np.zeros((N, 2)), A, b)
    with pytest.raises(SolverError, match="shape"):
        mpc.solve(np.zeros(2), np.zeros((N - 3, 2)), np.zeros((N, 2)), A, b)
    with pytest.raises(SolverError, match="exceed n_poly_rows"):
        mpc.solve(np.zeros(2), np.zeros((N + 1, 2)), np.zeros((N, 2)), np.zeros((N, 9, 2)), np.ones((N, 9)))


def test_non_finite_inputs_raise():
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
