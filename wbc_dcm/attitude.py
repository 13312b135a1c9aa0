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
accelerometer alone. ``kinematic_tilt`` (rad/s) weighs the roll and pitch part of ``e_k`` (about
the horizontal axes) apart from its yaw part: on ground the controller does not know, a footstep's
tilt is itself measured through this filter when the sole lands, so the feet would hold whatever
roll and pitch error the filter had then (biped12 blind on the random ground, seed 2, with the full
gain: the pitch settled 2.3-3.5 degrees off, the believed footstep heights climbed 3.5 mm a step
and the kinematic CoM ran 4 cm behind the body; with ``kinematic_tilt`` = ``kp`` the error's 2 s
means stayed within 0.6 degrees). The caller decides when a foot "stands" (the walking controller:
a loaded sole whose CoP is not at its edge, where it may be tipping). Walking accelerations tilt ``f`` away
from the vertical (about 0.6 m/s^2 of lateral sway, 3.5 degrees); a low ``k_p`` averages them out
over the gait cycle and the correction is skipped when ``|f|`` is far from ``g`` or its direction
far from the estimate's (a jolt, an impact).
The gyro's vertical bias is calibrated on the standing start. Gravity observes only the bias's
horizontal part; its vertical (yaw) part reaches the filter only through the feet, whose integral
has the time constant ``kinematic / ki`` (33 s), and an uncorrected yaw bias ``b`` turns the
robot's believed heading away from its true one: each landed sole's heading is measured through
the filter's yaw, which leads the feet by about ``b / kinematic`` (biped12 flat seed 0, a 1.3 mrad/s
yaw bias: believed minus true heading -0.5 degrees after 22 steps, against -0.1 without the bias).
While the feet stand still (``still`` in :meth:`AttitudeFilter.update`, with ``R_kin``), the gyro's
integral minus the trunk's rotation as the feet see it, ``y(t) = sum(w dt) - log3(R_kin(0)^T
R_kin(t))``, grows as ``b t`` plus noise (the rotations of a standing start are a few degrees, where
``sum(w dt)`` is the rotation vector to second order), and once the fit spans ``CALIBRATION_MIN``
the bias's part along ``R^T e_z`` is the least-squares slope of ``y`` over ``t``. The horizontal
part stays gravity's: the fit reads it 1.1-1.5 mrad/s off about x on biped12 (flat seeds 0-2; the
soles roll into MuJoCo's soft contact as the weight shifts, which the encoders do not see), and
taking it made the DCM estimate worse on terrain (seeds 2, 3, 6, 10: rmse 22-51 mm against 15-36).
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
# s: the shortest standing start whose bias fit is used (a shorter one keeps the integral's). The
# fit's spread over 20 seeds of the synthetic swaying start of tests/test_ekf.py (1e-3 rad on R_kin,
# gyro noise 5e-3 rad/s, 200 Hz): 1.8 mrad/s after 0.3 s, 0.75 after 0.5 s, 0.4 after 1.4 s (the
# scenarios' start), against the 2 mrad/s spread of the bias itself (noise.gyro_bias).
CALIBRATION_MIN = 0.5


def tilt_from_gravity(acc: np.ndarray, yaw: float) -> np.ndarray:
    """The rotation (3, 3) with yaw ``yaw`` about world z whose trunk z axis points along the
    measured specific force ``acc`` (trunk frame): the attitude of a trunk at rest."""
    up = np.asarray(acc, dtype=float) / np.linalg.norm(acc)
    tilt = pin.Quaternion.FromTwoVectors(up, E_Z).toRotationMatrix()  # trunk -> a level frame
    rpy = pin.rpy.matrixToRpy(tilt)
    return pin.rpy.rpyToMatrix(rpy[0], rpy[1], yaw)


class _SlopeFit:
    """Running least-squares fit of ``y = a + b t`` (``y`` (3,)): its sums, and the rotation and
    gyro integral the standing start's ``y`` is measured from."""

    def __init__(self, R0: np.ndarray) -> None:
        self.R0, self.gyro_integral = R0, np.zeros(3)
        self.n, self.t, self.st, self.stt = 0, 0.0, 0.0, 0.0
        self.sy, self.sty = np.zeros(3), np.zeros(3)

    def add(self, t: float, y: np.ndarray) -> None:
        self.n += 1
        self.t = t
        self.st += t
        self.stt += t * t
        self.sy += y
        self.sty += t * y

    def slope(self) -> np.ndarray:
        """``b`` (3,): ``cov(t, y) / var(t)``."""
        return (self.sty - self.st * self.sy / self.n) / (self.stt - self.st**2 / self.n)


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
        kinematic: gain of the standing sole's rotation error [rad/s] (module docstring); 0: unused.
        kinematic_tilt: its gain about the horizontal axes (roll, pitch) [rad/s]; None: ``kinematic``.
        start_age: the start-up gain is 1 / (start_age + time since reset) while that exceeds kp
            (a running average of the level, which a still robot would have), so that the first
            readings, often a jolt, do not set the level alone [s].
    """

    def __init__(self, dt: float, kp: float, ki: float, acc_gate: float, max_error: float = 0.1,
                 start_age: float = 0.1, kinematic: float = 0.0, kinematic_tilt: float | None = None) -> None:
        self.dt, self.kp, self.ki, self.acc_gate = float(dt), float(kp), float(ki), float(acc_gate)
        self.kinematic = float(kinematic)
        self.kinematic_tilt = self.kinematic if kinematic_tilt is None else float(kinematic_tilt)
        self.max_sin_error = float(np.sin(max_error))
        self.start_age = float(start_age)
        self.quat = pin.Quaternion.Identity()
        self.bias = np.zeros(3)
        self.age = self.start_age  # start_age + time since reset [s]
        self.initialised = False
        self._fit = None  # the standing start's bias fit (see calibrate)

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
        self._fit = None
        self.initialised = True

    def calibrate(self, gyro: np.ndarray, R_kin: np.ndarray) -> None:
        """One sample of the standing start's bias fit (module docstring): ``gyro`` (3,) this
        step's reading, ``R_kin`` (3, 3) the trunk's rotation as the standing feet see it. Once the
        fit spans ``CALIBRATION_MIN``, the bias's vertical part is its slope."""
        if self._fit is None:
            self._fit = _SlopeFit(np.asarray(R_kin, dtype=float).copy())
        f = self._fit
        f.gyro_integral += np.asarray(gyro, dtype=float) * self.dt
        f.add(f.t + self.dt, f.gyro_integral - pin.log3(f.R0.T @ np.asarray(R_kin, dtype=float)))
        if f.t >= CALIBRATION_MIN:
            up = self.quat.toRotationMatrix()[2]  # world z in the trunk frame
            self.bias = self.bias + ((f.slope() - self.bias) @ up) * up

    def update(self, gyro: np.ndarray, acc: np.ndarray, R_kin: np.ndarray | None = None,
               still: bool = False) -> np.ndarray:
        """One filter step; ``R_kin`` (3, 3): the trunk's rotation as a standing foot sees it, or
        None; ``still``: the feet stand still (the standing start: the gyro's bias is fitted, see
        the module docstring). Returns the new trunk rotation ``R`` (3, 3) (world from trunk)."""
        gyro = np.asarray(gyro, dtype=float)
        acc = np.asarray(acc, dtype=float)
        if still and R_kin is not None:
            self.calibrate(gyro, R_kin)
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
            if self.kinematic_tilt != self.kinematic:  # roll and pitch weighed apart from the heading
                heading = (e_k @ R[2]) * R[2]
                e_k = heading + (self.kinematic_tilt / self.kinematic) * (e_k - heading)
        self.bias -= self.ki * (e + e_k) * self.dt
        kp = max(self.kp, 1.0 / self.age)  # at the start: a running average of the readings
        rate = gyro - self.bias + kp * e + self.kinematic * e_k
        self.quat = self.quat * pin.Quaternion(pin.exp3(rate * self.dt))
        self.quat.normalize()
        if not math.isfinite(self.quat.norm()):  # (a normalised quaternion's norm is nan iff a coefficient is not finite)
            raise StateError("attitude: orientation became non-finite")
        return self.R

    @property
    def R(self) -> np.ndarray:
        """The trunk orientation (3, 3), world from trunk."""
        return self.quat.toRotationMatrix()
