"""Trunk attitude from the IMU's gyro and accelerometer: a Mahony complementary filter on SO(3).

Frames: ``R`` rotates trunk (IMU site) coordinates into the world (z up, x forward, y left); the
gyro ``w`` (rad/s) and the accelerometer's specific force ``f`` (m/s^2, +g along world z at rest)
are in the trunk frame. With the gyro bias estimate ``b`` and the world's up axis seen from the
trunk ``v = R^T e_z``, one update over ``dt`` is (Mahony, Hamel, Pflimlin 2008, "Nonlinear
complementary filters on the special orthogonal group", the explicit filter with bias):

    e  = (f / |f|) x v              gravity's disagreement with the estimate (trunk frame)
    b <- b - k_i e dt               gyro bias, integral action on e
    R <- R exp((w - b + k_p e) dt)  integrate the corrected rate (Pinocchio's exp3 / quaternions)

``e`` is perpendicular to ``v``, so gravity corrects roll and pitch only: the yaw is the gyro's
integral and drifts with the unobserved part of its bias.

Legged robots also know their attitude from their feet: a sole standing on ground whose
orientation the controller believes (its footstep's yaw, and on known terrain the map's tilt),
seen through the leg's encoders, gives a full rotation ``R_kin`` of the trunk. With
``kinematic > 0`` (rad/s) each update adds the rotation error ``e_k = vee(skew(R^T R_kin)) / 2``
with that gain (and into the bias integral), which holds roll, pitch and yaw to the feet while a
foot stands (Mahony et al. 2008's filter with a second, direct measurement); 0 leaves gyro and
accelerometer alone. The caller decides when a foot "stands" (the walking controller: a loaded
sole whose CoP is not at its edge, where it may be tipping). Walking accelerations tilt ``f`` away
from the vertical (about 0.6 m/s^2 of lateral sway, 3.5 degrees); a low ``k_p`` averages them out
over the gait cycle and the correction is skipped when ``|f|`` is far from ``g`` or its direction
far from the estimate's (a jolt, an impact).
The filter starts from the standing feet's view of the trunk when it uses the feet and a sole
stands (:meth:`AttitudeFilter.reset` with ``R_kin``); otherwise level with ``R`` from the first
accelerometer reading (roll and pitch) and the scenario's walking direction (yaw), with the gain
of a running average at first (``start_age``). The bias starts at zero.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from .errors import StateError
from .lipm import GRAVITY

E_Z = np.array([0.0, 0.0, 1.0])


def tilt_from_gravity(acc: np.ndarray, yaw: float) -> np.ndarray:
    """The rotation (3, 3) with yaw ``yaw`` about world z whose trunk z axis points along the
    measured specific force ``acc`` (trunk frame): the attitude of a trunk at rest."""
    up = np.asarray(acc, dtype=float) / np.linalg.norm(acc)
    tilt = pin.Quaternion.FromTwoVectors(up, E_Z).toRotationMatrix()  # trunk -> a level frame
    rpy = pin.rpy.matrixToRpy(tilt)
    return pin.rpy.rpyToMatrix(rpy[0], rpy[1], yaw)


class AttitudeFilter:
    """Mahony filter on gyro + accelerometer (see the module docstring).

    Args:
        dt: update period [s].
        kp: proportional gain on the gravity error [rad/s]; 1 / kp is the time over which the
            accelerometer corrects the gyro's integral.
        ki: integral gain for the gyro bias [rad/s^2].
        acc_gate: the correction is skipped when ``| |f| - g |`` exceeds this [m/s^2].
        max_error: the correction is also skipped when the reading's direction and the estimate's
            disagree by more than this angle [rad] (the start-up jolts read 15-20 degrees off).
        start_age: the start-up gain is 1 / (start_age + time since reset) while that exceeds kp
            (a running average of the level, which a still robot would have), so that the first
            readings, often a jolt, do not set the level alone [s].
    """

    def __init__(self, dt: float, kp: float, ki: float, acc_gate: float, max_error: float = 0.1,
                 start_age: float = 0.1, kinematic: float = 0.0) -> None:
        self.dt, self.kp, self.ki, self.acc_gate = float(dt), float(kp), float(ki), float(acc_gate)
        self.kinematic = float(kinematic)
        self.max_sin_error = float(np.sin(max_error))
        self.start_age = float(start_age)
        self.quat = pin.Quaternion.Identity()
        self.bias = np.zeros(3)
        self.age = self.start_age  # start_age + time since reset [s]
        self.initialised = False

    def reset(self, acc: np.ndarray, yaw: float, R_kin: np.ndarray | None = None) -> None:
        """Level the filter on the accelerometer reading ``acc`` at yaw ``yaw``; zero the bias.

        With ``R_kin`` (the trunk's rotation as a standing foot sees it) and a filter that uses
        the feet (``kinematic > 0``), start there instead, without the start-up average: the legs'
        encoders see the start stance's tilt better than one accelerometer reading does (a
        reading 1 degree off puts the kinematic CoM 1.4 cm off, and its return reads as a CoM
        velocity)."""
        acc = np.asarray(acc, dtype=float)
        if not (np.isfinite(acc).all() and np.linalg.norm(acc) > 0.5 * GRAVITY):
            raise StateError(f"attitude: cannot level on the accelerometer reading {acc.tolist()}")
        if R_kin is not None and self.kinematic > 0.0:
            self.quat = pin.Quaternion(np.asarray(R_kin, dtype=float))
            self.quat.normalize()
            self.age = math.inf
        else:
            self.quat = pin.Quaternion(tilt_from_gravity(acc, yaw))
            self.age = self.start_age
        self.bias = np.zeros(3)
        self.initialised = True

    def update(self, gyro: np.ndarray, acc: np.ndarray, R_kin: np.ndarray | None = None) -> np.ndarray:
        """One filter step; ``R_kin`` (3, 3): the trunk's rotation as a standing foot sees it, or
        None. Returns the new trunk rotation ``R`` (3, 3) (world from trunk)."""
        gyro = np.asarray(gyro, dtype=float)
        acc = np.asarray(acc, dtype=float)
        self.age += self.dt
        R = self.quat.toRotationMatrix()
        e = np.zeros(3)  # the gravity error
        norm = math.sqrt(acc @ acc)
        if abs(norm - GRAVITY) < self.acc_gate:
            e = pin.skew(acc / norm) @ R[2]  # the cross product; R[2] = R^T e_z, the up axis in the trunk frame
            if e @ e > self.max_sin_error**2:
                e = np.zeros(3)
        e_k = np.zeros(3)  # the feet's rotation error
        if R_kin is not None and self.kinematic > 0.0:
            e_k = pin.unSkew(R.T @ np.asarray(R_kin, dtype=float))  # vee of the skew part
        self.bias -= self.ki * (e + e_k) * self.dt
        kp = max(self.kp, 1.0 / self.age)  # at the start: a running average of the readings
        rate = gyro - self.bias + kp * e + self.kinematic * e_k
        self.quat = self.quat * pin.Quaternion(pin.exp3(rate * self.dt))
        self.quat.normalize()
        if not np.isfinite(self.quat.coeffs()).all():
            raise StateError("attitude: orientation became non-finite")
        return self.R

    @property
    def R(self) -> np.ndarray:
        """The trunk orientation (3, 3), world from trunk."""
        return self.quat.toRotationMatrix()
