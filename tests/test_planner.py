"""Properties of the footstep and DCM planners (paper eqs. 8-14) that would fail if they were wrong."""

import math

import numpy as np
import pytest

from wbc_dcm.config import GaitConfig
from wbc_dcm.dcm_planner import plan_from_gait, replan
from wbc_dcm.footsteps import plan_footsteps
from wbc_dcm.lipm import halfspaces, margin, omega, support_polygon

W = omega(0.78)
GAITS = [
    GaitConfig(),
    GaitConfig(step_length=0.2, step_width=0.2, n_steps=7, first_swing="left", double_support_ratio=0.4),
    GaitConfig(step_length=-0.05, step_duration=0.5, n_steps=5, double_support_split=0.3, direction=0.7),
    GaitConfig(step_length=0.0, n_steps=2, initial_double_support=0.5, double_support_ratio=0.1),
]


@pytest.fixture(params=range(len(GAITS)))
def planned(request):
    gait = GAITS[request.param]
    gp = plan_footsteps(gait)
    return gait, gp, plan_from_gait(gp, W)


def test_step_cops_and_timing(planned):
    gait, gp, plan = planned
    n = gait.n_steps
    assert len(gp.cops) == n + 2 and len(gp.swings) == n
    np.testing.assert_allclose(gp.step_t1[:-1], gp.step_t0[1:])
    np.testing.assert_allclose(np.diff(gp.step_t0[1:]), gait.step_duration)
    assert math.isinf(gp.step_t1[-1])
    # first and last CoP between both feet; each swing's CoP on its stance foot
    f = gp.footsteps
    np.testing.assert_allclose(gp.cops[0], 0.5 * (f[0].position[:2] + f[1].position[:2]))
    for k, s in enumerate(gp.swings, start=1):
        np.testing.assert_allclose(gp.cops[k], f[s.stance].position[:2])
        assert f[s.src].side == f[s.dst].side == s.side != f[s.stance].side
    last_l = max(i for i, x in enumerate(f) if x.side == "left")
    last_r = max(i for i, x in enumerate(f) if x.side == "right")
    np.testing.assert_allclose(gp.cops[-1], 0.5 * (f[last_l].position[:2] + f[last_r].position[:2]))
    # feet end side by side, (n - 1) step lengths ahead
    fwd = np.array([math.cos(gait.direction), math.sin(gait.direction)])
    assert np.dot(f[last_l].position[:2] - f[last_r].position[:2], fwd) == pytest.approx(0, abs=1e-12)
    assert np.dot(gp.cops[-1] - gp.cops[0], fwd) == pytest.approx((n - 1) * gait.step_length)


def test_end_of_step_recursion_independent(planned):
    """Eq. 9 recomputed from scratch, and eq. 10 outside the blend windows to 1e-9."""
    gait, gp, plan = planned
    r, dur = gp.cops, gp.durations
    M = len(r)
    eos = [None] * M
    eos[M - 2] = r[M - 1]
    for i in range(M - 2, 0, -1):
        eos[i - 1] = r[i] + math.exp(-W * dur[i]) * (eos[i] - r[i])
    np.testing.assert_allclose(plan.xi_eos[: M - 1], np.array(eos[: M - 1]), atol=1e-12)
    t = np.linspace(0, plan.t_end + 1, 4000)
    out = ~plan.in_blend(t)
    i = np.searchsorted(gp.step_t1, t, side="right")
    xi_expected = np.array(
        [r[k] + (math.exp(W * (tt - gp.step_t1[k])) * (plan.xi_eos[k] - r[k]) if k < M - 1 else 0) for tt, k in zip(t, i)]
    )
    xi, _ = plan.dcm(t)
    assert out.sum() > 1000
    np.testing.assert_allclose(xi[out], xi_expected[out], atol=1e-9)


def test_continuity_at_every_boundary(planned):
    gait, gp, plan = planned
    eps = 1e-7
    times = np.concatenate([plan.blend.ravel(), gp.step_t1[:-1]])
    for tb in times:
        a, b = np.array([tb - eps]), np.array([tb + eps])
        for f in (lambda t: plan.dcm(t)[0], lambda t: plan.dcm(t)[1], plan.cop, lambda t: plan.com(t)[0]):
            assert np.abs(f(a) - f(b)).max() < 1e-5, tb


def test_lipm_relations_and_com_integration(planned):
    gait, gp, plan = planned
    dt = 2e-4
    t = np.arange(0, plan.t_end + 2, dt)
    xi, xid = plan.dcm(t)
    c, cv = plan.com(t)
    # xi_dot from finite differences, c_dot = omega (xi - c) integrated independently (RK2)
    # trapezoid rule: xi[k+1] - xi[k] = dt (xid[k] + xid[k+1]) / 2 up to O(dt^2 |xi'''|) and the
    # curvature jumps at the blend ends
    np.testing.assert_allclose(np.diff(xi, axis=0) / dt, 0.5 * (xid[1:] + xid[:-1]), atol=5e-4)
    cn = np.empty_like(c)
    cn[0] = gp.cops[0]
    for k in range(len(t) - 1):
        mid = cn[k] + 0.5 * dt * W * (xi[k] - cn[k])
        cn[k + 1] = cn[k] + dt * W * (0.5 * (xi[k] + xi[k + 1]) - mid)
    assert np.abs(cn - c).max() < 1e-5
    np.testing.assert_allclose(cv, W * (xi - c), atol=1e-12)


def test_cop_inside_support_polygon(planned):
    gait, gp, plan = planned
    L, Wd = gp.sole_size
    t = np.linspace(0, plan.t_end + 1, 3000)
    cop = plan.cop(t)
    for tt, p in zip(t, cop):
        feet = [(gp.footsteps[i].position, gp.footsteps[i].yaw) for i in gp.contacts_at(tt)]
        A, b = halfspaces(support_polygon(feet, L, Wd))
        assert margin(p, A, b)[0] > -1e-9, (tt, p, len(feet))


def test_plan_ends_standing_on_final_cop(planned):
    gait, gp, plan = planned
    t_late = plan.t_end + 12 / W
    xi, xid = plan.dcm(t_late)
    c, cv = plan.com(t_late)
    np.testing.assert_allclose(xi, gp.cops[-1], atol=1e-12)
    np.testing.assert_allclose(xid, 0, atol=1e-12)
    np.testing.assert_allclose(c, gp.cops[-1], atol=1e-5)
    np.testing.assert_allclose(plan.dcm(0.0)[0], gp.cops[0])
    np.testing.assert_allclose(plan.cop(0.0), gp.cops[0])


@pytest.mark.parametrize("frac", [0.05, 0.3, 0.5, 0.77, 0.97])
def test_replan_from_own_state_reproduces_plan(planned, frac):
    gait, gp, plan = planned
    t = gp.step_t0[1] + frac * (plan.t_end - gp.step_t0[1])
    i = gp.step_index(t)
    if i > 0 and t < gp.step_t0[i] + (1 - gp.ds_split) * gp.t_ds:
        i -= 1  # inside the DSP window straddling the start of step i: keep the previous step
    xi, _ = plan.dcm(t)
    c, _ = plan.com(t)
    rp = replan(t, xi, gp.cops[i:], gp.durations[i:], W, gp.t_ds, gp.ds_split, t_first=gp.step_t0[i], com=c)
    tt = np.linspace(t, plan.t_end + 1, 700)
    np.testing.assert_allclose(rp.dcm(tt)[0], plan.dcm(tt)[0], atol=1e-9)
    np.testing.assert_allclose(rp.cop(tt), plan.cop(tt), atol=1e-9)
    np.testing.assert_allclose(rp.com(tt)[0], plan.com(tt)[0], atol=1e-9)


def test_replan_starts_at_measured_dcm_and_rejoins():
    gp = plan_footsteps(GaitConfig())
    plan = plan_from_gait(gp, W)
    t = gp.step_t0[5] + 0.3
    off = np.array([0.03, -0.02])
    xi, xid = plan.dcm(t)
    c, _ = plan.com(t)
    rp = replan(t, xi + off, gp.cops[5:15], gp.durations[5:15], W, gp.t_ds, gp.ds_split, t_first=gp.step_t0[5], com=c)
    np.testing.assert_allclose(rp.dcm(t)[0], xi + off, atol=1e-12)
    np.testing.assert_allclose(rp.dcm(t)[1], xid, atol=1e-12)  # the fade has zero slope at t
    np.testing.assert_allclose(rp.com(t)[0], c, atol=1e-12)
    t_after = gp.step_t1[5] + 0.01
    np.testing.assert_allclose(rp.dcm(t_after)[0], plan.dcm(t_after)[0], atol=1e-6)
    # CoM of the replan still obeys c_dot = omega (xi - c)
    tt = np.linspace(t, t + 2, 20001)
    cr, cvr = rp.com(tt)
    np.testing.assert_allclose(np.gradient(cr, tt[1] - tt[0], axis=0)[1:-1], cvr[1:-1], atol=1e-4)


def test_changed_durations_move_the_reference():
    """Step adaptation feeds new durations: a shorter current step ends the DCM segment earlier."""
    gp = plan_footsteps(GaitConfig())
    t = gp.step_t0[5] + 0.2
    xi, _ = plan_from_gait(gp, W).dcm(t)
    d = gp.durations[5:15].copy()
    d[0] -= 0.2
    rp = replan(t, xi, gp.cops[5:15], d, W, gp.t_ds, gp.ds_split, t_first=gp.step_t0[5])
    assert rp.step_t1[0] == pytest.approx(gp.step_t1[5] - 0.2)
    np.testing.assert_allclose(rp.dcm(rp.step_t1[0] + 0.1)[0], rp.cops[1] + math.exp(W * (0.1 - d[1])) * (rp.xi_eos[1] - rp.cops[1]), atol=1e-9)


def test_infeasible_timing_raises():
    from wbc_dcm.errors import PlanError

    with pytest.raises(PlanError, match="double support"):
        replan(0.0, np.zeros(2), np.zeros((4, 2)), np.array([0.5, 0.1, 0.5, np.inf]), W, 0.2)
    dur = np.array([0.5, 0.6, 0.6, np.inf])
    for bad in (0.0, -0.1, np.inf, np.nan):
        with pytest.raises(PlanError, match="converge"):
            replan(0.1, np.zeros(2), np.zeros((4, 2)), dur, W, 0.2, converge=bad)
    with pytest.raises(PlanError, match="not finite"):
        replan(0.1, np.array([np.nan, 0.0]), np.zeros((4, 2)), dur, W, 0.2)
    with pytest.raises(PlanError, match="com="):
        replan(0.1, np.zeros(2), np.zeros((4, 2)), dur, W, 0.2).com(0.2)


def test_grid_scalar_and_unsorted_evaluations_agree():
    """A grid, scalars (Python and numpy) and times out of order give the same reference, with and
    without a replan offset, and the shapes are (2,) for a scalar and (K, 2) otherwise."""
    gp = plan_footsteps(GaitConfig())
    plan = plan_from_gait(gp, W)
    t = gp.step_t0[5] + 0.3
    xi, _ = plan.dcm(t)
    c, _ = plan.com(t)
    rp = replan(t, xi + [0.02, -0.01], gp.cops[5:15], gp.durations[5:15], W, gp.t_ds, gp.ds_split,
                t_first=gp.step_t0[5], com=c)
    rng = np.random.default_rng(0)
    for p, t_start in ((plan, 0.0), (rp, t)):
        for k in range(40):
            grid = t_start + 0.05 * k + 0.02 * np.arange(31)
            xg, vg = p.dcm(grid)
            xs = np.array([p.dcm(float(tt))[0] for tt in grid])
            vs = np.array([p.dcm(tt)[1] for tt in grid])  # numpy scalars
            np.testing.assert_allclose(xg, xs, atol=1e-12)
            np.testing.assert_allclose(vg, vs, atol=1e-12)
            perm = rng.permutation(31)
            xu, vu = p.dcm(grid[perm])
            np.testing.assert_allclose(xu, xg[perm], atol=1e-12)
            np.testing.assert_allclose(vu, vg[perm], atol=1e-12)
            cg, cvg = p.com(grid)
            cs = np.array([np.concatenate(p.com(float(tt))) for tt in grid])
            np.testing.assert_allclose(cg, cs[:, :2], atol=1e-12)
            np.testing.assert_allclose(cvg, cs[:, 2:], atol=1e-12)
    assert plan.dcm(0.5)[0].shape == (2,) and plan.dcm(np.float64(0.5))[1].shape == (2,)
    assert plan.dcm(np.array([]))[0].shape == (0, 2)
    assert np.isnan(plan.dcm(np.array([np.nan, 1.0]))[0][0]).all()
    assert plan.com(0.5)[1].shape == (2,) and plan.com([0.5, 0.6])[0].shape == (2, 2)
    assert plan.cop(0.5).shape == (2,) and plan.cop(np.zeros((2, 3))).shape == (6, 2)


def test_plan_is_immutable_and_replan_leaves_it_unchanged():
    """A built plan cannot be changed (fields nor arrays), and replanning returns a new plan
    without touching the one it started from."""
    import dataclasses

    gp = plan_footsteps(GaitConfig())
    plan = plan_from_gait(gp, W)
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.omega = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.cops = np.zeros((3, 2))
    for name in ("cops", "step_t0", "step_t1", "xi_eos", "blend"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(plan, name)[0] = 1.0
    cops = gp.cops.copy()
    plan2 = plan_from_gait(gp, W)
    gp.cops[3] += 1.0  # the caller's arrays are copied
    np.testing.assert_array_equal(plan2.cops, cops)
    gp.cops[3] -= 1.0

    tt = np.linspace(0.0, plan.t_end + 1, 997)
    before = (*plan.dcm(tt), *plan.com(tt), plan.cops.copy(), plan.step_t1.copy(), plan.blend.copy())
    t = gp.step_t0[5] + 0.3
    xi, _ = plan.dcm(t)
    c, _ = plan.com(t)
    d = gp.durations[5:15].copy()
    d[0] -= 0.1
    rp = replan(t, xi + [0.04, -0.03], gp.cops[5:15] + 0.01, d, W, gp.t_ds, gp.ds_split,
                t_first=gp.step_t0[5], com=c + 0.01)
    assert rp is not plan and rp.step_t1[0] == pytest.approx(gp.step_t1[5] - 0.1)
    after = (*plan.dcm(tt), *plan.com(tt), plan.cops, plan.step_t1, plan.blend)
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    assert np.abs(rp.dcm(t)[0] - plan.dcm(t)[0]).max() > 0.03  # (the replan differs)

