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
stage k as half-spaces (m rows at most; an all-zero row ``0 p <= 1`` is padding).

QP. With the CoP sequence P (N, 2) (row k = p_k; as one vector z = [p_0x, p_0y, p_1x, ...]) the cost
is J = 1/2 z^T H z + g^T z + const with H = kron(Hs, I_2): both axes share the per-axis Hessian

    Hs = 2 (q Hx^T Hx + s I + r D^T D)      (D the first difference; its first row dropped without cop_prev)

which depends only on (omega, T, N, q, s, r): it and its inverse are built once and rebuilt only when
the weights or omega change. Per axis g = 2 [q Hx^T (Px xi_0 - xi_ref) - s p_ref - r D^T (cop_prev, 0..)].

Unconstrained law (eq. 25): the minimiser P0 = -Hs^{-1} g; in deviations from a dynamically
consistent reference (xi~ = xi - xi_ref, p~ = p - p_ref) with r = 0,

    p~ = -(Hx^T Q Hx + R)^{-1} Hx^T Q Px xi~_0                                      (eq. 25)

Solve. If P0 satisfies every A_k p_k <= b_k it is the QP optimum (the KKT conditions hold with zero
multipliers) and is returned as is (``"UNCONSTRAINED_OPTIMAL"``). Otherwise the constrained QP is
solved by :func:`dual_active_set`, a dual active-set method (Goldfarb-Idnani) that starts from P0
and works on the constraint rows directly, using the structure: the row of stage k touches only
p_k, so with H^-1 = kron(Hs^-1, I_2) the Schur complement C_W H^-1 C_W^T of two rows i, j is
Hs^-1[k_i, k_j] (a_i . a_j), read off the precomputed inverse. It is warm started from the previous
solve's active set (the solve runs every control tick and that set changes little), reusing that
set's inverse Schur complement while Hs and those rows are unchanged, and grows the set a stage
block at a time before single-row steps. ``solver="proxsuite"`` solves the same QP with
proxsuite's dense solver instead (fixed sizes n = 2N, n_in = N m; warm started from the previous
solution), the independent reference of the tests. Long horizons make Hs ill-conditioned
(condition number 10 at 30 stages of 0.02 s, 700 at 60, 3e6 at 120, 1e14 at 240): beyond about
150 stages neither solver is accurate.

Frames and units: world frame, x forward, y left; metres, seconds; omega in 1/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from proxsuite import proxqp

from .errors import ConfigError, SolverError

_INF = 1e20  # proxsuite treats |bound| >= 1e20 as unbounded

# Primal feasibility tolerance of the active-set solver and of the eq. 25 shortcut (m): a CoP may
# cross a polygon edge by this much. The optimum is exact to rounding (1e-16 m at 30 stages, 1e-10 m
# at 120 where Hs has condition number 3e6); 1 nm is far below anything physical.
FEASIBILITY_TOL = 1e-9
# A multiplier above -this counts as >= 0 in the final optimality check (units of J per metre; the
# multipliers of a bound walking state are 0.05-1 at the default weights).
MULTIPLIER_TOL = 1e-9
# Linear dependence, as a squared sine: a candidate row whose Schur complement s = a^T H^-1 a - (what
# the active rows explain) is at most this fraction of a^T H^-1 a depends on the active rows (a pure
# dual step follows); two rows of a stage whose normals make a smaller squared sine are parallel.
# Polygon edges meet at 20-90 degrees (squared sines >= 0.1); rounding makes ~1e-16 of exact ones.
DEPENDENT_TOL = 1e-10
# Block rounds of dual_active_set before its single-row steps: the bound walking states of the
# tests reach their optimum in 3-9 rounds at 30-120 stages (mpc_timing's walk).
MAX_BLOCK_ROUNDS = 12
SOLVERS = ("active_set", "proxsuite")


@dataclass(frozen=True)
class MpcSolution:
    """Result of one MPC solve.

    cop: (N, 2) optimal CoP sequence p_0..p_{N-1} [m]; ``cop[0]`` is the command for this tick.
    xi_pred: (N+1, 2) predicted DCM xi_0..xi_N under ``cop`` [m] (eq. 19).
    iterations: block rounds and Goldfarb-Idnani steps of :func:`dual_active_set` (0: the warm
        start's active set, less rows whose multipliers turned negative, was optimal), or
        proxsuite's iterations; 0 for the shortcut.
    status: ``"UNCONSTRAINED_OPTIMAL"`` (the eq. 25 minimiser satisfies every constraint),
        ``"ACTIVE_SET_SOLVED"`` or ``"PROXQP_SOLVED"``.
    cost: J at the solution (constant terms included).
    n_active: constraint rows active at the solution (0 for the shortcut): rows of the final active
        set, or rows with a positive proxsuite multiplier.
    """

    cop: np.ndarray
    xi_pred: np.ndarray
    iterations: int
    status: str
    cost: float
    n_active: int


@dataclass(frozen=True)
class _UnconstrainedLaw:
    """Hs^-1 and the gains of the unconstrained minimiser (DcmMpc._build_hessian), per axis."""

    hs_inv: np.ndarray  # (N, N)
    k_xi: np.ndarray  # (N, N) on xi_ref - Px xi_0
    k_cop: np.ndarray  # (N, N) on cop_ref
    k_prev: np.ndarray  # (N,) on cop_prev


@dataclass(frozen=True)
class ActiveSetFactor:
    """The inverse Schur complement M^-1 of active rows: it depends on Hs^-1 and the rows' stages and
    normals only (not on the DCM state or the references), so the next solve reuses it while they
    are unchanged (a hot start: most ticks, the solve runs every 5 ms and the polygons move every
    stage period at most)."""

    rows: np.ndarray  # (n,) row indices, sorted
    normals: np.ndarray  # (n, 2) their normals
    hs_inv: np.ndarray  # the Hs^-1 it was built with (the same object)
    m_inv: np.ndarray  # (n, n)

    def fits(self, hs_inv: np.ndarray, normals: np.ndarray, w: np.ndarray) -> bool:
        """Whether this is the factor of rows w of ``normals`` under ``hs_inv``."""
        return (hs_inv is self.hs_inv and w.shape == self.rows.shape and bool((w == self.rows).all())
                and bool((normals[w] == self.normals).all()))


@dataclass(frozen=True)
class ActiveSetResult:
    """Result of :func:`dual_active_set`: the optimum, its active rows and their multipliers."""

    cop: np.ndarray  # (N, 2)
    active: np.ndarray  # (n_active,) active rows, indices into A.reshape(-1, 2): stage i // m, row i % m
    multipliers: np.ndarray  # (n_active,) >= 0
    iterations: int  # block rounds and Goldfarb-Idnani steps
    factor: ActiveSetFactor | None  # of the active rows (None if there are none)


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
    zero = (A[:, :, 0] == 0.0) & (A[:, :, 1] == 0.0)
    if zero.any():
        if (b[zero] < 0.0).any():
            raise SolverError("polygon: a zero row with a negative bound (0 <= b < 0) makes the QP infeasible")
        real = ~zero
        if not real.any(axis=1).all():
            raise SolverError("polygon: a stage has no support-polygon rows")
        first = np.argmax(real, axis=1)
        idx = np.arange(n_)
        A = np.where(zero[:, :, None], A[idx, first][:, None, :], A)
        b = np.where(zero, (b[idx, first] + 1.0)[:, None], b)
    return A, b


def stage_slack(A: np.ndarray, b: np.ndarray, cop: np.ndarray) -> np.ndarray:
    """A_k p_k - b_k (N, m) of a CoP sequence cop (N, 2): <= 0 inside every stage polygon."""
    return (A @ cop[:, :, None])[:, :, 0] - b


class _StageRows:
    """The constraint rows of a stage-wise QP (see :func:`dual_active_set`) and the maps of an
    active set: row i is ``A.reshape(-1, 2)[i]`` of stage i // m."""

    def __init__(self, hs_inv: np.ndarray, cop0: np.ndarray, A: np.ndarray, b: np.ndarray,
                 slack0: np.ndarray | None = None) -> None:
        self.n, self.m = A.shape[:2]
        self.A, self.b = A, b
        self.hs_inv, self.cop0 = hs_inv, cop0
        self.normals = A.reshape(-1, 2)
        self.v0 = self.slack(cop0) if slack0 is None else slack0.ravel()  # every row's slack at P0

    def stage(self, w):
        """Stage of rows w."""
        return w // self.m

    def slack(self, cop: np.ndarray) -> np.ndarray:
        """A_i p_{k_i} - b_i of every row (n m,)."""
        return stage_slack(self.A, self.b, cop).ravel()

    def violation(self, cop: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, int]:
        """Every row's slack at cop, -inf on the active rows w (on their edges up to rounding), and
        the most violated row."""
        v = self.slack(cop)
        v[w] = -np.inf
        return v, int(v.argmax())

    def schur(self, w: np.ndarray) -> np.ndarray:
        """C_W H^-1 C_W^T of rows w: M_ij = Hs^-1[k_i, k_j] (a_i . a_j)."""
        k, a = self.stage(w), self.normals[w]
        return self.hs_inv.take(k, axis=0).take(k, axis=1) * (a @ a.T)

    def primal(self, w: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """P = P0 - H^-1 C_W^T lam, per axis (N, 2)."""
        return self.cop0 - self.hs_inv.take(self.stage(w), axis=1) @ (lam[:, None] * self.normals[w])

    def independent(self, w: np.ndarray, M: np.ndarray) -> bool:
        """Whether rows w (sorted, nonzero normals) with Schur complement M are linearly independent:
        C is block diagonal, so iff no stage has three of them and a stage's two are not parallel,
        their squared sine 1 - M_12^2 / (M_11 M_22) at least DEPENDENT_TOL (M_ij = Hs^-1[k, k]
        (a_i . a_j) within a stage). A subset of independent rows is independent."""
        k = self.stage(w)
        pair = k[1:] == k[:-1]
        if not pair.any():
            return True
        if (pair[1:] & pair[:-1]).any():
            return False
        d, off = M.diagonal(), M.diagonal(1)
        return bool((off[pair] ** 2 <= (1.0 - DEPENDENT_TOL) * d[:-1][pair] * d[1:][pair]).all())

    def factor(self, w: np.ndarray, M: np.ndarray) -> ActiveSetFactor:
        return ActiveSetFactor(w, self.normals[w], self.hs_inv, np.linalg.inv(M))

    def equality_start(self, w: np.ndarray, factor: ActiveSetFactor | None = None):
        """A valid dual start from rows w (sorted, unique): the optimum with w's rows as equalities,
        lam = M^-1 (A_W P0 - b_W), after dropping the rows whose multipliers are negative (and
        solving again) until none is: (rows, lam, their factor); None if w's rows are linearly
        dependent. Zero-normal rows (padding) are left out. ``factor``: w's, if known."""
        if factor is not None and factor.fits(self.hs_inv, self.normals, w):
            lam = factor.m_inv @ self.v0[w]
            if (lam >= 0.0).all():
                return w, lam, factor
        M = self.schur(w)
        real = M.diagonal() > 0.0  # zero-normal (padding) rows never bind: left out
        if not real.all():
            w, M = w[real], M[real][:, real]
        if not self.independent(w, M):
            return None
        while len(w):
            f = self.factor(w, M)
            lam = f.m_inv @ self.v0[w]
            keep = lam >= 0.0
            if keep.all():
                return w, lam, f
            w, M = w[keep], M[keep][:, keep]
        return w, np.empty(0), None

    def most_violated_per_stage(self, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The most violated row (slack v, with v = -inf on w) of each stage that has a violated row
        and fewer than two rows in w (a third row of a stage would depend on two: the CoP is 2-D),
        as sorted row indices. (A violated zero-normal row, an infeasible 0 p <= b < 0, is left out
        by equality_start and reported by the single-row steps.)"""
        v = v.reshape(self.n, self.m)
        row = v.argmax(axis=1)
        stages = np.arange(self.n)
        pick = (v[stages, row] > FEASIBILITY_TOL) & (np.bincount(self.stage(w), minlength=self.n) < 2)
        return stages[pick] * self.m + row[pick]


def dual_active_set(
    hs_inv: np.ndarray,
    cop0: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    guess: np.ndarray | None = None,
    max_iter: int = 1000,
    block_rounds: int | None = None,
    slack0: np.ndarray | None = None,
    factor: ActiveSetFactor | None = None,
) -> ActiveSetResult:
    """Minimise 1/2 (z - z0)^T H (z - z0) subject to A_k p_k <= b_k, H = kron(Hs, I_2).

    cop0 (N, 2) is the unconstrained minimiser z0, hs_inv = Hs^-1 (N, N), A (N, m, 2), b (N, m);
    row i is A.reshape(-1, 2)[i], of stage k_i = i // m. With active rows W (normals a_i,
    multipliers lam_i >= 0) the primal point and the rows' Schur complement C_W H^-1 C_W^T are

        P = P0 - sum_i lam_i Hs^-1[:, k_i] a_i^T,        M_ij = Hs^-1[k_i, k_j] (a_i . a_j),

    and keeping W's rows on their edges fixes lam = M^-1 (A_W P0 - b_W). A dual method: every
    iterate is such an optimum with lam >= 0 (a "valid start"), the primal constraints are met last.

    1. Start from the guess (e.g. the previous tick's active set; none: W empty, P = P0), made valid
       by dropping the rows with negative multipliers; a linearly dependent guess is ignored.
       (Zero-normal rows never bind: no valid step adds them; the guess's are left out.)
    2. Block rounds (at most ``block_rounds``, default MAX_BLOCK_ROUNDS): add the most violated row
       of every violated stage at once, make the set valid again as in 1. The active set of a
       walking MPC grows stage by stage along the horizon; rounds reach it in 3-9 solves where
       single-row steps take one per row (12-130 measured). They stop when nothing is violated, or
       when a round does not change W.
    3. Goldfarb and Idnani's method (Math. Programming 27, 1983) from there: take the most violated
       row p and raise its multiplier, moving P so that W's rows stay on their edges, until p's
       edge is reached (p joins W) or a multiplier of W reaches 0 first (that row leaves W); the
       dual objective rises at every step, so this ends, at the optimum or with a proof of
       infeasibility (a violated row that no multiplier can lift: raises SolverError).
    4. Steps of 3 update P and lam incrementally: after them the result is recomputed from W alone
       and checked (primal feasibility, lam >= 0). Every iterate of 1 and 2 is so computed from its
       sorted rows, lam = M^-1 (A_W P0 - b_W): the same set gives the same bits, whatever the path.

    max_iter: budget of iterations (block rounds and Goldfarb-Idnani steps); exceeding it raises
    SolverError (deterministic: a count, not a time). slack0: ``stage_slack(A, b, cop0)`` if the
    caller has it. factor: the guess's :class:`ActiveSetFactor` (e.g. the previous result's), used
    if it still fits; the result carries its own active set's. Multipliers are computed as
    M^-1 (A_W P0 - b_W) with M^-1 from ``np.linalg.inv``, whether the factor is reused or not.
    """
    rows = _StageRows(hs_inv, cop0, A, b, slack0)
    start = None if guess is None or len(guess) == 0 else rows.equality_start(guess, factor)  # 1.
    w, lam, factor = start if start is not None else (np.empty(0, dtype=int), np.empty(0), None)
    cop = rows.primal(w, lam)
    v, p = rows.violation(cop, w)
    iterations = 0

    def count() -> None:
        nonlocal iterations
        iterations += 1
        if iterations > max_iter:
            raise SolverError(f"mpc: the active-set QP did not converge within max_iter={max_iter} iterations")

    for _ in range(MAX_BLOCK_ROUNDS if block_rounds is None else block_rounds):  # 2. block rounds
        if v[p] <= FEASIBILITY_TOL:
            break
        count()
        new = rows.most_violated_per_stage(v, w)
        grown = rows.equality_start(np.sort(np.concatenate([w, new])))  # (disjoint: v[w] = -inf)
        if grown is None or np.array_equal(grown[0], w):
            break
        w, lam, factor = grown
        cop = rows.primal(w, lam)
        v, p = rows.violation(cop, w)
    steps = 0
    while v[p] > FEASIBILITY_TOL:  # 3. Goldfarb-Idnani steps
        cop, w, lam = _add_row(rows, p, v[p], cop, w, lam, count)
        v, p = rows.violation(cop, w)
        steps += 1
    if steps:  # 4. the optimum from its active set alone (sorted: the same set, the same bits)
        w = np.sort(w)
        factor = rows.factor(w, rows.schur(w))
        lam = factor.m_inv @ rows.v0[w]
        cop = rows.primal(w, lam)
        viol = float(rows.slack(cop).max())
        if viol > FEASIBILITY_TOL or lam.min() < -MULTIPLIER_TOL:
            raise SolverError(
                f"mpc: the active-set QP failed its optimality check (violation {viol:.2e} m, least "
                f"multiplier {lam.min():.2e}); ill-conditioned horizon or polygons"
            )
    return ActiveSetResult(cop, w, lam, iterations, factor)


def _add_row(rows: _StageRows, p: int, v_p: float, cop, w, lam, count):
    """One Goldfarb-Idnani addition of the violated row p (slack v_p > 0): (cop, w, lam) after it.

    Raising p's multiplier t moves lam_W by -r t, r = M_WW^-1 M_Wp, and p's slack by -s t with
    s = M_pp - M_pW r (s = 0: p depends on W's rows, a pure dual step). The step is the shorter of
    the full step v_p / s and the first multiplier of W reaching 0 (that row is dropped and the
    step repeated)."""
    a_p, k_p = rows.normals[p], rows.stage(p)
    hs_inv = rows.hs_inv
    m_pp = hs_inv[k_p, k_p] * (a_p @ a_p)
    lam_p = 0.0
    while True:
        count()
        m_wp = hs_inv[rows.stage(w), k_p] * (rows.normals[w] @ a_p)
        r = np.linalg.solve(rows.schur(w), m_wp) if len(w) else m_wp
        s = m_pp - m_wp @ r
        t_full = v_p / s if s > DEPENDENT_TOL * m_pp else np.inf
        shrink = r > 0.0
        ratios = np.where(shrink, lam, np.inf) / np.where(shrink, r, 1.0)
        drop = int(ratios.argmin()) if len(w) else -1
        t_drop = ratios[drop] if len(w) else np.inf
        if t_full == np.inf and t_drop == np.inf:
            raise SolverError(
                f"mpc: infeasible QP: the support polygon of stage {k_p} cannot be met with the "
                f"others (its row {p % rows.m} stays violated by {v_p:.3g} m)"
            )
        t = min(t_full, t_drop)
        if t_full < np.inf:  # a primal step (none for a row dependent on W)
            cop = cop + t * (hs_inv[:, rows.stage(w)] @ (r[:, None] * rows.normals[w]) - np.outer(hs_inv[:, k_p], a_p))
        lam = lam - t * r
        lam_p += t
        v_p -= t * s
        if t_full <= t_drop:
            return cop, np.append(w, p), np.append(lam, lam_p)
        w, lam = np.delete(w, drop), np.delete(lam, drop)


class DcmMpc:
    """Receding-horizon DCM tracking MPC with support-polygon CoP constraints (eqs. 15-25).

    Args:
        omega: LIPM natural frequency sqrt(g / z_c) [1/s].
        dt: MPC sampling period T [s] (e.g. 0.02-0.05).
        horizon: number of stages N (e.g. 20-40).
        q: DCM tracking weight (Q = q I) [1/m^2].
        s: CoP-to-reference weight (R = s I) [1/m^2].
        r_rate: optional CoP-rate weight [1/m^2]; 0 disables it.
        n_poly_rows: most half-space rows m per stage; shorter A, b are accepted (and padded for
            proxsuite's fixed-size problem).
        eps_abs: proxsuite absolute tolerance (``solver="proxsuite"``).
        max_iter: iteration budget: block rounds and steps of :func:`dual_active_set`, or
            proxsuite's iterations; exceeding it raises SolverError.
        constraint_tol: a proxsuite CoP violating A p <= b by more than this [m] raises SolverError.
        skip_qp_when_inactive: if the unconstrained minimiser (eq. 25 generalised) already satisfies
            all polygon constraints it is returned as is (it is then the exact QP optimum, status
            ``"UNCONSTRAINED_OPTIMAL"``, 0 iterations) and no QP is solved.
        warm_start_shift: stages the previous solution is shifted by for the warm start: 1 when
            solve() is called once per MPC period dt, 0 when it is called faster than that.
        solver: ``"active_set"`` (:func:`dual_active_set`, warm started from the previous active
            set) or ``"proxsuite"`` (proxsuite's dense QP, the reference).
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
        solver: str = "active_set",
    ) -> None:
        if not (np.isfinite(omega) and omega > 0):
            raise ConfigError(f"mpc: omega must be finite and > 0, got {omega}")
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"mpc: dt must be finite and > 0, got {dt}")
        if int(horizon) != horizon or horizon < 1:
            raise ConfigError(f"mpc: horizon must be a positive integer, got {horizon}")
        if int(n_poly_rows) != n_poly_rows or n_poly_rows < 3:
            raise ConfigError(f"mpc: n_poly_rows must be an integer >= 3, got {n_poly_rows}")
        if int(warm_start_shift) != warm_start_shift or not 0 <= warm_start_shift <= horizon:
            raise ConfigError(f"mpc: warm_start_shift must be an integer in [0, horizon], got {warm_start_shift}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ConfigError(f"mpc: max_iter must be a positive integer, got {max_iter}")
        if solver not in SOLVERS:
            raise ConfigError(f"mpc: solver must be one of {SOLVERS}, got {solver!r}")
        self.dt = float(dt)
        self.horizon = int(horizon)
        self.n_poly_rows = int(n_poly_rows)
        self.eps_abs = float(eps_abs)
        self.max_iter = int(max_iter)
        self.constraint_tol = float(constraint_tol)
        self.skip_qp_when_inactive = bool(skip_qp_when_inactive)
        self.warm_start_shift = int(warm_start_shift)
        self.solver = solver
        self.omega = float(omega)
        self.q = float(q)
        self.s = float(s)
        self.r_rate = float(r_rate)
        self._check_weights()
        self._qp: proxqp.dense.QP | None = None  # built on the first proxsuite solve
        self.reset()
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
        """Per-axis Hessians with and without cop_prev (the rate term's first row), their inverses,
        and the unconstrained minimiser -Hs^-1 g as gains on the inputs (eq. 25 generalised):

            P0 = K_xi (xi_ref - Px xi_0) + K_cop cop_ref + k_prev cop_prev^T,
            K_xi = 2 q Hs^-1 Hx^T,  K_cop = 2 s Hs^-1,  k_prev = 2 r Hs^-1[:, 0].
        """
        base = self.q * self.Hx.T @ self.Hx + self.s * np.eye(self.horizon)
        d0 = self._D[1:]  # without cop_prev the rate term's first row is dropped (no pull of p_0 to 0)
        self._Hs = 2.0 * (base + self.r_rate * self._D.T @ self._D)
        self._Hs_free = 2.0 * (base + self.r_rate * d0.T @ d0)
        if np.linalg.eigvalsh(self._Hs_free).min() <= 1e-12:
            raise ConfigError("mpc: Hessian is not positive definite; raise s or q")
        self._Hs_inv = np.linalg.inv(self._Hs)
        self._Hs_free_inv = np.linalg.inv(self._Hs_free)
        self._laws = {
            with_prev: _UnconstrainedLaw(hs_inv, 2.0 * self.q * hs_inv @ self.Hx.T, 2.0 * self.s * hs_inv,
                                         2.0 * self.r_rate * hs_inv[:, 0])
            for with_prev, hs_inv in ((False, self._Hs_free_inv), (True, self._Hs_inv))
        }
        self._qp_hessian = None  # proxsuite's H is set again on its next solve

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
        self._active: tuple | None = None  # the last optimum's active rows, m and ActiveSetFactor
        self._x_prev: np.ndarray | None = None  # proxsuite's last primal (2N,) and dual (N m,)
        self._z_prev: np.ndarray | None = None

    # ------------------------------------------------------------------ helpers
    def predict(self, xi0: np.ndarray, cop: np.ndarray) -> np.ndarray:
        """DCM xi_0..xi_N (N+1, 2) under a CoP sequence cop (N, 2) (eq. 19)."""
        xi0 = np.asarray(xi0, dtype=float).reshape(2)
        cop = np.asarray(cop, dtype=float).reshape(self.horizon, 2)
        return self._predict(xi0, cop)

    def _predict(self, xi0: np.ndarray, cop: np.ndarray) -> np.ndarray:
        return np.concatenate([xi0[None], self.Px[:, None] * xi0 + self.Hx @ cop])

    def cost(self, xi0, xi_ref, cop_ref, cop, cop_prev=None) -> float:
        """J (constant terms included) of a CoP sequence cop (N, 2)."""
        xi0, xi_ref, cop_ref, cop_prev = self._check_state(xi0, xi_ref, cop_ref, cop_prev)
        cop = np.asarray(cop, dtype=float).reshape(self.horizon, 2)
        return self._cost(self._predict(xi0, cop)[1:], xi_ref, cop_ref, cop, cop_prev)

    def _cost(self, xi, xi_ref, cop_ref, cop, cop_prev) -> float:
        e_xi, e_cop = xi - xi_ref, cop - cop_ref
        j = self.q * np.vdot(e_xi, e_xi) + self.s * np.vdot(e_cop, e_cop)
        if self.r_rate > 0:
            rate = np.diff(cop, axis=0)
            j += self.r_rate * np.vdot(rate, rate)
            if cop_prev is not None:
                j += self.r_rate * np.vdot(cop[0] - cop_prev, cop[0] - cop_prev)
        return float(j)

    def _check_state(self, xi0, xi_ref, cop_ref, cop_prev, finite_checked: bool = False):
        """xi0 (2,), xi_ref_1..N (N, 2), cop_ref (N, 2), cop_prev (2,) or None as float arrays;
        ``finite_checked``: the caller tests finiteness itself (:meth:`solve`: once, on a result
        that every input reaches)."""
        n_ = self.horizon
        xi0 = np.asarray(xi0, dtype=float)
        xi_ref = np.asarray(xi_ref, dtype=float)
        cop_ref = np.asarray(cop_ref, dtype=float)
        if xi0.shape != (2,):
            raise SolverError(f"mpc: xi0 must have shape (2,), got {xi0.shape}")
        if xi_ref.shape == (n_ + 1, 2):
            xi_ref = xi_ref[1:]
        elif xi_ref.shape != (n_, 2):
            raise SolverError(f"mpc: xi_ref must have shape ({n_ + 1}, 2) or ({n_}, 2), got {xi_ref.shape}")
        if cop_ref.shape != (n_, 2):
            raise SolverError(f"mpc: cop_ref must have shape ({n_}, 2), got {cop_ref.shape}")
        if cop_prev is not None:
            cop_prev = np.asarray(cop_prev, dtype=float).reshape(2)
        if not finite_checked:
            self._check_finite(xi0, xi_ref, cop_ref, cop_prev)
        return xi0, xi_ref, cop_ref, cop_prev

    @staticmethod
    def _check_finite(xi0, xi_ref, cop_ref, cop_prev, A=None, b=None) -> None:
        """SolverError naming the first non-finite input."""
        if not (np.isfinite(xi0).all() and np.isfinite(xi_ref).all() and np.isfinite(cop_ref).all()):
            raise SolverError("mpc: non-finite DCM state or reference")
        if cop_prev is not None and not np.isfinite(cop_prev).all():
            raise SolverError("mpc: non-finite cop_prev")
        if A is not None and not (np.isfinite(A).all() and np.isfinite(b).all()):
            raise SolverError("mpc: non-finite support polygon (A, b)")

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
        return A, b

    def _uses_prev(self, cop_prev) -> bool:
        return cop_prev is not None and self.r_rate > 0

    def _gradient(self, xi0, xi_ref, cop_ref, cop_prev) -> np.ndarray:
        """Per-axis gradient g (N, 2) of J at P = 0 (module docstring)."""
        g = (2.0 * self.q) * (self.Hx.T @ (self.Px[:, None] * xi0 - xi_ref)) - (2.0 * self.s) * cop_ref
        if self._uses_prev(cop_prev):
            g[0] -= 2.0 * self.r_rate * cop_prev
        return g

    def _law(self, cop_prev) -> "_UnconstrainedLaw":
        return self._laws[self._uses_prev(cop_prev)]

    def _unconstrained(self, free, xi_ref, cop_ref, cop_prev) -> np.ndarray:
        """P0 (N, 2) from the free response Px xi_0 (N, 2) (see _build_hessian)."""
        law = self._law(cop_prev)
        cop0 = law.k_xi @ (xi_ref - free) + law.k_cop @ cop_ref
        if self._uses_prev(cop_prev):
            cop0 += np.outer(law.k_prev, cop_prev)
        return cop0

    def unconstrained(self, xi0, xi_ref, cop_ref, cop_prev=None) -> np.ndarray:
        """Minimiser of J without constraints (N, 2): the closed form behind eq. 25.

        With xi_ref consistent with cop_ref and r_rate = 0 this equals
        ``cop_ref + unconstrained_gain(...)[:, None] * (xi0 - xi_ref_0)`` (eq. 25).
        """
        xi0, xi_ref, cop_ref, cop_prev = self._check_state(xi0, xi_ref, cop_ref, cop_prev)
        return self._unconstrained(self.Px[:, None] * xi0, xi_ref, cop_ref, cop_prev)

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

        Raises SolverError if the inputs are non-finite or misshapen, the QP is infeasible, or the
        solver fails (iteration budget, failed optimality check).
        """
        xi0, xi_ref, cop_ref, cop_prev = self._check_state(xi0, xi_ref, cop_ref, cop_prev, finite_checked=True)
        A, b = self._check_polygons(A, b)
        with np.errstate(invalid="ignore", over="ignore"):  # a non-finite input reaches the test below
            free = self.Px[:, None] * xi0  # the DCM's response to xi0 alone (eq. 19 with P = 0)
            cop0 = self._unconstrained(free, xi_ref, cop_ref, cop_prev)
            slack0 = stage_slack(A, b, cop0)
        if not np.isfinite(slack0).all():  # every input reaches it (A's zero rows too: 0 * nan)
            self._check_finite(xi0, xi_ref, cop_ref, cop_prev, A, b)
            raise SolverError("mpc: the unconstrained CoP sequence overflowed")
        if self.skip_qp_when_inactive and slack0.max() <= FEASIBILITY_TOL:  # eq. 25 is the optimum
            self.reset()
            self._x_prev = cop0.ravel()  # proxsuite's warm start: this point, zero multipliers
            cop, iterations, status, n_active = cop0, 0, "UNCONSTRAINED_OPTIMAL", 0
        elif self.solver == "active_set":
            guess, factor = self._warm_start(A.shape[1])
            res = dual_active_set(self._law(cop_prev).hs_inv, cop0, A, b, guess, self.max_iter, slack0=slack0,
                                  factor=factor)
            self._active = (res.active, A.shape[1], res.factor)
            cop, iterations, status, n_active = res.cop, res.iterations, "ACTIVE_SET_SOLVED", len(res.active)
        else:
            cop, iterations, n_active = self._solve_proxsuite(xi0, xi_ref, cop_ref, A, b, cop_prev)
            status = "PROXQP_SOLVED"
        xi_pred = np.concatenate([xi0[None], free + self.Hx @ cop])
        cost = self._cost(xi_pred[1:], xi_ref, cop_ref, cop, cop_prev)
        return MpcSolution(cop, xi_pred, iterations, status, cost, n_active)

    def _warm_start(self, m: int) -> tuple[np.ndarray | None, ActiveSetFactor | None]:
        """The previous active rows moved ``warm_start_shift`` stages earlier (stage 0's dropped), as
        sorted row indices of polygons with m rows a stage (none if m changed), and their factor
        (unshifted only: Hs^-1 differs between stages)."""
        if self._active is None or self._active[1] != m:
            return None, None
        rows, _, factor = self._active
        if self.warm_start_shift == 0:
            return rows, factor
        rows = rows - self.warm_start_shift * m
        return rows[rows >= 0], None

    def _solve_proxsuite(self, xi0, xi_ref, cop_ref, A, b, cop_prev) -> tuple[np.ndarray, int, int]:
        """The QP with proxsuite's dense solver: (cop, iterations, rows with a positive multiplier)."""
        n_, m = self.horizon, self.n_poly_rows
        A, b = pad_polygons(A, b, m)
        C = np.zeros((n_ * m, 2 * n_))  # block diagonal: stage k's rows act on columns 2k, 2k+1
        for i in range(2):
            C[np.arange(n_ * m), 2 * np.repeat(np.arange(n_), m) + i] = A[:, :, i].ravel()
        H = np.kron(self._Hs if self._uses_prev(cop_prev) else self._Hs_free, np.eye(2))
        g = self._gradient(xi0, xi_ref, cop_ref, cop_prev).ravel()
        u, low = b.ravel(), np.full(n_ * m, -_INF)
        if self._qp is None:
            self._qp = proxqp.dense.QP(2 * n_, 0, n_ * m)
            self._qp.settings.eps_abs = self.eps_abs
            self._qp.settings.eps_rel = 0.0
            self._qp.settings.max_iter = self.max_iter
            self._qp.init(H, g, None, None, C, low, u)
        elif self._qp_hessian is None or not np.array_equal(self._qp_hessian, H):
            self._qp.update(H=H, g=g, C=C, u=u, update_preconditioner=True)
        else:
            self._qp.update(g=g, C=C, u=u)
        self._qp_hessian = H
        if self._x_prev is None:
            self._qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
            self._qp.solve()
        else:
            x_ws, z_ws = self._proxsuite_warm_start()
            self._qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
            self._qp.solve(x_ws, None, z_ws)
        info = self._qp.results.info
        x = np.array(self._qp.results.x, dtype=float)
        if info.status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            self.reset()
            raise SolverError(
                f"mpc: proxsuite returned {info.status.name} after {info.iter} iterations "
                f"(primal residual {info.pri_res:.2e}); support polygons infeasible or problem ill-posed"
            )
        if not np.isfinite(x).all():
            self.reset()
            raise SolverError("mpc: proxsuite returned a non-finite CoP")
        cop = x.reshape(n_, 2)
        viol = float(stage_slack(A, b, cop).max())
        if viol > self.constraint_tol:
            self.reset()
            raise SolverError(f"mpc: solution violates the support polygon by {viol:.2e} m")
        z = np.array(self._qp.results.z, dtype=float)
        self._x_prev, self._z_prev = x, z
        return cop, int(info.iter), int(np.sum(z > self.eps_abs))

    def _proxsuite_warm_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Previous primal and dual shifted by ``warm_start_shift`` stages (last stage repeated)."""
        k, m = self.warm_start_shift, self.n_poly_rows
        x = self._x_prev
        z = np.zeros(self.horizon * m) if self._z_prev is None else self._z_prev
        if k == 0:
            return x, z
        return (np.concatenate([x[2 * k:], np.tile(x[-2:], k)]),
                np.concatenate([z[m * k:], np.tile(z[-m:], k)]))
