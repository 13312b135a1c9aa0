"""Tests of wbc_dcm.sensors: SensorProcessor.process against a direct computation with Pinocchio's
full kinematics pipeline, CoP from the sole wrenches, and the finiteness checks of Measurement."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wbc_dcm.errors import StateError
from wbc_dcm.robot import wxyz_to_xyzw
from wbc_dcm.sensors import SIDES, Measurement, SensorProcessor, quat_wxyz_to_R


def _random_measurement(rng, proc, t=0.0, light=False):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(0.0, 0.2)
    quat = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis]) * rng.uniform(0.98, 1.02)  # unnormalised
    q = np.array([proc.spec.standing[n] for n in proc.spec.leg_joints]) + rng.normal(0.0, 0.1, 12)
    fmax = 12.0 if light else 400.0  # light: below SensorProcessor.min_force in total
    force = {s: np.array([rng.normal(0, 20), rng.normal(0, 20), -rng.uniform(-20, fmax)]) for s in SIDES}
    torque = {s: rng.normal(0.0, 5.0, 3) for s in SIDES}
    return Measurement(t, q, quat, rng.normal(0, 0.1, 3), np.array([0.0, 0.0, 9.81]) + rng.normal(0, 1.0, 3), force, torque)


def _reference(proc, m, stance, pose):
    """The processing written out with updateFramePlacements/centerOfMass(q) and numpy."""
    model, data = proc.model, proc.data
    q = pin.neutral(model)
    q[3:7] = wxyz_to_xyzw(m.imu_quat)
    q[proc.idx_q] = m.q
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    com = pin.centerOfMass(model, data, q, False).copy()
    oMf = {f: data.oMf[i].homogeneous.copy() for f, i in proc.frame_ids.items()}
    shift = pose[:3, 3] - oMf[stance][:3, 3]
    for T in oMf.values():
        T[:3, 3] += shift
    F, n, zsum, fz = np.zeros(3), np.zeros(3), 0.0, {}
    for s in SIDES:
        R, o = oMf[s][:3, :3], oMf[s][:3, 3]
        f, tau = -R @ m.force[s], -R @ m.torque[s]
        fz[s] = max(float(f[2]), 0.0)
        if fz[s] > 0:
            F += f
            n += np.cross(o, f) + tau
            zsum += fz[s] * o[2]
    valid = F[2] > proc.min_force
    cop = np.array([(zsum / F[2] * F[0] - n[1]) / F[2], (n[0] + zsum / F[2] * F[1]) / F[2]]) if valid else np.full(2, np.nan)
    acc = quat_wxyz_to_R(m.imu_quat) @ m.acc - [0.0, 0.0, 9.81]
    return com + shift, oMf, fz, cop, valid, acc


def test_process_matches_full_pipeline(biped):
    proc = SensorProcessor(biped)
    rng = np.random.default_rng(0)
    n_valid = 0
    for k in range(60):
        m = _random_measurement(rng, proc, 0.005 * k, light=k % 5 == 0)
        stance = SIDES[k % 2] if k % 7 else "trunk"
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0.0, 1.0, 3)
        pr = proc.process(m, stance, pose)
        com, oMf, fz, cop, valid, acc = _reference(proc, m, stance, pose)
        np.testing.assert_allclose(pr.com, com, rtol=0, atol=1e-13)
        for s in SIDES:
            np.testing.assert_allclose(pr.feet[s], oMf[s], rtol=0, atol=1e-13)
            assert pr.fz[s] == pytest.approx(fz[s], rel=1e-12, abs=1e-10)
            assert type(pr.fz[s]) is float
        np.testing.assert_allclose(pr.trunk, oMf["trunk"], rtol=0, atol=1e-13)
        assert pr.cop_valid is bool(valid)
        np.testing.assert_allclose(pr.cop, cop, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pr.acc_world, acc, rtol=0, atol=1e-12)
        n_valid += valid
        # outputs are fresh arrays, not views of each other or of Pinocchio's data
        assert not np.shares_memory(pr.feet["left_foot"], pr.feet["right_foot"])
        assert not np.shares_memory(pr.trunk, proc.data.oMf[proc.frame_ids["trunk"]].homogeneous)
    assert 10 < n_valid < 60


def test_check_names_the_non_finite_sensor(biped):
    proc = SensorProcessor(biped)
    rng = np.random.default_rng(1)
    m = _random_measurement(rng, proc)
    m.check()
    for name in ("q", "imu_quat", "gyro", "acc"):
        for bad in (np.nan, np.inf, -np.inf):
            mm = _random_measurement(rng, proc)
            getattr(mm, name)[1] = bad
            with pytest.raises(StateError, match=f"sensor {name} is not finite"):
                mm.check()
    for s in SIDES:
        for kind in ("force", "torque"):
            mm = _random_measurement(rng, proc)
            getattr(mm, kind)[s][2] = np.nan
            with pytest.raises(StateError, match=f"force-torque sensor {s} is not finite"):
                mm.check()
    # +inf and -inf together (their sum is NaN) and huge finite values (whose sum overflows)
    mm = _random_measurement(rng, proc)
    mm.gyro[:] = [np.inf, -np.inf, 0.0]
    with pytest.raises(StateError, match="sensor gyro"):
        mm.check()
    mm = _random_measurement(rng, proc)
    mm.force["left_foot"][:] = [1e308, 1e308, 1e308]
    mm.check()  # finite: no error
    # plain lists are accepted as before
    Measurement(0.0, [0.0] * 12, [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3,
                {s: [0.0] * 3 for s in SIDES}, {s: [0.0] * 3 for s in SIDES}).check()


def test_non_finite_com_raises(biped):
    proc = SensorProcessor(biped)
    m = _random_measurement(np.random.default_rng(2), proc)
    pose = np.eye(4)
    pose[0, 3] = np.nan
    with pytest.raises(StateError, match="kinematic CoM is not finite"):
        proc.process(m, "left_foot", pose)
