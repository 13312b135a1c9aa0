"""TaskStack: tracking of moving CoM / foot targets on both robots, failures as SolverError."""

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
