"""robot.toml loading, the biped's dimensions, PlaCo standing posture, MuJoCo<->Pinocchio maps."""

import importlib.util
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.errors import ConfigError
from wbc_dcm.resources import data_dir
from wbc_dcm.robot import (JointMap, build_placo, leg_lengths, list_robots, load_robot, pin_model, robots_report,
                           standing_com_height, urdf_text, wxyz_to_xyzw, xyzw_to_wxyz)

BIPED_DIR = data_dir("robots") / "biped12"


def test_shipped_robots_listed():
    assert {"biped12", "talos", "talos_arms"} <= set(list_robots())


def test_biped_dimensions_and_masses_from_pinocchio():
    spec = load_robot("biped12")
    model = pin_model(spec)
    thigh, shank = leg_lengths(spec, model)
    assert thigh == pytest.approx(0.40, abs=1e-12) and shank == pytest.approx(0.38, abs=1e-12)
    mass = {model.names[i]: model.inertias[i].mass for i in range(1, model.njoints)}
    for side in ("left", "right"):
        assert mass[f"{side}_hip_pitch"] == pytest.approx(8.0)  # body moved by hip pitch = thigh
        assert mass[f"{side}_knee"] == pytest.approx(7.6)  # shank
    assert mass["root_joint"] == pytest.approx(40.0)  # trunk with pelvis
    assert 70.0 <= pin.computeTotalMass(model) <= 76.0
    assert model.nv == 18


def test_biped_inertias_physically_valid():
    root = ET.parse(BIPED_DIR / "biped12.urdf").getroot()
    n = 0
    for link in root.findall("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        i = inertial.find("inertia").attrib
        I = np.array([[i["ixx"], i["ixy"], i["ixz"]], [i["ixy"], i["iyy"], i["iyz"]], [i["ixz"], i["iyz"], i["izz"]]], float)
        ev = np.linalg.eigvalsh(I)
        assert ev.min() > 0, link.get("name")
        a, b, c = ev
        assert a + b >= c and a + c >= b and b + c >= a, link.get("name")
        assert float(inertial.find("mass").get("value")) > 0
        n += 1
    assert n == 13


def test_generated_urdf_is_up_to_date():
    spec = importlib.util.spec_from_file_location("gen", BIPED_DIR / "generate_urdf.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert gen.urdf() == (BIPED_DIR / "biped12.urdf").read_text()


@pytest.mark.parametrize("name", ["biped12", "talos", "romeo"])
def test_standing_posture_in_placo(name):
    spec = load_robot(name)
    robot = build_placo(spec)
    for f in ("left_foot", "right_foot"):
        T = robot.get_T_world_frame(f)
        assert abs(T[2, 3]) < 1e-9 and T[2, 2] > np.cos(0.01)
    c = robot.com_world()
    assert c[2] == pytest.approx(spec.com_height, abs=3e-3)
    assert robot.model.nv == 18
    assert standing_com_height(spec) == pytest.approx(c[2], abs=1e-9)
    if name == "biped12":
        y = [robot.get_T_world_frame(f)[1, 3] for f in ("left_foot", "right_foot")]
        assert y == pytest.approx([0.07, -0.07], abs=1e-12)
        assert c[2] == pytest.approx(0.78, abs=2e-3)


def test_talos_arms_free_joints_and_hand_frames():
    """robots/talos_arms: the arms free (14 actuated joints after the legs), torso/head/grippers
    locked, hand frames on the grippers; standing like talos (same arm angles)."""
    spec, talos = load_robot("talos_arms"), load_robot("talos")
    assert len(spec.free) == 14 and len(spec.locked) == 6 and spec.joints[:12] == spec.leg_joints
    assert set(spec.free) | set(spec.locked) == set(talos.locked)
    assert {"left_hand", "right_hand"} <= set(spec.frames) and spec.frames["left_hand"].parent == "gripper_left_base_link"
    model = pin_model(spec)
    assert model.nv == 6 + 26 and [model.names[i] for i in range(2, model.njoints)] == list(spec.leg_joints) + list(spec.free)
    assert pin.computeTotalMass(model) == pytest.approx(pin.computeTotalMass(pin_model(talos)), abs=1e-9)
    assert standing_com_height(spec, model) == pytest.approx(standing_com_height(talos), abs=1e-9)
    a = spec.actuators
    assert a["arm_left_1_joint"].force_limit == pytest.approx(44.64) and a["arm_left_5_joint"].force_limit == 3.0  # URDF effort
    assert a["leg_left_1_joint"].force_limit == 200.0 and a["leg_left_4_joint"].force_limit == 400.0
    robot = build_placo(spec)
    T = np.linalg.inv(robot.get_T_world_frame("gripper_left_base_link")) @ robot.get_T_world_frame("left_hand")
    assert np.allclose(T[:3, 3], [0.0, 0.0, -0.10]) and robot.get_joint("arm_left_4_joint") == pytest.approx(-0.525366)


@pytest.mark.parametrize("edit,key", [
    (lambda t: t.replace("[free]\narm_left_1_joint = 0.25847\n", "[free]\n"), "locked"),  # neither locked nor free
    (lambda t: t.replace("[free]\n", "[free]\ntorso_1_joint = 0.0\n"), "free.torso_1_joint"),  # locked and free
    (lambda t: t.replace("[free]\n", "[free]\nleg_left_1_joint = 0.0\n"), "free.leg_left_1_joint"),
    (lambda t: t.replace("arm_left_4_joint = -0.525366", "arm_left_4_joint = 0.5"), "free.arm_left_4_joint"),  # limits
    (lambda t: t.replace("[actuators.free]\n", "[actuators.free]\nstiffness = 1.0\n"), "actuators.free.stiffness"),
])
def test_bad_free_joints_name_the_key(tmp_path, edit, key):
    text = (data_dir("robots") / "talos_arms" / "robot.toml").read_text()
    p = tmp_path / "robot.toml"
    p.write_text(edit(text))
    assert p.read_text() != text
    with pytest.raises(ConfigError) as e:
        load_robot(p)
    assert f"[{key}]" in str(e.value) and "\n" not in str(e.value)


def test_talos_locked_joints_removed():
    spec = load_robot("talos")
    assert len(spec.locked) == 20
    text = urdf_text(spec)
    model = pin.buildModelFromXML(text, pin.JointModelFreeFlyer())
    assert [model.names[i] for i in range(2, model.njoints)] == list(spec.leg_joints)
    assert spec.urdf_path.is_file() and "example-robot-data" in str(spec.urdf_path)


def test_load_by_folder_and_toml_path():
    assert load_robot(BIPED_DIR).name == "biped12"
    assert load_robot(BIPED_DIR / "robot.toml").name == "biped12"
    with pytest.raises(ConfigError, match="unknown robot"):
        load_robot("no_such_robot")


def test_robots_report_table():
    rep = robots_report()
    lines = rep.splitlines()
    assert lines[0].split()[0] == "robot" and len(lines) == 1 + len(list_robots())
    row = next(line for line in lines if line.startswith("biped12")).split()
    assert row[1] == "12" and row[3] == "0.400" and row[4] == "0.380"
    # the CoP loop's authority: LIMIT_SHARE (0.75) of half the 0.22 m sole's CoP shift under m g on
    # the 3000 N m/rad ankle, 0.75 * 0.11 * 74.8 * 9.81 / 3000 = 20.2 mrad
    assert "CoP loop limit mrad" in lines[0] and row[10] == "20.2"


# ---- bad robot.toml files ----------------------------------------------------------------------

GOOD = (BIPED_DIR / "robot.toml").read_text().replace('urdf = "biped12.urdf"', f'urdf = "{BIPED_DIR / "biped12.urdf"}"')


@pytest.mark.parametrize("old,new,key", [
    ('right_foot = "right_foot"\n', "", "frames.right_foot"),  # missing frame
    ('left_foot = "left_foot"', 'left_foot = "left_sole"', "frames.left_foot"),  # no such link
    ('trunk = "trunk"', 'trunk = { parent = "nolink", xyz = [0, 0, 0] }', "frames.trunk"),
    ('"left_knee",', '"left_kneee",', "legs.left"),  # wrong joint name
    ('"left_knee",', "", "legs.left"),  # 5 joints
    (f'urdf = "{BIPED_DIR / "biped12.urdf"}"', 'urdf = "missing/biped12.urdf"', "urdf"),  # bad path
    (f'urdf = "{BIPED_DIR / "biped12.urdf"}"', "urdf = 3", "urdf"),
    (f'urdf = "{BIPED_DIR / "biped12.urdf"}"', 'urdf = { package = "no-such-dist", path = "x.urdf" }', "urdf.package"),
    ("com_height = 0.78", 'com_height = "high"', "com_height"),  # wrong type
    ("sole_size = [0.22, 0.12]", "sole_size = [0.22]", "sole_size"),
    ("left_knee = 0.6", "left_knee = true", "standing.left_knee"),
    ("left_knee = 0.6", "left_knee = 3.0", "standing.left_knee"),  # outside URDF limits
    ("left_knee = 0.6", "left_kne = 0.6", "standing.left_kne"),
    ("kp = 3000.0", 'kp = "stiff"', "actuators.kp"),
    ("kp = 3000.0", "kp = 3000.0\n[actuators.kind.elbow]\nkp = 1.0", "actuators.kind.elbow"),
    ("[legs]", "[lgs]", "lgs"),
    ("\n[controller.step]\n", '\n[mujoco]\ncone = "conic"\n\n[controller.step]\n', "mujoco.cone"),
    ("\n[controller.step]\n", "\n[mujoco]\nimpratio = 0.5\n\n[controller.step]\n", "mujoco.impratio"),
    ("\n[controller.step]\n", "\n[mujoco]\nnoslip = 3\n\n[controller.step]\n", "mujoco.noslip"),
])
def test_bad_robot_toml_names_the_key(tmp_path, old, new, key):
    assert old in GOOD
    p = tmp_path / "robot.toml"
    p.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_robot(p)
    msg = str(e.value)
    assert f"[{key}]" in msg and "\n" not in msg and str(p) in msg


def test_good_copy_loads_and_bad_toml_syntax(tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text(GOOD)
    assert load_robot(p).leg_joints[3] == "left_knee"
    p.write_text("name = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_robot(tmp_path)


def test_per_kind_and_per_joint_actuators(tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text(GOOD + "\n[actuators.kind.knee]\nkp = 5000.0\n\n[actuators.joint.right_knee]\nkv = 50.0\n")
    a = load_robot(p).actuators
    assert a["left_knee"].kp == 5000.0 and a["left_knee"].kv == 100.0
    assert a["right_knee"].kp == 5000.0 and a["right_knee"].kv == 50.0
    assert a["left_hip_yaw"].force_limit == 150.0  # URDF effort by default


def test_new_frame_by_parent_and_offset(tmp_path):
    """A frame given as parent link + offset is added as a massless fixed link."""
    p = tmp_path / "robot.toml"
    p.write_text(GOOD.replace('trunk = "trunk"', 'trunk = { parent = "trunk", xyz = [0.0, 0.0, 0.2] }'))
    with pytest.raises(ConfigError, match="already has a link"):
        load_robot(p)
    p.write_text(GOOD.replace('left_foot = "left_foot"', 'left_foot = { parent = "left_foot_link", xyz = [0.02, 0.0, -0.08] }'))
    urdf = (BIPED_DIR / "biped12.urdf").read_text().replace('<link name="left_foot"/>', "").replace(
        '<joint name="left_sole_fixed" type="fixed">\n    <parent link="left_foot_link"/><child link="left_foot"/>\n'
        '    <origin xyz="0.02 0 -0.08" rpy="0 0 0"/>\n  </joint>', "")
    assert "left_sole_fixed" not in urdf
    (tmp_path / "b.urdf").write_text(urdf)
    p.write_text(p.read_text().replace(f'urdf = "{BIPED_DIR / "biped12.urdf"}"', 'urdf = "b.urdf"'))
    spec = load_robot(p)
    assert spec.frames["left_foot"].added
    ref = build_placo(load_robot("biped12"))
    robot = build_placo(spec)
    assert np.allclose(robot.get_T_world_frame("left_foot"), ref.get_T_world_frame("left_foot"))


# ---- MuJoCo <-> Pinocchio conventions --------------------------------------------------------


def test_quaternion_conversion_both_ways():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        assert np.array_equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
        assert np.array_equal(wxyz_to_xyzw(xyzw_to_wxyz(q)), q)
    # identity: MuJoCo [1 0 0 0] == Pinocchio [0 0 0 1]
    assert np.array_equal(wxyz_to_xyzw([1, 0, 0, 0]), [0, 0, 0, 1])
    R = pin.Quaternion(*wxyz_to_xyzw([np.cos(0.3), 0, 0, np.sin(0.3)])[[3, 0, 1, 2]]).toRotationMatrix()
    assert np.allclose(R, pin.utils.rotate("z", 0.6))


def test_joint_map_permuted_order_both_ways():
    model = pin_model(load_robot("biped12"))
    names = [model.names[i] for i in range(2, model.njoints)]
    perm = np.random.default_rng(2).permutation(12)  # a plant that orders its joints differently
    mj_q = {names[k]: 7 + int(i) for i, k in enumerate(perm)}
    mj_v = {n: a - 1 for n, a in mj_q.items()}
    jm = JointMap.build(names, mj_q, mj_v, 19, 18, model)
    q = pin.randomConfiguration(model, -np.ones(19), np.ones(19))
    qpos = jm.pin_q_to_mj_qpos(q)
    assert np.array_equal(qpos[3:7], xyzw_to_wxyz(q[3:7]))
    for n in names:
        assert qpos[mj_q[n]] == q[model.joints[model.getJointId(n)].idx_q]
    assert np.allclose(jm.mj_qpos_to_pin_q(qpos), q)
    v = np.random.default_rng(3).normal(size=18)
    assert np.allclose(jm.mj_qvel_to_pin_v(qpos, jm.pin_v_to_mj_qvel(q, v)), v)
    qvel = jm.pin_v_to_mj_qvel(q, v)
    R = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
    assert np.allclose(qvel[:3], R @ v[:3]) and np.allclose(qvel[3:6], v[3:6])


def test_third_humanoid_needs_only_a_robot_toml(tmp_path):
    """Unitree G1 from example-robot-data, described by a robot.toml alone (sole offset approximate;
    com_height left out: the standing posture's)."""
    legs = {s: [f"{s}_{k}_joint" for k in ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")]
            for s in ("left", "right")}
    upper = ["waist_yaw", "waist_roll", "waist_pitch"] + [f"{s}_{k}" for s in ("left", "right") for k in (
        "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")]
    locked = "\n".join(f"{n}_joint = 0.0" for n in upper)
    (tmp_path / "robot.toml").write_text(f"""
name = "g1"
sole_size = [0.2, 0.08]
[urdf]
package = "example-robot-data"
path = "robots/g1_description/urdf/g1_29dof_rev_1_0.urdf"
[legs]
left = {legs['left']!r}
right = {legs['right']!r}
[frames]
trunk = "torso_link"
left_foot = {{ parent = "left_ankle_roll_link", xyz = [0.03, 0.0, -0.035] }}
right_foot = {{ parent = "right_ankle_roll_link", xyz = [0.03, 0.0, -0.035] }}
[locked]
{locked}
[standing]
left_hip_pitch_joint = -0.3
left_knee_joint = 0.6
left_ankle_pitch_joint = -0.3
right_hip_pitch_joint = -0.3
right_knee_joint = 0.6
right_ankle_pitch_joint = -0.3
""".replace("'", '"'))
    spec = load_robot(tmp_path)
    robot = build_placo(spec)
    assert robot.model.nv == 18 and abs(robot.get_T_world_frame("right_foot")[2, 3]) < 1e-9
    assert spec.com_height == pytest.approx(robot.com_world()[2], abs=1e-6)  # soles at z = 0
    from wbc_dcm.mujoco_model import build_model

    mjr = build_model(spec)
    assert mjr.model.body_mass.sum() == pytest.approx(robot.total_mass(), abs=1e-9)


def test_com_height_is_checked_against_the_model(tmp_path):
    """robot.toml's com_height: left out, the standing posture's CoM (biped12: 0.7796 m); a value
    more than 1 cm off is an error naming both numbers; within 1 cm it is kept."""
    p = tmp_path / "robot.toml"
    p.write_text(GOOD.replace("com_height = 0.78", "", 1))
    spec = load_robot(p)
    assert spec.com_height == pytest.approx(standing_com_height(spec), abs=1e-12)
    assert spec.com_height == pytest.approx(0.7796, abs=1e-4)
    p.write_text(GOOD.replace("com_height = 0.78", "com_height = 0.72", 1))  # 6 cm off
    with pytest.raises(ConfigError) as e:
        load_robot(p)
    msg = str(e.value)
    assert "[com_height]" in msg and "0.72" in msg and "0.7796" in msg and "\n" not in msg
    p.write_text(GOOD.replace("com_height = 0.78", "com_height = 0.771", 1))  # 8.6 mm off
    assert load_robot(p).com_height == 0.771


def test_romeo_is_facts_only():
    """The third humanoid: no [controller] table, com_height from the model, every leg servo's
    force limit the URDF's effort, and it stands in MuJoCo on its servos (the soles carry m g)."""
    import mujoco

    from wbc_dcm.mujoco_model import build_model

    spec = load_robot("romeo")
    assert spec.controller == {} and "romeo" in list_robots()
    assert spec.com_height == pytest.approx(standing_com_height(spec), abs=1e-12)
    assert all(spec.actuators[n].force_limit == spec.limits[n].effort > 0 for n in spec.leg_joints)
    robot = build_placo(spec)
    mjr = build_model(spec)
    m, d = mjr.model, mujoco.MjData(mjr.model)
    assert m.body_mass.sum() == pytest.approx(robot.total_mass(), abs=1e-9)
    d.qpos[:] = mjr.joint_map(robot.model).pin_q_to_mj_qpos(robot.state.q)
    d.ctrl[:] = [spec.standing[n] for n in spec.leg_joints]
    z0 = d.qpos[2]
    for _ in range(2000):
        mujoco.mj_step(m, d)
    fz = mjr.sensor(d, "left_foot_force")[2] + mjr.sensor(d, "right_foot_force")[2]
    assert fz == pytest.approx(-m.body_mass.sum() * 9.81, rel=0.01)
    assert abs(d.qpos[2] - z0) < 0.005 and mjr.non_foot_floor_contacts(d) == []


# ---- a robot's controller settings ------------------------------------------------------------

@pytest.mark.parametrize("table,key", [
    ("[controller]\ncompliance_ff = 3.0\n", "controller.compliance_ff"),  # out of range
    ("[controller]\ncomplience_ff = 0.3\n", "controller.complience_ff"),  # unknown key
    ("[controller.step]\ndead_band = [0.1]\n", "controller.step.dead_band"),  # wrong length
    ("controller = 3\n", "controller"),  # not a table
])
def test_bad_controller_table_names_the_key(tmp_path, table, key):
    p = tmp_path / "robot.toml"
    body = GOOD.split("\n[controller.step]")[0]  # biped12's own [controller.step] table comes last
    p.write_text(table + body if table.startswith("controller =") else body + "\n" + table)
    with pytest.raises(ConfigError) as e:
        load_robot(p)
    msg = str(e.value)
    assert f"[{key}]" in msg and "\n" not in msg and str(p) in msg


def test_shipped_robots_hold_facts_and_measured_limits_only():
    """No gains in a robot.toml (they come from the model); the step limits each carries have their
    measured reason beside them in the file; Romeo, the third humanoid, carries no [controller] table."""
    b = load_robot("biped12")
    assert b.controller == {"step": {"max_width": 0.30}}
    assert (b.cone, b.impratio) == ("pyramidal", 1.0)
    t = load_robot("talos")
    assert t.controller == {"step": {"dead_band": [0.08, 0.06]}}
    assert (t.cone, t.impratio) == ("elliptic", 10.0)
    import tomllib

    assert load_robot("romeo").controller == {}
    assert "controller" not in tomllib.loads(load_robot("romeo").toml_path.read_text())


def test_placo_missing_frame_warnings_are_dropped_and_nothing_else(capfd):
    import os

    from wbc_dcm.robot import _quiet_placo_warnings

    build_placo(load_robot("talos"))
    err = capfd.readouterr().err
    assert "head frames" not in err and "trunk frames" not in err
    with _quiet_placo_warnings():
        os.write(2, b"WARNING: Can't find head frames in the model, camera_look_at won't work\n")
        os.write(2, b"something else went wrong\n")
    assert capfd.readouterr().err == "something else went wrong\n"
    with pytest.raises(ValueError):  # an exception inside still restores stderr
        with _quiet_placo_warnings():
            raise ValueError
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"
