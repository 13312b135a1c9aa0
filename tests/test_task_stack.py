"""TaskStack: tracking of moving CoM / foot targets on both robots, failures as SolverError; every PlaCo
task kind on Talos with free arms, the checks a user meets, task files, the hands held while walking."""

from pathlib import Path

import numpy as np
import pytest

from wbc_dcm.errors import ConfigError, SolverError
from wbc_dcm.robot import build_placo, load_robot
from wbc_dcm.task_stack import TaskStack


@pytest.fixture(params=["biped12", "talos"])
def robot(request):
    return build_placo(load_robot(request.param))


def test_tracks_moving_com_and_foot(robot):
    stack = TaskStack.from_toml("walking", robot)
    assert set(stack.tasks) == {"left_foot", "right_foot", "com", "trunk_orientation", "posture"}
    com0 = robot.com_world().copy()
    left0 = robot.get_T_world_frame("left_foot").copy()
    worst_moving = 0.0
    for tick in range(300):  # targets move for 1 s (5 ms ticks), then hold
        s = min(1.0, tick / 200)
        com = com0 + s * np.array([0.03, -0.04, -0.02])
        left = left0.copy()
        left[:3, 3] += s * np.array([0.06, 0.01, 0.04])
        stack.set_targets(com=com, left_foot=left)
        q = stack.solve(tick)
        assert np.all(np.isfinite(q)) and q.shape == (robot.model.nq,)
        if 20 < tick < 200:
            worst_moving = max(worst_moving, stack.errors()["com"])
    e = stack.errors()
    assert e["com"] < 1e-3 and e["left_foot"] < 1e-6 and e["right_foot"] < 1e-6
    assert e["left_foot_rot"] < 1e-6 and e["trunk_orientation"] < 1e-3
    assert np.allclose(robot.com_world(), com, atol=1e-3)
    assert worst_moving < 2e-3  # lag while the target moves at 4 cm/s


def test_com_height_and_xy_split(robot):
    stack = TaskStack(robot)
    stack.add_foot("left_foot")
    stack.add_foot("right_foot")
    stack.add_com(axes="xy", name="com")
    stack.add_com(axes="z", name="com_height", weight=100.0)
    stack.add_trunk_orientation()
    stack.add_posture()
    target = robot.com_world() + np.array([0.01, 0.02, -0.03])
    for tick in range(200):
        stack.set_targets(com=target)
        stack.solve(tick)
    e = stack.errors()
    assert e["com"] < 1e-3 and e["com_height"] < 1e-3


def test_infeasible_qp_raises_solver_error(robot):
    stack = TaskStack(robot, velocity_limits=True)
    stack.add_foot("left_foot")
    stack.add_foot("right_foot")
    stack.add_com()
    q_before = robot.state.q.copy()
    far = robot.get_T_world_frame("left_foot").copy()
    far[0, 3] += 0.5  # a hard foot target beyond one tick's joint velocity limits
    stack.set_targets(left_foot=far)
    with pytest.raises(SolverError) as e:
        stack.solve(tick=17)
    msg = str(e.value)
    assert robot.model.name in msg and "tick 17" in msg and "\n" not in msg
    assert np.array_equal(robot.state.q, q_before)  # configuration left as it was


def test_nan_target_never_returns_nan(robot):
    stack = TaskStack(robot)
    stack.add_foot("left_foot")
    stack.add_foot("right_foot")
    stack.add_com()
    stack.set_targets(com=[np.nan, 0.0, 0.7])
    with pytest.raises(SolverError, match="tick 3"):
        stack.solve(3)
    assert np.all(np.isfinite(robot.state.q))


def test_bad_configuration(tmp_path):
    robot = build_placo(load_robot("biped12"))
    stack = TaskStack(robot)
    with pytest.raises(ConfigError, match="priority"):
        stack.add_com(priority="urgent")
    stack.add_com()
    with pytest.raises(ConfigError, match="twice"):
        stack.add_com()
    p = tmp_path / "t.toml"
    p.write_text("[com]\nweight = 'heavy'\n")
    with pytest.raises(ConfigError, match=r"\[com\].weight"):
        TaskStack.from_toml(p, robot)
    p.write_text("[elbow]\nweight = 1.0\n")
    with pytest.raises(ConfigError, match=r"\[elbow\]"):
        TaskStack.from_toml(p, robot)


@pytest.mark.parametrize("name", ["biped12", "talos"])
def test_kinematic_walk_tracks_the_paper_gait(name):
    from wbc_dcm.config import load_scenario
    from wbc_dcm.kinematic_walk import run_ik

    sc = load_scenario("flat", ["gait.n_steps=4", "gait.final_settle=0.5"])
    out = run_ik(sc, load_robot(name), dt=0.005)
    assert out["q"].shape[0] == out["t"].shape[0] and out["joints"].shape[1] == 12
    for k in ("com_error", "left_foot_error", "right_foot_error"):
        assert out[k].max() < 1e-3, k
    assert out["com"][-1, 0] == pytest.approx(3 * sc.gait.step_length, abs=2e-3)  # 4 steps: 3 L forward
    apex = max(out["left_foot"][:, 2].max(), out["right_foot"][:, 2].max())
    assert apex == pytest.approx(sc.gait.swing_height, abs=1e-3)
    assert out["joints"][:, [3, 9]].min() > 0.3  # knees stay bent, away from the singularity


# ---- tasks of every kind -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def talos_arms():
    return load_robot("talos_arms")


@pytest.fixture
def arms_stack(talos_arms):
    """The walking stack on Talos with free arms, standing."""
    return TaskStack.from_toml("walking", build_placo(talos_arms), name="talos_arms")


@pytest.fixture(scope="module")
def shared_arms_stack(talos_arms):
    """One walking stack for the tests that only fail to add (building Talos takes seconds)."""
    return TaskStack.from_toml("walking", build_placo(talos_arms), name="talos_arms")


def _Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _moved(T, dp, R_local):
    """``T`` translated by ``dp`` (in its reference's axes) and turned by ``R_local`` (its own axes)."""
    out = T.copy()
    out[:3, 3] += dp
    out[:3, :3] = T[:3, :3] @ R_local
    return out


def _solve(stack, n=150):
    for k in range(n):
        stack.solve(k)
    return stack.errors()


def _poses(robot, names):
    robot.update_kinematics()
    return {f: robot.get_T_world_frame(f) for f in names}


@pytest.mark.parametrize("kind,params,moved", [
    ("position", dict(frame="left_hand", weight=10.0), lambda T0, Tt: T0[:3, 3] + [0.10, -0.05, 0.05]),
    ("orientation", dict(frame="left_hand", weight=10.0), lambda T0, Tt: _Rz(0.3) @ T0[:3, :3]),
    ("frame", dict(frame="left_hand", weight=10.0, orientation_weight=1.0),
     lambda T0, Tt: _moved(T0, [0.08, -0.05, 0.05], _Rz(0.3))),
    ("relative_position", dict(frame="left_hand", relative_to="trunk", weight=10.0),
     lambda T0, Tt: (np.linalg.inv(Tt) @ T0)[:3, 3] + [0.15, -0.20, 0.15]),
    ("relative_orientation", dict(frame="left_hand", relative_to="trunk", weight=10.0),
     lambda T0, Tt: _Ry(-0.4) @ (Tt[:3, :3].T @ T0[:3, :3])),
    ("relative_frame", dict(frame="left_hand", relative_to="trunk", weight=10.0),
     lambda T0, Tt: _moved(np.linalg.inv(Tt) @ T0, [0.08, -0.05, 0.05], _Rz(0.3))),
    ("axis_align", dict(frame="left_hand", axis=[0.0, 0.0, 1.0], weight=10.0), lambda T0, Tt: np.array([1.0, 0.0, -1.0])),
    ("distance", dict(frame="left_hand", relative_to="right_hand", weight=10.0), lambda T0, Tt: 0.50),
])
def test_every_frame_kind_reaches_its_target(arms_stack, kind, params, moved):
    """Each frame kind, added by name with a target away from the current pose, is reached; the
    error PlaCo's QP sees (errors) and the one computed from the poses alone (pose_error) agree."""
    stack, robot = arms_stack, arms_stack.robot
    T0, Tt = robot.get_T_world_frame("left_hand").copy(), robot.get_T_world_frame("trunk").copy()
    task = stack.add(kind, "hand", **params)
    before = stack.pose_error("hand", _poses(robot, stack.task_frames("hand")))
    assert before["hand"] < 1e-9  # no target given: it holds where it is
    stack.set_target("hand", moved(T0, Tt))
    far = stack.pose_error("hand", _poses(robot, stack.task_frames("hand")))["hand"]
    assert far > 0.04  # (m or rad) the new target is well away
    e = _solve(stack)
    mine = stack.pose_error("hand", _poses(robot, stack.task_frames("hand")))
    for k, v in mine.items():
        assert v == pytest.approx(e[k], abs=1e-9), k
        assert v < 0.02 * far + 1e-4, k  # reached within the posture term's pull
    assert e["left_foot"] < 1e-6 and e["right_foot"] < 1e-6 and e["com"] < 1e-3  # walking tasks unharmed
    assert task.kind == kind and set(stack.task_frames("hand")) == {v for p, v in params.items() if p in ("frame", "relative_to")}


def test_hard_relative_task_is_exact_and_mask_frees_axes(arms_stack):
    stack, robot = arms_stack, arms_stack.robot
    Tt = robot.get_T_world_frame("trunk")
    p0 = (np.linalg.inv(Tt) @ robot.get_T_world_frame("right_hand"))[:3, 3]
    stack.add("relative_position", "right_hand", frame="right_hand", relative_to="trunk", priority="hard")
    stack.add("relative_position", "left_x", frame="left_hand", relative_to="trunk", mask="x", weight=10.0,
              target=[0.30, 0.0, 0.0])
    goal = np.array([0.35, -0.20, -0.20])
    for k in range(100):  # a hard task is met in one QP step: move its target gradually (joint limits)
        stack.set_target("right_hand", p0 + min(1.0, k / 50) * (goal - p0))
        stack.solve(k)
        assert stack.errors()["right_hand"] < 3e-3  # one linearised step behind at 7 mm a tick: measured <= 0.7 mm, 2.2 mm once
    e = stack.errors()
    assert e["right_hand"] < 1e-6
    p = (np.linalg.inv(robot.get_T_world_frame("trunk")) @ robot.get_T_world_frame("right_hand"))[:3, 3]
    assert np.allclose(p, [0.35, -0.20, -0.20], atol=1e-6) and np.linalg.norm(p - p0) > 0.2
    left = (np.linalg.inv(robot.get_T_world_frame("trunk")) @ robot.get_T_world_frame("left_hand"))[:3, 3]
    assert left[0] == pytest.approx(0.30, abs=1e-3)  # x reached
    assert abs(left[1]) > 0.3 and e["left_x"] < 1e-3  # y (0.46 m at the start) left free: only x counts


def test_com_joints_momentum_and_regularization(arms_stack):
    stack, robot = arms_stack, arms_stack.robot
    stack.add("joints", "elbows", target={"arm_left_4_joint": -1.2, "arm_right_4_joint": -1.0}, weight=1.0)
    stack.add("centroidal_momentum", "momentum", weight=1e-3)
    stack.add("regularization", "reg", weight=1e-6, joint_weights={"arm_left_1_joint": 10.0})
    stack.set_targets(com=robot.com_world() + [0.0, 0.02, -0.02])
    e = _solve(stack)
    assert robot.get_joint("arm_left_4_joint") == pytest.approx(-1.2, abs=2e-3)
    assert robot.get_joint("arm_right_4_joint") == pytest.approx(-1.0, abs=2e-3)
    assert e["elbows"] < 3e-3 and e["com"] < 1e-3 and "reg" not in e and e["momentum"] < 1e-3
    stack.set_target("elbows", {"arm_left_4_joint": -0.8})  # updates the joints it names, keeps the rest
    _solve(stack)
    assert robot.get_joint("arm_left_4_joint") == pytest.approx(-0.8, abs=2e-3)
    assert robot.get_joint("arm_right_4_joint") == pytest.approx(-1.0, abs=2e-3)


def test_moving_target_follows_update_targets(arms_stack):
    """A callable target (t -> target) is evaluated by update_targets: a hand traces a circle."""
    stack, robot = arms_stack, arms_stack.robot
    centre, r, f = np.array([0.35, -0.20, -0.15]), 0.08, 0.5  # m, m, Hz

    def circle(t):
        a = 2 * np.pi * f * t
        return centre + r * np.array([0.0, np.cos(a), np.sin(a)])

    stack.add("relative_position", "right_hand", frame="right_hand", relative_to="trunk", target=circle, weight=10.0)
    worst = 0.0
    for k in range(600):  # 3 s, 1.5 turns at 5 ms
        t = k * 0.005
        stack.update_targets(t)
        stack.solve(k)
        p = (np.linalg.inv(robot.get_T_world_frame("trunk")) @ robot.get_T_world_frame("right_hand"))[:3, 3]
        if k > 100:
            worst = max(worst, float(np.linalg.norm(p - circle(t))))
    assert worst < 2e-3  # measured 0.6 mm (0.25 m/s along the circle)


# ---- what a user can get wrong -----------------------------------------------------------------

def test_targets_for_missing_tasks_name_the_tasks_there_are(robot):
    stack = TaskStack(robot)
    stack.add_foot("left_foot")
    stack.add_foot("right_foot")
    with pytest.raises(ConfigError, match=r"no CoM task.*tasks: left_foot, right_foot"):
        stack.set_targets(com=[0.0, 0.0, 0.7])
    with pytest.raises(ConfigError, match=r"no task 'trunk_orientation'.*tasks: left_foot, right_foot"):
        stack.set_targets(trunk_R=np.eye(3))
    with pytest.raises(ConfigError, match=r"no task 'left_hand'.*tasks: left_foot, right_foot"):
        stack.set_target("left_hand", [0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match=r"task 'left_foot': target must be a 4x4 homogeneous transform, got shape \(2, 2\)"):
        stack.set_targets(left_foot=np.eye(2))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(ConfigError, match="not a rotation"):
        stack.set_targets(left_foot=T)
    T[:3, :3] = 1.01 * np.eye(3)
    with pytest.raises(ConfigError, match="not a rotation"):
        stack.set_target("left_foot", T)


@pytest.mark.parametrize("kind,params,match", [
    ("joints", dict(target={"leg_left_4_jiont": 0.5}), r"joint 'leg_left_4_jiont' is not in robot .*did you mean 'leg_left_4_joint'"),
    ("position", dict(frame="left_hnd"), r"frame 'left_hnd' is not in robot .*did you mean 'left_hand'"),
    ("relative_position", dict(frame="left_hand"), r"relative_to must name a frame"),
    ("position", dict(frame="left_hand", target=[0.0, 0.0]), r"target must be a 3-vector, got shape \(2,\)"),
    ("position", dict(frame="left_hand", target=[0.0, np.nan, 0.0]), r"target must be finite"),
    ("orientation", dict(frame="left_hand", target=np.ones((3, 3))), r"not a rotation"),
    ("position", dict(frame="left_hand", weight=0.0), r"weight must be a finite number > 0"),
    ("frame", dict(frame="left_hand", orientation_weight=np.inf), r"orientation_weight must be a finite number > 0"),
    ("position", dict(frame="left_hand", priority="urgent"), r"priority must be one of soft, hard"),
    ("position", dict(frame="left_hand", mask="xw"), r"mask must be .* distinct axes"),
    ("position", dict(frame="left_hand", mask="xx"), r"mask must be"),
    ("frame", dict(frame="left_hand", mask="x"), r"unknown parameter 'mask' for a frame task"),
    ("axis_align", dict(frame="left_hand"), r"needs axis"),
    ("distance", dict(frame="left_hand", relative_to="trunk", target=-0.1), r"distance >= 0"),
    ("joints", dict(), r"needs target"),
    ("regularization", dict(priority="hard"), r"always soft"),
    ("regularization", dict(joint_weights={"arm_left_9_joint": 1.0}), r"joint 'arm_left_9_joint' is not in robot"),
    ("elbow", dict(), r"unknown kind 'elbow' \(kinds: frame, position"),
])
def test_bad_task_names_the_parameter(shared_arms_stack, kind, params, match):
    with pytest.raises(ConfigError, match=match) as e:
        shared_arms_stack.add(kind, "hand", **params)
    assert "\n" not in str(e.value) and "'hand'" in str(e.value)
    assert "hand" not in shared_arms_stack.tasks


def test_tasks_file_is_checked_before_a_robot(tmp_path):
    from wbc_dcm.task_stack import read_tasks

    defs = read_tasks("walking_hands")
    assert [(d.name, d.kind) for d in defs] == [("left_hand", "relative_position"), ("right_hand", "relative_position")]
    assert defs[0].params["relative_to"] == "trunk" and defs[1].params["target"].tolist() == [0.35, -0.20, -0.20]
    p = tmp_path / "t.toml"
    for text, match in [
        ("[tasks.a]\nframe = 'left_hand'\n", r"\[tasks.a\]: kind missing"),
        ("[tasks.a]\nkind = 'position'\nframe = 'left_hand'\ntarget = [1, 2]\n", r"\[tasks.a\]: target must be a 3-vector"),
        ("[tasks.a]\nkind = 'position'\nframe = 'left_hand'\nwieght = 2.0\n", r"\[tasks.a\]: unknown parameter 'wieght'"),
        ("[com]\nweight = 1.0\n", r"\[com\] unknown table"),
        ("", r"no \[tasks.NAME\] table"),
        ("[tasks.a\n", r"t.toml"),
    ]:
        p.write_text(text)
        with pytest.raises(ConfigError, match=match):
            read_tasks(p)
    with pytest.raises(ConfigError, match=r"unknown task file 'walking_hand' \(shipped: .*walking_hands"):
        read_tasks("walking_hand")


def test_load_tasks_names_the_file_and_frame(tmp_path, robot):
    from wbc_dcm.task_stack import load_tasks

    p = tmp_path / "hands.toml"
    p.write_text("[tasks.left_hand]\nkind = 'relative_position'\nframe = 'left_hand'\nrelative_to = 'trunk'\n")
    stack = TaskStack.from_toml("walking", robot)
    with pytest.raises(ConfigError, match=r"hands.toml: task 'left_hand': frame 'left_hand' is not in robot"):
        load_tasks(p, stack)  # biped12 and talos have no hands


def test_from_toml_reads_extra_tasks_too(tmp_path, talos_arms):
    p = tmp_path / "stack.toml"
    walking = (Path(__file__).parents[1] / "tasks" / "walking.toml").read_text()
    extra = (Path(__file__).parents[1] / "tasks" / "walking_hands.toml").read_text()
    p.write_text(walking + "\n" + extra)
    stack = TaskStack.from_toml(p, build_placo(talos_arms))
    assert list(stack.tasks) == ["left_foot", "right_foot", "com", "trunk_orientation", "posture", "left_hand", "right_hand"]


# ---- walking with the hands held ---------------------------------------------------------------

def test_kinematic_walk_holds_both_hands_in_front_of_the_trunk(talos_arms):
    """tasks/walking_hands.toml on talos_arms through the `wbc-dcm ik` path: the hands stay at their
    trunk-frame targets over single support while the feet and CoM track as without them."""
    from wbc_dcm.config import load_scenario
    from wbc_dcm.kinematic_walk import run_ik

    sc = load_scenario("flat", ["gait.n_steps=6", "gait.final_settle=0.5"])
    out = run_ik(sc, talos_arms, dt=0.005, tasks="walking_hands")
    ss = out["single_support"]
    assert ss.sum() > 0.4 * len(ss) and list(out["task_names"]) == ["left_hand", "right_hand"]
    for h in ("left_hand", "right_hand"):
        assert out[f"task_error_{h}"][ss].max() < 1e-3  # measured 0.51 mm (the posture term's pull)
    for k in ("com_error", "left_foot_error", "right_foot_error"):
        assert out[k].max() < 1e-3, k
    # independently, from the configurations: each hand in the trunk frame, by Pinocchio
    import pinocchio as pin

    model = build_placo(talos_arms).model
    data = model.createData()
    fid = {f: model.getFrameId(f) for f in ("trunk", "left_hand", "right_hand")}
    worst = 0.0
    for q in out["q"][ss][::20]:
        pin.framesForwardKinematics(model, data, q)
        for h, y in (("left_hand", 0.20), ("right_hand", -0.20)):
            p = data.oMf[fid["trunk"]].actInv(data.oMf[fid[h]]).translation
            worst = max(worst, float(np.linalg.norm(p - [0.35, y, -0.20])))
    assert worst < 1e-3


def test_plant_frame_poses_give_the_same_errors(talos_arms):
    """pose_error from MuJoCo's bodies (what the plant's truth gives) equals the task stack's own
    error at the same configuration: the plant and the model name the same hand and trunk frames."""
    import mujoco

    from wbc_dcm.mujoco_model import build_model

    robot = build_placo(talos_arms)
    stack = TaskStack.from_toml("walking", robot)
    stack.add("relative_frame", "left_hand", frame="left_hand", relative_to="trunk", target=np.eye(4))
    stack.add("position", "right_hand", frame="right_hand", target=[0.3, -0.3, 0.9])
    q = robot.state.q.copy()
    q[7:] += np.random.default_rng(1).uniform(-0.3, 0.3, size=q.size - 7)
    stack.set_q(q)
    mj = build_model(talos_arms)
    d = mujoco.MjData(mj.model)
    d.qpos[:] = mj.joint_map(robot.model).pin_q_to_mj_qpos(q)
    mujoco.mj_kinematics(mj.model, d)
    e = stack.errors()
    for name in ("left_hand", "right_hand"):
        plant = stack.pose_error(name, {f: mj.frame_pose(d, f) for f in stack.task_frames(name)})
        for k, v in plant.items():
            assert v == pytest.approx(e[k], abs=1e-9) and v > 0.05
    from wbc_dcm.task_stack import PeakPoseErrors

    peak = PeakPoseErrors(stack, ["left_hand", "right_hand"])
    assert peak.frames == ["left_hand", "right_hand", "trunk"]
    peak.add({f: mj.frame_pose(d, f) for f in peak.frames})
    peak.add({f: robot.get_T_world_frame(f) for f in peak.frames})  # the same again: the peak holds
    assert set(peak.worst) == {"left_hand", "left_hand_rot", "right_hand"}
    assert all(peak.worst[k] == pytest.approx(e[k], abs=1e-9) for k in peak.worst)
    with pytest.raises(ConfigError, match="not about frames"):
        PeakPoseErrors(stack, ["com"])


def test_cli_ik_tasks_error_is_one_line():
    from conftest import run_cli

    code, out, err = run_cli("ik", "--scenario", "flat", "--robot", "talos", "--tasks", "walking_hands", "--out", "/dev/null")
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "walking_hands.toml: task 'left_hand': frame 'left_hand' is not in robot 'talos'" in err


def test_converge_gives_a_start_posture_meeting_new_tasks(arms_stack):
    from wbc_dcm.task_stack import load_tasks

    stack, robot = arms_stack, arms_stack.robot
    feet0 = {f: robot.get_T_world_frame(f).copy() for f in ("left_foot", "right_foot")}
    load_tasks("walking_hands", stack)
    assert stack.errors()["left_hand"] > 0.3  # the hands start 0.36 m from their targets
    q = stack.converge()
    e = stack.errors()
    assert e["left_hand"] < 1e-3 and e["right_hand"] < 1e-3 and e["com"] < 1e-4  # measured 0.51 mm, 0.01 mm
    assert all(np.allclose(robot.get_T_world_frame(f), T, atol=1e-6) for f, T in feet0.items())
    assert np.array_equal(q, robot.state.q) and np.abs(stack.solve() - q).max() < 1e-6  # at rest
