"""State estimation for DCM control: an EKF on the variable-height LIPM (paper section 4.4,
eqs. 26-31), a raw fallback estimator, and the paper's EKF-based MPC weight tuner (eqs. 29-30).

Frames and units: world frame, z up, x forward, y left; metres, seconds.

DcmEkf
------
State x = [c_x, c_y, c_z, cdot_x, cdot_y, cdot_z, p_x, p_y] (CoM position, CoM velocity, CoP);
inputs u = (p_cmd, a_z, z_s): the CoP commanded at the previous tick, the measured vertical CoM
acceleration and the support height. The pendulum (``EstimatorConfig.pendulum``):

    variable:  omega^2 = (g + a_z) / (c_z - p_z)    p_z the CoP's height (the loaded soles)
    fixed:     omega^2 = g / (c_z - z_ground)       z_ground the anchor sole's height

``variable`` is the exact horizontal dynamics of a point mass whose ground force passes through
the CoP (no angular momentum): c_xy'' (c_z - p_z) = (g + c_z'') (c_xy - p_xy).
Process over dt (eq. 26's prediction):

    a_xy   = omega^2 (c_xy - p)
    c_xy'  = c_xy + cdot_xy dt + a_xy dt^2 / 2,   cdot_xy' = cdot_xy + a_xy dt
    c_z'   = c_z + cdot_z dt + a_z dt^2 / 2,      cdot_z'  = cdot_z + a_z dt
    p'     = p + alpha (p_cmd - p),  alpha = 1 - exp(-dt / tau_cop)   (CoP pulled toward the command)

The LIPM has no vertical dynamics, so the vertical IMU acceleration ``a_z`` drives the height
channel as an input (its noise enters the process noise); the horizontal IMU accelerations are
measurements. Measurements (eq. 27's update), all in the world frame:

    c_kin = c                                   (3)  kinematic CoM, encoders + attitude filter
    p_ft  = p                                   (2)  sole F/T CoP, used only when p_ft_valid
    a_xy  = omega^2 (c_xy - p)                  (2)  IMU trunk acceleration (gravity removed)

``f``, ``h`` and their Jacobians ``process_jacobian`` (A = df/dx) and ``measurement_jacobian``
(H = dh/dx) are analytic (tested against finite differences); ``step`` is the textbook EKF on
them with the Joseph-form covariance update. The DCM (eq. 6) is xi = c_xy + cdot_xy / omega_0
with the pendulum's static frequency omega_0 = sqrt(g / (c_z - z_s)) (the tick-to-tick noise of
the measured a_z kept out of it).

RawEstimator
------------
Fallback with the same ``step`` signature when the EKF is off: CoM = c_kin, velocity = finite
difference of c_kin through a first-order low-pass (time constant tau_vel), CoP = p_ft when valid
else p_cmd.

WeightTuner
-----------
The paper's EKF over the MPC weights theta = [q, s] (eqs. 26-30). With the unconstrained MPC law
(eq. 25) p~(theta) = -(q Hx^T Hx + s I)^{-1} q Hx^T Px xi~_0 its derivatives are (eqs. 29-30)

    dp~/dq = -M^{-1} (Hx^T Px xi~_0 + Hx^T Hx p~),   dp~/ds = -M^{-1} p~,   M = q Hx^T Hx + s I.

Measurement: the realised DCM error one MPC period later and the CoP deviation, both with target
zero; their linearisation in theta is G dp~_0/dtheta and sqrt(lambda) dp~_0/dtheta. Each update is
thus one Gauss-Newton step on |xi~_{k+1}|^2 + lambda |p~_0|^2, filtered by the EKF covariance and
clipped to the bounds. Note: the unconstrained law depends on q/s only, so the Jacobian has rank 1
(q dp/dq + s dp/ds = 0); the bounds keep the unobservable scale in range. Off by default (the
controller decides whether to call it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import EstimatorConfig
from .errors import ConfigError, StateError
from .lipm import GRAVITY

N_STATE = 8
_I2, _I3, _I8 = np.eye(2), np.eye(3), np.eye(N_STATE)
_MIN_HEIGHT = 0.05  # [m] c_z - z_s below this is not a walking state
# The vertical specific force g + a_z the variable pendulum uses is clipped into this band [m/s^2]:
# the trunk IMU reads jolts of the stiff servos far outside it (-0.2 to 17 m/s^2 in the first 50 ms
# of a flat run, measured), which are not the pendulum's and would flip the sign of omega^2.
_SPECIFIC_FORCE_BAND = (0.5 * GRAVITY, 1.5 * GRAVITY)
_ROWS_ALL = slice(None)  # every measurement row (a view, not a copy)
_ROWS_NO_FT = np.array([0, 1, 2, 5, 6])  # c_kin, a_xy: the measurement rows without the F/T CoP
# The model's constant matrices (module docstring), x = [c (3), cdot (3), p (2)]:
_C_ACC = np.hstack([_I2, np.zeros((2, 4)), -_I2])  # c_xy - p = _C_ACC x (the pendulum's lever)
_H0 = np.zeros((7, N_STATE))  # the measurement's linear part: c_kin = c, p_ft = p (a_xy rows 5-6: zero)
_H0[0:3, 0:3], _H0[3:5, 6:8] = _I3, _I2


@dataclass(frozen=True)
class Estimate:
    """One estimator output, world frame.

    com: (3,) CoM position [m]; com_vel: (3,) CoM velocity [m/s]; dcm: (2,) DCM xi (eq. 6) [m];
    cop: (2,) CoP [m]; omega: the pendulum's static frequency the DCM uses [1/s];
    P: (8, 8) EKF covariance of [c, cdot, p], or None for the raw estimator.
    """

    com: np.ndarray
    com_vel: np.ndarray
    dcm: np.ndarray
    cop: np.ndarray
    omega: float
    P: np.ndarray | None


def _finite(name: str, v, n: int) -> np.ndarray:
    """``v`` as a float (n,) array; StateError naming ``name`` if an entry is not finite."""
    a = np.asarray(v, dtype=float).reshape(n)
    if not np.isfinite(a).all():
        raise StateError(f"estimator: non-finite {name} {a.tolist()}")
    return a


def _finite_all(**named) -> list[np.ndarray]:
    """:func:`_finite` of several ``name=(value, n)`` at once: one test of all of them, the
    per-name search only when it fails."""
    arrays = [np.asarray(v, dtype=float).reshape(n) for v, n in named.values()]
    if not np.isfinite(np.concatenate(arrays)).all():
        for name, a in zip(named, arrays):
            _finite(name, a, len(a))
    return arrays


def _finite_height(name: str, z) -> float:
    if not math.isfinite(z):
        raise StateError(f"estimator: non-finite {name} {z}")
    return float(z)


class DcmEkf:
    """EKF on the variable-height LIPM; see the module docstring for the model.

    Args:
        dt: estimator period [s] (1 ms at the sensor rate, or the control period).
        config: noises, time constant, initial spread and pendulum model (EstimatorConfig).
        z_ground: initial support height [m] (``step(z_ground=..., cop_z=...)`` update it).
    """

    def __init__(self, dt: float, config: EstimatorConfig | None = None, z_ground: float = 0.0) -> None:
        cfg = EstimatorConfig() if config is None else config
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"ekf: dt must be finite and > 0, got {dt}")
        if not np.isfinite(z_ground):
            raise ConfigError(f"ekf: z_ground must be finite, got {z_ground}")
        self.dt = float(dt)
        self.variable = cfg.pendulum == "variable"
        self.z_ground = float(z_ground)  # anchor sole height (fixed pendulum)
        self.cop_z = float(z_ground)  # CoP height (variable pendulum)
        self.alpha = float(1.0 - np.exp(-dt / cfg.tau_cop))
        self.P0 = np.diag(np.array([cfg.init_std_com] * 3 + [cfg.init_std_vel] * 3 + [cfg.init_std_cop] * 2) ** 2)
        # process noise: acceleration noise through [dt^2/2, dt] per axis, CoP random walk
        Q = np.zeros((N_STATE, N_STATE))
        for i, sa in enumerate((cfg.sigma_acc_model, cfg.sigma_acc_model, cfg.sigma_acc)):
            g = np.zeros(N_STATE)
            g[i], g[3 + i] = 0.5 * dt * dt, dt
            Q += sa**2 * np.outer(g, g)
        Q[6, 6] = Q[7, 7] = cfg.sigma_cop_walk**2 * dt
        self.Q = Q
        self.R = np.diag(np.array([cfg.sigma_c_kin] * 3 + [cfg.sigma_p_ft] * 2 + [cfg.sigma_acc] * 2) ** 2)
        # f(x) = Phi x + B u(x), u = [a_xy(x) (2), a_z, p_cmd (2)] (module docstring)
        self.Phi = np.eye(N_STATE)
        self.Phi[:3, 3:6] = dt * _I3
        self.Phi[6:8, 6:8] = (1.0 - self.alpha) * _I2
        self.B = np.zeros((N_STATE, 5))
        self.B[0:3, 0:3], self.B[3:6, 0:3] = 0.5 * dt * dt * _I3, dt * _I3  # a_xy and a_z: [dt^2/2, dt]
        self.B[6:8, 3:5] = self.alpha * _I2
        self._R_rows = {True: self.R, False: self.R[np.ix_(_ROWS_NO_FT, _ROWS_NO_FT)]}  # by p_ft_valid
        self.x = np.zeros(N_STATE)
        self.P = self.P0.copy()
        self._initialised = False

    # ------------------------------------------------------------------ model
    def support_height(self) -> float:
        """z_s: the CoP's height (variable pendulum) or the anchor sole's (fixed) [m]."""
        return self.cop_z if self.variable else self.z_ground

    def height(self, c_z: float) -> float:
        """c_z - z_s [m]; StateError below _MIN_HEIGHT."""
        h = c_z - self.support_height()
        if not h > _MIN_HEIGHT:
            raise StateError(f"ekf: CoM height above ground {h:.3f} m is not a walking state")
        return h

    def omega2(self, c_z: float, a_z: float = 0.0) -> float:
        """The pendulum's omega^2 [1/s^2] at CoM height c_z and vertical acceleration a_z."""
        force = min(max(GRAVITY + a_z, _SPECIFIC_FORCE_BAND[0]), _SPECIFIC_FORCE_BAND[1]) if self.variable else GRAVITY
        return float(force / self.height(c_z))

    def f(self, x: np.ndarray, p_cmd: np.ndarray, a_z: float) -> np.ndarray:
        """Process model x_{k+1} = f(x_k, p_cmd, a_z) = Phi x + B [a_xy(x), a_z, p_cmd]."""
        a_xy = self.omega2(x[2], a_z) * (_C_ACC @ x)
        return self.Phi @ x + self.B @ np.concatenate([a_xy, [a_z], p_cmd])

    def acceleration_jacobian(self, x: np.ndarray, a_z: float) -> np.ndarray:
        """d a_xy / dx (2, 8) of a_xy = omega^2(c_z) (c_xy - p): omega^2 on c_xy, -omega^2 on p,
        -omega^2 / (c_z - z_s) (c_xy - p) on c_z."""
        w2 = self.omega2(x[2], a_z)
        J = w2 * _C_ACC
        J[:, 2] = -w2 / self.height(x[2]) * (_C_ACC @ x)
        return J

    def process_jacobian(self, x: np.ndarray, a_z: float = 0.0) -> np.ndarray:
        """A = df/dx (8, 8) at x: Phi + B d u / dx, of which only a_xy depends on x."""
        return self.Phi + self.B[:, :2] @ self.acceleration_jacobian(x, a_z)

    def h(self, x: np.ndarray, a_z: float = 0.0) -> np.ndarray:
        """Full measurement model [c (3), p (2), a_xy (2)] (7,)."""
        return np.concatenate([x[:3], x[6:8], self.omega2(x[2], a_z) * (_C_ACC @ x)])

    def measurement_jacobian(self, x: np.ndarray, a_z: float = 0.0) -> np.ndarray:
        """H = dh/dx (7, 8) at x: the linear part _H0 with the a_xy rows d a_xy / dx."""
        H = _H0.copy()
        H[5:7] = self.acceleration_jacobian(x, a_z)
        return H

    # ------------------------------------------------------------------ filter
    def _set_heights(self, z_ground, cop_z) -> None:
        if z_ground is not None:
            self.z_ground = _finite_height("z_ground", z_ground)
        if cop_z is not None:
            self.cop_z = _finite_height("cop_z", cop_z)
        elif z_ground is not None:
            self.cop_z = self.z_ground

    def reset(self, c0, com_vel0=None, cop0=None, z_ground: float | None = None, cop_z: float | None = None) -> None:
        """Initialise the state: CoM c0 (3,), velocity (3,) (default 0), CoP (2,) (default under the CoM)."""
        self._set_heights(z_ground, cop_z)
        c0 = _finite("c0", c0, 3)
        v0 = np.zeros(3) if com_vel0 is None else _finite("com_vel0", com_vel0, 3)
        p0 = c0[:2].copy() if cop0 is None else _finite("cop0", cop0, 2)
        self.height(c0[2])
        self.x = np.concatenate([c0, v0, p0])
        self.P = self.P0.copy()
        self._initialised = True

    def step(self, c_kin, p_ft, p_ft_valid: bool, a_imu, p_cmd, z_ground: float | None = None,
             cop_z: float | None = None) -> Estimate:
        """One predict + update with this tick's measurements; returns the posterior estimate.

        Args:
            c_kin: (3,) kinematic CoM in world [m].
            p_ft: (2,) CoP from the sole F/T sensors [m] (ignored unless p_ft_valid).
            p_ft_valid: False when the total normal force is too small for a CoP.
            a_imu: (3,) trunk linear acceleration in world minus gravity (~ CoM acceleration) [m/s^2].
            p_cmd: (2,) CoP commanded at the previous tick (process input) [m].
            z_ground: optional new anchor sole height [m] (the fixed pendulum's support).
            cop_z: optional new CoP height [m] (the variable pendulum's; default z_ground).
        Raises StateError on non-finite inputs or state, or a CoM too close to the ground.
        """
        c_kin, a_imu, p_cmd, p_ft = _finite_all(c_kin=(c_kin, 3), a_imu=(a_imu, 3), p_cmd=(p_cmd, 2),
                                                p_ft=(p_ft if p_ft_valid else p_cmd, 2))
        self._set_heights(z_ground, cop_z)
        if not self._initialised:
            self.reset(c_kin, cop0=p_ft)
        a_z = float(a_imu[2])
        # predict (eq. 26)
        A = self.process_jacobian(self.x, a_z)
        x = self.f(self.x, p_cmd, a_z)
        P = A @ self.P @ A.T + self.Q
        # update (eq. 27) with the available measurement rows
        rows = _ROWS_ALL if p_ft_valid else _ROWS_NO_FT
        H = self.measurement_jacobian(x, a_z)[rows]
        R = self._R_rows[bool(p_ft_valid)]
        y = np.concatenate([c_kin, p_ft, a_imu[:2]])[rows] - self.h(x, a_z)[rows]
        PHt = P @ H.T
        S = H @ PHt + R
        K = np.linalg.solve(S, PHt.T).T  # K = P H^T S^-1 (S and P symmetric)
        x = x + K @ y
        I_KH = _I8 - K @ H
        P = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        if not (np.isfinite(x).all() and np.isfinite(P).all()):
            raise StateError("ekf: state or covariance became non-finite")
        self.x, self.P = x, P
        return self.estimate()

    def estimate(self) -> Estimate:
        x = self.x
        omega = math.sqrt(GRAVITY / self.height(x[2]))
        return Estimate(com=x[:3].copy(), com_vel=x[3:6].copy(), dcm=x[:2] + x[3:5] / omega, cop=x[6:8].copy(),
                        omega=omega, P=self.P.copy())


class RawEstimator:
    """EKF-off fallback with DcmEkf's ``step`` signature.

    CoM = c_kin; CoM velocity = (c_kin - c_kin_prev) / dt through a first-order low-pass of time
    constant ``config.raw_tau_vel`` [s]; CoP = p_ft when valid, else p_cmd; omega from
    c_z - z_ground.
    """

    def __init__(self, dt: float, config: EstimatorConfig | None = None, z_ground: float = 0.0) -> None:
        cfg = EstimatorConfig() if config is None else config
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"raw estimator: dt must be finite and > 0, got {dt}")
        self.dt = float(dt)
        self.z_ground = float(z_ground)
        self.beta = float(1.0 - np.exp(-dt / cfg.raw_tau_vel))
        self.c_prev: np.ndarray | None = None
        self.vel = np.zeros(3)

    def reset(self, c0, com_vel0=None, cop0=None, z_ground: float | None = None, cop_z: float | None = None) -> None:
        if z_ground is not None:
            self.z_ground = _finite_height("z_ground", z_ground)
        self.c_prev = _finite("c0", c0, 3)
        self.vel = np.zeros(3) if com_vel0 is None else _finite("com_vel0", com_vel0, 3)

    def step(self, c_kin, p_ft, p_ft_valid: bool, a_imu, p_cmd, z_ground: float | None = None,
             cop_z: float | None = None) -> Estimate:
        c = _finite("c_kin", c_kin, 3)
        p_cmd = _finite("p_cmd", p_cmd, 2)
        cop = _finite("p_ft", p_ft, 2) if p_ft_valid else p_cmd
        if z_ground is not None:
            self.z_ground = _finite_height("z_ground", z_ground)
        if self.c_prev is not None:
            self.vel = self.vel + self.beta * ((c - self.c_prev) / self.dt - self.vel)
        self.c_prev = c
        h = c[2] - self.z_ground
        if not h > _MIN_HEIGHT:
            raise StateError(f"raw estimator: CoM height above ground {h:.3f} m is not a walking state")
        omega = float(np.sqrt(GRAVITY / h))
        return Estimate(com=c.copy(), com_vel=self.vel.copy(), dcm=c[:2] + self.vel[:2] / omega, cop=cop.copy(),
                        omega=omega, P=None)


class WeightTuner:
    """EKF over the MPC weights theta = [q, s] (paper eqs. 26-30); see the module docstring.

    Args:
        omega, dt, horizon: the MPC's (use ``WeightTuner.for_mpc(mpc)``).
        q0, s0: initial weights.
        q_bounds, s_bounds: (min, max) for q and s; estimates are clipped into them.
        sigma_theta: process noise per update, relative to the current weight (random walk).
        sigma_meas: DCM-error measurement noise [m].
        cop_effort: lambda, weight of the CoP-deviation pseudo-measurement.
        p0_rel: initial standard deviation relative to the initial weights.
    """

    def __init__(
        self,
        omega: float,
        dt: float,
        horizon: int,
        q0: float = 1.0,
        s0: float = 0.1,
        q_bounds: tuple[float, float] = (0.1, 100.0),
        s_bounds: tuple[float, float] = (0.01, 10.0),
        sigma_theta: float = 0.02,
        sigma_meas: float = 0.005,
        cop_effort: float = 0.1,
        p0_rel: float = 0.3,
    ) -> None:
        from .mpc import condensed_matrices, dcm_zoh

        for name, (lo, hi) in (("q_bounds", q_bounds), ("s_bounds", s_bounds)):
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
                raise ConfigError(f"weight tuner: {name} must be 0 < min <= max, got {(lo, hi)}")
        self.lo = np.array([q_bounds[0], s_bounds[0]], dtype=float)
        self.hi = np.array([q_bounds[1], s_bounds[1]], dtype=float)
        self.theta = np.clip(np.array([q0, s0], dtype=float), self.lo, self.hi)
        self.P = np.diag((p0_rel * self.theta) ** 2)
        self.sigma_theta = float(sigma_theta)
        self.sigma_meas = float(sigma_meas)
        self.cop_effort = float(cop_effort)
        self.Px, self.Hx = condensed_matrices(omega, dt, horizon)
        self.F, self.G = dcm_zoh(omega, dt)
        self._HtH = self.Hx.T @ self.Hx
        self._HtP = self.Hx.T @ self.Px
        self.horizon = int(horizon)

    @classmethod
    def for_mpc(cls, mpc, **kwargs) -> "WeightTuner":
        return cls(mpc.omega, mpc.dt, mpc.horizon, q0=mpc.q, s0=mpc.s, **kwargs)

    @property
    def weights(self) -> tuple[float, float]:
        return float(self.theta[0]), float(self.theta[1])

    def law(self, xi_err: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """Unconstrained MPC deviation p~ (N, 2) for DCM error xi_err (2,) (eq. 25)."""
        q, s = self.theta if theta is None else theta
        m = q * self._HtH + s * np.eye(self.horizon)
        return -np.linalg.solve(m, q * np.outer(self._HtP, xi_err))

    def jacobian(self, xi_err: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """d p~_0 / d[q, s] (2, 2) from eqs. 29-30 (columns: q, s; rows: x, y)."""
        q, s = self.theta if theta is None else theta
        m = q * self._HtH + s * np.eye(self.horizon)
        rhs = np.outer(self._HtP, xi_err)  # (N, 2)
        p = -np.linalg.solve(m, q * rhs)
        dq = -np.linalg.solve(m, rhs + self._HtH @ p)  # eq. 29
        ds = -np.linalg.solve(m, p)  # eq. 30
        return np.stack([dq[0], ds[0]], axis=1)

    def update(self, xi_err: np.ndarray, xi_err_next: np.ndarray) -> tuple[float, float]:
        """One EKF step from the DCM error at the last MPC solve (xi_err) and the realised one an
        MPC period later (xi_err_next), both (2,) [m]. Returns the new (q, s)."""
        e0 = np.asarray(xi_err, dtype=float).reshape(2)
        e1 = np.asarray(xi_err_next, dtype=float).reshape(2)
        if not (np.isfinite(e0).all() and np.isfinite(e1).all()):
            raise StateError(f"weight tuner: non-finite DCM error {e0.tolist()} -> {e1.tolist()}")
        self.P = self.P + np.diag((self.sigma_theta * self.theta) ** 2)
        J = self.jacobian(e0)
        p0 = self.law(e0)[0]
        sl = np.sqrt(self.cop_effort)
        H = np.vstack([self.G * J, sl * J])  # (4, 2)
        innov = np.concatenate([-e1, -sl * p0])  # targets: zero DCM error, zero CoP deviation
        R = np.eye(4) * self.sigma_meas**2
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        theta = self.theta + K @ innov
        P = (np.eye(2) - K @ H) @ self.P
        P = 0.5 * (P + P.T)
        if not (np.isfinite(theta).all() and np.isfinite(P).all()):
            raise StateError("weight tuner: weights became non-finite")
        self.theta = np.clip(theta, self.lo, self.hi)
        # keep the covariance positive definite and bounded (clipped eigenvalues)
        w, v = np.linalg.eigh(P)
        w = np.clip(w, (1e-4 * self.lo.min()) ** 2, self.hi.max() ** 2)
        self.P = (v * w) @ v.T
        return self.weights
