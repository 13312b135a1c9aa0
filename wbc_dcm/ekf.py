"""State estimation for DCM control: an EKF on the variable-height LIPM (paper section 4.4,
eqs. 26-31), a raw fallback estimator, and the paper's EKF-based MPC weight tuner (eqs. 29-30).

Frames and units: world frame, z up, x forward, y left; metres, seconds. ``z_ground`` is the height
of the support surface under the stance foot [m]; ``omega^2 = g / (c_z - z_ground)`` [1/s^2].

DcmEkf
------
State x = [c_x, c_y, c_z, cdot_x, cdot_y, cdot_z, p_x, p_y] (CoM position, CoM velocity, CoP).
Process over dt (eq. 26's prediction, with the LIPM of eqs. 4-5 and a nonlinear omega):

    a_xy   = omega^2(c_z) (c_xy - p),  omega^2(c_z) = g / (c_z - z_ground)
    c_xy'  = c_xy + cdot_xy dt + a_xy dt^2 / 2,   cdot_xy' = cdot_xy + a_xy dt
    c_z'   = c_z + cdot_z dt + a_z dt^2 / 2,      cdot_z'  = cdot_z + a_z dt
    p'     = p + alpha (p_cmd - p),  alpha = 1 - exp(-dt / tau_cop)   (CoP pulled toward the command)

The LIPM has no vertical dynamics, so the vertical IMU acceleration ``a_imu[2]`` drives the height
channel as an input (its noise enters the process noise); the horizontal IMU accelerations are
measurements. Measurements (eq. 27's update), all in the world frame:

    c_kin = c                                   (3)  kinematic CoM, encoders + IMU orientation
    p_ft  = p                                   (2)  sole F/T CoP, used only when p_ft_valid
    a_xy  = g (c_xy - p) / (c_z - z_ground)     (2)  IMU trunk acceleration (minus gravity)

Jacobians A_k = df/dx, H_k = dh/dx are analytic (tested against finite differences); the covariance
update is P - K S K^T, which equals the Joseph form (I - K H) P (I - K H)^T + K R K^T at the optimal
gain K (``step`` computes it with a few block-matrix products, see ``_UpdateBuffers``). The DCM
(eq. 6) is xi = c_xy + cdot_xy / omega.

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

try:  # the gufunc behind np.linalg.solve, without its ~10 us of Python wrapping (S is SPD here)
    from numpy.linalg._umath_linalg import solve as _gu_solve
except ImportError:  # pragma: no cover - other numpy layouts
    def _gu_solve(a, b, out):
        out[...] = np.linalg.solve(a, b)
        return out

from .errors import ConfigError, StateError

N_STATE = 8
_MIN_HEIGHT = 0.05  # [m] c_z - z_ground below this is not a walking state


@dataclass(frozen=True)
class Estimate:
    """One estimator output, world frame.

    com: (3,) CoM position [m]; com_vel: (3,) CoM velocity [m/s]; dcm: (2,) DCM xi (eq. 6) [m];
    cop: (2,) CoP [m]; omega: LIPM frequency at the estimated height [1/s];
    P: (8, 8) EKF covariance of [c, cdot, p], or None for the raw estimator.
    """

    com: np.ndarray
    com_vel: np.ndarray
    dcm: np.ndarray
    cop: np.ndarray
    omega: float
    P: np.ndarray | None


_new_object = object.__new__


def _estimate(com, com_vel, dcm, cop, omega, P) -> Estimate:
    """``Estimate(com, com_vel, dcm, cop, omega, P)`` without the frozen dataclass ``__init__``
    (one ``object.__setattr__`` call per field, ~1 us): fills the instance dict directly."""
    e = _new_object(Estimate)
    d = e.__dict__
    d["com"], d["com_vel"], d["dcm"], d["cop"], d["omega"], d["P"] = com, com_vel, dcm, cop, omega, P
    return e


def _finite_list(name: str, v, n: int) -> list:
    """``_check_finite(name, v, n).tolist()``, faster for the usual (n,) float arrays."""
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        a = a.reshape(n)
    lst = a.tolist()
    if not all(map(math.isfinite, lst)):
        raise StateError(f"estimator: non-finite {name} {lst}")
    return lst


def _check_finite(name: str, v: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        a = a.reshape(n)
    if not np.isfinite(a).all():
        raise StateError(f"estimator: non-finite {name} {a.tolist()}")
    return a


class _UpdateBuffers:
    """The preallocated block matrices of ``DcmEkf.step`` for m measurement rows.

    At this size a numpy call costs ~1-2 us of overhead, far more than its arithmetic, so the
    predict + update is arranged as six products of block matrices and one solve (n = 8 states,
    m measurements; g = -2 (z - h(x_pred)), the scaled innovation):

        Bp      = [P A^T ; Q]                            (P A^T written into the top rows)
        F       = [A | I] Bp [I | H^T] = [Pp | Pp H^T]   Pp = A P A^T + Q, the prediction
        S'      = [0 | -2H | I] [g ; F_H ; -2R] = -2 S   S = H Pp H^T + R   (F_H = Pp H^T)
        X       = S'^-1 F_H^T = -K^T / 2                 K = Pp H^T S^-1, the gain
        [dx; Y] = [0, g ; Pp, F_H] [I / 2 ; X]           dx = K (z - h) = g X, Y = (Pp - K S K^T) / 2
        P+      = [Y ; 0 ; I]^T [I ; dx ; Y] = Y + Y^T   (one product, exactly symmetric)

    P+ = Pp - K S K^T is the Joseph form (I - K H) Pp (I - K H)^T + K R K^T at the optimal gain
    (they agree to rounding, ~1e-14 relative), with fewer products; the -2 and 1/2 scalings are
    exact in floating point. The state-dependent entries (12 of A, 6 of H in two places, g) are
    written with one fancy-index assignment into ``base``, which holds those matrices.
    """

    def __init__(self, A: np.ndarray, Q: np.ndarray, H: np.ndarray, r: np.ndarray) -> None:
        n, m = N_STATE, len(r)
        shapes = {"Ax": (n, 2 * n), "Jx": (n, n + m), "H2x": (m, 1 + n + m), "Fx": (1 + n + m, n + m)}
        offset, o = {}, 0
        for key, shape in shapes.items():
            offset[key] = o
            o += shape[0] * shape[1]
        base = np.zeros(o)
        Ax, Jx, H2x, Fx = (base[offset[k]:offset[k] + s[0] * s[1]].reshape(s) for k, s in shapes.items())
        Ax[:, :n], Ax[:, n:] = A, np.eye(n)  # [A | I]
        Jx[:, :n], Jx[:, n:] = np.eye(n), H.T  # [I | H^T]
        H2x[:, 1:n + 1], H2x[:, n + 1:] = -2.0 * H, np.eye(m)  # [0 | -2H | I]
        Fx[n + 1:, n:] = -2.0 * np.diag(r)  # rows [g ; F (written by a product) ; -2R] (columns n: )
        Bp = np.zeros((2 * n, n))
        Bp[n:] = Q  # [P A^T (written by a product) ; Q]
        C = np.zeros((n + m, n))
        C[:n] = 0.5 * np.eye(n)  # [I / 2 ; X (written by the solve)]
        Z = np.zeros((3 * n + 2, n))
        Z[:n] = Z[2 * n + 2:] = np.eye(n)  # rows [I ; dx ; Y (both written by a product) ; 0 ; I]

        def flat(key, i, j):
            return offset[key] + i * shapes[key][1] + j

        # flat indices of the state-dependent entries, in the order step() lists their values
        a_rows, a_cols = (0, 1, 0, 1, 0, 1, 3, 4, 3, 4, 3, 4), (0, 1, 2, 2, 6, 7, 0, 1, 2, 2, 6, 7)
        h_rows, h_cols = (m - 2, m - 1, m - 2, m - 1, m - 2, m - 1), (0, 1, 6, 7, 2, 2)  # the a_xy rows
        idx = [flat("Ax", i, j) for i, j in zip(a_rows, a_cols)]
        idx += [flat("Jx", j, n + i) for i, j in zip(h_rows, h_cols)]
        idx += [flat("H2x", i, 1 + j) for i, j in zip(h_rows, h_cols)]
        idx += [flat("Fx", 0, n + i) for i in range(m)]
        # what step() unpacks, in this order (views into the buffers above)
        self.views = (base, np.array(idx),
                      Ax[:, :n].T, Bp[:n],  # A^T, and where P A^T goes
                      Ax, Bp, Jx, Fx[1:n + 1],  # [A | I], Bp, [I | H^T], and where F goes
                      H2x, Fx[:, n:], Fx[1:n + 1, n:].T, C[n:],  # S' = H2x [g ; F_H ; -2R]; F_H^T; where X goes
                      Fx[:n + 1], C, Z[n:2 * n + 1],  # [0, g ; F], [I / 2 ; X], and where [dx ; Y] goes
                      Z[n + 1:].T, Z[:2 * n + 1], Z[n])  # [Y ; 0 ; I]^T, [I ; dx ; Y], dx


class DcmEkf:
    """EKF on the variable-height LIPM; see the module docstring for the model.

    Args:
        dt: estimator period [s] (1 ms at the sensor rate, or the control period).
        g: gravity [m/s^2].
        z_ground: initial support height [m] (``step(z_ground=...)`` updates it).
        sigma_c_kin: kinematic CoM noise [m] (1e-3 rad encoders over ~0.8 m legs: 2-3 mm).
        sigma_p_ft: F/T CoP noise [m].
        sigma_acc: IMU acceleration noise [m/s^2].
        sigma_acc_model: horizontal acceleration model error (unmodelled forces, arms, angular
            momentum) [m/s^2], process noise.
        sigma_cop_walk: CoP process noise [m/sqrt(s)] (how fast the realised CoP may leave p_cmd).
        tau_cop: time constant of the realised CoP following the command [s].
        p0_c, p0_v, p0_p: initial standard deviations of CoM position [m], velocity [m/s], CoP [m].
    """

    def __init__(
        self,
        dt: float,
        g: float = 9.81,
        z_ground: float = 0.0,
        sigma_c_kin: float = 2.5e-3,
        sigma_p_ft: float = 8e-3,
        sigma_acc: float = 0.1,
        sigma_acc_model: float = 0.5,
        sigma_cop_walk: float = 0.2,
        tau_cop: float = 0.02,
        p0_c: float = 0.02,
        p0_v: float = 0.2,
        p0_p: float = 0.03,
    ) -> None:
        for name, v in (("dt", dt), ("g", g), ("sigma_c_kin", sigma_c_kin), ("sigma_p_ft", sigma_p_ft),
                        ("sigma_acc", sigma_acc), ("sigma_acc_model", sigma_acc_model),
                        ("sigma_cop_walk", sigma_cop_walk), ("tau_cop", tau_cop),
                        ("p0_c", p0_c), ("p0_v", p0_v), ("p0_p", p0_p)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"ekf: {name} must be finite and > 0, got {v}")
        if not np.isfinite(z_ground):
            raise ConfigError(f"ekf: z_ground must be finite, got {z_ground}")
        self.dt = float(dt)
        self.g = float(g)
        self.z_ground = float(z_ground)
        self.alpha = float(1.0 - np.exp(-dt / tau_cop))
        self._p0 = np.array([p0_c] * 3 + [p0_v] * 3 + [p0_p] * 2) ** 2
        # Process noise: acceleration noise through [dt^2/2, dt] per axis, CoP random walk.
        dt2 = 0.5 * dt * dt
        q = np.zeros((N_STATE, N_STATE))
        for i, sa in enumerate((sigma_acc_model, sigma_acc_model, sigma_acc)):
            gvec = np.zeros(N_STATE)
            gvec[i], gvec[3 + i] = dt2, dt
            q += sa**2 * np.outer(gvec, gvec)
        q[6, 6] = q[7, 7] = sigma_cop_walk**2 * dt
        self.Q = q
        self._r_c = sigma_c_kin**2
        self._r_p = sigma_p_ft**2
        self._r_a = sigma_acc**2
        self.x = np.zeros(N_STATE)
        self.P = np.diag(self._p0)
        self._initialised = False
        self._ones64 = np.ones(N_STATE * N_STATE)
        self._make_buffers()

    def _make_buffers(self) -> None:
        """step()'s preallocated block matrices, one set per measurement count (7 rows, or the 5
        without p_ft); see _UpdateBuffers. Scratch space only (nothing carries over between
        ticks), so copies and pickles leave them out and rebuild them (they hold views)."""
        A = np.eye(N_STATE)  # process_jacobian's constant part
        A[0, 3] = A[1, 4] = A[2, 5] = self.dt
        A[6, 6] = A[7, 7] = 1.0 - self.alpha
        H7 = np.zeros((7, N_STATE))  # measurement_jacobian's constant part
        H7[[0, 1, 2, 3, 4], [0, 1, 2, 6, 7]] = 1.0
        r7 = np.array([self._r_c] * 3 + [self._r_p] * 2 + [self._r_a] * 2)
        rows5 = [0, 1, 2, 5, 6]
        self._buf7 = _UpdateBuffers(A, self.Q, H7, r7).views
        self._buf5 = _UpdateBuffers(A, self.Q, H7[rows5], r7[rows5]).views

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_buf7"], state["_buf5"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_buffers()

    # ------------------------------------------------------------------ model
    def omega2(self, c_z: float, z_ground: float | None = None) -> float:
        h = c_z - (self.z_ground if z_ground is None else z_ground)
        if not h > _MIN_HEIGHT:
            raise StateError(f"ekf: CoM height above ground {h:.3f} m is not a walking state")
        return self.g / h

    def f(self, x: np.ndarray, p_cmd: np.ndarray, a_z: float) -> np.ndarray:
        """Process model x_{k+1} = f(x_k, p_cmd, a_z)."""
        dt = self.dt
        w2 = self.omega2(x[2])
        a = np.empty(3)
        a[:2] = w2 * (x[:2] - x[6:8])
        a[2] = a_z
        out = np.empty(N_STATE)
        out[:3] = x[:3] + x[3:6] * dt + 0.5 * a * dt * dt
        out[3:6] = x[3:6] + a * dt
        out[6:8] = x[6:8] + self.alpha * (p_cmd - x[6:8])
        return out

    def process_jacobian(self, x: np.ndarray) -> np.ndarray:
        """A = df/dx (8, 8) at x."""
        dt = self.dt
        w2 = self.omega2(x[2])
        h = x[2] - self.z_ground
        d = x[:2] - x[6:8]
        # da_xy/dx: w2 on c_xy, -w2 on p, -w2/h (c_xy - p) on c_z
        da = np.zeros((2, N_STATE))
        da[0, 0] = da[1, 1] = w2
        da[0, 6] = da[1, 7] = -w2
        da[:, 2] = -w2 / h * d
        A = np.eye(N_STATE)
        A[:3, 3:6] += dt * np.eye(3)
        A[:2] += 0.5 * dt * dt * da
        A[3:5] += dt * da
        A[6, 6] = A[7, 7] = 1.0 - self.alpha
        return A

    def h(self, x: np.ndarray) -> np.ndarray:
        """Full measurement model [c (3), p (2), a_xy (2)] (7,)."""
        w2 = self.omega2(x[2])
        return np.concatenate([x[:3], x[6:8], w2 * (x[:2] - x[6:8])])

    def measurement_jacobian(self, x: np.ndarray) -> np.ndarray:
        """H = dh/dx (7, 8) at x."""
        w2 = self.omega2(x[2])
        hgt = x[2] - self.z_ground
        H = np.zeros((7, N_STATE))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        H[3, 6] = H[4, 7] = 1.0
        H[5, 0] = H[6, 1] = w2
        H[5, 6] = H[6, 7] = -w2
        H[5:7, 2] = -w2 / hgt * (x[:2] - x[6:8])
        return H

    # ------------------------------------------------------------------ filter
    def reset(self, c0, com_vel0=None, cop0=None, z_ground: float | None = None) -> None:
        """Initialise the state: CoM c0 (3,), velocity (3,) (default 0), CoP (2,) (default under the CoM)."""
        if z_ground is not None:
            self.z_ground = float(z_ground)
        c0 = _check_finite("c0", c0, 3)
        v0 = np.zeros(3) if com_vel0 is None else _check_finite("com_vel0", com_vel0, 3)
        p0 = c0[:2].copy() if cop0 is None else _check_finite("cop0", cop0, 2)
        self.omega2(c0[2])
        self.x = np.concatenate([c0, v0, p0])
        self.P = np.diag(self._p0)
        self._initialised = True

    def step(self, c_kin, p_ft, p_ft_valid: bool, a_imu, p_cmd, z_ground: float | None = None) -> Estimate:
        """One predict + update with this tick's measurements; returns the posterior estimate.

        Args:
            c_kin: (3,) kinematic CoM in world [m].
            p_ft: (2,) CoP from the sole F/T sensors [m] (ignored unless p_ft_valid).
            p_ft_valid: False when the total normal force is too small for a CoP.
            a_imu: (3,) trunk linear acceleration in world minus gravity (~ CoM acceleration) [m/s^2].
            p_cmd: (2,) CoP commanded at the previous tick (process input) [m].
            z_ground: optional new support height [m].
        Raises StateError on non-finite inputs or state, or a CoM too close to the ground.
        """
        # f / process_jacobian / h / measurement_jacobian and the matrix update inlined: the small
        # vectors in Python floats, the matrices as the block products of _UpdateBuffers.
        try:  # usual case: (n,) float arrays, all finite (one sum); otherwise the per-input checks
            k0, k1, k2 = c_kin.tolist()
            a0, a1, a2 = a_imu.tolist()
            q0, q1 = p_cmd.tolist()
            f0, f1 = p_ft.tolist() if p_ft_valid else (q0, q1)
            fast = math.isfinite(k0 + k1 + k2 + a0 + a1 + a2 + q0 + q1 + f0 + f1)
        except (AttributeError, TypeError, ValueError):
            fast = False
        if not fast:
            k0, k1, k2 = _finite_list("c_kin", c_kin, 3)
            a0, a1, a2 = _finite_list("a_imu", a_imu, 3)
            q0, q1 = _finite_list("p_cmd", p_cmd, 2)
            if p_ft_valid:
                f0, f1 = _finite_list("p_ft", p_ft, 2)
        if z_ground is not None:
            if not (math.isfinite(z_ground) if type(z_ground) is float else np.isfinite(z_ground)):
                raise StateError(f"ekf: non-finite z_ground {z_ground}")
            self.z_ground = float(z_ground)
        if not self._initialised:
            self.reset(c_kin, cop0=p_ft if p_ft_valid else p_cmd)
        dt, zg, g = self.dt, self.z_ground, self.g
        cx, cy, cz, vx, vy, vz, px, py = self.x.tolist()
        # predict (eq. 26): A at the prior, f(x)
        w2 = self.omega2(cz)  # (raises below _MIN_HEIGHT)
        h = cz - zg
        dx, dy = cx - px, cy - py
        k = -w2 / h
        dzx, dzy = k * dx, k * dy
        c2 = 0.5 * dt * dt
        nw2 = -w2
        vals = [1.0 + c2 * w2, 1.0 + c2 * w2, c2 * dzx, c2 * dzy, c2 * nw2, c2 * nw2,  # A (_UpdateBuffers)
                dt * w2, dt * w2, dt * dzx, dt * dzy, dt * nw2, dt * nw2]
        ax, ay, az = w2 * dx, w2 * dy, a2
        alpha = self.alpha
        cx, cy, cz, vx, vy, vz, px, py = (
            cx + vx * dt + 0.5 * ax * dt * dt, cy + vy * dt + 0.5 * ay * dt * dt, cz + vz * dt + 0.5 * az * dt * dt,
            vx + ax * dt, vy + ay * dt, vz + az * dt, px + alpha * (q0 - px), py + alpha * (q1 - py))
        # update (eq. 27): H and h at the prediction
        w2 = self.omega2(cz)  # (raises below _MIN_HEIGHT)
        h = cz - zg
        dx, dy = cx - px, cy - py
        k = -w2 / h
        kx, ky = k * dx, k * dy
        w2m = -2.0 * w2
        vals += [w2, w2, -w2, -w2, kx, ky, w2m, w2m, -w2m, -w2m, -2.0 * kx, -2.0 * ky,  # H, -2H
                 -2.0 * (k0 - cx), -2.0 * (k1 - cy), -2.0 * (k2 - cz)]  # g = -2 (z - h(x)): c_kin
        if p_ft_valid:
            vals += [-2.0 * (f0 - px), -2.0 * (f1 - py)]  # p_ft
            bufs = self._buf7
        else:
            bufs = self._buf5
        vals += [-2.0 * (a0 - w2 * dx), -2.0 * (a1 - w2 * dy)]  # a_xy
        base, idx, AT, Bp_top, Ax, Bp, Jx, F, H2x, Fs, FHt, X, Fy, C, Y, Zt, Zb, dxr = bufs
        base[idx] = vals
        self.P.dot(AT, out=Bp_top)  # (ndarray.dot(out=): less dispatch than np.dot or @)
        Ax.dot(Bp).dot(Jx, out=F)
        _gu_solve(H2x.dot(Fs), FHt, out=X)
        Fy.dot(C, out=Y)
        P = Zt.dot(Zb)
        d0, d1, d2, d3, d4, d5, d6, d7 = dxr.tolist()
        cx, cy, cz, vx, vy, vz, px, py = xl = [cx + d0, cy + d1, cz + d2, vx + d3, vy + d4, vz + d5, px + d6, py + d7]
        # (one sum is non-finite if any entry is, or on overflow: then the exact test)
        if not math.isfinite(cx + cy + cz + vx + vy + vz + px + py + P.ravel().dot(self._ones64)) and not (
                np.isfinite(xl).all() and np.isfinite(P).all()):
            raise StateError("ekf: state or covariance became non-finite")
        # estimate()
        h = cz - zg
        if not h > _MIN_HEIGHT:
            self.x, self.P = np.array(xl), P
            raise StateError(f"ekf: CoM height above ground {h:.3f} m is not a walking state")
        omega = math.sqrt(g / h)
        # one buffer: the state and the four estimate vectors as disjoint views (one allocation)
        out = np.array((cx, cy, cz, vx, vy, vz, px, py,
                        cx, cy, cz, vx, vy, vz, cx + vx / omega, cy + vy / omega, px, py))
        self.x = out[0:8]
        self.P = P
        return _estimate(out[8:11], out[11:14], out[14:16], out[16:18], omega, P.copy())

    def estimate(self) -> Estimate:
        x = self.x
        omega = float(np.sqrt(self.omega2(x[2])))
        return Estimate(
            com=x[:3].copy(),
            com_vel=x[3:6].copy(),
            dcm=x[:2] + x[3:5] / omega,
            cop=x[6:8].copy(),
            omega=omega,
            P=self.P.copy(),
        )


class RawEstimator:
    """EKF-off fallback with DcmEkf's ``step`` signature.

    CoM = c_kin; CoM velocity = (c_kin - c_kin_prev) / dt through a first-order low-pass of time
    constant ``tau_vel`` [s]; CoP = p_ft when valid, else p_cmd; omega from c_z - z_ground.
    """

    def __init__(self, dt: float, g: float = 9.81, z_ground: float = 0.0, tau_vel: float = 0.03) -> None:
        for name, v in (("dt", dt), ("g", g), ("tau_vel", tau_vel)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"raw estimator: {name} must be finite and > 0, got {v}")
        self.dt = float(dt)
        self.g = float(g)
        self.z_ground = float(z_ground)
        self.beta = float(1.0 - np.exp(-dt / tau_vel))
        self._c_prev: tuple | None = None  # previous c_kin and the velocity, as Python floats
        self._v = (0.0, 0.0, 0.0)

    def reset(self, c0, com_vel0=None, cop0=None, z_ground: float | None = None) -> None:
        if z_ground is not None:
            self.z_ground = float(z_ground)
        self._c_prev = tuple(_check_finite("c0", c0, 3).tolist())
        self._v = (0.0, 0.0, 0.0) if com_vel0 is None else tuple(_check_finite("com_vel0", com_vel0, 3).tolist())

    def step(self, c_kin, p_ft, p_ft_valid: bool, a_imu, p_cmd, z_ground: float | None = None) -> Estimate:
        try:  # usual case: (n,) float arrays, all finite (one sum); otherwise the per-input checks
            cx, cy, cz = c_kin.tolist()
            q0, q1 = p_cmd.tolist()
            p0, p1 = p_ft.tolist() if p_ft_valid else (q0, q1)
            fast = math.isfinite(cx + cy + cz + q0 + q1 + p0 + p1)
        except (AttributeError, TypeError, ValueError):
            fast = False
        if not fast:
            cx, cy, cz = _finite_list("c_kin", c_kin, 3)
            q0, q1 = _finite_list("p_cmd", p_cmd, 2)
            p0, p1 = _finite_list("p_ft", p_ft, 2) if p_ft_valid else (q0, q1)
        if z_ground is not None:
            if not (math.isfinite(z_ground) if type(z_ground) is float else np.isfinite(z_ground)):
                raise StateError(f"raw estimator: non-finite z_ground {z_ground}")
            self.z_ground = float(z_ground)
        vx, vy, vz = self._v
        if self._c_prev is not None:  # v += beta ((c - c_prev) / dt - v)
            qx, qy, qz = self._c_prev
            dt, beta = self.dt, self.beta
            vx = vx + beta * ((cx - qx) / dt - vx)
            vy = vy + beta * ((cy - qy) / dt - vy)
            vz = vz + beta * ((cz - qz) / dt - vz)
            self._v = (vx, vy, vz)
        self._c_prev = (cx, cy, cz)
        h = cz - self.z_ground
        if not h > _MIN_HEIGHT:
            raise StateError(f"raw estimator: CoM height above ground {h:.3f} m is not a walking state")
        omega = math.sqrt(self.g / h)
        out = np.array((cx, cy, cz, vx, vy, vz, cx + vx / omega, cy + vy / omega, p0, p1))
        return _estimate(out[0:3], out[3:6], out[6:8], out[8:10], omega, None)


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
