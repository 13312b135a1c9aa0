"""The swing foot: its trajectory, and the swing in flight (phase, retargeting, late descent)."""

import numpy as np
import pytest

from wbc_dcm.swing import CLEARANCE_SAMPLES, SwingFoot, swing_clearance, swing_position, swing_state


def test_swing_trajectory_ends_apex_and_velocity():
    """The swing foot leaves and lands at rest, peaks at the swing height mid-way, and its velocity
    is the derivative of its position."""
    p0, p1, h, T = np.array([0.0, 0.07, 0.0]), np.array([0.2, 0.08, 0.03]), 0.025, 0.6
    np.testing.assert_allclose(swing_position(p0, p1, h, 0.0), p0, atol=1e-15)
    np.testing.assert_allclose(swing_position(p0, p1, h, 1.0), p1, atol=1e-15)
    for s in (0.0, 1.0):
        np.testing.assert_allclose(swing_state(p0, p1, h, s, T)[1], 0.0, atol=1e-12)
    mid = swing_position(p0, p1, h, 0.5)
    assert mid[2] == pytest.approx(0.5 * (p0[2] + p1[2]) + h)
    for s in np.linspace(0.05, 0.95, 7):
        ds = 1e-6
        fd = (swing_position(p0, p1, h, s + ds) - swing_position(p0, p1, h, s - ds)) / (2 * ds * T)
        np.testing.assert_allclose(swing_state(p0, p1, h, s, T)[1], fd, atol=1e-6)


def test_phase_reaches_one_at_the_touchdown_time_even_when_retimed():
    dt = 0.005
    foot = SwingFoot(0.025, retarget_speed=3.0, late_descent=0.15, late_max=0.06, dt=dt)
    foot.start(np.zeros(3), np.array([0.1, 0.0, 0.0]))
    t, t_land = 0.0, 0.6
    while not foot.ended:
        t += dt
        if abs(t - 0.3) < dt / 2:
            t_land = 0.5  # step adaptation shortens the swing mid-way
        foot.advance(t, t_land)
    assert t == pytest.approx(0.5, abs=dt)


def test_landing_target_moves_at_the_retarget_speed():
    dt, v = 0.005, 3.0
    foot = SwingFoot(0.025, retarget_speed=v, late_descent=0.15, late_max=0.06, dt=dt)
    foot.start(np.zeros(3), np.array([0.1, 0.0, 0.0]))
    new = np.array([0.25, 0.1, 0.0])
    foot.retarget(new)
    assert np.linalg.norm(foot.goal - [0.1, 0.0, 0.0]) == pytest.approx(v * dt)
    for _ in range(100):
        foot.retarget(new)
    assert foot.at_goal(new, tol=1e-12)
    # a late swing keeps descending, at most late_max below its target
    foot.phase = 1.0
    while foot.can_descend():
        foot.descend()
    assert foot.target()[2] == pytest.approx(-0.06, abs=0.15 * dt)


def test_a_foot_behind_its_target_is_held_up_and_not_landed_on_the_clock():
    """A retarget the leg cannot follow: in the second half of the swing the measured sole lags its
    target, so the target's height is raised by lag_lift per metre of lag beyond the tolerance
    (capped), and the swing reports it lags its landing target; a sole on its target is not."""
    foot = SwingFoot(0.025, retarget_speed=3.0, late_descent=0.15, late_max=0.06, dt=0.005,
                     lag_tolerance=0.03, lag_lift=0.4, lag_lift_max=0.06)
    foot.start(np.zeros(3), np.array([0.3, 0.0, 0.0]))
    foot.phase = 0.9
    nominal = swing_position(np.zeros(3), np.array([0.3, 0.0, 0.0]), 0.025, 0.9)
    foot.measure(nominal)  # on its target
    np.testing.assert_allclose(foot.target(), nominal, atol=1e-15)
    assert not foot.lagging  # 3 mm from the landing target
    foot.measure(nominal - [0.13, 0.0, 0.0])  # 13 cm behind: 0.4 * (0.13 - 0.03) = 4 cm up
    assert foot.target()[2] == pytest.approx(0.04)
    assert foot.lagging
    foot.measure(nominal - [0.5, 0.0, 0.0])  # far behind: capped
    assert foot.target()[2] == pytest.approx(0.06)
    foot.phase = 0.3  # rising half: the ordinary profile
    foot.measure(np.zeros(3))
    np.testing.assert_allclose(foot.target(), swing_position(np.zeros(3), foot.goal, 0.025, 0.3), atol=1e-15)
    foot.phase, foot.lag_lift = 0.9, 0.0  # lag_lift 0 holds the apex
    foot.measure(nominal - [0.13, 0.0, 0.0])
    assert foot.target()[2] == pytest.approx(0.025)
    foot.measure(foot.goal)
    assert not foot.lagging


def _tread(edge: float, drop: float):
    """Ground at 0 up to x = edge, ``drop`` (m, negative: lower) beyond: a step down along x."""
    return lambda x, y: np.where(np.asarray(x) < edge, 0.0, drop)


def test_clearance_counts_the_heel_crossing_a_tread_edge():
    """Steps seed 7's landing: from x 0.07 on the upper tread to 0.415 on one 38 mm lower whose edge
    is at 0.30. The centre passes the edge early; the heel (0.11 m behind) is still over the upper
    tread at the last sample before the landing, where the straight path has come down 10/11 of the
    drop: that is the clearance. The centre alone saw only the drop at the last sample before x 0.30."""
    ground = _tread(0.30, -0.038)
    p0, p1 = np.array([0.07, -0.07, 0.0]), np.array([0.415, -0.07, -0.038])
    a = np.linspace(0.0, 1.0, CLEARANCE_SAMPLES)
    last_heel_over_upper = a[(p0[0] + a * (p1[0] - p0[0]) - 0.11) < 0.30][-1]
    assert swing_clearance(ground, p0, p1, np.eye(3), 0.22) == pytest.approx(0.038 * last_heel_over_upper, abs=1e-12)
    centre_only = swing_clearance(ground, p0, p1, np.eye(3), 0.0)
    assert centre_only == pytest.approx(0.038 * a[(p0[0] + a * (p1[0] - p0[0])) < 0.30][-1], abs=1e-12)
    assert centre_only < 0.8 * swing_clearance(ground, p0, p1, np.eye(3), 0.22)


def test_clearance_is_zero_over_flat_ground_and_along_a_slope_the_sole_lies_on():
    p0, p1 = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.0, 0.0])
    assert swing_clearance(lambda x, y: np.zeros_like(x), p0, p1, np.eye(3), 0.22) == 0.0
    slope = np.radians(12.0)  # ground z = x tan(slope); the sole landing on it is pitched with it
    R = np.array([[np.cos(slope), 0.0, -np.sin(slope)], [0.0, 1.0, 0.0], [np.sin(slope), 0.0, np.cos(slope)]])
    up = np.array([0.3, 0.0, 0.3 * np.tan(slope)])
    ground = lambda x, y: np.asarray(x) * np.tan(slope)
    assert swing_clearance(ground, p0, up, R, 0.22) == pytest.approx(0.0, abs=1e-12)
    # held level instead, its toe would dig into the slope by half a sole times its grade
    assert swing_clearance(ground, p0, up, np.eye(3), 0.22) == pytest.approx(0.11 * np.tan(slope), abs=1e-12)
