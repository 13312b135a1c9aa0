"""ZMP-tracking preview MPC on the cart-table model (Kajita 2003 / Wieber 2006): the paper's
baseline of Figure 10 (Zhang et al. 2022, section 5).

Model per ground axis (x and y decouple), state s = (c, cdot, cddot), input the CoM jerk j held
over a period T:

    s_{k+1} = A s_k + B j_k,   A = [[1, T, T^2/2], [0, 1, T], [0, 0, 1]],  B = [T^3/6, T^2/2, T]
    z_k     = c_k - cddot_k / omega^2                                   (ZMP of the cart-table)

Condensed over N stages: Z = [z_1 .. z_N] = Pz s_0 + Pu J. Cost (Wieber 2006):

    J = w_zmp sum |z_k - z_ref_k|^2 + w_jerk sum |j_k|^2 (+ w_vel sum |cdot_k - v_ref|^2, optional)

Constraints: A_k z_k <= b_k for k = 1..N, the support polygon at that stage, in the same padded
(N, m, 2) / (N, m) format as :class:`wbc_dcm.mpc.DcmMpc` (``zmp_ref[k]``, ``A[k]``, ``b[k]`` refer
to stage k+1, one period ahead). Decision vector J = [j_x (N), j_y (N)]; the QP is
min 1/2 J^T H J + g^T J s.t. C J <= u, with H = kron(I_2, Hs) fixed.

Solve. As in the DCM-MPC, the unconstrained minimiser J0 = -H^-1 g (Hs^-1 built once) is the
optimum when it satisfies every polygon row, and is returned as is (``"UNCONSTRAINED_OPTIMAL"``;
walking on flat ground no row is ever active). Otherwise proxsuite's dense QP (built once: n = 2N,
n_eq = 0, n_in = N m; updated and warm started every tick) finds the active set, and the solution
is the exact optimum on that set (rows with a positive multiplier W: J = J0 - H^-1 C_W^T lambda,
(C_W H^-1 C_W^T) lambda = C_W J0 - u_W), kept when lambda >= 0 and every row holds within
``POLISH_TOL``. proxsuite's own iterate is not returned: its last bits depend on where its work
arrays sit in memory (the same problem on 40 fresh solver objects gave 2 different results), so a
run's result would depend on what ran before it in the same process (a sweep worker); the exact
solve on the active set depends only on that set.

Frames and units: world frame, x forward, y left; metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from proxsuite import proxqp

from .errors import ConfigError, SolverError
from .mpc import pad_polygons

_INF = 1e20
ACTIVE_TOL = 1e-6  # m: a polygon row within this of equality counts as active
POLISH_TOL = 1e-9  # m: the exact solve on proxsuite's active set may exceed an inactive row by this (else proxsuite's iterate stands)


@dataclass(frozen=True)
class ZmpMpcSolution:
    """zmp: (N, 2) predicted ZMP z_1..z_N [m]; com: (N+1, 3, 2) states s_0..s_N, rows (c, cdot,
    cddot), columns (x, y); jerk: (N, 2) [m/s^3]; first_jerk: (2,) the command for this tick;
    next_state: (3, 2) s_1; iterations; status; n_active: polygon rows active at the optimum."""

    zmp: np.ndarray
    com: np.ndarray
    jerk: np.ndarray
    first_jerk: np.ndarray
    next_state: np.ndarray
    iterations: int
    status: str
    n_active: int = 0


def cart_table_matrices(omega: float, dt: float, horizon: int):
    """Per-axis (A (3,3), B (3,), Ps (N,3,3), Pj (N,3,N), Pz (N,3), Pu (N,N)) with
    s_{k+1} = Ps[k] s_0 + Pj[k] J and z_{k+1} = Pz[k] s_0 + Pu[k] J."""
    a = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    bv = np.array([dt**3 / 6, dt * dt / 2, dt])
    cz = np.array([1.0, 0.0, -1.0 / omega**2])
    ps = np.empty((horizon, 3, 3))
    pj = np.zeros((horizon, 3, horizon))
    ak = np.eye(3)
    powers = [np.eye(3)]
    for k in range(horizon):
        ak = a @ ak
        ps[k] = ak
        powers.append(ak)
    for k in range(horizon):
        for j in range(k + 1):
            pj[k, :, j] = powers[k - j] @ bv
    return a, bv, ps, pj, ps.transpose(0, 2, 1) @ cz, np.einsum("i,kin->kn", cz, pj)


class ZmpMpc:
    """Cart-table ZMP preview MPC with support-polygon constraints; see the module docstring.

    Args:
        omega: sqrt(g / z_c) [1/s].
        dt: sampling period [s].
        horizon: stages N (preview N dt should cover ~1.5-2 s for walking).
        w_zmp: ZMP tracking weight [1/m^2]; w_jerk: jerk weight [s^6/m^2]; w_vel: optional CoM
            velocity tracking weight [s^2/m^2] (0 disables).
        n_poly_rows: fixed rows m per stage; eps_abs, max_iter: proxsuite settings.
    """

    def __init__(
        self,
        omega: float,
        dt: float,
        horizon: int,
        w_zmp: float = 1.0,
        w_jerk: float = 1e-6,
        w_vel: float = 0.0,
        n_poly_rows: int = 8,
        eps_abs: float = 1e-7,
        max_iter: int = 2000,
    ) -> None:
        if not (np.isfinite(omega) and omega > 0 and np.isfinite(dt) and dt > 0):
            raise ConfigError(f"zmp mpc: omega and dt must be finite and > 0, got {omega}, {dt}")
        if int(horizon) != horizon or horizon < 1:
            raise ConfigError(f"zmp mpc: horizon must be a positive integer, got {horizon}")
        if not (w_zmp > 0 and w_jerk > 0 and w_vel >= 0):
            raise ConfigError(f"zmp mpc: need w_zmp > 0, w_jerk > 0, w_vel >= 0, got {w_zmp}, {w_jerk}, {w_vel}")
        self.omega, self.dt, self.horizon = float(omega), float(dt), int(horizon)
        self.n_poly_rows = int(n_poly_rows)
        self.w_zmp, self.w_jerk, self.w_vel = float(w_zmp), float(w_jerk), float(w_vel)
        n_ = self.horizon
        self.A, self.B, self.Ps, self.Pj, self.Pz, self.Pu = cart_table_matrices(omega, dt, n_)
        self._Pv_s = self.Ps[:, 1, :]  # velocity rows (N, 3)
        self._Pv_j = self.Pj[:, 1, :]  # (N, N)
        hs = 2.0 * (self.w_zmp * self.Pu.T @ self.Pu + self.w_jerk * np.eye(n_)
                    + self.w_vel * self._Pv_j.T @ self._Pv_j)
        self._Hs = hs
        self._Hs_inv = np.linalg.inv(hs)  # condition number about 6e4 at 75 stages of 0.02 s
        self._H = np.kron(np.eye(2), hs)
        self._n_in = n_ * self.n_poly_rows
        self._l = np.full(self._n_in, -_INF)
        self._qp = proxqp.dense.QP(2 * n_, 0, self._n_in)
        self._qp.settings.eps_abs = float(eps_abs)
        self._qp.settings.eps_rel = 0.0
        self._qp.settings.max_iter = int(max_iter)
        self._initialised = False
        self._x_prev: np.ndarray | None = None
        self._z_prev: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm start."""
        self._x_prev = None
        self._z_prev = None

    def predict(self, state: np.ndarray, jerk: np.ndarray) -> np.ndarray:
        """States s_0..s_N (N+1, 3, 2) under jerk (N, 2)."""
        state = np.asarray(state, dtype=float).reshape(3, 2)
        out = np.empty((self.horizon + 1, 3, 2))
        out[0] = state
        out[1:] = np.einsum("kij,ja->kia", self.Ps, state) + np.einsum("kin,na->kia", self.Pj, jerk)
        return out

    def solve(self, state, zmp_ref, A, b, com_vel_ref=None) -> ZmpMpcSolution:
        """One tick.

        Args:
            state: (3, 2) current (c, cdot, cddot) per axis [m, m/s, m/s^2].
            zmp_ref: (N, 2) reference ZMP for stages 1..N [m].
            A: (N, m', 2), b: (N, m'): support polygon A[k] z_{k+1} <= b[k].
            com_vel_ref: optional (N, 2) CoM velocity reference (used when w_vel > 0).
        Raises SolverError on non-finite input, infeasibility or a failed/non-finite solve.
        """
        n_, m = self.horizon, self.n_poly_rows
        s0 = np.asarray(state, dtype=float).reshape(3, 2)
        zr = np.asarray(zmp_ref, dtype=float)
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        if zr.shape != (n_, 2):
            raise SolverError(f"zmp mpc: zmp_ref must have shape ({n_}, 2), got {zr.shape}")
        if A.ndim != 3 or A.shape[0] != n_ or A.shape[2] != 2 or b.shape != A.shape[:2] or A.shape[1] > m:
            raise SolverError(f"zmp mpc: A must be ({n_}, <= {m}, 2) and b ({n_}, m'), got {A.shape}, {b.shape}")
        if not all(np.isfinite(a).all() for a in (s0, zr, A, b)):
            raise SolverError("zmp mpc: non-finite state, reference or polygon")
        A, b = pad_polygons(A, b, m)
        z_free = self.Pz @ s0  # (N, 2)
        g = 2.0 * self.w_zmp * self.Pu.T @ (z_free - zr)
        if self.w_vel > 0:
            vr = np.zeros((n_, 2)) if com_vel_ref is None else np.asarray(com_vel_ref, dtype=float).reshape(n_, 2)
            g = g + 2.0 * self.w_vel * self._Pv_j.T @ (self._Pv_s @ s0 - vr)
        g = g.T.ravel()  # [x stages, y stages]
        C = np.concatenate([A[:, :, 0, None] * self.Pu[:, None, :], A[:, :, 1, None] * self.Pu[:, None, :]],
                           axis=2).reshape(self._n_in, 2 * n_)
        u = (b - np.einsum("kmi,ki->km", A, z_free)).ravel()
        x, z, slack, iterations, status = self._solve_qp(g, C, u)
        viol = float(np.max(slack))
        if viol > 1e-4:
            self.reset()
            raise SolverError(f"zmp mpc: solution violates the support polygon by {viol:.2e} m")
        self._x_prev, self._z_prev = x, z
        jerk = x.reshape(2, n_).T.copy()
        com = self.predict(s0, jerk)
        zmp = com[1:, 0, :] - com[1:, 2, :] / self.omega**2
        return ZmpMpcSolution(zmp=zmp, com=com, jerk=jerk, first_jerk=jerk[0].copy(), next_state=com[1].copy(),
                              iterations=iterations, status=status,
                              n_active=int(np.count_nonzero(slack > -ACTIVE_TOL)))

    def _h_inv(self, v: np.ndarray) -> np.ndarray:
        """H^-1 v for v (2N,) or (2N, k), H = kron(I_2, Hs): Hs^-1 on each axis's block."""
        n_ = self.horizon
        return np.concatenate([self._Hs_inv @ v[:n_], self._Hs_inv @ v[n_:]])

    def _solve_qp(self, g: np.ndarray, C: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, str]:
        """min 1/2 J^T H J + g^T J s.t. C J <= u (module docstring): (J, multipliers (N m,), the
        rows' slack C J - u, proxsuite's iterations, status)."""
        x0 = -self._h_inv(g)
        slack0 = C @ x0 - u
        if np.all(slack0 <= 0.0):
            return x0, np.zeros(self._n_in), slack0, 0, "UNCONSTRAINED_OPTIMAL"
        qp, n_, m = self._qp, self.horizon, self.n_poly_rows
        if not self._initialised:
            qp.init(self._H, g, None, None, C, self._l, u)
            self._initialised = True
        else:
            qp.update(g=g, C=C, u=u)
        if self._x_prev is None:
            qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.solve()
        else:
            # shift by one stage per axis
            xp = self._x_prev.reshape(2, n_)
            x_ws = np.concatenate([xp[:, 1:], xp[:, -1:]], axis=1).ravel()
            z_ws = np.concatenate([self._z_prev[m:], self._z_prev[-m:]])
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
            qp.solve(x_ws, None, z_ws)
        info = qp.results.info
        x = np.asarray(qp.results.x, dtype=float).copy()
        z = np.asarray(qp.results.z, dtype=float).copy()
        if info.status != proxqp.QPSolverOutput.PROXQP_SOLVED or not np.isfinite(x).all():
            self.reset()
            raise SolverError(f"zmp mpc: proxsuite returned {info.status.name} after {info.iter} iterations "
                              f"(primal residual {info.pri_res:.2e}); support polygons infeasible or problem ill-posed")
        slack = C @ x - u
        rows = np.flatnonzero((z > 0.0) & (slack > -ACTIVE_TOL))  # the active set: binding, with a multiplier
        if len(rows):
            Ca = C[rows]
            HiCt = self._h_inv(Ca.T)  # H^-1 C_W^T (2N, k)
            try:
                lam = np.linalg.solve(Ca @ HiCt, Ca @ x0 - u[rows])
            except np.linalg.LinAlgError:  # dependent rows: proxsuite's iterate stands
                return x, z, slack, int(info.iter), info.status.name
            exact = x0 - HiCt @ lam
            exact_slack = C @ exact - u
            if np.all(lam >= 0.0) and np.all(exact_slack <= POLISH_TOL):
                x, z, slack = exact, np.zeros(self._n_in), exact_slack
                z[rows] = lam
        return x, z, slack, int(info.iter), info.status.name
