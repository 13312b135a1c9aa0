"""Linear inverted pendulum with finite-sized feet (paper eqs. 1-7) and support polygons (eqs. 20-22).

Model: the CoM ``c`` moves on the plane ``z = z_c`` above the ground; the CoP ``p`` (the point where
the ground reaction acts, anywhere inside the support polygon thanks to the ankle torque of the
finite-sized foot) drives it::

    c_ddot = omega^2 (c - p),            omega = sqrt(g / z_c)          (eq. 4, 5)
    xi     = c + c_dot / omega           (DCM, eq. 6)
    xi_dot = omega (xi - p)              (eq. 7)
    c_dot  = omega (xi - c)              (the CoM converges to the DCM)

Support polygons are convex and stored as half-spaces ``A p <= b`` with one row per edge, in the
form of eq. 22: for a counter-clockwise edge ``a -> b`` the row is ``[b_y - a_y, a_x - b_x]`` and
the bound ``a_x b_y - b_x a_y``. Rows are normalised to unit normals so that ``b - A p`` is the
signed distance (m) to each edge, positive inside.

Units SI; world frame z up, x forward, y left; ground quantities are ``(2,)`` or ``(K, 2)`` arrays.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.81
"""Gravitational acceleration (m/s^2) used throughout wbc-dcm."""


def omega(com_height: float, g: float = GRAVITY) -> float:
    """Natural frequency ``sqrt(g / z_c)`` (1/s) of the LIPM with CoM height ``z_c`` (m)."""
    if not (com_height > 0 and math.isfinite(com_height)):
        raise ValueError(f"CoM height must be positive and finite, got {com_height}")
    return math.sqrt(g / com_height)


def dcm(com: np.ndarray, com_vel: np.ndarray, w: float) -> np.ndarray:
    """DCM ``xi = c + c_dot / omega`` (eq. 6) of ground-plane CoM position and velocity."""
    return np.asarray(com)[..., :2] + np.asarray(com_vel)[..., :2] / w


def foot_corners(position: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    """The 4 corners (4, 2), counter-clockwise, of a sole rectangle centred at ``position`` (x, y).

    ``length`` is along the foot's x axis (forward), ``width`` along its y axis.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(position, dtype=float)[:2] + local @ rot.T


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (H, 2) of 2-D points, counter-clockwise, collinear points dropped (monotone chain).

    Plain Python floats: the support polygons have 8 points, where numpy's per-call cost dominates."""
    pts = sorted(set(map(tuple, np.asarray(points, dtype=float).reshape(-1, 2).tolist())))
    if len(pts) < 3:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-12:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-12:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def halfspaces(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces ``A p <= b`` (eq. 22) of a convex counter-clockwise polygon, unit-normal rows."""
    v = np.asarray(vertices, dtype=float).reshape(-1, 2).tolist()
    rows, rhs = [], []
    for (ax, ay), (bx, by) in zip(v, v[1:] + v[:1]):
        nx, ny = by - ay, ax - bx
        n = math.sqrt(nx * nx + ny * ny)
        rows.append((nx / n, ny / n))
        rhs.append((ax * by - bx * ay) / n)
    return np.array(rows).reshape(-1, 2), np.array(rhs)


def support_polygon(feet: list[tuple[np.ndarray, float]], length: float, width: float) -> np.ndarray:
    """Support polygon vertices (counter-clockwise) of the feet in contact.

    ``feet`` lists ``(position, yaw)`` of each sole in contact: one foot in single support (SSP),
    two in double support (DSP, the convex hull of both soles, Figure 4 of the paper).
    """
    corners = np.concatenate([foot_corners(p, y, length, width) for p, y in feet])
    return convex_hull(corners) if len(feet) > 1 else corners


def padded_halfspaces(vertices: np.ndarray, rows: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces padded to a fixed number of rows with the trivial ``0 p <= 1`` (for fixed-size QPs)."""
    A, b = halfspaces(vertices)
    if len(b) > rows:
        raise ValueError(f"polygon has {len(b)} edges, more than the {rows} rows available")
    Ap = np.zeros((rows, 2))
    bp = np.ones(rows)
    Ap[: len(b)] = A
    bp[: len(b)] = b
    return Ap, bp


def margin(points: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed distance (m) of each point to the polygon boundary, positive inside (unit-normal rows)."""
    pts = np.atleast_2d(points)
    return np.min(b[None, :] - pts @ A.T, axis=1)
