"""MuJoCo plant model vs the controller's Pinocchio/PlaCo model: same robot, same numbers."""

from types import SimpleNamespace

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.mujoco_model import TIMESTEP, build_model
from wbc_dcm.robot import build_placo, list_robots, load_robot


@pytest.fixture(scope="module", params=["biped12", "talos", "romeo"])
def pair(request):
    spec = load_robot(request.param)
    mjr = build_model(spec)
    robot = build_placo(spec)
    return spec, mjr, robot, mjr.joint_map(robot.model)


def test_every_shipped_robot_compiles():
    for name in list_robots():
        spec = load_robot(name)
        m = build_model(spec).model
        assert m.nu == len(spec.joints) == 12 + len(spec.free) and m.nv == 6 + m.nu and m.opt.timestep == TIMESTEP
        assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_contact_options_come_from_the_robot():
    """robot.toml [mujoco]: biped12 keeps MuJoCo's defaults, Talos has stiffer friction (less creep)."""
    m = build_model(load_robot("biped12")).model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and m.opt.impratio == 1.0
    m = build_model(load_robot("talos")).model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == 10.0


def test_mass_com_and_frames_agree(pair):
    spec, mjr, robot, jm = pair
    m = mjr.model
    d = mujoco.MjData(m)
    assert m.body_mass.sum() == pytest.approx(robot.total_mass(), abs=1e-9)
    q0 = robot.state.q.copy()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(25):
        q = q0.copy()
        q[:3] += rng.normal(scale=0.2, size=3)
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        q[7:] += rng.uniform(-0.4, 0.4, size=12)
        robot.state.q = q
        robot.update_kinematics()
        d.qpos[:] = jm.pin_q_to_mj_qpos(q)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        worst = max(worst, np.abs(d.subtree_com[0] - robot.com_world()).max())
        for f in ("trunk", "left_foot", "right_foot"):
            b, T = mjr.frame_body_ids[f], robot.get_T_world_frame(f)
            worst = max(worst, np.abs(d.xpos[b] - T[:3, 3]).max(), np.abs(d.xmat[b].reshape(3, 3) - T[:3, :3]).max())
        assert np.allclose(jm.mj_qpos_to_pin_q(d.qpos), q)
    robot.state.q = q0
    robot.update_kinematics()
    assert worst < 1e-9


def test_velocity_conventions(pair):
    """MuJoCo free-joint qvel (world linear, body angular) vs Pinocchio v (both body)."""
    spec, mjr, robot, jm = pair
    m = mjr.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(4)
    q = robot.state.q.copy()
    q[3:7] = pin.Quaternion(pin.utils.rpyToMatrix(0.2, -0.1, 0.7)).coeffs()
    v = rng.normal(size=18)
    d.qpos[:], d.qvel[:] = jm.pin_q_to_mj_qpos(q), jm.pin_v_to_mj_qvel(q, v)
    mujoco.mj_forward(m, d)
    model = robot.model
    data = model.createData()
    pin.forwardKinematics(model, data, q, v)
    pin.updateFramePlacements(model, data)
    for f in ("left_foot", "trunk"):
        vel = np.zeros(6)  # [angular, linear], world-aligned, at the body frame origin (XBODY, not the CoM)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, mjr.frame_body_ids[f], vel, 0)
        tw = pin.getFrameVelocity(model, data, model.getFrameId(f), pin.LOCAL_WORLD_ALIGNED)
        assert np.allclose(vel[3:], tw.linear, atol=1e-9) and np.allclose(vel[:3], tw.angular, atol=1e-9)


def test_name_maps_and_sole_geoms(pair):
    spec, mjr, robot, jm = pair
    m = mjr.model
    assert [m.actuator(i).name for i in range(m.nu)] == list(spec.leg_joints)
    assert [int(m.actuator_trnid[i, 0]) for i in range(m.nu)] == [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in spec.leg_joints]
    for i, n in enumerate(spec.leg_joints):
        a = spec.actuators[n]
        assert m.actuator_gainprm[i, 0] == a.kp and np.allclose(m.actuator_biasprm[i, :3], [0, -a.kp, -a.kv])
        assert np.allclose(m.actuator_forcerange[i], [-a.force_limit, a.force_limit])
        assert m.dof_armature[mjr.dof_adr[n]] == a.armature and m.dof_damping[mjr.dof_adr[n]] == a.damping
    for name, dim in (("imu_gyro", 3), ("imu_acc", 3), ("imu_quat", 4), ("left_foot_force", 3), ("right_foot_torque", 3)):
        assert mjr.sensor_adr[name][1] == dim
    L, W = spec.sole_size
    for side, g in mjr.sole_geom_ids.items():
        assert np.allclose(m.geom_size[g][:2], [L / 2, W / 2])
        assert m.geom_bodyid[g] == mjr.frame_body_ids[side] and m.geom_bodyid[g] in mjr.foot_body_ids[side]
        assert m.geom_pos[g][2] == pytest.approx(m.geom_size[g][2])  # bottom face on the sole plane
    # the only colliding geoms on the feet are the soles
    feet = mjr.all_foot_body_ids
    colliding = {g for g in range(m.ngeom) if m.geom_bodyid[g] in feet and (m.geom_contype[g] or m.geom_conaffinity[g])}
    assert colliding == set(mjr.sole_geom_ids.values())


def test_standing_holds_and_sensors(pair):
    spec, mjr, robot, jm = pair
    m = mjr.model
    d = mujoco.MjData(m)
    d.qpos[:] = jm.pin_q_to_mj_qpos(robot.state.q)
    d.ctrl[:] = [spec.standing[n] for n in spec.leg_joints]
    z0 = d.qpos[2]
    for _ in range(1000):
        mujoco.mj_step(m, d)
    mg = m.body_mass.sum() * 9.81
    fz = mjr.sensor(d, "left_foot_force")[2] + mjr.sensor(d, "right_foot_force")[2]
    assert fz == pytest.approx(-mg, rel=0.02)  # reading = minus the ground reaction
    assert abs(d.qpos[2] - z0) < 0.01
    assert mjr.sensor(d, "imu_acc")[2] == pytest.approx(9.81, abs=0.2)
    assert np.linalg.norm(mjr.sensor(d, "imu_gyro")) < 0.05
    assert mjr.non_foot_floor_contacts(d) == []


def test_fall_is_detectable():
    spec = load_robot("biped12")
    mjr = build_model(spec)
    d = mujoco.MjData(mjr.model)
    d.qpos[2] = 0.2
    d.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # lying on its side
    for _ in range(200):
        mujoco.mj_step(mjr.model, d)
    assert mjr.frame_body_ids["trunk"] in mjr.non_foot_floor_contacts(d)


def test_heightfield_matches_samples():
    x, y = np.meshgrid(np.arange(41) * 0.05, np.arange(31) * 0.05)
    heights = 0.03 * np.sin(3 * x) + 0.02 * np.cos(4 * y)
    terrain = SimpleNamespace(heights=heights, cell=0.05, origin=(-0.5, -0.75))
    mjr = build_model(load_robot("biped12"), terrain=terrain)
    m = mjr.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    geomid = np.zeros(1, np.int32)
    for i, j in ((0, 0), (5, 17), (30, 40), (12, 3)):
        p = np.array([-0.5 + j * 0.05, -0.75 + i * 0.05, 1.0])
        dist = mujoco.mj_ray(m, d, p, np.array([0, 0, -1.0]), None, 1, -1, geomid)
        assert geomid[0] == mjr.floor_geom_id
        assert 1.0 - dist == pytest.approx(heights[i, j], abs=1e-6)


def _stand(mjr, spec, steps=2000):
    """Stand the robot on its servos for ``steps`` physics steps; returns the MjData."""
    m = mjr.model
    d = mujoco.MjData(m)
    robot = build_placo(spec)
    d.qpos[:] = mjr.joint_map(robot.model).pin_q_to_mj_qpos(robot.state.q)
    d.ctrl[:] = [spec.standing[n] for n in spec.leg_joints]
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return d


def _sole_contacts(mjr, d, side):
    """Contact points of one sole (in its sole frame) and their count."""
    geoms = set(mjr.sole_contact_geom_ids[side])
    b = mjr.frame_body_ids[side]
    pts = np.array([c.pos for c in d.contact[: d.ncon] if c.geom1 in geoms or c.geom2 in geoms])
    return (pts - d.xpos[b]) @ d.xmat[b].reshape(3, 3)


def test_heightfield_sole_touches_its_whole_rectangle():
    """On a flat heightfield (2 cm cells) the sole spheres stand like the box on a plane: each sole
    supported from corner to corner, at the plane's sink and centred CoP. (A box sole made one
    contact per prism up to MuJoCo's 50 a pair: it kept the -y strip y -0.052..-0.015 m only, the
    soles sank unequally and the right sole's CoP sat 44 mm off centre.)"""
    spec = load_robot("biped12")
    L, W = spec.sole_size
    plane = build_model(spec)
    flat = SimpleNamespace(heights=np.zeros((51, 181)), cell=0.02, origin=(-0.6, -0.5))
    hf = build_model(spec, terrain=flat)
    m = hf.model
    for side in ("left_foot", "right_foot"):
        ids = hf.sole_contact_geom_ids[side]
        assert len(ids) == 9 and all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE for g in ids)
        lowest = np.array([m.geom_pos[g] - [0, 0, m.geom_size[g][0]] for g in ids])
        assert np.allclose(lowest[:, 2], 0.0) and np.allclose(np.ptp(lowest[:, :2], axis=0), [L, W])
        assert plane.sole_contact_geom_ids[side] == (plane.sole_geom_ids[side],)  # the box on a plane
    d_plane, d_hf = _stand(plane, spec), _stand(hf, spec)
    for side in ("left_foot", "right_foot"):
        p = _sole_contacts(hf, d_hf, side)
        assert len(p) <= 2 * 9
        assert np.allclose(p[:, :2].min(axis=0), [-L / 2, -W / 2], atol=2e-3)
        assert np.allclose(p[:, :2].max(axis=0), [L / 2, W / 2], atol=2e-3)
        b = hf.frame_body_ids[side]
        assert abs(d_hf.xpos[b][2] - d_plane.xpos[b][2]) < 1e-3  # sinks like the plane's box (~1 mm)
        f, t = hf.sensor(d_hf, f"{side}_force"), hf.sensor(d_hf, f"{side}_torque")
        assert abs(t[0] / f[2]) < 0.005 and abs(t[1] / f[2]) < 0.01  # CoP near the sole centre


def _steps_terrain(seed=21):
    from wbc_dcm.config import load_scenario
    from wbc_dcm.terrain import make_terrain

    sc = load_scenario("steps", [f"seed={seed}"])
    return make_terrain(sc.terrain, sc.seed)


def test_steps_are_boxes_at_the_map_heights():
    """Steps: one box per tread, vertical risers; ray casts hit the tread height_at gives, 1 mm
    either side of every riser too, and the sole collides as its box."""
    ter = _steps_terrain()
    mjr = build_model(load_robot("biped12"), terrain=ter)
    m = mjr.model
    d = mujoco.MjData(m)
    d.qpos[0] = 50.0  # robot out of the way of the rays
    mujoco.mj_forward(m, d)
    assert len(mjr.ground_geom_ids) == len(ter.levels) and mjr.floor_geom_id in mjr.ground_geom_ids
    assert all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX for g in mjr.ground_geom_ids)
    for side in ("left_foot", "right_foot"):
        assert mjr.sole_contact_geom_ids[side] == (mjr.sole_geom_ids[side],)
    x0, x1, y0, y1 = ter.extent
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.uniform(x0 + 0.01, x1 - 0.01, 100), ter.edges[1:-1] - 1e-3, ter.edges[1:-1] + 1e-3])
    gid = np.array([-1], dtype=np.int32)
    for x in xs:
        y = rng.uniform(y0 + 0.01, y1 - 0.01)
        dist = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0, 0, -1.0]), None, 1, -1, gid)
        assert gid[0] in mjr.ground_geom_ids
        assert 1.0 - dist == pytest.approx(float(ter.height_at(x, y)), abs=1e-9)


def test_fall_on_steps_is_detectable():
    """A body lying on any tread (not only the first ground geom) is a fall, for the model and the plant."""
    from wbc_dcm.config import NoiseConfig
    from wbc_dcm.plant import MujocoPlant

    ter = _steps_terrain()
    spec = load_robot("biped12")
    plant = MujocoPlant(spec, NoiseConfig(), np.random.default_rng(0), terrain=ter)
    d = plant.data
    d.qpos[0] = 1.5  # over a later tread, not the first ("floor") box
    d.qpos[2] = 0.3 + float(ter.height_at(1.5, 0.0))
    d.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # lying on its side
    for _ in range(300):
        mujoco.mj_step(plant.model, d)
    trunk = plant.mj.frame_body_ids["trunk"]
    touching = {int(plant.model.geom_bodyid[c.geom1 if c.geom2 in plant.mj.ground_geom_ids else c.geom2])
                for c in d.contact[: d.ncon]}
    assert plant.mj.floor_geom_id not in {c.geom1 for c in d.contact[: d.ncon]} | {c.geom2 for c in d.contact[: d.ncon]}
    assert trunk in plant.non_foot_contacts() and trunk in plant.mj.non_foot_floor_contacts(d) and trunk in touching
