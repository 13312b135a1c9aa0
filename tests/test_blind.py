"""Walking blind on uneven ground (``terrain.known = false``): the plan continues on the plane of the
last landing, a landed sole that hangs is lowered until it stands, a loaded sole may turn far
enough to lie on the ground, and the feet hold the attitude filter's heading but not its tilt."""

import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.attitude import AttitudeFilter
from wbc_dcm.config import load_scenario
from wbc_dcm.cop_realisation import CopTracking, FootState
from wbc_dcm.footsteps import plan_footsteps
from wbc_dcm.gait import GROUND_SLOPE_SHARE, GROUND_TILT_MAX, GaitState, Side, pose, tilt_rotation
from wbc_dcm.lipm import GRAVITY
from wbc_dcm.robot import load_robot
from wbc_dcm.sim import simulate

SOLE = (0.22, 0.12)


def _blind_gait() -> GaitState:
    sc = load_scenario("terrain", ["terrain.known=false"])
    return GaitState(plan_footsteps(sc.gait, sole_size=SOLE), SOLE, measured_ground=True)


def _on_slope(position, slope) -> np.ndarray:
    """A sole pose at ``position`` lying on ground that rises by -slope . d (heading 0)."""
    n = np.array([slope[0], slope[1], 1.0]) / np.hypot(1.0, np.hypot(*slope))
    return pose(np.asarray(position, dtype=float), 0.0, tilt_rotation(n))


def test_the_next_footstep_is_expected_on_the_plane_of_the_last_landing():
    gait = _blind_gait()
    i = 5
    p = gait.positions[i] + [0.01, -0.005, 0.0]
    p[2] = 0.012
    slope = np.array([0.10, -0.05])  # the ground falls 10 % forward and rises 5 % to the left
    gait.place(i, _on_slope(p, slope))
    np.testing.assert_allclose(gait.positions[i], p, atol=1e-12)
    d = gait.positions[i + 1, :2] - gait.positions[i, :2]
    expected = p[2] - GROUND_SLOPE_SHARE * slope @ d
    assert gait.positions[i + 1, 2] == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(gait.positions[i + 2:, 2], expected, atol=1e-12)  # later: at its height
    n_next = gait.foot_pose(i + 1)[:3, 2]  # the next sole lies on the shrunk plane
    np.testing.assert_allclose(n_next[:2] / n_next[2], GROUND_SLOPE_SHARE * slope, atol=1e-12)
    assert np.allclose(gait.tilts[i + 2], np.eye(3))  # the one after waits for its own turn


def test_the_expected_slope_is_bounded():
    gait = _blind_gait()
    gait.place(4, _on_slope(gait.positions[4], [0.8, 0.0]))  # a 39 degree reading (a sole tipping over)
    n = gait.foot_pose(5)[:3, 2]
    assert np.degrees(np.arccos(n[2])) == pytest.approx(np.degrees(GROUND_TILT_MAX), abs=1e-9)


def test_an_adapted_landing_is_expected_on_the_stance_soles_plane_one_sole_length_off_at_most():
    gait = _blind_gait()
    gait.k = 4
    sw = gait.swing
    slope = np.array([0.0, 0.2])  # the stance sole lies on ground falling 20 % to the left
    gait.place(sw.stance, _on_slope(gait.positions[sw.stance], slope))
    p = gait.positions[sw.stance]
    near = p[:2] + [0.10, 0.08 * sw.side.sign]
    gait.adapt(5.0, near, float(gait.bounds[gait.k + 1]))
    assert gait.positions[sw.dst, 2] == pytest.approx(p[2] - GROUND_SLOPE_SHARE * slope @ (near - p[:2]), abs=1e-12)
    far = p[:2] + [0.40, 0.30 * sw.side.sign]  # a long step: the plane is followed one sole length
    gait.adapt(5.0, far, float(gait.bounds[gait.k + 1]))
    d = (far - p[:2]) * SOLE[0] / np.hypot(*(far - p[:2]))
    assert gait.positions[sw.dst, 2] == pytest.approx(p[2] - GROUND_SLOPE_SHARE * slope @ d, abs=1e-12)


def test_a_hanging_footstep_is_lowered_with_the_ground_expected_after_it():
    blind = _blind_gait()
    before = blind.positions[:, 2].copy()
    version = blind.version
    blind.lower(6, 0.004)
    np.testing.assert_allclose(blind.positions[6:, 2], before[6:] - 0.004)
    np.testing.assert_array_equal(blind.positions[:6, 2], before[:6])
    assert blind.version > version  # foot poses are rebuilt
    sc = load_scenario("terrain")
    known = GaitState(plan_footsteps(sc.gait, sole_size=SOLE), SOLE)  # heights of a map: only that one
    before = known.positions[:, 2].copy()
    known.lower(6, 0.004)
    assert known.positions[6, 2] == pytest.approx(before[6] - 0.004)
    np.testing.assert_array_equal(np.delete(known.positions[:, 2], 6), np.delete(before, 6))


def _loop(limit) -> CopTracking:
    axes = {side: np.array([[0.0, -1.0], [1.0, 0.0]]) for side in Side}  # CoP shift per ankle torque / load
    return CopTracking(30.0, 1 / 30.0, axes, ankle_kp=3000.0, leg_stiffness=1e5, bandwidth=28.0, release=0.05,
                       limit=limit, sole=SOLE, margin=0.015, min_load=37.0, dt=0.005)


def test_a_sole_on_its_heel_edge_turns_as_far_as_the_blind_bound():
    """The stance sole stands on its heel edge (its CoP 10 cm behind its centre, 700 N) and the
    command is at its centre: the loop's offsets move at its law's rate (bandwidth f_z / kp J^-1 e)
    and, as long as the CoP stays on the edge, grow to the bound: the blind one (0.25 rad) turns the
    sole 14 degrees, the known-ground one (0.02) one. Once the footstep took the tilt the sole came
    to rest at, the offsets are that footstep's and return to zero."""
    centre = np.array([0.40, 0.07])
    heel = centre + [-0.10, 0.0]
    feet = {Side.LEFT: FootState(pose(np.array([*centre, 0.0]), 0.0), 700.0, heel, True),
            Side.RIGHT: FootState(pose(np.array([0.30, -0.07, 0.0]), 0.0), 0.0, np.full(2, np.nan), False)}
    J_inv = np.linalg.inv(np.array([[0.0, -1.0], [1.0, 0.0]]))
    for bound in (0.25, 0.02):
        loop = _loop(bound)
        d = loop.realise(centre, centre, centre, feet).ankle[Side.LEFT]
        np.testing.assert_allclose(d, 0.005 * 28.0 * 700.0 / 3000.0 * (J_inv @ [0.10, 0.0]), atol=1e-12)
        for _ in range(400):
            d = loop.realise(centre, centre, centre, feet).ankle[Side.LEFT]
        assert np.max(np.abs(d)) == pytest.approx(bound)
        loop.absorb(Side.LEFT)
        np.testing.assert_array_equal(loop.offsets[Side.LEFT], [0.0, 0.0])


def test_the_feet_hold_the_heading_and_gravity_holds_the_tilt():
    """A still trunk whose standing sole's believed orientation is 3 degrees off in pitch and 2 in
    yaw: the filter settles where the gravity and feet corrections balance (e + r e_k = 0 about
    the horizontal axes, r = kinematic_tilt / kinematic): pitch 3 r / (1 + r) off the truth, so
    1.5 degrees at r = 1 and 0.69 at r = 0.3 (kinematic_tilt = kp, blind); the yaw follows the feet."""
    yaw0 = 0.3
    R_true = pin.rpy.rpyToMatrix(0.0, 0.0, yaw0)
    R_kin = pin.rpy.rpyToMatrix(0.0, np.radians(3.0), yaw0 + np.radians(2.0))
    acc = R_true.T @ [0.0, 0.0, GRAVITY]
    pitch = {}
    for tilt_gain in (None, 0.3):
        f = AttitudeFilter(0.005, kp=0.3, ki=0.03, acc_gate=2.0, kinematic=1.0, kinematic_tilt=tilt_gain)
        f.reset(acc, yaw=yaw0, R_kin=R_true)
        for _ in range(int(400.0 / 0.005)):
            f.update(np.zeros(3), acc, R_kin)
        rpy = pin.rpy.matrixToRpy(f.R)
        pitch[tilt_gain] = np.degrees(rpy[1])
        assert np.degrees(rpy[2] - yaw0) == pytest.approx(2.0, abs=0.05)
    assert pitch[None] == pytest.approx(1.5, abs=0.05)
    assert pitch[0.3] == pytest.approx(3.0 * 0.3 / 1.3, abs=0.05)


def test_blind_walking_over_the_random_ground():
    """Terrain seed 5 blind: 22 steps, 2.1 m, upright. Before the plan continued on the last
    landing's plane and hanging soles were lowered, every seed of 1-20 fell blind (this one after
    16 steps at 11.7 s), and soles the plan had in contact hung unloaded more than 5 mm above the
    ground for 113 ticks of this run (none now)."""
    from wbc_dcm.terrain import make_terrain

    sc = load_scenario("terrain", ["seed=5", "terrain.known=false"])
    spec = load_robot("biped12")
    ground = make_terrain(sc.terrain, sc.seed)
    hanging = []

    def on_tick(st):
        truth = st.truth
        for k, side in enumerate(Side):  # (the log's feet order: left, right)
            if st.report.swing_side == side.value or truth["fz"][k] > 20.0:
                continue
            x, y, z = truth["feet_pos"][k]
            if z - ground.plane_under(x, y, 0.0, *SOLE)[0] > 0.005:
                hanging.append(st.t)

    s = simulate(sc, spec, terrain=ground, on_tick=on_tick).summary
    assert not s["fell"] and s["error"] is None, s
    assert s["steps"] >= 20 and s["distance"] >= 1.8, s
    assert len(hanging) < 10, hanging


def test_blind_the_cop_loops_bound_is_the_blind_one():
    """Blind, a footstep's tilt is only what its sole came to rest at: the CoP loop's authority
    (``limit = "auto"``) is ``blind_limit``; on a known map it is the model's 0.75 (L / 2) m g /
    kp_ankle, and a given limit stands either way."""
    from wbc_dcm.controller import WalkingController
    from wbc_dcm.cop_realisation import LIMIT_SHARE

    spec = load_robot("biped12")

    def controller(*ov):
        return WalkingController(load_scenario("terrain", list(ov)), spec)

    def loop(*ov):
        return controller(*ov).realisation

    blind = loop("terrain.known=false")
    assert blind.limit == load_scenario("terrain").controller.cop_loop.blind_limit == 0.25
    on_map = controller()
    known, mass = on_map.realisation, on_map.sensing.mass
    assert known.limit == pytest.approx(LIMIT_SHARE * 0.5 * SOLE[0] * mass * GRAVITY / known.ankle_kp)
    assert 0.015 < known.limit < 0.025
    assert loop("terrain.known=false", "controller.cop_loop.limit=0.05").limit == 0.05
