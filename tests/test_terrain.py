"""Terrain maps: the generator's scenario keys, the slope measure, the steps kind."""

import math

import numpy as np
import pytest

from wbc_dcm.config import load_scenario
from wbc_dcm.errors import ConfigError
from wbc_dcm.terrain import Steps, Terrain, make_terrain


def _terrain(*sets, scenario="terrain"):
    sc = load_scenario(scenario, list(sets))
    return make_terrain(sc.terrain, sc.seed)


def _band(ter, band):
    """Heights of the grid rows within band / 2 of y = 0."""
    ys = ter.origin[1] + ter.cell * np.arange(ter.heights.shape[0])
    return ter.heights[np.abs(ys) <= 0.5 * band]


def test_terrain_seed_is_its_own_stream():
    """terrain.seed draws the map whatever the scenario's seed; left out, the scenario's seed does."""
    a = _terrain("seed=5", "terrain.seed=21")
    b = _terrain("seed=6", "terrain.seed=21")
    assert np.array_equal(a.heights, b.heights)
    assert np.array_equal(_terrain("seed=21").heights, a.heights)
    assert not np.array_equal(_terrain("seed=5").heights, a.heights)


@pytest.mark.parametrize("amplitude,band", [(0.05, 0.5), (0.03, 0.3)])
def test_amplitude_spans_the_walked_band(amplitude, band):
    ter = _terrain("seed=21", f"terrain.amplitude={amplitude}", f"terrain.band={band}")
    h = _band(ter, band)
    assert h.max() == pytest.approx(amplitude, abs=1e-12) and h.min() == pytest.approx(-amplitude, abs=1e-12)
    assert np.abs(ter.heights).max() <= amplitude + 1e-12


def test_cell_sets_the_grid():
    ter = _terrain("seed=21", "terrain.cell=0.04")
    assert ter.cell == 0.04 and ter.heights.shape == (26, 91)  # 1.0 x 3.6 m


def test_slope_of_a_plane():
    """max_slope_deg on a plane z = a x + b y is atan(|(a, b)|), on every triangle."""
    x, y = np.meshgrid(np.arange(30) * 0.02, np.arange(20) * 0.02)
    ter = Terrain(0.1 * x - 0.2 * y, 0.02, (0.0, -0.2))
    assert ter.max_slope_deg() == pytest.approx(math.degrees(math.atan(math.hypot(0.1, 0.2))), abs=1e-9)
    assert ter.max_slope_deg(band=0.1) == pytest.approx(ter.max_slope_deg(), abs=1e-9)


def test_slope_is_taken_over_the_walked_band_only():
    """One raised sample, outside the band, then inside: its steepest triangle's tilt (from the
    triangle's normal) counts only inside."""
    c, d = 0.02, 0.02
    h = np.zeros((51, 31))
    h[45, 10] = d  # y = -0.5 + 0.9 = 0.4 m: outside a 0.5 m band around y = 0
    ter = Terrain(h, c, (0.0, -0.5))
    # triangle (0, 0, 0), (c, 0, d), (c, c, 0): the raised sample is its second vertex
    n = np.cross([c, 0.0, d], [c, c, 0.0])
    tilt = math.degrees(math.acos(n[2] / np.linalg.norm(n)))
    assert ter.max_slope_deg(band=0.5) == 0.0
    assert ter.max_slope_deg() == pytest.approx(tilt, abs=1e-9)
    h[25, 10] = d  # y = 0
    assert ter.max_slope_deg(band=0.5) == pytest.approx(tilt, abs=1e-9)


def test_plane_under_fits_a_plane_exactly():
    """plane_under on a plane z = z0 + a x + b y returns the height under the centre and the plane's
    normal, at any yaw."""
    x, y = np.meshgrid(np.arange(60) * 0.02, np.arange(40) * 0.02)
    ter = Terrain(0.01 + 0.1 * x - 0.05 * y, 0.02, (0.0, 0.0))
    n = np.array([-0.1, 0.05, 1.0]) / np.linalg.norm([-0.1, 0.05, 1.0])
    for yaw in (0.0, 0.4, -1.2):
        z, normal = ter.plane_under(0.6, 0.4, yaw, 0.22, 0.12)
        assert z == pytest.approx(0.01 + 0.06 - 0.02, abs=1e-12) and np.allclose(normal, n, atol=1e-12)


def test_correlation_sets_the_steepness():
    """Longer correlation, gentler ground (the same seeds, +-5 cm): the walked band's steepest
    slope at 0.2 / 0.4 / 0.6 m, seeds 21-30, measured 15.5-27.0 / 10.8-18.9 / 7.5-17.9 degrees
    (means 19.9 / 13.3 / 11.4)."""
    worst = {}
    for corr in (0.2, 0.4, 0.6):
        worst[corr] = [_terrain(f"seed={s}", f"terrain.correlation={corr}").max_slope_deg(band=0.5)
                       for s in range(21, 31)]
    assert 10.0 < min(worst[0.2]) and max(worst[0.2]) < 40.0
    assert 7.0 < min(worst[0.4]) and max(worst[0.4]) < 28.0
    assert 5.0 < min(worst[0.6]) and max(worst[0.6]) < 27.0
    assert np.mean(worst[0.2]) > np.mean(worst[0.4]) > np.mean(worst[0.6])


def test_steps_treads_and_rises():
    sc = load_scenario("steps", ["seed=21"])
    t = sc.terrain
    ter = make_terrain(t, sc.seed)
    assert isinstance(ter, Steps)
    depth = np.diff(ter.edges)
    x0, x1, y0, y1 = ter.extent
    assert ter.edges[0] == x0 and ter.edges[-1] == pytest.approx(x1)
    assert ter.edges[1] == pytest.approx(t.flat_radius)  # the first tread: flat under the start
    assert ter.levels[0] == 0.0
    assert np.all((depth[1:-1] >= t.tread[0]) & (depth[1:-1] <= t.tread[1]))  # the last ends with the map
    assert np.all(np.abs(ter.rises()) <= t.max_rise) and np.abs(ter.rises()).max() > 0.25 * t.max_rise
    # heights: each tread's level, everywhere across the map
    for k, (a, b, z) in enumerate(ter.treads()):
        xs = np.linspace(a + 1e-6, b - 1e-6, 7)
        for y in (y0, 0.0, y1):
            assert np.all(ter.height_at(xs, np.full_like(xs, y)) == z)
    for x, y in ((0.0, 0.07), (0.0, -0.07), (0.15, 0.0), (-0.15, 0.0)):
        assert float(ter.height_at(x, y)) == 0.0
    # the logged/drawn grid samples the same treads
    xs = x0 + ter.cell * np.arange(ter.heights.shape[1])
    assert np.array_equal(ter.heights[7], ter.height_at(xs, np.zeros_like(xs)))
    # the rises of seeds 21-30 cover [-max_rise, +max_rise] evenly
    rises = np.concatenate([make_terrain(t, s).rises() for s in range(21, 31)])
    assert rises.min() < -0.8 * t.max_rise and rises.max() > 0.8 * t.max_rise and abs(rises.mean()) < 0.01


def test_steps_keys():
    flat = _terrain("seed=21", "terrain.max_rise=0.0", scenario="steps")
    assert np.all(flat.levels == 0.0)
    deep = _terrain("seed=21", "terrain.tread=[0.6, 0.6]", scenario="steps")
    assert np.allclose(np.diff(deep.edges)[1:-1], 0.6)
    assert not np.array_equal(_terrain("seed=21", scenario="steps").levels, _terrain("seed=22", scenario="steps").levels)


@pytest.mark.parametrize("override,key", [
    ("terrain.tread=[0.5, 0.25]", "terrain.tread"),
    ("terrain.tread=[0.0, 0.25]", "terrain.tread"),
    ("terrain.seed=-2", "terrain.seed"),
    ("terrain.band=0.0", "terrain.band"),
    ("terrain.max_rise=-0.01", "terrain.max_rise"),
    ('terrain.kind="stairs"', "terrain.kind"),
    ("terrain.size=[0.01, 1.0]", "terrain.size"),
])
def test_bad_terrain_keys_name_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_scenario("terrain", [override])
    assert str(e.value).startswith(key) and "\n" not in str(e.value)


def test_step_edges_are_risers_not_slopes():
    """edge_under finds the risers of the steps kind (a rise over 31 degrees across one cell) and
    nothing on the random grids, even the steepest (correlation 0.2 m)."""
    steps = _terrain("seed=21", scenario="steps")
    x_riser = steps.origin[0] + steps.cell * (np.nonzero(np.abs(np.diff(steps.heights[steps.heights.shape[0] // 2])) >
                                                          0.6 * steps.cell)[0][0] + 0.5)
    assert steps.edge_under(x_riser, 0.07, 0.0, 0.22, 0.12)  # a sole centred on the riser
    assert not steps.edge_under(x_riser - 0.13, 0.07, 0.0, 0.22, 0.12)  # its heel 2 cm short of it
    for seed in (1, 2, 3, 21):
        rough = _terrain(f"seed={seed}", "terrain.correlation=0.2")
        xs = np.linspace(0.0, 2.2, 45)
        assert not any(rough.edge_under(x, y, 0.0, 0.22, 0.12) for x in xs for y in (-0.07, 0.07))


def test_known_steps_plan_keeps_every_sole_off_the_risers(monkeypatch):
    """On the steps kind the planned landings move along the walk (at most FOOTHOLD_SEARCH) so that
    no sole stands across a riser, and fewer stand within FOOTHOLD_CLEARANCE of one than if nearness
    cost nothing; the same plan without the map has soles across risers."""
    import wbc_dcm.footsteps as fs

    sc = load_scenario("steps", ["seed=21"])
    ter = make_terrain(sc.terrain, sc.seed)
    free = fs.sole_foothold(ter, (0.22, 0.12))

    def near(plan):
        return sum(not free(f.position[0], f.position[1], f.yaw, fs.FOOTHOLD_CLEARANCE) for f in plan.footsteps)

    plain = fs.plan_footsteps(sc.gait, sole_size=(0.22, 0.12))
    placed = fs.plan_footsteps(sc.gait, sole_size=(0.22, 0.12), foothold=free)
    across = [f for f in plain.footsteps if not free(f.position[0], f.position[1], f.yaw, 0.0)]
    assert len(across) >= 3
    assert all(free(f.position[0], f.position[1], f.yaw, 0.0) for f in placed.footsteps)
    moved = [abs(a.position[0] - b.position[0]) for a, b in zip(plain.footsteps, placed.footsteps)]
    assert 0.0 < max(moved) <= fs.FOOTHOLD_SEARCH + 1e-9
    monkeypatch.setattr(fs, "FOOTHOLD_COST_NEAR", 0.0)
    careless = fs.plan_footsteps(sc.gait, sole_size=(0.22, 0.12), foothold=free)
    assert near(placed) < near(careless)


def test_footholds_are_the_best_sequence_not_each_nearest():
    """choose_footholds returns the cheapest sequence of shifts (checked against every sequence of a
    small case): a landing that must move takes the steps around it along, so no step doubles."""
    import itertools

    from wbc_dcm.footsteps import FOOTHOLD_COST_SHIFT, FOOTHOLD_SHIFTS, choose_footholds

    nominal = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    banned = (0.12, 0.27)  # no landing may stand with its centre in here

    def cost(k, d):
        return 1.0 if banned[0] < nominal[k] + d < banned[1] else 0.0

    def total(shifts):
        x, xn = np.concatenate([[0.0], nominal[1:] + shifts]), nominal
        return (np.sum((np.diff(x) - np.diff(xn)) ** 2) + FOOTHOLD_COST_SHIFT * np.sum(np.square(shifts))
                + sum(cost(k + 1, d) for k, d in enumerate(shifts)))

    got = choose_footholds(nominal, cost)
    d = np.array(FOOTHOLD_SHIFTS)
    sub = d[np.abs(d) <= 0.08 + 1e-9]  # every sequence of a smaller set: the optimum lies in it
    best = min(total(np.array(c)) for c in itertools.product(sub, repeat=4))
    assert total(got) == pytest.approx(best, abs=1e-12)
    x = nominal[1:] + got
    assert not any(banned[0] < v < banned[1] for v in x)
    assert np.count_nonzero(got) >= 3  # the neighbours moved too, not only the two banned landings
    assert np.max(np.diff(np.concatenate([[0.0], x]))) < 0.2


def test_a_landing_off_its_aim_does_not_carry_later_footsteps_onto_a_riser():
    """GaitState.move_footsteps on a map with risers: a later footstep moves with a landing's error
    unless that would stand it nearer a riser than it stands now, then it keeps its place; the
    same shift on ground without edges moves every later footstep."""
    from wbc_dcm.footsteps import FOOTHOLD_CLEARANCE, plan_footsteps, sole_foothold
    from wbc_dcm.gait import GaitState

    sc = load_scenario("steps", ["seed=21"])
    ter = make_terrain(sc.terrain, sc.seed)
    free = sole_foothold(ter, (0.22, 0.12))
    plan = plan_footsteps(sc.gait, sole_size=(0.22, 0.12), foothold=free)
    gait = GaitState(plan, (0.22, 0.12), ter)
    before = gait.positions.copy()
    gait.move_footsteps(4, np.array([0.04, 0.0]))  # footstep 4 landed 4 cm beyond its aim
    moved = np.abs(gait.positions[:, 0] - before[:, 0]) > 1e-9
    assert moved[4] and not moved[:4].any()
    kept = [j for j in range(5, len(before)) if not moved[j]]
    assert kept and any(moved[5:])  # some follow the landing, some keep their tread
    for j in kept:  # each kept one would have stood nearer a riser
        x, y = before[j, 0], before[j, 1]
        grade = lambda x: free(x, y, 0.0, FOOTHOLD_CLEARANCE) + free(x, y, 0.0, 0.0)  # noqa: E731
        assert grade(x + 0.04) < grade(x)
    flat = GaitState(plan_footsteps(sc.gait, sole_size=(0.22, 0.12)), (0.22, 0.12),
                     Terrain(np.zeros((50, 180)), 0.02, (-0.6, -0.5)))
    b = flat.positions.copy()
    flat.move_footsteps(4, np.array([0.04, 0.0]))
    assert np.allclose(flat.positions[4:, 0] - b[4:, 0], 0.04)
