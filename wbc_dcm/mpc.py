"""DCM-tracking model predictive controller (paper Zhang et al. 2022, section 4, eqs. 15-25).

Model (eqs. 7, 15-18). The divergent component of motion (DCM) xi = c + cdot/omega obeys
``xi_dot = omega (xi - p)`` with p the centre of pressure (CoP). Zero-order hold over a sampling
period T gives, per ground axis (x and y decouple),

    xi_{k+1} = F xi_k + G p_k,        F = e^{omega T},  G = 1 - e^{omega T}        (eq. 18)

(the paper's eq. 17 prints G with a sign/variable slip; ``1 - e^{omega T}`` is the exact ZOH value,
checked against integration in the tests).

Condensed prediction over N stages (eq. 19), per axis:

    [xi_1 .. xi_N] = Px xi_0 + Hx [p_0 .. p_{N-1}],   Px[k] = F^{k+1},  Hx[k, j] = F^{k-j} G (j <= k)

Cost (eqs. 23, 31 with Q = q I, R = s I), plus an optional CoP-rate term r:

    J = sum_k q |xi_{k+1} - xi_ref_{k+1}|^2 + s |p_k - p_ref_k|^2 + r |p_k - p_{k-1}|^2

with p_{-1} the CoP applied at the previous tick (``cop_prev``; the rate term's first row is
dropped when it is not given). Constraints (eqs. 20-22): A_k p_k <= b_k, the support polygon of
stage k as half-spaces, passed padded to a fixed number of rows m (a padding row is ``0 p <= 1``).

Decision vector: z = [p_0x, p_0y, p_1x, p_1y, ...] (2N), so the stage constraints are block
diagonal. The Hessian depends only on (omega, T, N, q, s, r): it is built once and rebuilt only
when the weights or omega change. The proxsuite dense QP is constructed once with fixed sizes
(n = 2N, n_eq = 0, n_in = N m); every tick only g, C and u are updated and the solve is warm
started from the previous solution shifted by one stage.

Unconstrained law (eq. 25), in deviations from a dynamically consistent reference
(xi~ = xi - xi_ref, p~ = p - p_ref):

    p~ = -(Hx^T Q Hx + R)^{-1} Hx^T Q Px xi~_0                                      (eq. 25)

Frames and units: world frame, x forward, y left; metres, seconds; omega in 1/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from proxsuite import proxqp

from .errors import ConfigError, SolverError
from .lipm import _F64, _einsum

_INF = 1e20  # proxsuite treats |bound| >= 1e20 as unbounded


@dataclass(frozen=True)
class MpcSolution:
    """Result of one MPC solve.

    cop: (N, 2) optimal CoP sequence p_0..p_{N-1} [m]; ``cop[0]`` is the command for this tick.
    xi_pred: (N+1, 2) predicted DCM xi_0..xi_N under ``cop`` [m].
    iterations: proxsuite iterations.
    status: ``"PROXQP_SOLVED"``, or ``"UNCONSTRAINED_OPTIMAL"`` when no constraint binds and the
        closed form was returned without calling proxsuite (see ``skip_qp_when_inactive``).
    cost: value of J at the solution (constant terms included).

    :meth:`DcmMpc.solve` runs every control tick, and the controller reads only ``cop``: it creates
    its solutions without the dataclass ``__init__`` (frozen: ~3 us) and with ``xi_pred`` and
    ``cost`` pending, computed on first access from a snapshot of what they depend on (the same
    values as computed eagerly). Copies and pickles carry the computed values.
    """

    cop: np.ndarray
    xi_pred: np.ndarray
    iterations: int
    status: str
    cost: float

    @classmethod
    def _with_pending(cls, cop: np.ndarray, iterations: int, status: str, pending: tuple) -> "MpcSolution":
        """A solution with xi_pred, cost = pending[0](*pending[1:]) computed on first access."""
        sol = object.__new__(cls)
        d = sol.__dict__
        d["cop"] = cop
        d["iterations"] = iterations
        d["status"] = status
        d["_pending"] = pending
        return sol

    def __getattr__(self, name: str):
        # Only called for attributes the instance lacks: xi_pred and cost of a solution from
        # DcmMpc.solve before their first read.
        if name == "xi_pred" or name == "cost":
            d = self.__dict__
            pending = d.pop("_pending", None)
            if pending is not None:
                d["xi_pred"], d["cost"] = pending[0](*pending[1:])
                return d[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __reduce__(self):
        return (type(self), (self.cop, self.xi_pred, self.iterations, self.status, self.cost))


def _cost_value(q, s, r, xi, xi_ref, cop, cop_ref, cop_prev) -> float:
    """J (constant terms included) of a CoP sequence cop (N, 2) with prediction xi_1..N (N, 2)."""
    j = q * np.sum((xi - xi_ref) ** 2) + s * np.sum((cop - cop_ref) ** 2)
    if r > 0:
        d = np.diff(cop, axis=0)
        j += r * np.sum(d**2)
        if cop_prev is not None:
            j += r * np.sum((cop[0] - cop_prev) ** 2)
    return float(j)


def _qp_prediction_and_cost(Px, Hx, q, s, r, xi0, xi_ref, cop_ref, cop, cop_prev) -> tuple[np.ndarray, float]:
    """xi_pred and J of a proxsuite solution (DcmMpc.predict and DcmMpc._cost, from copies)."""
    xi_pred = np.empty((len(cop) + 1, 2))
    xi_pred[0] = xi0
    xi_pred[1:] = Px[:, None] * xi0[None, :] + Hx @ cop
    return xi_pred, _cost_value(q, s, r, xi_pred[1:], xi_ref, cop, cop_ref, cop_prev)


def _shortcut_prediction_and_cost(gain, n_, q, s, r, zz, cop_prev) -> tuple[np.ndarray, float]:
    """xi_pred and J of a shortcut solution: the full linear map of ``DcmMpc._build_gains`` applied
    to the stacked inputs zz = [xi0, xi_ref_1..N, cop_ref_0..N-1(, cop_prev)] (the solve's copy)."""
    sol = gain.dot(zz)
    cop, xi_pred = sol[:n_], sol[n_:]
    xi_ref, cop_ref = zz[1 : n_ + 1], zz[n_ + 1 : 2 * n_ + 1]
    if r > 0:
        return xi_pred, _cost_value(q, s, r, xi_pred[1:], xi_ref, cop, cop_ref, cop_prev)
    e = (xi_pred[1:] - xi_ref).ravel()
    f = (cop - cop_ref).ravel()
    return xi_pred, float(q * e.dot(e) + s * f.dot(f))


def dcm_zoh(omega: float, dt: float) -> tuple[float, float]:
    """Scalar ZOH coefficients (F, G) of xi_{k+1} = F xi_k + G p_k (eq. 18)."""
    f = float(np.exp(omega * dt))
    return f, 1.0 - f


def condensed_matrices(omega: float, dt: float, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis condensed prediction (eq. 19): xi_{1..N} = Px xi_0 + Hx p_{0..N-1}.

    Returns Px (N,) and Hx (N, N) lower triangular.
    """
    f, g = dcm_zoh(omega, dt)
    k = np.arange(horizon)
    px = f ** (k + 1.0)
    diff = k[:, None] - k[None, :]
    hx = np.where(diff >= 0, g * f ** np.maximum(diff, 0).astype(float), 0.0)
    return px, hx


def unconstrained_gain(omega: float, dt: float, horizon: int, q: float, s: float) -> np.ndarray:
    """Per-axis gain K (N,) of eq. 25: p~_{0..N-1} = K xi~_0 (deviations from a consistent reference)."""
    px, hx = condensed_matrices(omega, dt, horizon)
    m = q * hx.T @ hx + s * np.eye(horizon)
    return -np.linalg.solve(m, q * hx.T @ px)


def pad_polygons(A: np.ndarray, b: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad stage polygons A (N, m', 2), b (N, m') to m rows for a fixed-size proxsuite problem.

    Padding rows (0 p <= 1, or any all-zero row) slow proxsuite's equilibration down (9 vs 1
    iterations measured): each is replaced by a redundant copy of the stage's first real row,
    loosened by 1 m, which never binds. Raises SolverError for a zero row with a negative bound or
    a stage without rows.
    """
    n_ = A.shape[0]
    if A.shape[1] < m:
        pad = m - A.shape[1]
        A = np.concatenate([A, np.zeros((n_, pad, 2))], axis=1)
        b = np.concatenate([b, np.ones((n_, pad))], axis=1)
    zero = A[:, :, 0] == 0.0
    zero &= A[:, :, 1] == 0.0
    if zero.any():
        if (b[zero] < 0.0).any():
            raise SolverError("polygon: a zero row with a negative bound (0 <= b < 0) makes the QP infeasible")
        if not zero[:, 0].any():  # (the usual layout: real rows first; fewer numpy calls)
            return np.where(zero[:, :, None], A[:, :1], A), np.where(zero, b[:, :1] + 1.0, b)
        real = ~zero
        if not real.any(axis=1).all():
            raise SolverError("polygon: a stage has no support-polygon rows")
        first = np.argmax(real, axis=1)
        idx = np.arange(n_)
        A = np.where(zero[:, :, None], A[idx, first][:, None, :], A)
        b = np.where(zero, (b[idx, first] + 1.0)[:, None], b)
    return A, b


class DcmMpc:
    """Receding-horizon DCM tracking MPC with support-polygon CoP constraints (eqs. 15-25).

    Args:
        omega: LIPM natural frequency sqrt(g / z_c) [1/s].
        dt: MPC sampling period T [s] (e.g. 0.02-0.05).
        horizon: number of stages N (e.g. 20-40).
        q: DCM tracking weight (Q = q I) [1/m^2].
        s: CoP-to-reference weight (R = s I) [1/m^2].
        r_rate: optional CoP-rate weight [1/m^2]; 0 disables it.
        n_poly_rows: fixed number m of half-space rows per stage; shorter A, b are padded.
        eps_abs: proxsuite absolute tolerance.
        max_iter: proxsuite iteration limit.
        constraint_tol: a returned CoP violating A p <= b by more than this [m] raises SolverError.
        skip_qp_when_inactive: if the unconstrained minimiser (eq. 25 generalised) already satisfies
            all polygon constraints it is returned as is (it is then the exact QP optimum, status
            ``"UNCONSTRAINED_OPTIMAL"``, 0 iterations) and proxsuite is not called. proxsuite costs
            300-3000 us per solve here even at one iteration, the shortcut about 20 us.
        warm_start_shift: stages the previous solution is shifted by for the warm start: 1 when
            solve() is called once per MPC period dt, 0 when it is called faster than that.
    """

    def __init__(
        self,
        omega: float,
        dt: float,
        horizon: int,
        q: float = 1.0,
        s: float = 0.1,
        r_rate: float = 0.0,
        n_poly_rows: int = 8,
        eps_abs: float = 1e-6,
        max_iter: int = 1000,
        constraint_tol: float = 1e-4,
        skip_qp_when_inactive: bool = True,
        warm_start_shift: int = 1,
    ) -> None:
        if not (np.isfinite(omega) and omega > 0):
            raise ConfigError(f"mpc: omega must be finite and > 0, got {omega}")
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"mpc: dt must be finite and > 0, got {dt}")
        if int(horizon) != horizon or horizon < 1:
            raise ConfigError(f"mpc: horizon must be a positive integer, got {horizon}")
        if int(n_poly_rows) != n_poly_rows or n_poly_rows < 3:
            raise ConfigError(f"mpc: n_poly_rows must be an integer >= 3, got {n_poly_rows}")
        self.dt = float(dt)
        self.horizon = int(horizon)
        self.n_poly_rows = int(n_poly_rows)
        self.constraint_tol = float(constraint_tol)
        self.skip_qp_when_inactive = bool(skip_qp_when_inactive)
        if int(warm_start_shift) != warm_start_shift or not 0 <= warm_start_shift <= horizon:
            raise ConfigError(f"mpc: warm_start_shift must be an integer in [0, horizon], got {warm_start_shift}")
        self.warm_start_shift = int(warm_start_shift)
        n = 2 * self.horizon
        self._n = n
        self._n_in = self.horizon * self.n_poly_rows
        # Block-diagonal index pattern of C: stage k rows [k m, (k+1) m), columns [2k, 2k+2).
        m = self.n_poly_rows
        stage = np.repeat(np.arange(self.horizon), m)
        rows = np.arange(self._n_in)
        self._c_rows = np.repeat(rows, 2)
        self._c_cols = (2 * stage[:, None] + np.arange(2)[None, :]).ravel()
        self._C = np.zeros((self._n_in, n))
        self._l = np.full(self._n_in, -_INF)
        self._qp = proxqp.dense.QP(n, 0, self._n_in)
        self._qp.settings.eps_abs = float(eps_abs)
        self._qp.settings.eps_rel = 0.0
        self._qp.settings.max_iter = int(max_iter)
        self._qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
        self._initialised = False
        self._hessian_dirty = True
        self._x_prev: np.ndarray | None = None
        self._z_prev: np.ndarray | None = None
        self._z_zero = np.zeros(self._n_in)  # the shortcut's dual warm start (shared, read-only)
        self._z_zero.flags.writeable = False
        # solve()'s hot path: the shapes and polygon dtypes of the controller's call
        N = self.horizon
        self._hot = ((2,), (N + 1, 2), (N, 2), (N, m, 2), (N, m), _F64, _F64)
        self.omega = float(omega)
        self.q = float(q)
        self.s = float(s)
        self.r_rate = float(r_rate)
        self._check_weights()
        self._build_dynamics()

    # ------------------------------------------------------------------ structure
    def _check_weights(self) -> None:
        for name, v in (("q", self.q), ("s", self.s), ("r_rate", self.r_rate)):
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"mpc: weight {name} must be finite and >= 0, got {v}")
        if self.q <= 0 and self.s <= 0 and self.r_rate <= 0:
            raise ConfigError("mpc: at least one of q, s, r_rate must be > 0")

    def _build_dynamics(self) -> None:
        n_ = self.horizon
        self.F, self.G = dcm_zoh(self.omega, self.dt)
        self.Px, self.Hx = condensed_matrices(self.omega, self.dt, n_)
        # First-difference operator D (N, N): (D p)_k = p_k - p_{k-1}, row 0 = p_0 (minus cop_prev).
        self._D = np.eye(n_) - np.eye(n_, k=-1)
        self._build_hessian()

    def _build_hessian(self) -> None:
        n_ = self.horizon
        hs = 2.0 * (
            self.q * self.Hx.T @ self.Hx + self.s * np.eye(n_) + self.r_rate * self._D.T @ self._D
        )
        # Without cop_prev the rate term's first row is dropped (no pull of p_0 toward 0).
        d0 = self._D[1:]
        hs_free = 2.0 * (self.q * self.Hx.T @ self.Hx + self.s * np.eye(n_) + self.r_rate * d0.T @ d0)
        self._Hs = hs  # per-axis Hessian with cop_prev
        self._Hs_free = hs_free
        self._Hs_inv = np.linalg.inv(hs)
        self._Hs_free_inv = np.linalg.inv(hs_free)
        self._H = np.kron(hs, np.eye(2))
        self._H_free = np.kron(hs_free, np.eye(2))
        if np.linalg.eigvalsh(hs_free).min() <= 1e-12:
            raise ConfigError("mpc: Hessian is not positive definite; raise s or q")
        self._hessian_dirty = True
        self._build_gains()

    def _build_gains(self) -> None:
        """Unconstrained solution and its prediction as one linear map (the shortcut of solve()).

        Per axis, with z = [xi0, xi_ref_1..N, cop_ref_0..N-1, cop_prev] (2N+2,), the minimiser
        -Hs^{-1} g (see _gradient) is cop = G z and the prediction (eq. 19) xi_0..N = [e_0; Px e_0^T
        + Hx G] z. ``_gain_free``/``_gain_prev`` (2N+1+N+1, 2N+2) stack both, without and with the
        rate term's pull to cop_prev (``_gain_free`` without the last column).
        """
        n_ = self.horizon
        q, s, r = self.q, self.s, self.r_rate
        HtPx = self.Hx.T @ self.Px
        out = []
        for hs_inv, with_prev in ((self._Hs_free_inv, False), (self._Hs_inv, True)):
            G = np.zeros((n_, 2 * n_ + 2))
            G[:, 0] = -2.0 * q * (hs_inv @ HtPx)
            G[:, 1 : n_ + 1] = 2.0 * q * (hs_inv @ self.Hx.T)
            G[:, n_ + 1 : 2 * n_ + 1] = 2.0 * s * hs_inv
            if with_prev:
                G[:, 2 * n_ + 1] = 2.0 * r * hs_inv[:, 0]
            X = self.Hx @ G
            X[:, 0] += self.Px
            x0 = np.zeros((1, 2 * n_ + 2))
            x0[0, 0] = 1.0
            out.append(np.vstack([G, x0, X]))
        self._gain_free = np.ascontiguousarray(out[0][:, : 2 * n_ + 1])
        self._gain_prev = np.ascontiguousarray(out[1])
        # The shortcut itself needs only the CoP rows (a third of the flops; the prediction is
        # computed on demand, see MpcSolution).
        self._cop_gain_free = self._gain_free[:n_].copy()
        self._cop_gain_prev = self._gain_prev[:n_].copy()
        # what a shortcut solution computes xi_pred and cost from, besides its inputs
        self._pending_free = (self._gain_free, n_, q, s, r)
        self._pending_prev = (self._gain_prev, n_, q, s, r)

    def set_weights(self, q: float | None = None, s: float | None = None, r_rate: float | None = None) -> None:
        """Change the cost weights (e.g. from :class:`wbc_dcm.ekf.WeightTuner`); rebuilds H."""
        if q is not None:
            self.q = float(q)
        if s is not None:
            self.s = float(s)
        if r_rate is not None:
            self.r_rate = float(r_rate)
        self._check_weights()
        self._build_hessian()

    def set_omega(self, omega: float) -> None:
        """Change omega (e.g. when the CoM height changes); rebuilds the dynamics and H."""
        if not (np.isfinite(omega) and omega > 0):
            raise ConfigError(f"mpc: omega must be finite and > 0, got {omega}")
        if omega != self.omega:
            self.omega = float(omega)
            self._build_dynamics()

    def reset(self) -> None:
        """Forget the warm start (next solve is cold)."""
        self._x_prev = None
        self._z_prev = None

    # ------------------------------------------------------------------ helpers
    def predict(self, xi0: np.ndarray, cop: np.ndarray) -> np.ndarray:
        """DCM xi_0..xi_N (N+1, 2) under a CoP sequence cop (N, 2) (eq. 19)."""
        xi0 = np.asarray(xi0, dtype=float).reshape(2)
        cop = np.asarray(cop, dtype=float).reshape(self.horizon, 2)
        out = np.empty((self.horizon + 1, 2))
        out[0] = xi0
        out[1:] = self.Px[:, None] * xi0[None, :] + self.Hx @ cop
        return out

    def _refs(self, xi_ref: np.ndarray, cop_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n_ = self.horizon
        if type(xi_ref) is not np.ndarray or xi_ref.dtype != _F64:
            xi_ref = np.asarray(xi_ref, dtype=float)
        shape = xi_ref.shape
        if shape == (n_ + 1, 2):
            xi_ref = xi_ref[1:]
        elif shape != (n_, 2):
            raise SolverError(f"mpc: xi_ref must have shape ({n_ + 1}, 2) or ({n_}, 2), got {shape}")
        if type(cop_ref) is not np.ndarray or cop_ref.dtype != _F64:
            cop_ref = np.asarray(cop_ref, dtype=float)
        if cop_ref.shape != (n_, 2):
            raise SolverError(f"mpc: cop_ref must have shape ({n_}, 2), got {cop_ref.shape}")
        return xi_ref, cop_ref

    def _gradient(self, xi0, xi_ref, cop_ref, cop_prev) -> np.ndarray:
        # Per axis: g = 2 [q Hx^T (Px xi0 - xi_ref) - s p_ref - r D^T d], d = (cop_prev, 0, ..., 0).
        free = self.Px[:, None] * xi0[None, :] - xi_ref
        g = 2.0 * (self.q * self.Hx.T @ free - self.s * cop_ref)
        if cop_prev is not None and self.r_rate > 0:
            g[0] -= 2.0 * self.r_rate * cop_prev
        return g.ravel()

    def unconstrained(self, xi0, xi_ref, cop_ref, cop_prev=None) -> np.ndarray:
        """Minimiser of J without constraints (N, 2): the closed form behind eq. 25.

        With xi_ref consistent with cop_ref and r_rate = 0 this equals
        ``cop_ref + unconstrained_gain(...)[:, None] * (xi0 - xi_ref_0)`` (eq. 25).
        """
        xi0 = np.asarray(xi0, dtype=float).reshape(2)
        xi_ref, cop_ref = self._refs(xi_ref, cop_ref)
        cp = None if cop_prev is None else np.asarray(cop_prev, dtype=float).reshape(2)
        g = self._gradient(xi0, xi_ref, cop_ref, cp).reshape(self.horizon, 2)
        hs_inv = self._Hs_inv if (cp is not None and self.r_rate > 0) else self._Hs_free_inv
        return -hs_inv @ g

    def _check_polygons(self, A, b) -> tuple[np.ndarray, np.ndarray]:
        n_, m = self.horizon, self.n_poly_rows
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        if A.ndim != 3 or A.shape[0] != n_ or A.shape[2] != 2 or b.shape != A.shape[:2]:
            raise SolverError(
                f"mpc: A must be ({n_}, m, 2) and b ({n_}, m) with m <= {m}, got {A.shape} and {b.shape}"
            )
        if A.shape[1] > m:
            raise SolverError(f"mpc: {A.shape[1]} polygon rows exceed n_poly_rows={m}")
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            raise SolverError("mpc: non-finite support polygon (A, b)")
        return A, b

    def _pad(self, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return pad_polygons(A, b, self.n_poly_rows)

    def _shortcut(self, xi0, xi_ref, cop_ref, A, b, cp) -> MpcSolution | None:
        """The unconstrained minimiser if it satisfies every A_k p_k <= b_k, else None.

        Exact: it is then the QP optimum (KKT holds with zero multipliers). cop = G z (one matmul),
        z = [xi0, xi_ref_1..N, cop_ref_0..N-1(, cop_prev)] (see _build_gains); z is a fresh array,
        the snapshot the solution's pending xi_pred and cost are computed from. xi_ref is
        (N+1, 2) or (N, 2); cp is given only if the rate term uses it. Every numpy call costs
        ~1 us here, the dozen below are the whole cost of a tick's solve.

        None also when an input is non-finite: the checks of solve() then raise. The inputs' sum of
        squares is tested first (finite iff they are; unlike a plain sum no floating-point warning
        for +inf and -inf), so the products below raise no warnings; then the slack v = A p - b is
        all finite and <= 0 iff its largest entry is <= 0 and its smallest > -inf (argmax/argmin
        return the first NaN; einsum raises no warnings either; ndarray.max costs 2 us here).
        """
        n_ = self.horizon
        if cp is None:
            z = np.empty((2 * n_ + 1, 2))
            cop_gain, pending = self._cop_gain_free, self._pending_free
        else:
            z = np.empty((2 * n_ + 2, 2))
            z[2 * n_ + 1] = cp
            cop_gain, pending = self._cop_gain_prev, self._pending_prev
        if xi_ref.shape[0] == n_:
            z[1 : n_ + 1] = xi_ref
        else:
            z[: n_ + 1] = xi_ref  # (xi_ref_0 is overwritten by xi0)
        z[0] = xi0
        z[n_ + 1 : 2 * n_ + 1] = cop_ref
        zf = z.ravel()
        if not math.isfinite(zf.dot(zf)):
            return None
        cop = cop_gain.dot(z)
        v = _einsum("kmi,ki->km", A, cop)
        v -= b
        if not (v.item(v.argmax()) <= 0.0 and v.item(v.argmin()) > -math.inf):
            return None
        # warm start for a later proxsuite solve: cop itself (shared with the solution, as x is on
        # the proxsuite path) and zero multipliers
        self._x_prev = cop
        self._z_prev = self._z_zero
        pending = (_shortcut_prediction_and_cost, *pending, z, cp)
        return MpcSolution._with_pending(cop, 0, "UNCONSTRAINED_OPTIMAL", pending)

    # ------------------------------------------------------------------ solve
    def solve(self, xi0, xi_ref, cop_ref, A, b, cop_prev=None) -> MpcSolution:
        """Solve one MPC tick.

        Args:
            xi0: (2,) current (measured or estimated) DCM [m].
            xi_ref: (N+1, 2) reference DCM xi_ref_0..xi_ref_N, or (N, 2) xi_ref_1..xi_ref_N [m].
            cop_ref: (N, 2) reference CoP p_ref_0..p_ref_{N-1} [m].
            A: (N, m', 2) support-polygon normals per stage, m' <= n_poly_rows.
            b: (N, m') offsets: A[k] @ p_k <= b[k].
            cop_prev: optional (2,) CoP commanded at the previous tick (for the rate term).

        Raises SolverError if the inputs are non-finite, the QP is infeasible or unsolved, or the
        result is non-finite or violates the constraints.
        """
        skip = self.skip_qp_when_inactive
        hot = (skip and cop_prev is None
               and type(xi0) is type(xi_ref) is type(cop_ref) is type(A) is type(b) is np.ndarray
               and (xi0.shape, xi_ref.shape, cop_ref.shape, A.shape, b.shape, A.dtype, b.dtype) == self._hot)
        if hot:
            # the controller's call, every tick: straight to the shortcut (the assignments into z
            # convert xi0 and the references as np.asarray(dtype=float) would)
            sol = self._shortcut(xi0, xi_ref, cop_ref, A, b, None)
            if sol is not None:
                return sol
        xi0 = np.asarray(xi0, dtype=float).reshape(2)
        xi_ref, cop_ref = self._refs(xi_ref, cop_ref)
        cp = None if cop_prev is None else np.asarray(cop_prev, dtype=float).reshape(2)
        use_prev_h = cp is not None and self.r_rate > 0
        n_ = self.horizon
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        sa = A.shape
        if (skip and not hot and len(sa) == 3 and sa[0] == n_ and sa[2] == 2
                and sa[1] <= self.n_poly_rows and b.shape == sa[:2]):
            sol = self._shortcut(xi0, xi_ref, cop_ref, A, b, cp if use_prev_h else None)
            if sol is not None:
                return sol
        if not (np.isfinite(xi0).all() and np.isfinite(xi_ref).all() and np.isfinite(cop_ref).all()):
            raise SolverError("mpc: non-finite DCM state or reference")
        if cp is not None and not np.isfinite(cp).all():
            raise SolverError("mpc: non-finite cop_prev")
        A, b = self._check_polygons(A, b)
        g = self._gradient(xi0, xi_ref, cop_ref, cp)
        A, b = self._pad(A, b)
        self._C[self._c_rows, self._c_cols] = A.ravel()
        u = b.ravel()
        H = self._H if use_prev_h else self._H_free
        if self._initialised and getattr(self, "_H_used", None) is not H:
            self._hessian_dirty = True
        qp = self._qp
        if not self._initialised:
            qp.init(H, g, None, None, self._C, self._l, u)
            self._initialised = True
        elif self._hessian_dirty:
            qp.update(H=H, g=g, C=self._C, u=u, update_preconditioner=True)
        else:
            qp.update(g=g, C=self._C, u=u)
        self._H_used = H
        self._hessian_dirty = False
        x_ws, z_ws = self._warm_start()
        if x_ws is None:
            qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.solve()
        else:
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
            qp.solve(x_ws, None, z_ws)
        info = qp.results.info
        status = info.status
        x = np.asarray(qp.results.x, dtype=float).copy()
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            self.reset()
            raise SolverError(
                f"mpc: proxsuite returned {status.name} after {info.iter} iterations "
                f"(primal residual {info.pri_res:.2e}); support polygons infeasible or problem ill-posed"
            )
        if not np.isfinite(x).all():
            self.reset()
            raise SolverError("mpc: proxsuite returned a non-finite CoP")
        cop = x.reshape(n_, 2)
        v = _einsum("kmi,ki->km", A, cop)  # (= C x, without the zeros of the block-diagonal C)
        v -= b
        viol = v.item(v.argmax())
        if viol > self.constraint_tol:
            self.reset()
            raise SolverError(f"mpc: solution violates the support polygon by {viol:.2e} m")
        self._x_prev = x
        self._z_prev = np.asarray(qp.results.z, dtype=float).copy()
        # xi_pred and cost on first access (~40 us), from copies of what they depend on
        pending = (_qp_prediction_and_cost, self.Px, self.Hx, self.q, self.s, self.r_rate, xi0.copy(),
                   xi_ref.copy(), cop_ref.copy(), cop.copy(), None if cp is None else cp.copy())
        return MpcSolution._with_pending(cop, int(info.iter), status.name, pending)

    def _cost(self, xi0, xi_ref, cop_ref, cop, cop_prev) -> float:
        xi = self.Px[:, None] * xi0[None, :] + self.Hx @ cop
        return _cost_value(self.q, self.s, self.r_rate, xi, xi_ref, cop, cop_ref, cop_prev)

    def _warm_start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Previous solution shifted by ``warm_start_shift`` stages (last stage repeated)."""
        if self._x_prev is None:
            return None, None
        k = self.warm_start_shift
        x_prev = self._x_prev.reshape(-1)  # (the shortcut stores its (N, 2) CoP)
        if k == 0:
            return x_prev, self._z_prev
        m = self.n_poly_rows
        x = np.concatenate([x_prev[2 * k:], np.tile(x_prev[-2:], k)])
        z = np.concatenate([self._z_prev[m * k:], np.tile(self._z_prev[-m:], k)])
        return x, z
