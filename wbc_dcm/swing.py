"""Swing-foot trajectory: smooth lift-off and touchdown, apex ``height`` above the straight path.

Phase ``s`` in [0, 1] (``s = (t - t_lift) / (t_land - t_lift)``). Horizontal and height-difference
blend by the quintic ``sigma(s) = 10 s^3 - 15 s^4 + 6 s^5`` (zero velocity and acceleration at both
ends); the lift is ``16 height s^2 (1 - s)^2`` (zero velocity at both ends, ``height`` at s = 0.5).
Positions in the world frame (m); pure numpy.
"""

from __future__ import annotations

import numpy as np


def _sigma(s):
    return s * s * s * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2


def swing_position(p0, p1, height: float, s: float) -> np.ndarray:
    """Foot position (3,) at phase ``s`` from ``p0`` to ``p1`` (3,)."""
    return swing_state(p0, p1, height, s, 1.0)[0]


def swing_point(p0, p1, height: float, s: float) -> tuple[float, float, float]:
    """:func:`swing_position` as Python floats (the controller's per-tick form)."""
    return _swing(p0, p1, height, s)[0]


def swing_state(p0, p1, height: float, s: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and velocity (3,) (m/s, for a swing of ``duration`` s) at phase ``s``."""
    p, v = _swing(p0, p1, height, s)
    return np.array(p), np.array(v) / duration


def _swing(p0, p1, height: float, s: float) -> tuple[tuple, tuple]:
    """Position and phase rate (d/ds) at phase ``s``, as Python floats (called every control tick)."""
    s = min(max(float(s), 0.0), 1.0)
    x0, y0, z0 = np.asarray(p0, float).tolist()
    x1, y1, z1 = np.asarray(p1, float).tolist()
    sig, dsig = _sigma(s)
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    lift = 16 * height * s * s * (1 - s) ** 2
    dlift = 16 * height * (2 * s * (1 - s) ** 2 - 2 * s * s * (1 - s))
    return (x0 + sig * dx, y0 + sig * dy, (z0 + sig * dz) + lift), (dsig * dx, dsig * dy, dsig * dz + dlift)
