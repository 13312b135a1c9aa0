"""Tests of wbc_dcm.sensors: the CoP of known pressure distributions, SensorProcessor.process
against Pinocchio's kinematics computed another way, and the finiteness checks of Measurement."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.errors import StateError
from wbc_dcm.lipm import GRAVITY
from wbc_dcm.sensors import SIDES, Measurement, SensorProcessor, cop_from_wrenches


def _reading(sole: pin.SE3, points, forces):
    """The sole sensor's reading (sole frame, about the sole centre) for ground reactions
    ``forces`` (world, N) applied at the world ``points``: minus the reaction's wrench."""
    f = sum(forces)
    tau = sum(np.cross(p - sole.translation, fi) for p, fi in zip(points, forces))
    R = sole.rotation
    return -R.T @ f, -R.T @ tau


def test_cop_is_the_centre_of_pressure_of_point_loads():
    """Vertical point loads on two level soles at different heights: the CoP is their
    force-weighted mean point, at the force-weighted height; a sole pulled up (fz < 0) is unloaded."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        soles = {s: pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, rng.uniform(-0.5, 0.5)), rng.normal(0, 0.2, 3)) for s in SIDES}
        force, torque, pts, fzs = {}, {}, [], []
        for s in SIDES:
            p = [soles[s].act(np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), 0.0])) for _ in range(3)]
            f = [np.array([0.0, 0.0, rng.uniform(10.0, 200.0)]) for _ in p]
            force[s], torque[s] = _reading(soles[s], p, f)
            pts += p
            fzs += [fi[2] for fi in f]
        cop, fz = cop_from_wrenches(soles, force, torque, min_force=30.0)
        w = np.array(fzs) / sum(fzs)
        np.testing.assert_allclose(cop[:2], w @ np.array(pts)[:, :2], atol=1e-12)
        assert cop[2] == pytest.approx(w @ np.array(pts)[:, 2], abs=1e-12)
        assert sum(fz.values()) == pytest.approx(sum(fzs), rel=1e-12)
    # a sole pulled off the ground carries nothing; below min_force there is no CoP
    soles = {s: pin.SE3(np.eye(3), np.array([0.0, y, 0.0])) for s, y in zip(SIDES, (0.07, -0.07))}
    force = {"left_foot": np.array([0.0, 0.0, -100.0]), "right_foot": np.array([0.0, 0.0, 50.0])}
    torque = {s: np.zeros(3) for s in SIDES}
    cop, fz = cop_from_wrenches(soles, force, torque, min_force=30.0)
    assert fz == {"left_foot": 100.0, "right_foot": 0.0}
    np.testing.assert_allclose(cop, [0.0, 0.07, 0.0], atol=1e-15)
    cop, _ = cop_from_wrenches(soles, force, torque, min_force=150.0)
    assert np.isnan(cop).all()


def test_cop_of_a_tilted_sole_lies_on_its_line_of_action():
    """A force through a point of a tilted sole: the CoP is where its line of action meets the
    plane z = sole height."""
    sole = pin.SE3(pin.rpy.rpyToMatrix(0.1, -0.15, 0.3), np.array([0.2, 0.1, 0.04]))
    p = sole.act(np.array([0.05, 0.02, 0.0]))
    f = np.array([10.0, -20.0, 300.0])
    fs, ts = _reading(sole, [p], [f])
    other = pin.SE3(np.eye(3), np.array([0.0, -0.2, 0.0]))
    cop, _ = cop_from_wrenches({"left_foot": sole, "right_foot": other}, {"left_foot": fs, "right_foot": np.zeros(3)},
                               {"left_foot": ts, "right_foot": np.zeros(3)}, 30.0)
    s = (0.04 - p[2]) / f[2]
    np.testing.assert_allclose(cop, p + s * f, atol=1e-12)


def _measurement(rng, spec, t=0.0):
    q = np.array([spec.standing[n] for n in spec.leg_joints]) + rng.normal(0.0, 0.1, 12)
    force = {s: np.array([rng.normal(0, 20), rng.normal(0, 20), -rng.uniform(-20, 400)]) for s in SIDES}
    torque = {s: rng.normal(0.0, 5.0, 3) for s in SIDES}
    return Measurement(t, q, rng.normal(0, 0.1, 3), np.array([0.0, 0.0, GRAVITY]) + rng.normal(0, 0.3, 3), force, torque)


def test_process_matches_the_kinematics_of_the_estimated_attitude(biped):
    """CoM, soles and trunk from a second Pinocchio pipeline (joint placements, frame by frame,
    centre of mass summed over the bodies) at the attitude filter's orientation, translated so the
    stance frame sits at its known position; the trunk acceleration is R f - g."""
    proc = SensorProcessor(biped, dt=0.005, yaw0=0.3)
    model = proc.model
    data = model.createData()
    rng = np.random.default_rng(0)
    for k in range(30):
        m = _measurement(rng, biped, 0.005 * k)
        stance = ("left_foot", "right_foot", "trunk")[k % 3]
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0.0, 1.0, 3)
        pr = proc.process(m, stance, pose)
        R = proc.attitude.R
        if k == 0:  # the first reading levels the filter at the given yaw
            assert pin.rpy.matrixToRpy(R)[2] == pytest.approx(0.3, abs=1e-12)
            np.testing.assert_allclose(R @ (m.acc / np.linalg.norm(m.acc)), [0.0, 0.0, 1.0], atol=1e-12)
        q = pin.neutral(model)
        q[3:7] = pin.Quaternion(R).coeffs()
        q[proc.idx_q] = m.q
        pin.forwardKinematics(model, data, q)
        com = sum(model.inertias[i].mass * data.oMi[i].act(model.inertias[i].lever) for i in range(1, model.njoints))
        com = com / sum(model.inertias[i].mass for i in range(1, model.njoints))
        oMf = {f: pin.updateFramePlacement(model, data, proc.frame_ids[f]).homogeneous for f in ("trunk", *SIDES)}
        shift = pose[:3, 3] - oMf[stance][:3, 3]
        np.testing.assert_allclose(pr.com, com + shift, atol=1e-12)
        for f in SIDES:
            np.testing.assert_allclose(pr.feet[f][:3, :3], oMf[f][:3, :3], atol=1e-12)
            np.testing.assert_allclose(pr.feet[f][:3, 3], oMf[f][:3, 3] + shift, atol=1e-12)
        np.testing.assert_allclose(pr.trunk[:3, 3], oMf["trunk"][:3, 3] + shift, atol=1e-12)
        np.testing.assert_allclose(pr.acc_world, R @ m.acc - [0.0, 0.0, GRAVITY], atol=1e-12)
        if pr.cop_valid:
            assert pr.cop_z == pytest.approx(np.average([pr.feet[s][2, 3] for s in SIDES if pr.fz[s] > 0],
                                                        weights=[pr.fz[s] for s in SIDES if pr.fz[s] > 0]), abs=1e-12)
        else:
            assert pr.cop_z == pytest.approx(pose[2, 3], abs=1e-12)


def test_check_names_the_non_finite_sensor(biped):
    rng = np.random.default_rng(1)
    _measurement(rng, biped).check()
    for name in ("q", "gyro", "acc"):
        for bad in (np.nan, np.inf, -np.inf):
            mm = _measurement(rng, biped)
            getattr(mm, name)[1] = bad
            with pytest.raises(StateError, match=f"sensor {name} is not finite"):
                mm.check()
    for s in SIDES:
        for kind in ("force", "torque"):
            mm = _measurement(rng, biped)
            getattr(mm, kind)[s][2] = np.nan
            with pytest.raises(StateError, match=f"force-torque sensor {s} is not finite"):
                mm.check()
    mm = _measurement(rng, biped)
    mm.force["left_foot"][:] = [1e308, 1e308, 1e308]
    mm.check()  # huge but finite: no error


def test_non_finite_com_raises(biped):
    proc = SensorProcessor(biped)
    m = _measurement(np.random.default_rng(2), biped)
    pose = np.eye(4)
    pose[0, 3] = np.nan
    with pytest.raises(StateError, match="kinematic CoM is not finite"):
        proc.process(m, "left_foot", pose)
