"""Tests of the ZMP preview MPC baseline (wbc_dcm.zmp_mpc)."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_dcm.errors import SolverError
from wbc_dcm.zmp_mpc import ZmpMpc, cart_table_matrices

OMEGA = float(np.sqrt(9.81 / 0.78))
DT, N = 0.05, 32


def box(cx, cy, hx, hy):
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    return a, np.array([cx + hx, -cx + hx, cy + hy, -cy + hy])


def test_condensed_matrices_match_recursion():
    a, bv, ps, pj, pz, pu = cart_table_matrices(OMEGA, DT, 6)
    rng = np.random.default_rng(0)
    s = rng.normal(size=3)
    jerk = rng.normal(size=6)
    s0 = s.copy()
    for k in range(6):
        s = a @ s + bv * jerk[k]
        np.testing.assert_allclose(ps[k] @ s0 + pj[k] @ jerk, s, atol=1e-12)
        np.testing.assert_allclose(pz[k] @ s0 + pu[k] @ jerk, s[0] - s[2] / OMEGA**2, atol=1e-12)


def polygons(t_stages, t_switch):
    A, b = [], []
    for t in t_stages:
        a_, b_ = box(0.0, 0.0, 0.11, 0.13) if t < t_switch else box(0.0, -0.07, 0.11, 0.06)
        A.append(a_)
        b.append(b_)
    return np.array(A), np.array(b)


def test_tracks_zmp_step_within_constraints():
    mpc = ZmpMpc(OMEGA, DT, N)
    state = np.zeros((3, 2))
    t_switch = 0.5
    zmps, coms = [], []
    for k in range(60):
        t_st = (k + 1 + np.arange(N)) * DT
        zr = np.stack([np.zeros(N), np.where(t_st < t_switch, 0.0, -0.07)], axis=1)
        A, b = polygons(t_st, t_switch)
        sol = mpc.solve(state, zr, A, b)
        state = mpc.A @ state + np.outer(mpc.B, sol.first_jerk)
        z = state[0] - state[2] / OMEGA**2
        # the realised ZMP stays in the stage polygon
        assert np.all(A[0] @ z <= b[0] + 1e-5)
        zmps.append(z)
        coms.append(state[0].copy())
    zmps, coms = np.array(zmps), np.array(coms)
    # preview: the CoM starts moving toward the new support before the ZMP switches
    assert coms[int(t_switch / DT) - 3, 1] < -0.002
    # and settles on the new reference
    assert zmps[-1, 1] == pytest.approx(-0.07, abs=2e-3)
    assert coms[-1, 1] == pytest.approx(-0.07, abs=5e-3)
    assert np.max(np.abs(zmps[:, 0])) < 1e-6


def test_constraints_bind_when_reference_violates():
    mpc = ZmpMpc(OMEGA, DT, N)
    zr = np.tile([0.0, -0.2], (N, 1))  # 7 cm outside the right sole
    A, b = polygons(np.ones(N), 0.0)
    sol = mpc.solve(np.zeros((3, 2)), zr, A, b)
    assert np.all(np.einsum("kmi,ki->km", A, sol.zmp) <= b + 1e-5)
    assert sol.zmp[-1, 1] == pytest.approx(-0.13, abs=1e-3)


def test_warm_start_equals_cold():
    warm, cold = ZmpMpc(OMEGA, DT, N), ZmpMpc(OMEGA, DT, N)
    state = np.zeros((3, 2))
    for k in range(10):
        t_st = (k + 1 + np.arange(N)) * DT
        zr = np.stack([np.zeros(N), np.where(t_st < 0.3, 0.0, -0.07)], axis=1)
        A, b = polygons(t_st, 0.3)
        sw = warm.solve(state, zr, A, b)
        cold.reset()
        sc = cold.solve(state, zr, A, b)
        np.testing.assert_allclose(sw.zmp, sc.zmp, atol=1e-4)
        state = sw.next_state


def test_infeasible_raises():
    mpc = ZmpMpc(OMEGA, DT, N)
    A, b = polygons(np.ones(N), 0.0)
    b = b.copy()
    b[3, 2] = -0.3  # y <= -0.3 and y >= -0.13: empty
    with pytest.raises(SolverError, match="zmp mpc"):
        mpc.solve(np.zeros((3, 2)), np.zeros((N, 2)), A, b)
    with pytest.raises(SolverError, match="non-finite"):
        mpc.solve(np.full((3, 2), np.nan), np.zeros((N, 2)), A, b)


def test_a_solve_does_not_depend_on_where_the_solver_sits_in_memory():
    """The same problem on fresh solvers, each made after a different amount of the heap is taken:
    one result, bit for bit. proxsuite's own iterate differs in its last bits with its work arrays'
    placement (here 2-3 different results over 40 solvers), so a run would depend on what ran before it
    in the same process; the exact solve on proxsuite's active set does not."""
    rng = np.random.default_rng(0)
    zr = np.tile([0.0, -0.2], (N, 1))
    A, b = polygons(np.ones(N), 0.0)
    results, held = set(), []
    for _ in range(40):
        held.append(bytearray(int(rng.integers(1, 5000))))  # move the small-object heap on
        mpc = ZmpMpc(OMEGA, DT, N)
        sol = mpc.solve(np.zeros((3, 2)), zr, A, b)
        assert sol.status == "PROXQP_SOLVED" and sol.n_active > 0
        results.add(sol.jerk.tobytes())
        held.append(mpc)
    assert len(results) == 1


def test_unconstrained_optimum_is_the_exact_minimiser():
    mpc = ZmpMpc(OMEGA, DT, N)
    zr = np.tile([0.01, -0.02], (N, 1))
    A, b = polygons(np.zeros(N), 1.0)  # the double-support box about the start: the reference is well inside
    sol = mpc.solve(np.zeros((3, 2)), zr, A, b)
    assert sol.status == "UNCONSTRAINED_OPTIMAL" and sol.iterations == 0
    g = 2.0 * mpc.Pu.T @ (-zr)  # z_free = 0 from rest; w_zmp = 1
    np.testing.assert_allclose(mpc._Hs @ sol.jerk, -g, rtol=0, atol=1e-12)
