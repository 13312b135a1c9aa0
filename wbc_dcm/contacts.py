"""Contact schedule: the support segments of a gait and their support polygons (paper eqs. 20-22).

The footsteps' contact intervals (:class:`~wbc_dcm.gait.GaitState`) cut the time line into
segments between contact events; in each segment a fixed set of soles touches the ground and the
support polygon is their convex hull (one sole in single support, the hull of both in double
support), stored as half-spaces ``A p <= b`` with unit-normal rows (:mod:`wbc_dcm.lipm`), padded to
a fixed number of rows for the fixed-size QPs, optionally shrunk by a margin (m) so a CoP on the
polygon's edge is still that far inside the real soles.

Polygons are built when a look-up first reaches their segment: while a landing settles the
footsteps move every tick, and most segments are never looked at before the next change. The
schedule follows its gait state by the state's version counters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gait import GaitState
from .lipm import halfspaces, support_polygon


@dataclass(frozen=True)
class SupportPolygon:
    """The support of one segment: ``feet`` (footstep indices in contact), ``vertices`` (V, 2)
    counter-clockwise, and ``A`` (rows, 2), ``b`` (rows,) with ``A p <= b`` inside (shrunk by the
    schedule's margin; padding rows ``0 p <= 1``)."""

    feet: tuple[int, ...]
    vertices: np.ndarray
    A: np.ndarray
    b: np.ndarray


class ContactSchedule:
    """Support segments and polygons of ``gait`` (see the module docstring).

    ``rows``: the fixed number of half-space rows per polygon; ``margin``: how far (m) the
    polygons' half-spaces are moved inside the soles' hull.
    """

    def __init__(self, gait: GaitState, rows: int = 8, margin: float = 0.0):
        self.gait = gait
        self.rows = int(rows)
        self.margin = float(margin)
        self._timing = self._version = -1
        self._sync()

    def _sync(self) -> None:
        g = self.gait
        if g.timing_version != self._timing:
            self._timing = g.timing_version
            events = np.unique(np.concatenate([g.t_start, g.t_end[np.isfinite(g.t_end)]]))
            self._t = events
            # (S, F): footstep f touches the ground during segment s
            self._in = (g.t_start[None, :] <= events[:, None]) & (events[:, None] < g.t_end[None, :])
            self._version = -1
        if g.version != self._version:
            self._version = g.version
            S = len(self._t)
            self._polygons: list[SupportPolygon | None] = [None] * S
            self._A = np.zeros((S, self.rows, 2))
            self._b = np.ones((S, self.rows))

    def _build(self, j: int) -> SupportPolygon:
        g = self.gait
        feet = tuple(int(i) for i in np.nonzero(self._in[j])[0])
        vertices = support_polygon([(g.positions[i], float(g.yaws[i])) for i in feet], *g.sole_size)
        A, b = halfspaces(vertices)
        if len(b) > self.rows:
            raise ValueError(f"support polygon has {len(b)} edges, more than the {self.rows} rows available")
        self._A[j, : len(b)] = A
        self._b[j, : len(b)] = b - self.margin
        poly = self._polygons[j] = SupportPolygon(feet, vertices, self._A[j], self._b[j])
        return poly

    def segments(self, t) -> np.ndarray:
        """Segment index of each time in ``t`` (times before the first event belong to segment 0)."""
        self._sync()
        return np.maximum(self._t.searchsorted(np.atleast_1d(t), "right") - 1, 0)

    def at(self, t: float) -> SupportPolygon:
        """The support polygon at time ``t``."""
        j = int(self.segments(t)[0])
        return self._polygons[j] or self._build(j)

    def horizon(self, times: np.ndarray) -> tuple[SupportPolygon, np.ndarray, np.ndarray]:
        """The support polygon at ``times[0]`` and the stacked half-spaces ``A`` (N, rows, 2), ``b``
        (N, rows) at each of the sorted ``times`` (the MPC's stages)."""
        seg = self.segments(times)
        for j in range(int(seg[0]), int(seg[-1]) + 1):
            if self._polygons[j] is None:
                self._build(j)
        return self._polygons[int(seg[0])], self._A[seg], self._b[seg]
