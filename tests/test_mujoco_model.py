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
        m = build_model(load_robot(name)).model
        assert m.nu == 12 and m.nv == 18 and m.opt.timestep == TIMESTEP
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
