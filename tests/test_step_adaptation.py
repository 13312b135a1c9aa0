"""Tests of wbc_dcm.step_adaptation: nominal fixed point, push responses, bounds, dead band."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_dcm.errors import ConfigError, SolverError
from wbc_dcm.step_adaptation import StepAdapter, outside_band

OMEGA = float(np.sqrt(9.81 / 0.78))
STANCE = np.array([0.0, -0.07])  # right foot; the LEFT foot swings
U_NOM = np.array([0.10, 0.07])
B_NOM = np.array([-0.03, -0.05])
T_ELAPSED, T_REM = 0.3, 0.5


def adapter(**kw):
    args = dict(T_min=0.3, T_max=1.2, max_length=0.4, min_width=0.08, max_width=0.4)
    args.update(kw)
    return StepAdapter(OMEGA, **args)


def nominal_dcm(stance=STANCE, u=U_NOM, b=B_NOM, t_rem=T_REM):
    return stance + np.exp(-OMEGA * t_rem) * (u + b - stance)


def solve(sa, xi, **kw):
    args = dict(t_elapsed=T_ELAPSED, xi_meas=xi, stance_cop=STANCE, stance_yaw=0.0, side="left",
                u_nom=U_NOM, T_nom_remaining=T_REM, b_nom=B_NOM)
    args.update(kw)
    return sa.solve(**args)


def test_on_plan_returns_nominal():
    sa = adapter()
    r = solve(sa, nominal_dcm())
    np.testing.assert_allclose(r.u, U_NOM, atol=1e-6)
    np.testing.assert_allclose(r.b, B_NOM, atol=1e-6)
    assert r.T_remaining == pytest.approx(T_REM, abs=1e-6)
    assert not r.changed
    # rotated stance frame and right swing: still the nominal
    yaw = 0.4
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    st, u, b = R @ [0.0, 0.07], R @ [0.1, -0.07], R @ [-0.03, 0.05]
    r = sa.solve(T_ELAPSED, nominal_dcm(st, u, b), st, yaw, "right", u, T_REM, b)
    np.testing.assert_allclose(r.u, u, atol=1e-6)
    assert r.T_remaining == pytest.approx(T_REM, abs=1e-6)


def test_consistency_constraint_holds():
    sa = adapter()
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = nominal_dcm() + rng.normal(0.0, 0.03, 2)
        r = solve(sa, xi)
        tau = np.exp(OMEGA * r.T_remaining)
        np.testing.assert_allclose(r.u + r.b, (xi - STANCE) * tau + STANCE, atol=1e-6)


def test_lateral_push_outward_widens_or_hastens():
    sa = adapter()
    r0 = solve(sa, nominal_dcm())
    for dv in (0.01, 0.02, 0.04):
        r = solve(sa, nominal_dcm() + [0.0, dv])  # left swing: +y is outward
        assert r.changed
        assert r.u[1] > r0.u[1] + 1e-3 or r.T_remaining < r0.T_remaining - 1e-3
        assert r.u[1] > r0.u[1]  # with these weights it does widen
    # inward push: narrower (but no crossing)
    r = solve(sa, nominal_dcm() + [0.0, -0.03])
    assert r.u[1] < r0.u[1]
    assert r.u[1] >= STANCE[1] + 0.08 - 1e-6


def test_forward_push_lengthens_or_hastens():
    sa = adapter()
    r0 = solve(sa, nominal_dcm())
    for dx in (0.01, 0.03):
        r = solve(sa, nominal_dcm() + [dx, 0.0])
        assert r.u[0] > r0.u[0] + 1e-3 or r.T_remaining < r0.T_remaining - 1e-3
        assert r.u[0] > r0.u[0]
        assert r.T_remaining < r0.T_remaining  # the step also comes earlier
    r = solve(sa, nominal_dcm() - [0.03, 0.0])  # backward push: shorter step
    assert r.u[0] < r0.u[0]


def test_bounds_and_no_crossing_respected():
    sa = adapter()
    rng = np.random.default_rng(1)
    for yaw in (0.0, 0.5, -1.0):
        fwd, lat = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            for _ in range(20):
                t_el = rng.uniform(0.0, 1.1)
                xi = STANCE + rng.normal(0.0, 0.15, 2)
                r = sa.solve(t_el, xi, STANCE, yaw, side, STANCE + sgn * 0.15 * lat + 0.1 * fwd, 0.4,
                             np.zeros(2))
                d = r.u - STANCE
                assert -0.4 - 1e-6 <= fwd @ d <= 0.4 + 1e-6
                assert 0.08 - 1e-6 <= sgn * (lat @ d) <= 0.4 + 1e-6
                lo = max(0.3 - t_el, 0.05)
                hi = max(1.2 - t_el, lo)
                assert lo - 1e-6 <= r.T_remaining <= hi + 1e-6


def test_crossing_push_is_clamped_at_margin():
    sa = adapter()
    r = solve(sa, nominal_dcm() + [0.0, -0.25])  # huge inward push: would cross
    assert r.u[1] == pytest.approx(STANCE[1] + 0.08, abs=1e-5)
    assert r.T_remaining < T_REM  # then the timing shortens too


def test_infeasible_raises():
    sa = adapter(b_max=(0.05, 0.05))
    with pytest.raises(SolverError, match="step adaptation"):
        solve(sa, nominal_dcm() + [0.0, 0.5])  # far outside any capturable step
    # and it recovers on the next, feasible call
    r = solve(sa, nominal_dcm())
    np.testing.assert_allclose(r.u, U_NOM, atol=1e-6)
    with pytest.raises(SolverError, match="non-finite"):
        solve(sa, np.array([np.nan, 0.0]))
    with pytest.raises(ConfigError):
        adapter(min_width=0.5, max_width=0.4)


def test_warm_start_matches_cold():
    rng = np.random.default_rng(2)
    warm = adapter()
    for _ in range(20):
        xi = nominal_dcm() + rng.normal(0.0, 0.04, 2)
        a = solve(warm, xi)
        b = solve(adapter(), xi)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        assert a.T_remaining == pytest.approx(b.T_remaining, abs=1e-6)


def test_dead_band():
    band = (0.08, 0.04)
    assert not outside_band([0.07, 0.03], band)
    assert outside_band([0.09, 0.0], band)
    assert outside_band([0.0, -0.05], band)
    # the band is in the stance-foot frame: a 0.07 m error along a 90 deg yawed foot is lateral
    assert outside_band([0.07, 0.0], band, yaw=np.pi / 2)
    assert not outside_band([0.0, 0.07], band, yaw=np.pi / 2)


def test_a_landing_kept_on_its_stretch_still_captures_the_dcm():
    """fwd_bounds (a tread the landing must stay on): a forward push that would land past the
    stretch's end lands at its end instead, and the step's timing and offset change so that the
    DCM still ends the step at u + b (the QP's equality)."""
    sa = adapter()
    xi = nominal_dcm() + [0.04, 0.0]
    free = solve(sa, xi)
    assert free.u[0] > 0.13
    kept = solve(sa, xi, fwd_bounds=(0.0, 0.12))
    assert kept.u[0] == pytest.approx(0.12, abs=1e-6)
    tau = np.exp(OMEGA * kept.T_remaining)
    np.testing.assert_allclose(kept.u + kept.b, (xi - STANCE) * tau + STANCE, atol=1e-6)
    assert kept.T_remaining < free.T_remaining - 1e-3  # held short, it steps sooner
    with pytest.raises(SolverError, match="outside the step box"):
        solve(sa, xi, fwd_bounds=(0.5, 0.6))  # beyond max_length: no landing there


def test_foothold_stretch_is_the_nearest_free_run_preferring_clearance():
    """foothold_stretch: the run of free places nearest to the point, along the heading; places
    with the clearance if any lie within the search, else any free place; None if none is."""
    from wbc_dcm.footsteps import FOOTHOLD_CLEARANCE
    from wbc_dcm.step_adaptation import foothold_stretch

    def across(x, c):  # a riser band at x in (0.30, 0.40), kept c away from
        return 0.30 - c < x < 0.40 + c

    def foothold(x, y, yaw, c):
        return not across(x, c)

    lo, hi = foothold_stretch(foothold, [0.33, -0.07], 0.0)
    assert hi == pytest.approx(0.30 - FOOTHOLD_CLEARANCE, abs=0.011) and lo == pytest.approx(0.21, abs=1e-9)
    lo, hi = foothold_stretch(foothold, [0.38, -0.07], 0.0)  # nearer the far side
    assert lo == pytest.approx(0.40 + FOOTHOLD_CLEARANCE, abs=0.011) and hi == pytest.approx(0.50, abs=1e-9)
    # turned by 90 degrees the walk runs along y: the same band across x is then everywhere or nowhere
    assert foothold_stretch(foothold, [0.35, 0.0], np.pi / 2) is None
    lo, hi = foothold_stretch(foothold, [0.20, 0.0], np.pi / 2)
    assert lo == pytest.approx(-0.12, abs=1e-9) and hi == pytest.approx(0.12, abs=1e-9)
    # no place with the clearance within the search, a free one without it
    narrow = lambda x, y, yaw, c: not (0.30 - 3 * c < x < 0.40 + 3 * c or 0.45 - c < x < 0.50 + c)  # noqa: E731
    lo, hi = foothold_stretch(narrow, [0.35, 0.0], 0.0, search=0.08)
    assert narrow(lo, 0.0, 0.0, 0.0) and narrow(hi, 0.0, 0.0, 0.0) and hi - lo >= 0.02 - 1e-9
    assert not narrow(lo, 0.0, 0.0, FOOTHOLD_CLEARANCE)


def test_a_landing_the_swing_cannot_reach_in_time_gets_the_time_it_needs():
    """A forward push at mid support with the swinging sole still at its lift-off point: the free
    answer asks the sole to cover its step faster than ``step.swing_speed``; with the sole's
    position the policy gives the step the time it needs (and the landing moves on with the DCM)."""
    from wbc_dcm.config import load_scenario
    from wbc_dcm.dcm_planner import plan_from_gait
    from wbc_dcm.footsteps import plan_footsteps
    from wbc_dcm.gait import GaitState
    from wbc_dcm.step_adaptation import StepAdaptationPolicy

    sc = load_scenario("flat", [])
    sole = (0.22, 0.12)
    planned = plan_footsteps(sc.gait, sole_size=sole)
    cfg = sc.controller
    assert cfg.step.swing_speed == 1.5

    def answer(swing_xy):
        gait = GaitState(planned, sole)
        plan = plan_from_gait(planned, OMEGA)
        policy = StepAdaptationPolicy(OMEGA, cfg.step, planned.t_ds, planned.ds_split, cfg.replan_steps)
        sw = gait.swing
        t = 0.5 * (sw.t_lift + sw.t_land)
        u, t_end = policy.propose(t, 0.5, gait, plan, plan.dcm(t)[0] + [0.12, 0.0], swing_xy)
        return u, t_end - t, gait.positions[sw.src, :2], policy.ds_part

    u_free, T_free, lift, ds_part = answer(None)
    assert np.linalg.norm(u_free - lift) / 1.5 + ds_part > T_free + 0.05  # too fast for the sole (measured: 67 ms short)
    u, T, _, _ = answer(lift)
    assert T == pytest.approx(np.linalg.norm(u - lift) / 1.5 + ds_part, abs=1e-3)  # just reachable
    assert T > T_free + 0.06 and u[0] > u_free[0] + 0.02  # later, so farther on (to the step box's end)
