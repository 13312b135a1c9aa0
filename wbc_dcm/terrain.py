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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError

# ---- limits of a terrain (checked before any work: see check_config, load_terrain_file, check_covers)
# Grid points (random or file): 1e6 points (1000 x 1000, e.g. 20 m x 20 m at 2 cm) are 8 MB of
# float64 heights, and MuJoCo's heightfield of them builds in well under a second.
MAX_POINTS = 1_000_000
# Work of smoothing a random terrain, (padded grid points) x (kernel taps): the shipped terrain's is
# 6.5e6 (0.05 s), a 20 m x 5 m one at 2 cm 7e7 (0.13 s, measured), so 3e8 stays under a second.
MAX_SMOOTHING_WORK = 3e8
# |height| of any grid point (m): a metre is beyond a leg length (biped12's 0.78 m CoM height), so
# no gait here can walk a grid that exceeds it; 1e6 m heights stood the robot inside the ground.
MAX_HEIGHT = 1.0
# The soles of the start stance stand at z = 0 (the plant settles the robot there): the ground
# under them must be within this of 0 m, else the robot starts inside or above the ground.
START_TOLERANCE = 0.005
# Margin (m) around each planned sole the grid must cover: step adaptation moves a footstep by a
# few cm within a step's time (measured 4-9 cm in the push tests), and the plant has no ground
# beyond the grid.
COVER_MARGIN = 0.10
# A step edge (a riser of the steps kind): neighbouring grid points whose height differs by more
# than this times the cell, a slope of 31 degrees: risers of more than 1.2 cm at a 2 cm cell. The
# random grids at correlation 0.4 m have none (seeds 1-16, 21-40); at 0.2 m one seed in 36 (5) has a few.
EDGE_SLOPE = 0.6


# the sole-plane fit's samples: a 5 x 5 grid over the unit rectangle, centred (see Terrain.plane_under)
_SOLE_A, _SOLE_B = (g.ravel() for g in np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5)))


@dataclass
class Terrain:
    heights: np.ndarray  # (ny, nx), m
    cell: float  # m
    origin: tuple[float, float]  # world x, y of heights[0, 0]
    _edges: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)  # (see edge_under)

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

    def edge_under(self, x: float, y: float, yaw: float, length: float, width: float) -> bool:
        """Whether a step edge (a riser: two neighbouring grid points whose height differs by more
        than ``EDGE_SLOPE`` times the cell) lies under a sole rectangle centred at ``x, y`` and
        turned by ``yaw`` (m, rad). A sole across an edge rests on its rim, not on a plane."""
        if self._edges is None:
            h, s = self.heights, EDGE_SLOPE * self.cell
            steep = np.zeros(h.shape, bool)
            dx, dy = np.abs(np.diff(h, axis=1)) > s, np.abs(np.diff(h, axis=0)) > s
            steep[:, 1:] |= dx
            steep[:, :-1] |= dx
            steep[1:, :] |= dy
            steep[:-1, :] |= dy
            iy, ix = np.nonzero(steep)
            self._edges = np.column_stack([self.origin[0] + ix * self.cell, self.origin[1] + iy * self.cell])
        if not len(self._edges):
            return False
        c, s = math.cos(yaw), math.sin(yaw)
        d = self._edges - (x, y)
        a, b = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]  # in the sole's axes
        return bool(np.any((np.abs(a) <= 0.5 * length) & (np.abs(b) <= 0.5 * width)))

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


def random_grid(size: tuple[float, float], cell: float, correlation: float) -> tuple[int, int, int]:
    """Grid points (nx, ny) of a random terrain and the padding (points a side) of its smoothing
    kernel, which spans 3 correlation lengths either way."""
    return int(round(size[0] / cell)) + 1, int(round(size[1] / cell)) + 1, int(math.ceil(3 * correlation / cell))


def check_config(cfg) -> None:
    """Bounds of a scenario's ``[terrain]`` table that keep the random grid's memory and smoothing
    time bounded (:data:`MAX_POINTS`, :data:`MAX_SMOOTHING_WORK`); ConfigError naming the key."""
    if cfg.kind == "file" and not cfg.file:
        raise ConfigError("terrain.file: required when terrain.kind = \"file\"")
    if cfg.kind != "random":
        return
    nx, ny, pad = random_grid(cfg.size, cfg.cell, cfg.correlation)
    if min(nx, ny) < 2:
        raise ConfigError(f"terrain.size: {list(cfg.size)} m is less than one cell ({cfg.cell} m) a side")
    if nx * ny > MAX_POINTS:
        raise ConfigError(f"terrain.size: {list(cfg.size)} m at terrain.cell = {cfg.cell} m is {nx} x {ny} points, "
                          f"more than {MAX_POINTS}")
    work = (nx + 2 * pad) * (ny + 2 * pad) * (2 * pad + 1)
    if work > MAX_SMOOTHING_WORK:
        raise ConfigError(f"terrain.correlation: {cfg.correlation} m is {pad} cells of {cfg.cell} m; smoothing "
                          f"{nx} x {ny} points with it costs {work:.1e} > {MAX_SMOOTHING_WORK:.0e} (a larger cell or a "
                          "shorter correlation)")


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
    nx, ny, pad = random_grid(size, cell, correlation)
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


def _read_header(f, version: tuple[int, int]):
    """(shape, fortran_order, dtype) of an open .npy file after its magic string (numpy's public readers)."""
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    return read(f)


def load_terrain_file(path: str, cell: float, origin: tuple[float, float]) -> Terrain:
    """A height grid from a ``.npy`` array (ny, nx) in m, with its cell size and origin.

    Checked before the heights are read (the header only): one real-valued 2-D array of at most
    :data:`MAX_POINTS` points; then every height finite and within :data:`MAX_HEIGHT`."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"terrain.file: {path} not found")
    try:  # the header alone first: dtype and shape are checked before any height is read
        with open(p, "rb") as f:
            version = np.lib.format.read_magic(f)
            shape, _, dtype = _read_header(f, version)
    except Exception as e:  # noqa: BLE001 - report any unreadable file as a config error
        why = " ".join(str(e).split())[:120]
        raise ConfigError(f"terrain.file: cannot read {path} as a .npy array ({type(e).__name__}: {why})") from None
    if dtype.kind not in "iuf":
        raise ConfigError(f"terrain.file: {path} must hold real numbers (heights in m), got dtype {dtype}")
    if len(shape) != 2 or min(shape) < 2:
        raise ConfigError(f"terrain.file: {path} must hold a 2-D grid (rows along y) of at least 2 x 2 heights, "
                          f"got shape {shape}")
    if shape[0] * shape[1] > MAX_POINTS:
        raise ConfigError(f"terrain.file: {path} has {shape[0]} x {shape[1]} points, more than {MAX_POINTS}")
    try:
        h = np.load(p, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - e.g. a file shorter than its header says
        why = " ".join(str(e).split())[:120]
        raise ConfigError(f"terrain.file: cannot read {path} ({type(e).__name__}: {why})") from None
    h = h.astype(float)
    bad = ~np.isfinite(h)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ConfigError(f"terrain.file: {path} holds {int(bad.sum())} non-finite heights (the first at row {i}, "
                          f"column {j})")
    if np.abs(h).max() > MAX_HEIGHT:
        i, j = np.unravel_index(np.argmax(np.abs(h)), h.shape)
        raise ConfigError(f"terrain.file: {path} has a height of {h[i, j]:.3g} m (row {i}, column {j}); heights must "
                          f"be within +-{MAX_HEIGHT} m")
    return Terrain(h, float(cell), (float(origin[0]), float(origin[1])))


def check_covers(terrain: Terrain, footsteps, sole_size: tuple[float, float], margin: float = COVER_MARGIN,
                 start: int = 2) -> None:
    """ConfigError unless the grid covers every planned sole (``footsteps`` rows: side, x, y, z, yaw,
    ...) grown by ``margin`` on every side, and the ground under the first ``start`` soles (the standing start,
    at z = 0) is within :data:`START_TOLERANCE` of 0."""
    from .lipm import foot_corners

    x0, x1, y0, y1 = terrain.extent
    L, W = sole_size
    fs = np.asarray(footsteps, float).reshape(-1, 7)
    for k, f in enumerate(fs):
        pts = foot_corners(f[1:3], f[4], L + 2 * margin, W + 2 * margin)
        if pts[:, 0].min() < x0 or pts[:, 0].max() > x1 or pts[:, 1].min() < y0 or pts[:, 1].max() > y1:
            raise ConfigError(
                f"terrain: the grid (x {x0:.2f}..{x1:.2f} m, y {y0:.2f}..{y1:.2f} m) does not cover footstep {k} at "
                f"({f[1]:.2f}, {f[2]:.2f}) m with its {margin} m margin (terrain.size / terrain.origin, or fewer steps)")
    for k, f in enumerate(fs[:start]):
        pts = foot_corners(f[1:3], f[4], L, W)
        z = terrain.height_at(pts[:, 0], pts[:, 1])
        if np.abs(z).max() > START_TOLERANCE:
            raise ConfigError(f"terrain: the ground under start footstep {k} is {float(z[np.argmax(np.abs(z))]):.3f} m "
                              f"high; the robot starts on z = 0 (within {START_TOLERANCE} m)")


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
