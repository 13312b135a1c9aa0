"""The CoP realisation: the measured CoP follows the balance part's command (tracking), against
the open-loop CoM-offset mapping; the loop's gains come from the robot model."""

import numpy as np
import pytest

from wbc_dcm.config import load_scenario
from wbc_dcm.cop_realisation import distribute, local_cop, model_gains, pendulum_gains, world_cop
from wbc_dcm.robot import robot_gains
from wbc_dcm.gait import Side
from wbc_dcm.robot import load_robot
from wbc_dcm.sim import CONTACT_FORCE, cop_tracking, simulate


@pytest.fixture(scope="module")
def walks():
    base = {"gait": {"n_steps": 8}}
    return {mode: simulate(load_scenario("flat", {**base, "controller": {"cop_mode": mode}})).log
            for mode in ("tracking", "com_offset")}


def test_the_measured_cop_follows_the_command_in_single_support(walks):
    """Measured on this 8-step walk: tracking 3-4 mm rms in x and 3-5 mm in y, means under 3 mm;
    the open-loop mapping 20-25 mm rms with a 20+ mm forward bias (seeds 0-3 of the full walk)."""
    track = cop_tracking(walks["tracking"])
    rms, mean = np.array(track["cop_error_ss_rms"]), np.array(track["cop_error_ss_mean"])
    assert np.all(rms < [0.006, 0.008]) and np.all(np.abs(mean) < 0.004), track
    # relative to the stance sole (odometry and heading drift left out) it is no worse
    assert np.all(np.array(track["cop_error_ss_rms_sole"]) < rms + 0.001), track
    assert track["cop_error_ds_rms"] < 0.025, track
    open_loop = cop_tracking(walks["com_offset"])
    assert open_loop["cop_error_ss_rms"][0] > 0.015 and open_loop["cop_error_ss_mean"][0] > 0.012, open_loop


def test_the_true_cop_stays_inside_the_stance_sole(walks):
    """1st percentile of the true CoP's distance inside the stance sole in single support: measured
    40-45 mm with the loop (the MPC's polygons are the soles shrunk by 15 mm)."""
    log = walks["tracking"]
    L, W = log["sole_size"]
    c = log["fz"] > CONTACT_FORCE
    inside = []
    for k in np.nonzero(c.sum(1) == 1)[0]:
        i = 0 if c[k, 0] else 1
        yaw = log["feet_yaw"][k, i]
        R = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        local = R @ (log["cop"][k] - log["feet_pos"][k, i, :2])
        inside.append(min(L / 2 - abs(local[0]), W / 2 - abs(local[1])))
    assert np.percentile(inside, 1) > 0.025
    # the summary's figure leaves out 40 ms around contact changes, a few per cent of the ticks: the same
    # figure within a millimetre (measured 40.61 and 40.62 mm; not larger by construction, since a percentile of
    # fewer samples can fall either way)
    assert cop_tracking(log)["cop_inside_sole_p1"] == pytest.approx(np.percentile(inside, 1), abs=1e-3)


def test_gains_from_the_model():
    """kappa k_ff = 1 and kappa = kp / (m g h) - 1 for the pendulum on its ankle servo; the auto
    settings of biped12 come out of its model (not of its robot.toml, which holds no gain)."""
    kappa, k_ff = pendulum_gains(74.8, 0.78, 3000.0)
    assert kappa * k_ff == pytest.approx(1.0) and kappa == pytest.approx(3000.0 / (74.8 * 9.81 * 0.78) - 1.0)
    with pytest.raises(ValueError, match="cannot hold"):
        pendulum_gains(74.8, 0.78, 400.0)
    g = robot_gains(load_robot("biped12"))
    assert g["compliance_ff"] == pytest.approx(1 / g["cop_gain"]) and g["bandwidth"] == pytest.approx(8 * g["omega"])
    assert g["limit"] == pytest.approx(0.75 * 0.11 * 74.8 * 9.81 / 3000.0, rel=0.01)
    sc = load_scenario("flat", ["controller.cop_gain=5.0", "controller.cop_loop.bandwidth=12"])
    fixed = model_gains(sc.controller, 74.8, 0.78, 3000.0, 0.22)
    assert fixed["cop_gain"] == 5.0 and fixed["bandwidth"] == 12.0


def sole_cop(pose, force, torque):
    """The controller's path from a sole's force-torque reading to its world CoP and load."""
    local, fz = local_cop(force, torque)
    return world_cop(pose, local), fz


def test_a_sole_cop_from_its_wrench_and_the_split_of_a_command():
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.07, 0.02]
    # 700 N pressing at 3 cm ahead and 1 cm inside the sole centre: the reading is minus the reaction
    p, fz = sole_cop(pose, np.array([0.0, 0.0, -700.0]), -np.cross([0.03, 0.01, 0.0], [0.0, 0.0, 700.0]))
    assert fz == pytest.approx(700.0) and np.allclose(p, [0.33, -0.06])
    # a turned and tilted sole: the 3-D formula o + n x tau / f_n with the world reaction
    import pinocchio as pin
    pose[:3, :3] = pin.rpy.rpyToMatrix(0.1, -0.15, 0.7)
    force, torque = np.array([5.0, -3.0, -650.0]), np.array([4.0, -9.0, 0.5])
    R, n = pose[:3, :3], pose[:3, 2]
    f_world, tau_world = -R @ force, -R @ torque
    expected = (pose[:3, 3] + np.cross(n, tau_world) / (n @ f_world))[:2]
    p, fz = sole_cop(pose, force, torque)
    assert fz == pytest.approx(650.0) and np.allclose(p, expected, atol=1e-12)
    shares, targets = distribute(np.array([0.05, 0.035]), {Side.LEFT: np.array([0.0, 0.07]),
                                                           Side.RIGHT: np.array([0.1, -0.07])})
    weighted = shares[Side.LEFT] * targets[Side.LEFT] + shares[Side.RIGHT] * targets[Side.RIGHT]
    assert np.allclose(weighted, [0.05, 0.035]) and 0.5 < shares[Side.LEFT] < 1.0
