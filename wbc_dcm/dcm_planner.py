"""DCM reference: backward recursion of the exponential solution (eqs. 8-10) + Hermite DSP (eqs. 12-14).

Given per-step CoP references ``r_i`` and step durations ``t_i^step`` (instant-transfer model, see
:mod:`wbc_dcm.footsteps`):

- end-of-step DCMs by the backward recursion of eq. 9::

      xi_eos[M-1] = xi_eos[M-2] = r[M-1]              (the plan ends standing on r[M-1])
      xi_eos[i-1] = r[i] + exp(-omega t_i^step) (xi_eos[i] - r[i])

- in single support, eq. 10: ``xi(t) = r_i + exp(omega (t - step_t1[i])) (xi_eos[i] - r_i)``;
- in each double-support window ``[t_a, t_b]`` straddling a step boundary, the cubic Hermite segment
  of eqs. 12-14 matching position and velocity of eq. 10 at both ends, so the DCM is C1 and the CoP
  ``p = xi - xi_dot / omega`` (eq. 11) is continuous (no instant transfer). The first window starts
  at rest (``xi = r_0``, ``xi_dot = 0``);
- the CoM from ``c_dot = omega (xi - c)``, in closed form.

Everything is evaluated in closed form at any time ``t`` (scalars or arrays). Internally the time
line is cut into pieces on which ``xi(t) = P(t - t_s) + d exp(omega (t - T))`` with ``P`` a cubic:
exponential pieces have ``P = r``, Hermite pieces ``d = 0``. On such a piece the CoM is
``c = P - P'/w + P''/w^2 - P'''/w^3 + d/2 exp(w (t - T)) + K exp(-w (t - t_s))`` with ``K`` from
continuity, so the CoM is exact too.

:func:`replan` rebuilds the reference from the current time, the measured DCM and the (possibly
adapted) remaining CoPs and durations: the recursion above, plus the measured offset
``xi_meas - xi_plan(t)`` fading out with a Hermite weight (1 at ``t``, 0 with zero slope after
``converge`` seconds). From the plan's own state it reproduces the plan exactly.

Units SI, world x-y; arrays ``(K, 2)``.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from .errors import PlanError
from .lipm import _F64, _einsum
_XI, _XID = (slice(None), slice(0, 2)), (slice(None), slice(2, 4))  # columns of dcm_grid's result
_WIDE = 4  # dcm_grid: a sorted grid spanning up to this many (refined) pieces takes one matmul
_EXP_MAX = 700.0  # exp() overflows above ~709


@dataclass
class DcmPlan:
    """A DCM / CoP / CoM reference in closed form. Build it with :func:`plan_dcm` or :func:`replan`.

    Attributes (M steps, B blend windows, S pieces):
        omega: LIPM natural frequency (1/s).
        cops: (M, 2) CoP reference ``r_i`` of each step (eq. 9).
        step_t0, step_t1: (M,) start and end of each step, ``inf`` for the last.
        xi_eos: (M, 2) end-of-step DCM (eq. 9).
        blend: (B, 2) the DSP windows shaped by eqs. 12-14.
    """

    omega: float
    cops: np.ndarray
    step_t0: np.ndarray
    step_t1: np.ndarray
    xi_eos: np.ndarray
    blend: np.ndarray
    _ts: np.ndarray  # (S,) piece start times
    _poly: np.ndarray  # (S, 4, 2) cubic coefficients in tau = t - ts
    _d: np.ndarray  # (S, 2) exponential amplitude
    _T: np.ndarray  # (S,) exponential reference time
    _K: np.ndarray | None = None  # (S, 2) CoM homogeneous term, None if no CoM initial state
    _off: tuple | None = None  # (t0, Tc, delta (2,)): measured offset fading out (replan)
    _ev: "_EvalTables | None" = field(default=None, init=False, repr=False, compare=False)

    # -- evaluation ------------------------------------------------------------------------
    # dcm()/com() run every control tick (a 31-point horizon grid and a scalar), where numpy's
    # per-call overhead (~1 us a call) dominates: the grid path is a dozen whole-array ops and one
    # small matmul, the scalar paths are plain Python floats. Both use tables built on first use
    # from the piece arrays (treated as immutable) and rebuilt when _K or _off is reassigned
    # (replan sets them after construction).
    def _piece(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._ts, t, side="right") - 1, 0, len(self._ts) - 1)

    def _tables(self) -> "_EvalTables":
        ev = self._ev
        if ev is None or ev.off is not self._off or ev.K is not self._K:
            ev = self._ev = _EvalTables(self)
        return ev

    def dcm(self, t) -> tuple[np.ndarray, np.ndarray]:
        """DCM ``xi`` and its rate ``xi_dot`` at time(s) ``t``: arrays (2,) or (K, 2)."""
        ev = self._tables()
        if type(t) is np.ndarray and t.ndim == 1 and t.dtype == _F64:  # the controller's horizon grid
            out = ev.dcm_grid(t)
            return out[_XI], out[_XID]
        if type(t) is float or type(t) is int:
            x, y, vx, vy = ev.dcm_scalar(float(t))
            return np.array((x, y)), np.array((vx, vy))
        ta = np.asarray(t, dtype=float)
        if ta.ndim == 0:
            x, y, vx, vy = ev.dcm_scalar(float(ta))
            return np.array((x, y)), np.array((vx, vy))
        if ta.ndim != 1:
            ta = ta.ravel()  # (the result is (K, 2) for any non-scalar t, as before)
        out = ev.dcm_grid(ta)
        return out[_XI], out[_XID]

    def dcm_at(self, t: float) -> tuple[float, float, float, float]:
        """``xi_x, xi_y, xid_x, xid_y`` at one time ``t`` as Python floats (:meth:`dcm`'s values)."""
        return self._tables().dcm_scalar(float(t))

    def com_at(self, t: float) -> tuple[float, float, float, float]:
        """``c_x, c_y, cdot_x, cdot_y`` at one time ``t`` as Python floats (:meth:`com`'s values)."""
        if self._K is None:
            raise PlanError("this plan was replanned without a CoM state: pass com= to replan()")
        return self._tables().com_scalar(float(t))

    def cop(self, t) -> np.ndarray:
        """CoP reference ``p = xi - xi_dot / omega`` (eq. 11)."""
        xi, xid = self.dcm(t)
        return xi - xid / self.omega

    def com(self, t) -> tuple[np.ndarray, np.ndarray]:
        """CoM position and velocity (x-y) from ``c_dot = omega (xi - c)`` in closed form."""
        if self._K is None:
            raise PlanError("this plan was replanned without a CoM state: pass com= to replan()")
        ev = self._tables()
        if type(t) is float or type(t) is int or np.ndim(t) == 0:
            cx, cy, vx, vy = ev.com_scalar(float(t))
            return np.array((cx, cy)), np.array((vx, vy))
        ta = np.asarray(t, dtype=float)
        tt = np.atleast_1d(ta)
        j = self._piece(tt)
        c = self._com_particular(j, tt) + np.exp(-self.omega * (tt - self._ts[j]))[:, None] * self._K[j]
        if self._off is not None:
            c = c + self._fade(tt)[2][:, None] * self._off[2]
        xi, _ = self.dcm(tt)
        v = self.omega * (xi - c)
        return c, v

    def _fade(self, tt: np.ndarray):
        """Offset weight ``h`` (Hermite, 1 -> 0 with zero slopes over ``[t0, t0 + Tc]``), its rate, and
        ``g``, the CoM's share: ``g_dot = omega (h - g)``, ``g(t0) = 0``."""
        t0, Tc, _ = self._off
        w = self.omega
        u = np.clip(tt - t0, 0.0, None)
        sv = np.clip(u / Tc, 0.0, 1.0)
        h = (2 * sv - 3) * sv * sv + 1
        hd = np.where(u < Tc, (6 * sv * sv - 6 * sv) / Tc, 0.0)
        a = Tc * w

        def part(x):  # particular solution h - h1/w + h2/w^2 - h3/w^3 (hk: k-th derivative), x = u/Tc
            return (2 * x - 3) * x * x + 1 - (6 * x * x - 6 * x) / a + (12 * x - 6) / a**2 - 12 / a**3

        g0 = part(0.0)
        gT = part(1.0) - g0 * math.exp(-w * Tc)
        g = np.where(u < Tc, part(sv) - g0 * np.exp(-w * np.minimum(u, Tc)), gT * np.exp(-w * (u - Tc)))
        return h, hd, g

    def _com_particular(self, j: np.ndarray, tt: np.ndarray) -> np.ndarray:
        w = self.omega
        tau = (tt - self._ts[j])[:, None]
        a3, a2, a1, a0 = (self._poly[j][:, i] for i in range(4))
        P = ((a3 * tau + a2) * tau + a1) * tau + a0
        P1 = (3 * a3 * tau + 2 * a2) * tau + a1
        P2 = 6 * a3 * tau + 2 * a2
        P3 = 6 * a3
        e = np.exp(w * (tt - self._T[j]))[:, None] * self._d[j]
        return P - P1 / w + P2 / w**2 - P3 / w**3 + 0.5 * e

    def _init_com(self, c0: np.ndarray) -> None:
        """Set the CoM homogeneous terms so the CoM is continuous and starts at ``c0``."""
        S = len(self._ts)
        idx = np.arange(S)
        start = self._com_particular(idx, self._ts)  # particular solution at each piece start
        if S > 1:
            end = self._com_particular(idx[:-1], self._ts[1:])  # ... and at each piece end
            decay = np.exp(-self.omega * np.diff(self._ts)).tolist()
        K = np.empty((S, 2))
        cx, cy = float(c0[0]), float(c0[1])
        sx, sy = start[:, 0].tolist(), start[:, 1].tolist()
        for s in range(S):
            kx, ky = cx - sx[s], cy - sy[s]
            K[s] = (kx, ky)
            if s + 1 < S:
                cx = end[s, 0] + decay[s] * kx
                cy = end[s, 1] + decay[s] * ky
        self._K = K

    @property
    def t_end(self) -> float:
        """End of the last blend window: from then on the reference stands still."""
        return float(self.blend[-1, 1]) if len(self.blend) else float(self.step_t0[0])

    def in_blend(self, t) -> np.ndarray:
        """True where ``t`` lies inside a DSP (Hermite) window."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        return np.any((tt[:, None] >= self.blend[None, :, 0]) & (tt[:, None] < self.blend[None, :, 1]), axis=1)


class _EvalTables:
    """Evaluation tables of a :class:`DcmPlan` (see ``DcmPlan._tables``).

    Scalar paths: the original formulas in Python floats, from per-piece tuples.

    Grid path (tables built on its first use). The pieces are refined at the fade's start t0 and
    end t0 + Tc, so that on each refined piece the fade ``h = 2 sv^3 - 3 sv^2 + 1``,
    ``sv = (t - t0) / Tc``, is 1, 0 or a cubic, folded into the piece's cubic: a refined piece is
    ``xi = P(t - ts) + d exp(omega (t - T))`` with ``ts``, ``T`` those of its original piece. A
    sorted grid whose first point lies on refined piece g and which spans at most _WIDE pieces is
    evaluated on the basis ``B = [1, E, u, u^2, u^3]`` (5, K), ``u = t - ts_g``,
    ``E = exp(omega u)``, common to its points: pieces g, g+1, ... re-expanded about ``ts_g``
    (cubic in ``u``, ``d exp(omega (ts_g - T))`` on ``E``) side by side in ``Cw[g]`` (5, 4 _WIDE),
    one matmul, each point's 4 columns gathered. Other grids: the per-point basis (``u = t - ts``
    of each point's piece) and an einsum with each point's (5, 4) matrix ``C[j]``. The matrices
    are built when first needed (a plan lives a step or less; its grids visit a few pieces).
    """

    __slots__ = ("off", "K", "w", "tsl", "tsl1", "Tl", "poly", "dd", "KK", "fade", "grid", "refined", "bufs")

    def __init__(self, plan: "DcmPlan") -> None:
        self.off = plan._off
        self.K = plan._K
        w = self.w = float(plan.omega)
        self.tsl = tsl = np.asarray(plan._ts, dtype=float).tolist()
        self.tsl1 = tsl[1:]  # bisect_right(tsl1, t) == clip(bisect_right(tsl, t) - 1, 0)
        self.Tl = np.asarray(plan._T, dtype=float).tolist()
        flat = np.asarray(plan._poly, dtype=float).reshape(len(tsl), 8).tolist()
        self.poly = list(map(tuple, flat))  # a3x a3y a2x a2y a1x a1y a0x a0y
        self.dd = list(map(tuple, np.asarray(plan._d, dtype=float).tolist()))
        self.KK = None if plan._K is None else list(map(tuple, np.asarray(plan._K, dtype=float).tolist()))
        if plan._off is None:
            self.fade = None
        else:
            t0, Tc, delta = plan._off
            t0, Tc = float(t0), float(Tc)
            dx, dy = np.asarray(delta, dtype=float).reshape(2).tolist()
            a = Tc * w

            def part(x):  # as DcmPlan._fade
                return (2 * x - 3) * x * x + 1 - (6 * x * x - 6 * x) / a + (12 * x - 6) / a**2 - 12 / a**3

            g0 = part(0.0)
            gT = part(1.0) - g0 * math.exp(-w * Tc)
            self.fade = (t0, Tc, dx, dy, a, g0, gT)
        self.grid = self.refined = None
        # grid path, built on first use: -n: basis buffers of n-point grids; g: the matrices of
        # refined piece g's window; (n, g): those and the gather index; "per_point": (tsT, C)
        self.bufs = {}

    def _grid_tables(self) -> tuple:
        """(ts1, tsb, t_end, t_exp, w) of the refined pieces (G of them).

        searchsorted(ts1, t, "right") is the refined piece g of t, ``tsb[g]`` the start of its
        original piece, ``t_end[g]`` its end; the common basis about ``tsb[g]`` is finite below
        ``t_exp[g]`` (exp overflow). tsb and w (omega) are 0-d arrays: a Python float operand
        costs ~0.5 us more per ufunc call. The refined pieces' coefficients (fade folded in, Python
        floats) are kept in ``self.refined`` for the matrices, built on first use (_window,
        _per_point): a plan lasts a step or less, and its grids only visit a few of its pieces."""
        w = self.w
        tsl, tsl1, Tl, poly, dd = self.tsl, self.tsl1, self.Tl, self.poly, self.dd
        f = self.fade
        if f is None:
            cuts = tsl1
            refined = [(tsl[s], Tl[s], poly[s], dd[s]) for s in range(len(tsl))]
        else:
            t0, Tc, ox, oy = f[:4]
            t1 = t0 + Tc
            cuts = sorted(set(tsl1).union(c for c in (t0, t1) if math.isfinite(c)))
            ends = [-math.inf] + cuts + [math.inf]
            refined = []
            for g in range(len(cuts) + 1):  # refined piece g covers [ends[g], ends[g + 1])
                lo, hi = ends[g], ends[g + 1]
                s = bisect_right(tsl1, lo) if g else 0
                if lo > -math.inf:
                    mid = 0.5 * (lo + hi) if hi < math.inf else lo + 1.0
                else:
                    mid = hi - 1.0 if hi < math.inf else 0.0
                r = (mid - t0) / Tc  # sv before clipping, on one side of 0 and of 1 in the whole piece
                if r != r:
                    h = (math.nan,) * 4  # (t0 or Tc NaN)
                elif r <= 0.0:
                    h = (1.0, 0.0, 0.0, 0.0)  # sv = 0 (before the fade): the whole offset
                elif r < 1.0:
                    # h(sv), sv = (tau + c) / Tc, c = ts[s] - t0, as a cubic in tau = t - ts[s]
                    c = tsl[s] - t0
                    h = (2 * c**3 / Tc**3 - 3 * c**2 / Tc**2 + 1, 6 * c**2 / Tc**3 - 6 * c / Tc**2,
                         6 * c / Tc**3 - 3 / Tc**2, 2 / Tc**3)
                else:
                    h = None  # sv = 1: faded out
                a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y = poly[s]
                if h is not None:
                    h0, h1, h2, h3 = h
                    a3x, a3y, a2x, a2y = a3x + h3 * ox, a3y + h3 * oy, a2x + h2 * ox, a2y + h2 * oy
                    a1x, a1y, a0x, a0y = a1x + h1 * ox, a1y + h1 * oy, a0x + h0 * ox, a0y + h0 * oy
                refined.append((tsl[s], Tl[s], (a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y), dd[s]))
        self.refined = refined
        tsb = [np.array(r[0]) for r in refined]  # (0-d arrays: see w)
        t_exp = [r[0] + _EXP_MAX / w for r in refined]
        self.grid = g = (np.array(cuts, dtype=float), tsb, cuts + [math.inf], t_exp, np.array(w))
        return g

    def _window(self, n: int, g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Cw, C1, idx) of n-point grids starting on refined piece g: pieces g, g+1, ... (_WIDE of
        them, zero-padded) re-expanded about ts0 = tsb[g], side by side (5, 4 _WIDE), and the
        first of them (5, 4): maps from [1, E, u, u^2, u^3], u = t - ts0, E = exp(omega u), to
        [xi_x, xi_y, xid_x, xid_y]; idx = _WIDE arange(n) - g (the gather of dcm_grid)."""
        win = self.bufs.get(g)
        if win is not None:
            win = self.bufs[n, g] = (*win, _WIDE * np.arange(n) - g)
            return win
        w = self.w
        refined = self.refined
        ts0 = refined[g][0]
        rows = [[], [], [], [], []]
        for p in range(g, g + _WIDE):
            if p >= len(refined):
                for r in rows:
                    r += (0.0, 0.0, 0.0, 0.0)
                continue
            tsp, Tp, (a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y), (dx, dy) = refined[p]
            c = tsp - ts0  # the cubic in tau = u - c, re-expanded in u
            s0x = a0x - a1x * c + a2x * c * c - a3x * c**3
            s0y = a0y - a1y * c + a2y * c * c - a3y * c**3
            s1x = a1x - 2 * a2x * c + 3 * a3x * c * c
            s1y = a1y - 2 * a2y * c + 3 * a3y * c * c
            s2x, s2y = a2x - 3 * a3x * c, a2y - 3 * a3y * c
            e = math.exp(w * (ts0 - Tp))  # d exp(omega (t - T)) = d e E  (T >= tsp >= ts0: e <= 1)
            ex, ey = dx * e, dy * e
            rows[0] += (s0x, s0y, s1x, s1y)
            rows[1] += (ex, ey, w * ex, w * ey)
            rows[2] += (s1x, s1y, 2 * s2x, 2 * s2y)
            rows[3] += (s2x, s2y, 3 * a3x, 3 * a3y)
            rows[4] += (a3x, a3y, 0.0, 0.0)
        self.bufs[g] = (np.array(rows), np.array([r[:4] for r in rows]))
        return self._window(n, g)

    def _per_point(self) -> tuple[np.ndarray, np.ndarray]:
        """(tsT, C): [T, ts] (2, G) and the matrices (G, 5, 4) of the refined pieces in
        u = t - ts, E = exp(omega (t - T)) (the grids the common basis does not take)."""
        refined = self.refined
        a = np.array([r[2] for r in refined]).reshape(-1, 4, 2)  # a3, a2, a1, a0
        d = np.array([r[3] for r in refined])
        C = np.zeros((len(refined), 5, 4))
        C[:, 0, :2] = a[:, 3]
        C[:, 1, :2] = d
        C[:, 2, :2] = a[:, 2]
        C[:, 3, :2] = a[:, 1]
        C[:, 4, :2] = a[:, 0]
        C[:, 0, 2:] = a[:, 2]
        C[:, 1, 2:] = self.w * d
        C[:, 2, 2:] = 2 * a[:, 1]
        C[:, 3, 2:] = 3 * a[:, 0]
        tsT = np.array([[r[1] for r in refined], [r[0] for r in refined]])
        pp = self.bufs["per_point"] = (tsT, C)
        return pp

    # -- grid ------------------------------------------------------------------------------
    def dcm_grid(self, tt: np.ndarray) -> np.ndarray:
        """(K, 4) [xi_x, xi_y, xid_x, xid_y] at the times tt (K,)."""
        n = tt.shape[0]
        if n == 0:
            return np.empty((0, 4))
        ts1, tsb, t_end, t_exp, w = self.grid or self._grid_tables()
        bufs = self.bufs
        basis = bufs.get(-n)
        if basis is None:
            B = np.empty((5, n))
            B[0] = 1.0
            basis = bufs[-n] = (B, B[1], B[2], B[3], B[4], B.T)  # (views made once)
        B, E, u, u2, u3, BT = basis
        j = ts1.searchsorted(tt, "right")
        jl = j.tolist()
        j0, j1 = jl[0], jl[-1]
        if j1 - j0 < _WIDE and jl == sorted(jl) and (t_end[j1] < t_exp[j0] or tt.max() < t_exp[j0]):
            np.subtract(tt, tsb[j0], out=u)
            np.multiply(u, w, out=E)
            np.exp(E, out=E)
            np.multiply(u, u, out=u2)
            np.multiply(u2, u, out=u3)
            Cw, C1, idx = bufs.get((n, j0)) or self._window(n, j0)
            if j0 == j1:
                return BT.dot(C1)  # (ndarray.dot: BLAS, ~1 us less than the matmul operator here)
            # R.reshape(n _WIDE, 4) row _WIDE k + j - j0: point k on piece j (one matmul per piece
            # costs ~2 us each here)
            R = BT.dot(Cw)
            np.add(j, idx, out=j)
            return R.reshape(n * _WIDE, 4).take(j, axis=0)
        tsT, C = bufs.get("per_point") or self._per_point()
        np.subtract(tt, tsT.take(j, axis=1), out=B[1:3])  # t - T[j], u = t - ts[j]
        np.multiply(E, w, out=E)
        np.exp(E, out=E)
        np.multiply(u, u, out=u2)
        np.multiply(u2, u, out=u3)
        return _einsum("bk,kbc->kc", B, C[j])

    # -- scalars ---------------------------------------------------------------------------
    def dcm_scalar(self, t: float) -> tuple[float, float, float, float]:
        s = bisect_right(self.tsl1, t)
        a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y = self.poly[s]
        tau = t - self.tsl[s]
        w = self.w
        ee = math.exp(w * (t - self.Tl[s]))
        dx, dy = self.dd[s]
        ex, ey = ee * dx, ee * dy
        x = ((a3x * tau + a2x) * tau + a1x) * tau + a0x + ex
        y = ((a3y * tau + a2y) * tau + a1y) * tau + a0y + ey
        vx = (3 * a3x * tau + 2 * a2x) * tau + a1x + w * ex
        vy = (3 * a3y * tau + 2 * a2y) * tau + a1y + w * ey
        f = self.fade
        if f is not None:
            Tc, ox, oy = f[1], f[2], f[3]
            u, sv, h = _fade_at(t, f[0], Tc)
            hd = (6 * sv * sv - 6 * sv) / Tc if u < Tc else 0.0
            x, y = x + h * ox, y + h * oy
            vx, vy = vx + hd * ox, vy + hd * oy
        return x, y, vx, vy

    def com_scalar(self, t: float) -> tuple[float, float, float, float]:
        """CoM and its velocity; the DCM position it needs is computed alongside (same formulas as
        dcm_scalar, sharing the piece look-up and the polynomial)."""
        s = bisect_right(self.tsl1, t)
        a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y = self.poly[s]
        tau = t - self.tsl[s]
        w = self.w
        ee = math.exp(w * (t - self.Tl[s]))
        dx, dy = self.dd[s]
        kx, ky = self.KK[s]
        ek = math.exp(-w * tau)
        ex, ey = ee * dx, ee * dy
        px = ((a3x * tau + a2x) * tau + a1x) * tau + a0x
        py = ((a3y * tau + a2y) * tau + a1y) * tau + a0y
        x, y = px + ex, py + ey
        w2, w3 = w * w, w**3
        cx = (px - ((3 * a3x * tau + 2 * a2x) * tau + a1x) / w
              + (6 * a3x * tau + 2 * a2x) / w2 - 6 * a3x / w3 + 0.5 * ex) + ek * kx
        cy = (py - ((3 * a3y * tau + 2 * a2y) * tau + a1y) / w
              + (6 * a3y * tau + 2 * a2y) / w2 - 6 * a3y / w3 + 0.5 * ey) + ek * ky
        f = self.fade
        if f is not None:
            t0, Tc, ox, oy, a, g0, gT = f
            u, sv, h = _fade_at(t, t0, Tc)
            x, y = x + h * ox, y + h * oy
            if u < Tc:
                g = (2 * sv - 3) * sv * sv + 1 - (6 * sv * sv - 6 * sv) / a + (12 * sv - 6) / a**2 - 12 / a**3
                g = g - g0 * math.exp(-w * u)
            else:
                g = gT * math.exp(-w * (u - Tc))
            cx, cy = cx + g * ox, cy + g * oy
        return cx, cy, w * (x - cx), w * (y - cy)


def _fade_at(t: float, t0: float, Tc: float) -> tuple[float, float, float]:
    """Scalar fade of a replan's offset: time since ``t0`` (>= 0; nan stays nan), its coordinate
    ``sv = u / Tc`` clipped to 1, and ``h = 2 sv^3 - 3 sv^2 + 1`` (1 at t0, 0 from t0 + Tc)."""
    u = t - t0
    if not u > 0.0:
        u = 0.0 if u <= 0.0 else u
    sv = u / Tc
    if sv > 1.0:
        sv = 1.0
    return u, sv, (2 * sv - 3) * sv * sv + 1


def end_of_step_dcm(cops: np.ndarray, durations: np.ndarray, omega: float) -> np.ndarray:
    """Backward recursion of eq. 9: end-of-step DCM of each step (M, 2)."""
    M = len(cops)
    rx, ry = cops[:, 0].tolist(), cops[:, 1].tolist()
    e = np.exp(-omega * np.asarray(durations, dtype=float)).tolist()
    xi = np.empty((M, 2))
    x, y = rx[M - 1], ry[M - 1]
    xi[M - 1] = (x, y)
    if M >= 2:
        xi[M - 2] = (x, y)
    for i in range(M - 2, 0, -1):
        x = rx[i] + e[i] * (x - rx[i])
        y = ry[i] + e[i] * (y - ry[i])
        xi[i - 1] = (x, y)
    return xi


_NO_EXP = 1e12  # exponential reference time of pieces without an exponential term


def _build(
    omega: float,
    cops: np.ndarray,
    bounds: np.ndarray,
    t_first: float,
    t_ds: float,
    split: float,
    standing_start: bool,
) -> DcmPlan:
    """Pieces of the reference (pure-Python floats: a 10-step horizon builds in tens of us)."""
    cops = np.asarray(cops, dtype=float)[:, :2]
    M = len(cops)
    if M < 2:
        raise PlanError("a DCM plan needs at least two steps (a start and a final CoP)")
    bl = [float(b) for b in bounds]
    if len(bl) != M - 1:
        raise PlanError(f"{M} steps need {M - 1} step boundaries, got {len(bl)}")
    rx, ry = cops[:, 0].tolist(), cops[:, 1].tolist()
    if not all(map(math.isfinite, rx + ry + bl + [t_first])):
        raise PlanError("the CoP references and step times must be finite")
    t0s = [float(t_first)] + bl
    t1s = bl + [math.inf]
    for i in range(1, M - 1):
        if t1s[i] - t0s[i] <= t_ds:
            raise PlanError(
                f"step {i}: duration {t1s[i] - t0s[i]:.3f} s is not longer than the double support {t_ds:.3f} s"
            )
    w = omega
    exp = math.exp
    # eq. 9, backward: end-of-step DCM
    ex, ey = [0.0] * M, [0.0] * M
    x, y = rx[-1], ry[-1]
    ex[-1], ey[-1] = x, y
    for i in range(M - 2, -1, -1):
        ex[i], ey[i] = x, y  # xi_eos[i] = xi_ios[i+1]
        if i >= 1:
            e = exp(-w * (t1s[i] - t0s[i]))
            x = rx[i] + e * (x - rx[i])
            y = ry[i] + e * (y - ry[i])
    dx = [ex[i] - rx[i] for i in range(M)]
    dy = [ey[i] - ry[i] for i in range(M)]
    ts: list[float] = []
    poly: list = []
    dd: list = []
    TT: list[float] = []
    if not standing_start:
        ts.append(t0s[0])
        poly += (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, rx[0], ry[0])
        dd += (dx[0], dy[0])
        TT.append(t1s[0])
    blend = []
    a_, b_ = split * t_ds, (1 - split) * t_ds
    for b in range(M - 1):
        ta = t0s[0] if (standing_start and b == 0) else bl[b] - a_
        tb = bl[b] + b_
        blend.append((ta, tb))
        if standing_start and b == 0:
            xa, ya, vxa, vya = rx[0], ry[0], 0.0, 0.0
        else:
            e = exp(w * (ta - bl[b]))
            xa, ya = rx[b] + e * dx[b], ry[b] + e * dy[b]
            vxa, vya = w * e * dx[b], w * e * dy[b]
        T1 = t1s[b + 1] if b + 1 < M - 1 else _NO_EXP
        e = exp(w * (tb - T1))
        xb, yb = rx[b + 1] + e * dx[b + 1], ry[b + 1] + e * dy[b + 1]
        vxb, vyb = w * e * dx[b + 1], w * e * dy[b + 1]
        T = tb - ta
        T2, T3 = T * T, T * T * T
        poly += (
            2 * (xa - xb) / T3 + (vxa + vxb) / T2, 2 * (ya - yb) / T3 + (vya + vyb) / T2,
            3 * (xb - xa) / T2 - (2 * vxa + vxb) / T, 3 * (yb - ya) / T2 - (2 * vya + vyb) / T,
            vxa, vya,
            xa, ya,
        )
        ts.append(ta)
        dd += (0.0, 0.0)
        TT.append(_NO_EXP)
        ts.append(tb)
        poly += (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, rx[b + 1], ry[b + 1])
        dd += (dx[b + 1], dy[b + 1])
        TT.append(T1)
    return DcmPlan(
        omega=w,
        cops=cops,
        step_t0=np.array(t0s),
        step_t1=np.array(t1s),
        xi_eos=np.array([ex, ey]).T,
        blend=np.array(blend),
        _ts=np.array(ts),
        _poly=np.array(poly).reshape(len(ts), 4, 2),  # (flat lists: np.array is slow on nested tuples)
        _d=np.array(dd).reshape(len(ts), 2),
        _T=np.array(TT),
    )


def plan_dcm(
    cops: np.ndarray,
    step_t0: np.ndarray,
    step_t1: np.ndarray,
    omega: float,
    t_ds: float,
    split: float = 0.5,
) -> DcmPlan:
    """Full plan from standing still: step 0 starts at rest on ``r_0``; the CoM starts at ``r_0``."""
    plan = _build(omega, cops, np.asarray(step_t1)[:-1], float(step_t0[0]), t_ds, split, standing_start=True)
    plan._init_com(np.asarray(cops, dtype=float)[0, :2])
    return plan


def plan_from_gait(gait_plan, omega: float) -> DcmPlan:
    """Plan the DCM of a :class:`~wbc_dcm.footsteps.GaitPlan`."""
    return plan_dcm(gait_plan.cops, gait_plan.step_t0, gait_plan.step_t1, omega, gait_plan.t_ds, gait_plan.ds_split)


def replan(
    t: float,
    xi_measured: np.ndarray,
    cops: np.ndarray,
    durations: np.ndarray,
    omega: float,
    t_ds: float,
    split: float = 0.5,
    t_first: float | None = None,
    com: np.ndarray | None = None,
    converge: float | None = None,
) -> DcmPlan:
    """Reference from time ``t`` for the remaining steps, starting at the measured DCM.

    Args:
        t: current time (s).
        xi_measured: measured (estimated) DCM at ``t`` (2,).
        cops: (R, 2) CoP references of the remaining steps; ``cops[0]`` is the step under way (or the
            previous one, if ``t`` lies in the DSP window straddling its end).
        durations: (R,) duration of each of these steps; the last may be ``inf`` (final stance).
            The last CoP is the terminal CoP of the recursion (eq. 9).
        t_first: start time of step ``cops[0]`` (default ``t``).
        com: CoM (x-y) at ``t``, to make :meth:`DcmPlan.com` available.
        converge: seconds over which the measured offset fades out (default: until the end of the
            step under way, at least 0.2 s).

    The returned plan is valid for times ``>= t``. When ``xi_measured`` is the plan's own DCM at ``t``
    and the steps are the same, it equals :func:`plan_dcm`'s plan.
    """
    cops = np.asarray(cops, dtype=float)
    dur = np.asarray(durations, dtype=float)
    t0 = t if t_first is None else float(t_first)
    bounds = t0 + np.cumsum(dur[:-1])
    plan = _build(omega, cops, bounds, t0, t_ds, split, standing_start=False)
    if com is not None:
        _init_com_at(plan, t, np.asarray(com, dtype=float))
    xi_nom, _ = plan.dcm(t)
    delta = np.asarray(xi_measured, dtype=float)[:2] - xi_nom
    if not np.all(np.isfinite(delta)):
        raise PlanError(f"replan at t={t:.3f} s: measured DCM is not finite ({xi_measured})")
    Tc = converge if converge is not None else max(float(bounds[0]) - t if len(bounds) else 0.5, 0.2)
    plan._off = (float(t), float(Tc), delta)
    return plan


def _init_com_at(plan: DcmPlan, t: float, com: np.ndarray) -> None:
    """CoM homogeneous terms such that ``c(t) = com``; the plan is then valid for times >= ``t``.

    (Python floats, piece by piece: the particular solution is DcmPlan._com_particular's.)"""
    w = float(plan.omega)
    ts = plan._ts.tolist()
    TT = plan._T.tolist()
    poly = plan._poly.reshape(len(ts), 8).tolist()  # a3x a3y a2x a2y a1x a1y a0x a0y
    dd = plan._d.tolist()
    S = len(ts)
    j = bisect_right(ts, float(t)) - 1
    j = min(max(j, 0), S - 1)
    w2, w3 = w**2, w**3
    exp = math.exp

    def particular(s: int, tt: float) -> tuple[float, float]:
        a3x, a3y, a2x, a2y, a1x, a1y, a0x, a0y = poly[s]
        dx, dy = dd[s]
        if a3x == a3y == a2x == a2y == a1x == a1y == 0.0:  # exponential piece: the polynomial terms vanish
            e = exp(w * (tt - TT[s]))
            return a0x + 0.5 * (e * dx), a0y + 0.5 * (e * dy)
        tau = tt - ts[s]
        ex = ey = 0.0  # Hermite piece (d = 0)
        if dx != 0.0 or dy != 0.0:
            e = exp(w * (tt - TT[s]))
            ex, ey = e * dx, e * dy
        px = (((a3x * tau + a2x) * tau + a1x) * tau + a0x - ((3 * a3x * tau + 2 * a2x) * tau + a1x) / w
              + (6 * a3x * tau + 2 * a2x) / w2 - 6 * a3x / w3 + 0.5 * ex)
        py = (((a3y * tau + a2y) * tau + a1y) * tau + a0y - ((3 * a3y * tau + 2 * a2y) * tau + a1y) / w
              + (6 * a3y * tau + 2 * a2y) / w2 - 6 * a3y / w3 + 0.5 * ey)
        return px, py

    K = [(0.0, 0.0)] * S
    cx, cy = float(com[0]), float(com[1])
    t_from = float(t)  # where each piece's CoM is first needed
    for s in range(j, S):
        sx, sy = particular(s, t_from)
        kx, ky = cx - sx, cy - sy  # homogeneous amplitude at t_from
        g = exp(w * (t_from - ts[s]))
        K[s] = (kx * g, ky * g)
        if s + 1 < S:
            dec = exp(-w * (ts[s + 1] - t_from))
            ex, ey = particular(s, ts[s + 1])
            cx, cy = ex + dec * kx, ey + dec * ky
            t_from = ts[s + 1]
    plan._K = np.array(K)
