"""Ground height maps: flat, a seeded random heightfield, seeded steps, or a grid from a ``.npy`` file.

A :class:`Terrain` is a regular grid ``heights[i, j]`` (m) at world ``(x0 + j cell, y0 + i cell)``
(rows along y), the same layout as the MuJoCo heightfield built by :mod:`wbc_dcm.mujoco_model`.
Between grid points the height is interpolated on the triangles MuJoCo uses (each cell split along
its ``(i, j) - (i+1, j+1)`` diagonal), so :meth:`Terrain.height_at` matches ray casts on the plant.

The random terrain is Gaussian noise smoothed with a Gaussian kernel of the correlation length,
scaled so heights span exactly ``[-amplitude, +amplitude]`` over the walked band, blended to 0 on a
disc of ``flat_radius`` around the start stance.

:class:`Steps` is a staircase of flat treads along x (the walking direction of the shipped
scenarios), each spanning the map's whole width: tread ``k`` covers ``edges[k] <= x < edges[k+1]``
at height ``levels[k]``, with vertical risers between treads. The plant builds it from one box per
tread (:meth:`Steps.treads`), so its heights are exact; its ``heights`` grid (the treads sampled at
``cell``) is only for the viewer and the log.

Known-terrain controllers may read the map (the only truth they may read). Every draw comes from
``terrain.seed`` (default: the scenario's seed) on a stream of its own, so terrain and sensor noise
can be varied separately. numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError


# the sole-plane fit's samples: a 5 x 5 grid over the unit rectangle, centred (see Terrain.plane_under)
_SOLE_A, _SOLE_B = (g.ravel() for g in np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5)))


@dataclass
class Terrain:
    heights: np.ndarray  # (ny, nx), m
    cell: float  # m
    origin: tuple[float, float]  # world x, y of heights[0, 0]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        ny, nx = self.heights.shape
        x0, y0 = self.origin
        return x0, x0 + (nx - 1) * self.cell, y0, y0 + (ny - 1) * self.cell

    def height_at(self, x, y) -> np.ndarray:
        """Height (m) at world x, y (scalars or arrays), on MuJoCo's triangulation; clamped at the edges."""
        h = self.heights
        ny, nx = h.shape
        u = np.clip((np.asarray(x, float) - self.origin[0]) / self.cell, 0, nx - 1 - 1e-9)
        v = np.clip((np.asarray(y, float) - self.origin[1]) / self.cell, 0, ny - 1 - 1e-9)
        j, i = np.floor(u).astype(int), np.floor(v).astype(int)
        fu, fv = u - j, v - i
        h00, h01, h10, h11 = h[i, j], h[i, j + 1], h[i + 1, j], h[i + 1, j + 1]
        lower = fu >= fv  # triangle (0,0)-(0,1)-(1,1) in (v, u) order
        z_lo = h00 + fu * (h01 - h00) + fv * (h11 - h01)
        z_up = h00 + fv * (h10 - h00) + fu * (h11 - h10)
        return np.where(lower, z_lo, z_up)

    def plane_under(self, x: float, y: float, yaw: float, length: float, width: float):
        """Least-squares plane under a sole rectangle: (z at centre, unit normal (3,)).

        Samples a 5 x 5 grid over the sole; the normal is what a slope-aligned sole should match.
        The grid is symmetric about the sole centre, so in the sole's axes (a, b) the normal
        equations of ``z = z0 + g_a a + g_b b`` are diagonal: ``z0`` is the mean sample height,
        ``g_a = sum(a z) / sum(a^2)``, ``g_b = sum(b z) / sum(b^2)``; the world gradient is
        ``(g_a, g_b)`` turned by ``yaw``.
        """
        c, s = math.cos(yaw), math.sin(yaw)
        a, b = _SOLE_A * length, _SOLE_B * width
        pz = self.height_at(x + c * a - s * b, y + s * a + c * b)
        ga, gb = float(a @ pz) / float(a @ a), float(b @ pz) / float(b @ b)
        n = np.array([-(c * ga - s * gb), -(s * ga + c * gb), 1.0])
        return float(pz.mean()), n / math.sqrt(float(n @ n))

    def max_slope_deg(self, band: float | None = None, center_y: float = 0.0) -> float:
        """Steepest slope (degrees) of the height surface: the largest tilt of MuJoCo's triangles
        (:meth:`height_at`) over the cells whose centre lies within ``band / 2`` of ``center_y``
        (``band`` None: every cell)."""
        h, c = self.heights, self.cell
        h00, h01, h10, h11 = h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]
        # lower triangle (0,0)-(0,1)-(1,1) and upper triangle (0,0)-(1,0)-(1,1) of each cell
        lower = np.hypot(h01 - h00, h11 - h01) / c
        upper = np.hypot(h10 - h00, h11 - h10) / c
        grad = np.maximum(lower, upper)
        if band is not None:
            yc = self.origin[1] + c * (np.arange(h.shape[0] - 1) + 0.5)
            grad = grad[np.abs(yc - center_y) <= 0.5 * band]
        return float(np.degrees(np.arctan(grad.max()))) if grad.size else 0.0


@dataclass
class Steps(Terrain):
    """Flat treads along x: tread ``k`` spans ``edges[k] <= x < edges[k+1]`` (and the map's whole
    width) at height ``levels[k]``; vertical risers between them (see the module docstring)."""

    edges: np.ndarray = None  # (K + 1,) m, increasing x
    levels: np.ndarray = None  # (K,) m

    def height_at(self, x, y) -> np.ndarray:
        """Height (m) at world x, y: the level of the tread under x (the edge tread beyond the ends)."""
        k = np.clip(np.searchsorted(self.edges, np.asarray(x, float), side="right") - 1, 0, len(self.levels) - 1)
        return self.levels[k] + 0.0 * np.asarray(y, float)

    def treads(self) -> np.ndarray:
        """(K, 3) rows ``(x_start, x_end, height)`` (m), one per tread, for the plant's boxes."""
        return np.column_stack([self.edges[:-1], self.edges[1:], self.levels])

    def rises(self) -> np.ndarray:
        """(K - 1,) m, height of each tread above the one before it."""
        return np.diff(self.levels)


def random_terrain(
    rng: np.random.Generator,
    amplitude: float,
    correlation: float,
    cell: float,
    size: tuple[float, float],
    origin: tuple[float, float],
    flat_radius: float,
    flat_center: tuple[float, float] = (0.0, 0.0),
    band: float = 0.5,
) -> Terrain:
    """Seeded rough ground, flat near ``flat_center``; heights span exactly [-amplitude, +amplitude]
    over the walked band (``band`` wide, centred on the start's y) and stay within it elsewhere."""
    nx = int(round(size[0] / cell)) + 1
    ny = int(round(size[1] / cell)) + 1
    pad = int(math.ceil(3 * correlation / cell))
    noise = rng.standard_normal((ny + 2 * pad, nx + 2 * pad))
    # kernel std = correlation / 1.2: the height autocorrelation is still 0.7 at one correlation
    # length, and slopes stay near the ~8 degrees of a step-scale +-5 cm ground (measured 8-10 deg)
    sigma = correlation / cell / 1.2
    k = np.arange(-pad, pad + 1)
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    sm = np.apply_along_axis(lambda r: np.convolve(r, g, mode="same"), 1, noise)
    sm = np.apply_along_axis(lambda r: np.convolve(r, g, mode="same"), 0, sm)
    h = sm[pad : pad + ny, pad : pad + nx]
    xs = origin[0] + cell * np.arange(nx)
    ys = origin[1] + cell * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)
    r = np.hypot(X - flat_center[0], Y - flat_center[1])
    blend = np.clip((r - flat_radius) / max(correlation, 1e-6), 0.0, 1.0)
    blend = blend * blend * (3 - 2 * blend)  # smoothstep from the flat disc to full roughness
    walked = np.abs(Y - flat_center[1]) <= 0.5 * band  # the band the feet cover
    h = (h - h[walked].mean()) * blend
    # scale each sign so the walked band spans exactly [-amplitude, +amplitude]; clip the rest
    hi, lo = max(h[walked].max(), 1e-12), max(-h[walked].min(), 1e-12)
    h = np.clip(np.where(h > 0, h * amplitude / hi, h * amplitude / lo), -amplitude, amplitude)
    return Terrain(h, cell, (float(origin[0]), float(origin[1])))


def load_terrain_file(path: str, cell: float, origin: tuple[float, float]) -> Terrain:
    """A height grid from a ``.npy`` array (ny, nx) in m, with its cell size and origin."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"terrain.file: {path} not found")
    try:
        h = np.load(p)
    except Exception as e:  # noqa: BLE001 - report any unreadable file as a config error
        raise ConfigError(f"terrain.file: cannot read {path}: {e}") from None
    if h.ndim != 2 or min(h.shape) < 2 or not np.all(np.isfinite(h)):
        raise ConfigError(f"terrain.file: {path} must hold a finite 2-D array of heights, got shape {h.shape}")
    return Terrain(h.astype(float), float(cell), (float(origin[0]), float(origin[1])))


def step_terrain(
    rng: np.random.Generator,
    max_rise: float,
    tread: tuple[float, float],
    cell: float,
    size: tuple[float, float],
    origin: tuple[float, float],
    flat_radius: float,
    flat_center: tuple[float, float] = (0.0, 0.0),
) -> Steps:
    """Seeded steps along x: a first tread at height 0 from the map's start to ``flat_radius`` past
    ``flat_center`` (flat under the start), then treads of depths drawn uniformly in ``tread``
    (min, max; m), each ``rise ~ U[-max_rise, +max_rise]`` above the one before, to the map's end."""
    x_end = origin[0] + size[0]
    edges = [float(origin[0]), float(flat_center[0] + flat_radius)]
    while edges[-1] < x_end:
        edges.append(edges[-1] + float(rng.uniform(*tread)))
    edges[-1] = x_end  # the last tread ends with the map
    rises = rng.uniform(-max_rise, max_rise, len(edges) - 2)
    levels = np.concatenate([[0.0], np.cumsum(rises)])
    nx = int(round(size[0] / cell)) + 1
    ny = int(round(size[1] / cell)) + 1
    edges = np.asarray(edges)
    xs = origin[0] + cell * np.arange(nx)
    row = levels[np.clip(np.searchsorted(edges, xs, side="right") - 1, 0, len(levels) - 1)]
    return Steps(np.tile(row, (ny, 1)), float(cell), (float(origin[0]), float(origin[1])), edges, levels)


# the terrain's own random streams (one per kind): a terrain draw never shifts the sensor noise
_RANDOM_STREAM, _STEPS_STREAM = 0x7E44A1, 0x57E95


def make_terrain(cfg, seed: int) -> Terrain | None:
    """Terrain of a scenario's ``[terrain]`` table (None for flat ground); ``seed`` is the
    scenario's, used unless ``cfg.seed`` (>= 0) sets the terrain's own."""
    if cfg.kind == "flat":
        return None
    if cfg.kind == "file":
        return load_terrain_file(cfg.file, cfg.cell, cfg.origin)
    s = cfg.seed if cfg.seed >= 0 else seed
    if cfg.kind == "steps":
        rng = np.random.default_rng([s, _STEPS_STREAM])
        return step_terrain(rng, cfg.max_rise, cfg.tread, cfg.cell, cfg.size, cfg.origin, cfg.flat_radius)
    rng = np.random.default_rng([s, _RANDOM_STREAM])
    return random_terrain(rng, cfg.amplitude, cfg.correlation, cfg.cell, cfg.size, cfg.origin, cfg.flat_radius,
                          band=cfg.band)
