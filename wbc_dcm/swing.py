"""Swing foot: its trajectory (smooth lift-off and touchdown, apex ``height`` above the straight
path) and the swing in flight (phase, a landing target that moves smoothly when step adaptation
retargets it, late descent on rough ground, a foot held up while it lags its target).

Phase ``s`` in [0, 1]. Horizontal motion and height difference blend by the quintic
``sigma(s) = 10 s^3 - 15 s^4 + 6 s^5`` (zero velocity and acceleration at both ends); the lift is
``16 height s^2 (1 - s)^2`` (zero velocity at both ends, ``height`` at s = 0.5). Positions in the
world frame (m); pure numpy.
"""

from __future__ import annotations

import numpy as np


def _sigma(s: float) -> tuple[float, float]:
    """The quintic blend and its derivative d/ds."""
    return s**3 * (10 - 15 * s + 6 * s**2), 30 * s**2 * (1 - s) ** 2


def _bump(s: float) -> tuple[float, float]:
    """The lift profile 16 s^2 (1 - s)^2 (1 at s = 0.5) and its derivative d/ds."""
    return 16 * s**2 * (1 - s) ** 2, 32 * s * (1 - s) * (1 - 2 * s)


def swing_state(p0, p1, height: float, s: float, duration: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and velocity (3,) (m/s, for a swing of ``duration`` s) at phase ``s`` from
    ``p0`` to ``p1`` (3,)."""
    s = min(max(float(s), 0.0), 1.0)
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    sig, dsig = _sigma(s)
    bump, dbump = _bump(s)
    lift = np.array([0.0, 0.0, height * bump])
    dlift = np.array([0.0, 0.0, height * dbump])
    return p0 + sig * (p1 - p0) + lift, (dsig * (p1 - p0) + dlift) / duration


def swing_position(p0, p1, height: float, s: float) -> np.ndarray:
    """Foot position (3,) at phase ``s`` from ``p0`` to ``p1`` (3,)."""
    return swing_state(p0, p1, height, s)[0]


# evenly spaced points along a swing's straight path, lift-off to landing, checked against known
# terrain (the lift-off point itself is not: the sole stands there)
CLEARANCE_SAMPLES = 12


def swing_clearance(height_at, p0, p1, R, sole_length: float) -> float:
    """Extra apex (m) so that a swing from ``p0`` to ``p1`` (3,) clears known terrain bulging above
    its straight path: the most the ground (``height_at(x, y)``, vectorised) rises above the sole's
    heel, centre or toe, the sole turned as it will land (``R`` (3, 3), world from sole; the swing
    holds its landing orientation), at the ``CLEARANCE_SAMPLES`` points but lift-off; 0 when nothing
    does.

    The heel and toe lie ``sole_length / 2`` fore and aft of the centre: a sole stepping down past a
    tread edge crosses it with its heel after its centre has passed, and one stepping up meets the
    riser with its toe first (steps seed 7: a landing whose heel was to clear the edge by 5 mm came
    down 26 mm short, onto the rim, and the robot fell). Measured with the centre alone against heel,
    centre and toe (``wbc-dcm sweep steps``): random treads seeds 1-20 walked 16 / 18 of 20, 21-30
    7 / 9 of 10, 31-40 8 / 10 of 10; on the random heightfield the apex rises 2-3 mm on average, on
    treads 6 mm (at most 35). It raises the apex only: the quintic blend still finishes the
    horizontal motion last, so a heel that passes a rim just before touchdown passes it low (seed 7's
    landing: 22 mm under the rim's top at phase 0.88 with either apex, were the foot on its path).
    """
    p0, p1, R = (np.asarray(a, dtype=float) for a in (p0, p1, R))
    a = np.linspace(0.0, 1.0, CLEARANCE_SAMPLES)[1:]
    path = p0[None, :] + a[:, None] * (p1 - p0)[None, :]
    half = 0.5 * float(sole_length)
    offsets = np.array([-half, 0.0, half])[:, None] * R[:, 0][None, :]  # heel, centre, toe (3, 3)
    points = (path[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    bump = np.asarray(height_at(points[:, 0], points[:, 1]), dtype=float) - points[:, 2]
    return float(max(0.0, np.max(bump)))


class SwingFoot:
    """The swing in flight.

    ``start`` at lift-off; then every control period ``advance`` integrates the phase so that it
    reaches 1 exactly at the (possibly adapted) touchdown time, ``retarget`` moves the landing
    target toward the footstep at most ``retarget_speed`` (m/s), and ``target`` is the foot's
    position now. On known rough ground a swing that finds no ground on time keeps descending at
    ``late_descent`` (m/s), at most ``late_max`` (m) below its target (``descend``).

    A fast retarget can outrun the leg: the sole then lags its target and, following the target's
    descent, lands short. ``measure`` gives the sole's measured position each control period; in
    the second half of the swing, while it lags its target horizontally by more than
    ``lag_tolerance`` (m), the target's height is raised to at least ``lag_lift`` (m/m) times the
    excess lag (at most ``lag_lift_max``; ``lag_lift`` 0: the apex height), and ``lagging`` tells
    the controller not to land it on the clock.
    """

    def __init__(self, height: float, retarget_speed: float, late_descent: float, late_max: float, dt: float,
                 lag_tolerance: float = np.inf, lag_lift: float = 0.0, lag_lift_max: float = 0.0):
        self.height = height
        self.retarget_speed = retarget_speed
        self.late_descent = late_descent
        self.late_max = late_max
        self.dt = dt
        self.lag_tolerance, self.lag_lift, self.lag_lift_max = lag_tolerance, lag_lift, lag_lift_max
        self.active = False
        self.phase = 0.0
        self.late = 0.0
        self.measured: np.ndarray | None = None

    def start(self, lift: np.ndarray, goal: np.ndarray, clearance: float = 0.0) -> None:
        """Lift-off from ``lift`` (3,) toward ``goal`` (3,), with ``clearance`` (m) added to the apex."""
        self.active = True
        self.lift = np.array(lift, dtype=float)
        self.goal = np.array(goal, dtype=float)
        self.apex = self.height + clearance
        self.phase = 0.0
        self.late = 0.0
        self.measured = None

    def advance(self, t: float, t_land: float) -> float:
        """One control period later: the phase, reaching 1 at ``t_land``."""
        self.phase += self.dt * (1.0 - self.phase) / max(t_land - t + self.dt, self.dt)
        return min(self.phase, 1.0)

    @property
    def ended(self) -> bool:
        """The phase has reached 1 (the planned touchdown time)."""
        return self.phase >= 1.0 - 1e-9

    def at_goal(self, footstep: np.ndarray, tol: float = 0.01) -> bool:
        """The moving landing target has reached the footstep (within ``tol`` m)."""
        return bool(np.linalg.norm(np.asarray(footstep) - self.goal) < tol)

    def retarget(self, footstep: np.ndarray) -> None:
        """Move the landing target toward the (possibly adapted) footstep, rate-limited."""
        err = np.asarray(footstep, dtype=float) - self.goal
        n = float(np.linalg.norm(err))
        step = self.retarget_speed * self.dt
        self.goal = self.goal + (err if n <= step else err * (step / n))

    def can_descend(self) -> bool:
        return self.late < self.late_max

    def descend(self) -> None:
        """No ground yet at the end of the swing: keep lowering the foot one control period more."""
        self.late += self.late_descent * self.dt

    def measure(self, position: np.ndarray) -> None:
        """The swing sole's measured position (3,), world, this control period."""
        self.measured = np.asarray(position, dtype=float)

    def _lag(self, point: np.ndarray) -> float:
        """Horizontal distance (m) of the measured sole from ``point`` (0 before any measurement)."""
        return 0.0 if self.measured is None else float(np.linalg.norm(point[:2] - self.measured[:2]))

    @property
    def lagging(self) -> bool:
        """The measured sole is farther than ``lag_tolerance`` from the landing target."""
        return self._lag(self.goal) > self.lag_tolerance

    def target(self) -> np.ndarray:
        """The foot's position target now (3,), world."""
        p = swing_position(self.lift, self.goal, self.apex, self.phase)
        excess = self._lag(p) - self.lag_tolerance
        if self.phase > 0.5 and excess > 0:  # held up while it lags (class docstring)
            hold = min(self.lag_lift * excess, self.lag_lift_max) if self.lag_lift > 0 else self.apex
            p[2] += max(hold - self.apex * _bump(self.phase)[0], 0.0)  # lift above the path at least hold
        p[2] -= self.late
        return p
