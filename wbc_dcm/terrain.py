"""Ground height maps: flat, a seeded random heightfield, or a grid loaded from a ``.npy`` file.

A :class:`Terrain` is a regular grid ``heights[i, j]`` (m) at world ``(x0 + j cell, y0 + i cell)``
(rows along y), the same layout as the MuJoCo heightfield built by :mod:`wbc_dcm.mujoco_model`.
Between grid points the height is interpolated on the triangles MuJoCo uses (each cell split along
its ``(i, j) - (i+1, j+1)`` diagonal), so :meth:`Terrain.height_at` matches ray casts on the plant.

The random terrain is Gaussian noise smoothed with a Gaussian kernel of the correlation length,
scaled so heights span exactly ``[-amplitude, +amplitude]`` over the walked area, blended to 0 on a
disc of ``flat_radius`` around the start stance. Known-terrain controllers may read it (the only
truth they may read); numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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
        """
        c, s = math.cos(yaw), math.sin(yaw)
        a, b = np.meshgrid(np.linspace(-0.5, 0.5, 5) * length, np.linspace(-0.5, 0.5, 5) * width)
        px = x + c * a - s * b
        py = y + s * a + c * b
        pz = self.height_at(px, py)
        A = np.stack([px.ravel() - x, py.ravel() - y, np.ones(px.size)], axis=1)
        (gx, gy, z0), *_ = np.linalg.lstsq(A, pz.ravel(), rcond=None)
        n = np.array([-gx, -gy, 1.0])
        return float(z0), n / np.linalg.norm(n)

    def max_slope_deg(self) -> float:
        gy, gx = np.gradient(self.heights, self.cell)
        return float(np.degrees(np.arctan(np.hypot(gx, gy)).max()))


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
    walk_halfwidth: float = 0.25,
) -> Terrain:
    """Seeded rough ground, flat near ``flat_center``; heights span exactly [-amplitude, +amplitude]
    over the walked band (``walk_halfwidth`` either side of the start's y) and stay within it elsewhere."""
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
    walked = np.abs(Y - flat_center[1]) <= walk_halfwidth  # the band the feet cover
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


def make_terrain(cfg, seed: int) -> Terrain | None:
    """Terrain of a scenario's ``[terrain]`` table (None for flat ground)."""
    if cfg.kind == "flat":
        return None
    if cfg.kind == "file":
        return load_terrain_file(cfg.file, cfg.cell, cfg.origin)
    rng = np.random.default_rng([seed, 0x7E44A1])  # its own stream: terrain does not shift the noise
    return random_terrain(rng, cfg.amplitude, cfg.correlation, cfg.cell, cfg.size, cfg.origin, cfg.flat_radius)
