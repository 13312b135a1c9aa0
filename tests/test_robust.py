"""Short forms of the push and terrain scenarios, and the terrain maps themselves."""

import numpy as np
import pytest

from wbc_dcm.config import load_scenario
from wbc_dcm.robot import load_robot
from wbc_dcm.sim import simulate
from wbc_dcm.terrain import Terrain, make_terrain

# swing 4 (left foot) of the shipped gait lasts 3.9-4.5 s: 4.2 s is mid right single support
SHORT_PUSH = ["gait.n_steps=9", "push.time=4.2", "duration=7.5"]


@pytest.fixture(scope="module")
def biped():
    return load_robot("biped12")


@pytest.mark.parametrize("impulse", [15.0, -15.0])
def test_lateral_push_is_recovered_with_adaptation(biped, impulse):
    sc = load_scenario("push", SHORT_PUSH + [f"push.force=[0, {impulse / 0.01}, 0]"])
    res = simulate(sc, biped)
    s = res.summary
    assert not s["fell"] and s["error"] is None, (s["fall_reason"], s["error"])
    assert s["push"]["impulse"] == pytest.approx(abs(impulse))
    assert s["push"]["body"] == "right_hip_roll_link" and s["push"]["time"] == 4.2
    assert s["steps"] >= 6
    log = res.log
    assert log["push_active"].sum() >= 2  # the 10 ms push was applied and logged
    # walking on: the CoM keeps advancing after the push
    t = log["t"]
    assert log["com"][t > 7.0, 0].mean() > log["com"][np.abs(t - 4.2) < 0.05, 0].mean() + 0.15


def test_outward_push_makes_the_step_wider_and_earlier(biped):
    """+y 25 N s mid right support: the left swing lands wider than planned and earlier."""
    sc = load_scenario("push", SHORT_PUSH + ["push.force=[0, 2500, 0]"])
    res = simulate(sc, biped)
    log = res.log
    assert not res.summary["fell"]
    adapted = log["adaptations"][log["adaptations"][:, 1] == 3]  # swing index 3 = the 4th swing, under way at 4.2 s
    assert len(adapted), "step adaptation did not fire for the pushed swing"
    nominal = log["footsteps_nominal"]
    k = 2 + 3  # its footstep: two initial ones, then one per swing
    td = [x for x in log["footsteps_executed"] if x[0] == 0 and 4.2 < x[1] < 4.8]  # left touchdowns
    assert td, "no left touchdown after the push"
    _, t_td, _, y_landed, _ = td[0]
    assert adapted[:, 4].max() - nominal[k, 2] > 0.04  # the target moved >= 4 cm outward
    assert y_landed - nominal[k, 2] > 0.01  # and the foot came down wider than planned
    assert t_td < 4.5 - 1e-3  # earlier than the nominal touchdown


def test_forward_push_retargets_the_swing_in_flight_and_it_lands_there(biped):
    """+40 N s forward mid right support: adaptation moves the left swing under way forward, the leg
    cannot follow the moving target at once, and the foot is held up until it gets there (landing
    later than planned, measured 3.5 cm from its command; landing with the target's descent put it
    down 15.5 cm short and the robot fell)."""
    res = simulate(load_scenario("push", SHORT_PUSH + ["push.force=[4000, 0, 0]"]), biped)
    s, log = res.summary, res.log
    assert not s["fell"] and s["error"] is None, (s["fall_reason"], s["error"])
    adapted = log["adaptations"][log["adaptations"][:, 1] == 3]  # the swing under way at 4.2 s
    assert len(adapted) and adapted[0, 0] < 4.25
    planned_end = adapted[0, 2]
    nominal_x = log["footsteps_nominal"][2 + 3, 1]
    assert adapted[:, 3].max() - nominal_x > 0.1  # the landing target moved forward by > 10 cm
    k = np.flatnonzero((log["landing_t"] > 4.2) & (log["landing_t"] < 5.0))[0]
    assert log["landing_t"][k] > planned_end  # it kept going past the planned touchdown
    assert np.linalg.norm(log["landing_exec"][k, :2] - log["landing_cmd"][k, :2]) < 0.05


def test_a_backward_push_far_from_the_origin_lands_every_step_where_it_was_aimed(biped):
    """-35 N s mid right support at 9.00 s, 0.9 m from the world origin: the pushed body pitches up
    to 13 degrees against the task stack's model, and the correction that carries the swing targets
    into the model must follow it. Bounded on the translation of ``model * measured^-1`` (which
    grows with the rotation times the distance from the origin), the correction froze for 0.35 s,
    the second landing missed its aim by 92 mm and the robot fell at 11.2 s."""
    res = simulate(load_scenario("push", ["push.force=[-3500, 0, 0]", "duration=13.0"]), biped)
    s, log = res.summary, res.log
    assert not s["fell"] and s["error"] is None, (s["fall_reason"], s["error"])
    assert s["steps_after_push"] >= 3
    after = log["landing_t"] > 9.0
    miss = np.linalg.norm(log["landing_exec"][after, :2] - log["landing_cmd"][after, :2], axis=1)
    assert len(miss) >= 3 and miss.max() < 0.03  # measured 21, 19, 14 mm


def test_the_trunk_discrepancy_does_not_depend_on_where_the_robot_stands():
    import pinocchio as pin

    from wbc_dcm.controller import SWING_CORRECTION_MAX, trunk_discrepancy

    pitch = pin.rpy.rpyToMatrix(0.0, np.radians(5.0), 0.0)
    for x in (0.0, 2.0):
        model = pin.SE3(np.eye(3), np.array([x, 0.0, 0.9]))
        measured = pin.SE3(pitch, np.array([x + 0.02, 0.0, 0.9]))
        angle, distance = trunk_discrepancy(model, measured)
        assert angle == pytest.approx(np.radians(5.0)) and distance == pytest.approx(0.02)
        assert angle <= SWING_CORRECTION_MAX[0] and distance <= SWING_CORRECTION_MAX[1]
    # the old gate (the translation of model * measured^-1) read the 2 m case as 0.17 m apart: a glitch
    assert np.linalg.norm((model * measured.inverse()).translation) > SWING_CORRECTION_MAX[1]


def test_adaptation_off_keeps_the_nominal_steps(biped):
    sc = load_scenario("push", SHORT_PUSH + ["push.force=[0, 1500, 0]", "controller.step_adaptation=false"])
    res = simulate(sc, biped)
    log = res.log
    assert len(log["adaptations"]) == 0 and res.summary["adaptations"] == 0
    # every lift-off as planned (footstep t_end), and every later footstep where it was planned
    # but for the measured landing errors (up to 4 cm after this push)
    assert np.array_equal(log["footsteps_planned"][:, 6], log["footsteps_nominal"][:, 6])
    assert np.abs(log["footsteps_planned"][:, 1:3] - log["footsteps_nominal"][:, 1:3]).max() < 0.06


def test_terrain_map_properties():
    sc = load_scenario("terrain", ["seed=2"])
    ter = make_terrain(sc.terrain, sc.seed)
    assert ter.heights.min() == pytest.approx(-0.05) and ter.heights.max() == pytest.approx(0.05)
    # flat under the start stance, rough at the scale of a step
    for x, y in ((0.0, 0.07), (0.0, -0.07), (0.1, 0.0), (-0.1, 0.0)):
        assert abs(float(ter.height_at(x, y))) < 1e-3
    xs = np.linspace(0.5, 2.3, 200)
    h = ter.height_at(xs, np.zeros_like(xs))
    assert np.ptp(h) > 0.03  # it really varies along the walk
    assert ter.max_slope_deg() < 13.0
    again = make_terrain(sc.terrain, sc.seed)
    assert np.array_equal(ter.heights, again.heights)
    other = make_terrain(sc.terrain, 3)
    assert not np.array_equal(ter.heights, other.heights)


def test_terrain_heights_agree_with_mujoco(biped):
    import mujoco

    from wbc_dcm.mujoco_model import build_model

    ter = make_terrain(load_scenario("terrain").terrain, 1)
    r = build_model(biped, ter)
    d = mujoco.MjData(r.model)
    d.qpos[0] = 50.0  # robot out of the way of the rays
    mujoco.mj_forward(r.model, d)
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = ter.extent
    gid = np.array([-1], dtype=np.int32)
    for x, y in zip(rng.uniform(x0 + 0.05, x1 - 0.05, 100), rng.uniform(y0 + 0.05, y1 - 0.05, 100)):
        dist = mujoco.mj_ray(r.model, d, np.array([x, y, 1.0]), np.array([0, 0, -1.0]), None, 1, -1, gid)
        assert abs((1.0 - dist) - float(ter.height_at(x, y))) < 1e-6


def test_terrain_from_file(tmp_path):
    h = np.random.default_rng(1).uniform(-0.02, 0.02, (30, 50))
    p = tmp_path / "ground.npy"
    np.save(p, h)
    sc = load_scenario("terrain", ["terrain.kind=\"file\"", f"terrain.file=\"{p}\"", "terrain.cell=0.05",
                                   "terrain.origin=[-0.5, -0.7]"])
    ter = make_terrain(sc.terrain, sc.seed)
    assert isinstance(ter, Terrain) and np.array_equal(ter.heights, h)
    assert float(ter.height_at(-0.5 + 3 * 0.05, -0.7 + 2 * 0.05)) == pytest.approx(h[2, 3])
    from wbc_dcm.errors import ConfigError

    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros(5))
    with pytest.raises(ConfigError, match="terrain.file"):
        make_terrain(load_scenario("terrain", ["terrain.kind=\"file\"", f"terrain.file=\"{bad}\""]).terrain, 0)


def test_short_terrain_walk_known_heights(biped):
    sc = load_scenario("terrain", ["seed=2", "gait.n_steps=7"])
    res = simulate(sc, biped)
    s = res.summary
    assert not s["fell"] and s["error"] is None, (s["fall_reason"], s["error"])
    assert s["steps"] >= 7 and s["distance"] > 0.5
    ter = res.terrain
    L, W = biped.sole_size
    for _, x, y, zf, yaw, _, _ in res.log["footsteps_planned"][2:]:  # footstep heights are the map's (known terrain)
        z, n = ter.plane_under(x, y, yaw, L, W)
        assert zf == pytest.approx(z, abs=1e-9)
    # the true soles came down on the ground where the map says: 0.1 s after each touchdown the
    # sole sits on the map's plane under it (measured 0.9-5.8 mm above it; at the first contact the
    # sole is still tilted, heel or edge first: 4-18 mm)
    log = res.log
    for t, x, y, z in log["touchdowns"]:
        i = np.searchsorted(log["t"], t + 0.1)
        side = 0 if y > 0 else 1
        p = log["feet_pos"][i, side]
        z_map, _ = ter.plane_under(p[0], p[1], float(log["feet_yaw"][i, side]), L, W)
        assert -0.002 < p[2] - z_map < 0.009



def test_a_swing_down_a_riser_takes_the_com_down_before_it_lands(biped):
    """Known steps, seed 7: the first riser drops 3.8 cm. The CoM target goes down while the foot
    swings down to the lower tread (the landing's footstep height, low-passed over ground_tau), not
    after it has landed: the stance leg cannot reach a step down and ahead from the upper tread's
    height (with the old rule the stance sole lifted off and the robot fell at 5.4 s)."""
    res = simulate(load_scenario("steps", ["seed=7", "duration=4.5", "gait.step_duration=0.8",
                                           "gait.double_support_ratio=0.25"]), biped)  # the paper's timing
    assert not res.summary["fell"]
    log = res.log
    fp = log["footsteps_planned"]
    down = next(r for r in fp[2:] if r[3] < -0.03)  # the first footstep on the lower tread
    t_lift = max(r[6] for r in fp if r[0] == down[0] and r[6] < down[5])  # that foot's lift-off
    i0, i1 = np.searchsorted(log["t"], [t_lift, down[5]])
    z = log["com_cmd"][:, 2]
    assert z[i0] == pytest.approx(biped.com_height, abs=2e-3)  # still on the upper tread
    assert z[i1] < z[i0] - 0.02  # most of the 3.8 cm before the planned touchdown


def test_push_map_stops_at_the_first_fall_and_passes_overrides():
    """studies.push_map: the ladder stops at the first rung no seed recovers; ``overrides`` reach
    every run (here a 10x shorter push turns the 200 N s rung into 20 N s, which is recovered).
    2.5 s after the push leaves room for the 3 steps that make a recovery."""
    from wbc_dcm import studies, sweep

    with sweep.cluster(workers=2) as client:
        kw = dict(directions=["+y"], phases=(0.5,), ladder=(5, 200), settle=2.5, seeds=(0,), client=client,
                  progress=False)
        pm = studies.push_map(**kw)
        (row,) = pm["table"]
        assert row["with_adaptation"] == 5 and row["without_adaptation"] == 5 and pm["runs"] == 4
        assert row["with_adaptation_recovered"] == {"5": "1/1", "200": "0/1"}
        pm = studies.push_map(**kw, overrides=["push.duration=0.001"])
        assert pm["table"][0]["with_adaptation"] == 200


def test_push_body_by_leg_joint_kind_on_every_robot(biped):
    """``push.body = "right_hip_roll"`` names the body the right hip-roll joint moves, on any robot;
    a body name works as it is; anything else is refused with the choices."""
    from wbc_dcm.errors import ConfigError
    from wbc_dcm.mujoco_model import build_model
    from wbc_dcm.plant import push_body_id

    talos = load_robot("talos")
    for spec, body in ((biped, "right_hip_roll_link"), (talos, "leg_right_2_link")):
        m = build_model(spec).model
        assert m.body(push_body_id(m, spec, "right_hip_roll")).name == body
        assert push_body_id(m, spec, body) == push_body_id(m, spec, "right_hip_roll")
        assert m.body(push_body_id(m, spec, "left_knee")).name != m.body(push_body_id(m, spec, "right_knee")).name
        with pytest.raises(ConfigError, match="hip_roll.*bodies: "):
            push_body_id(m, spec, "right_elbow")


def test_talos_recovers_the_short_push_on_its_hip():
    sc = load_scenario("push", SHORT_PUSH + ['robot="talos"', "push.force=[0, 1500, 0]"])
    s = simulate(sc, load_robot("talos")).summary
    assert s["push"]["body"] == "leg_right_2_link"
    assert not s["fell"] and s["error"] is None, (s["fall_reason"], s["error"])
    assert s["steps"] >= 6


def test_outward_push_on_the_stance_side_needs_the_inset(biped):
    """-25 N s mid right support (the paper's push, outward of the stance foot), just beyond the
    LIPM's 0-step bound with the CoP tracking loop: recovered with the single supports' CoP
    reference 2 cm inside the sole (gait.cop_inset, a narrower DCM sway), at biped12's cap on
    adapted step width (0.30 m, its robot.toml) and without it (0.40 m); with the paper's centred
    CoP reference the DCM ends outside the sole (seeds 0-3 alike, measured: falls at 10.4-10.7 s)."""
    run = ["push.force=[0, -2500, 0]", "duration=12.5", "gait.cop_inset=0.02"]
    assert load_scenario("push").controller.step.max_width == 0.30
    for extra in ([], ["controller.step.max_width=0.4"]):
        s = simulate(load_scenario("push", run + extra), biped).summary
        assert not s["fell"] and s["error"] is None, (extra, s["fall_reason"], s["error"])
        assert s["adaptations"] > 0
    s = simulate(load_scenario("push", run + ["gait.cop_inset=0.0"]), biped).summary
    assert s["fell"] and 10.0 < s["fall_time"] < 12.5


def _header_only_npy(path, shape, dtype="<f8"):
    """A .npy whose header claims ``shape`` but holds no data (a huge grid without the disk space)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": dtype, "fortran_order": False, "shape": shape})


def _npz_named_npy(path):
    with open(path, "wb") as f:  # (savez appends .npz to a name, not to an open file)
        np.savez(f, h=FLAT_120x300)


FLAT_120x300 = np.zeros((60, 200))  # 1.2 m x 4 m at 2 cm from (-0.6, -0.5): covers the 22-step flat walk


@pytest.mark.parametrize("make, words", [
    (lambda p: np.save(p, np.array([["a", "b"], ["c", "d"]])), "real numbers"),
    (lambda p: np.save(p, np.zeros((60, 200), dtype=[("a", "f8"), ("b", "i4")])), "real numbers"),
    (lambda p: np.save(p, FLAT_120x300 + 1j), "got dtype complex128"),
    (lambda p: np.save(p, np.zeros((60, 200), dtype=bool)), "real numbers"),
    (lambda p: np.save(p, np.zeros(5)), "2-D grid"),
    (lambda p: np.save(p, np.zeros((2, 2))), "does not cover footstep 0"),
    (lambda p: np.save(p, FLAT_120x300[:, :100]), "does not cover footstep"),
    (lambda p: np.save(p, np.full((60, 200), 1e6)), "height of 1e+06 m"),
    (lambda p: np.save(p, np.where(np.arange(200) == 150, np.nan, FLAT_120x300)), "non-finite heights"),
    (lambda p: np.save(p, FLAT_120x300 + 0.05), "ground under start footstep 0 is 0.050 m"),
    (lambda p: _header_only_npy(p, (20000, 20000)), "20000 x 20000 points, more than 1000000"),
    (lambda p: _npz_named_npy(p), "cannot read"),
    (lambda p: p.write_bytes(b"not numpy"), "cannot read"),
])
def test_terrain_file_is_checked_before_any_work(biped, tmp_path, make, words):
    """Every bad grid is one ConfigError naming it, from the preflight of a run (no simulation);
    the NaN grid's message names the heights, not the shape."""
    from wbc_dcm.errors import ConfigError
    from wbc_dcm.plan_export import preflight

    p = tmp_path / "ground.npy"
    make(p)
    sc = load_scenario("flat", ['terrain.kind="file"', f'terrain.file="{p}"', "terrain.cell=0.02",
                                "terrain.origin=[-0.6, -0.5]"])
    with pytest.raises(ConfigError, match="terrain") as e:
        preflight(sc, biped)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_terrain_file_that_covers_the_walk_passes(biped, tmp_path):
    from wbc_dcm.plan_export import preflight
    from wbc_dcm.terrain import COVER_MARGIN, check_covers

    p = tmp_path / "ground.npy"
    np.save(p, FLAT_120x300)
    sc = load_scenario("flat", ['terrain.kind="file"', f'terrain.file="{p}"'])
    gait, duration = preflight(sc, biped)
    assert duration == pytest.approx(gait.t_end + sc.gait.final_settle)
    # the last footstep's sole front edge plus the margin against the grid's end at x = 3.38 m
    last = max(f.position[0] for f in gait.footsteps)
    assert last + 0.5 * biped.sole_size[0] + COVER_MARGIN < -0.6 + 199 * 0.02
    short = Terrain(FLAT_120x300[:, : int((last + 0.5 * biped.sole_size[0] + 0.6) / 0.02)], 0.02, (-0.6, -0.5))
    from wbc_dcm.errors import ConfigError
    from wbc_dcm.plan_export import footstep_array

    with pytest.raises(ConfigError, match="does not cover footstep"):
        check_covers(short, footstep_array(gait), biped.sole_size)


def test_plots_of_a_run_stopped_before_its_first_tick(biped, tmp_path):
    """plot_run draws a figure saying why when the log has no samples (was an IndexError)."""
    from wbc_dcm.plots import plot_run

    res = simulate(load_scenario("flat"), biped, duration=1e-9)
    assert len(res.log["t"]) == 0
    plot_run(tmp_path / "p.png", res.log, res.summary)
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
