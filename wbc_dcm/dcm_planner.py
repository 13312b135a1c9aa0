"""DCM reference: backward recursion of the exponential solution (eqs. 8-10) + Hermite DSP (eqs. 12-14).

Conventions. SI units (m, s); world frame, x forward, y left: every quantity is its ground-plane
(x, y) part, an array ``(2,)`` at one time or ``(K, 2)`` at ``K`` times. Steps ``i = 0 .. M-1`` with
CoP references ``r_i`` and times ``step_t0[i] .. step_t1[i]`` follow the timing convention of
:mod:`wbc_dcm.footsteps` (instant-transfer model; step 0 is the standing start, step ``M-1`` the final
stance with ``step_t1 = inf``; a DSP window ``[b - a T_ds, b + (1 - a) T_ds]`` around every step
boundary ``b``, ``a`` the split; the first window starts at the plan start).

The reference:

- end-of-step DCMs by the backward recursion of eq. 9::

      xi_eos[M-1] = xi_eos[M-2] = r[M-1]              (the plan ends standing on r[M-1])
      xi_eos[i-1] = r[i] + exp(-omega t_i^step) (xi_eos[i] - r[i])

- in single support, eq. 10: ``xi(t) = r_i + exp(omega (t - step_t1[i])) (xi_eos[i] - r_i)``;
- in each DSP window ``[t_a, t_b]``, the cubic Hermite segment of eqs. 12-14 matching position and
  velocity of eq. 10 at both ends, so the DCM is C1 and the CoP ``p = xi - xi_dot / omega`` (eq. 11)
  is continuous (no instant transfer). The first window starts at rest (``xi = r_0``,
  ``xi_dot = 0``);
- the CoM from ``c_dot = omega (xi - c)``, in closed form.

Pieces. The time line is cut into pieces ``[ts_s, ts_{s+1})`` on each of which::

    xi(t) = P(t - ts) + d exp(omega (t - T))          P a cubic

(eq. 10's pieces: ``P = r_i``, ``T = step_t1[i]``; Hermite pieces: ``d = 0``). On such a piece the
CoM is the particular solution of ``c + c_dot / omega = xi`` plus a homogeneous term::

    c(t) = P - P'/w + P''/w^2 - P'''/w^3 + d/2 exp(w (t - T)) + k exp(-w (t - ts))

with ``k`` set once per plan so that the CoM starts where it should and is continuous. A piece is
stored as the coefficients of six basis functions ``1, tau, tau^2, tau^3, exp(w (t - T)),
exp(-w tau)`` (``tau = t - ts``) for the value and for its rate, and one evaluator (:func:`_evaluate`)
computes any of them at any times.

:func:`replan` rebuilds the reference from the current time, the measured DCM and the (possibly
adapted) remaining CoPs and durations: the recursion above, plus the measured offset
``xi_meas - xi_plan(t)`` fading out over ``converge`` seconds along the Hermite segment (eqs. 12-14)
from the offset to zero, both with zero slope. The fade is folded into the pieces (they are cut where
it starts and ends), so the CoM follows it through the same particular solution. From the plan's own
state it reproduces the plan. A plan is immutable: replanning returns a new one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import PlanError

# rows of a piece table (S, 6, C), the coefficients of the basis functions of _basis: rows 0-3 the
# cubic's a_0 .. a_3 (ascending powers of tau = t - ts), then these two
_GROW, _DECAY = 4, 5  # exp(omega (t - T)), exp(-omega tau)
_POWERS = np.arange(4.0)
_DERIV = np.diag(np.arange(1.0, 4.0), 1)  # coefficients of P' from those of P
_BINOM = np.array([[math.comb(n, k) for n in range(4)] for k in range(4)], dtype=float)  # [k, n]
_GAP = np.maximum(np.arange(4)[None, :] - np.arange(4)[:, None], 0)  # [k, n]: n - k (0 below)


def _piece_index(ts: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Piece of each time: the last ``s`` with ``ts[s] <= t``, 0 before the first start (the number
    of later starts ``<= t``)."""
    return ts[1:].searchsorted(t, "right")


def _basis(ts: np.ndarray, T: np.ndarray, omega: float, j: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The six basis functions (K, 6) at times ``t`` (K,) on pieces ``j`` (K,):
    ``1, tau, tau^2, tau^3, exp(omega (t - T)), exp(-omega tau)``, ``tau = t - ts``."""
    tau = t - ts[j]
    basis = np.empty((len(t), 6))
    basis[:, :4] = tau[:, None] ** _POWERS
    basis[:, _GROW] = np.exp(omega * (t - T[j]))
    basis[:, _DECAY] = np.exp(-omega * tau)
    return basis


def _evaluate(
    table: np.ndarray, ts: np.ndarray, T: np.ndarray, omega: float, j: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """The function of a piece table (S, 6, C) at times ``t`` (K,) on pieces ``j`` (K,): (K, C)."""
    return (_basis(ts, T, omega, j, t)[:, None, :] @ table[j])[:, 0]


def _with_rate(table: np.ndarray, omega: float) -> np.ndarray:
    """A value table (S, 6, 2) and its time derivative side by side (S, 6, 4): value, rate."""
    out = np.zeros(table.shape[:2] + (4,))
    out[:, :, :2] = table
    out[:, :4, 2:] = _DERIV @ table[:, :4]
    out[:, _GROW, 2:] = omega * table[:, _GROW]
    out[:, _DECAY, 2:] = -omega * table[:, _DECAY]
    return out


def _hermite(xa: np.ndarray, va: np.ndarray, xb: np.ndarray, vb: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Eqs. 12-14: the cubic from (xa, va) to (xb, vb) in time T, coefficients a_0 .. a_3 on axis 1.

    ``xa .. vb`` are (B, 2), ``T`` (B, 1); the result is (B, 4, 2)."""
    # eq. 14: a_2 = 3 (xb - xa) / T^2 - (2 va + vb) / T,  a_3 = 2 (xa - xb) / T^3 + (va + vb) / T^2
    slope = (xb - xa) / T
    a = np.empty((len(xa), 4, 2))
    a[:, 0] = xa
    a[:, 1] = va
    a[:, 2] = (3 * slope - 2 * va - vb) / T
    a[:, 3] = (va + vb - 2 * slope) / (T * T)
    return a


def _shift(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Coefficients (S, 4, 2) of ``P(tau + c)`` from those of ``P(tau)`` (S or 1, 4, 2), ``c`` (S,):
    ``b_k = sum_n C(n, k) c^(n - k) a_n``."""
    return (_BINOM * c[:, None, None] ** _GAP) @ a


def _com_particular(dcm: np.ndarray, omega: float) -> np.ndarray:
    """Table of the CoM's particular solution on each piece of a DCM table (S, 6, C):
    ``P - P'/w + P''/w^2 - P'''/w^3 + d/2 exp(w (t - T))`` (it solves ``c + c_dot / w = xi``).

    The map commutes with d/dt: the rate columns of a table from :func:`_with_rate` become the
    particular solution's rate."""
    P = dcm[:, :4]
    P1 = _DERIV @ P
    P2 = _DERIV @ P1
    part = np.zeros(dcm.shape)
    part[:, :4] = P - P1 / omega + P2 / omega**2 - (_DERIV @ P2) / omega**3
    part[:, _GROW] = 0.5 * dcm[:, _GROW]
    return part


def _com_table(ts: np.ndarray, T: np.ndarray, dcm: np.ndarray, omega: float, t: float, com: np.ndarray) -> np.ndarray:
    """Table (S, 6, 4) of the CoM, value and rate, through ``c(t) = com``, from the DCM's (S, 6, 4):
    the particular solution plus ``k exp(-w (t - ts))`` on each piece.

    The homogeneous part is a sum of decaying exponentials, one started at ``t`` to correct the
    particular solution there, and one at each later piece start to cancel its jump:
    ``k_s = sum_{m <= s} exp(-w (ts_s - ts_m)) jump_m``. Pieces before ``t``'s get ``k = 0`` (the
    CoM is defined from ``t`` on)."""
    table = _com_particular(dcm, omega)
    S = len(ts)
    j = int(_piece_index(ts, t))
    later = np.arange(j + 1, S)
    # one evaluation: the particular solution at t, and at each later start ts_s on pieces s-1 and s
    pieces = np.concatenate([[j], later - 1, later])
    times = np.concatenate([[t], ts[later], ts[later]])
    p = _evaluate(table[:, :, :2], ts, T, omega, pieces, times)
    jump = np.zeros((S, 2))
    jump[j] = (com - p[0]) * math.exp(omega * (t - ts[j]))  # (as an amplitude at ts_j)
    jump[j + 1 :] = p[1 : S - j] - p[S - j :]
    since = ts[:, None] - ts[None, :]  # [s, m]: ts_s - ts_m, used for m <= s
    index = np.arange(S)
    k = np.where(index[:, None] >= index, np.exp(-omega * np.maximum(since, 0.0)), 0.0) @ jump
    table[:, _DECAY, :2] = k
    table[:, _DECAY, 2:] = -omega * k
    return table


@dataclass(frozen=True, eq=False)
class DcmPlan:
    """A DCM / CoP / CoM reference in closed form, immutable (its arrays are read-only). Build it
    with :func:`plan_dcm`, :func:`plan_from_gait` or :func:`replan`.

    Attributes (M steps, B DSP windows):
        omega: LIPM natural frequency (1/s).
        cops: (M, 2) CoP reference ``r_i`` of each step (eq. 9).
        step_t0, step_t1: (M,) start and end of each step, ``inf`` for the last.
        xi_eos: (M, 2) end-of-step DCM (eq. 9).
        blend: (B, 2) the DSP windows shaped by eqs. 12-14.

    The pieces (S of them, see the module docstring): starts ``_ts`` (S,), exponential reference
    times ``_T`` (S,), and the tables (S, 6, 4) of the DCM and of the CoM: for each basis function,
    its coefficient in the value (x, y) and in the rate (x, y). ``_com`` is None when the plan was
    replanned without a CoM state.
    """

    omega: float
    cops: np.ndarray
    step_t0: np.ndarray
    step_t1: np.ndarray
    xi_eos: np.ndarray
    blend: np.ndarray
    _ts: np.ndarray = field(repr=False)
    _T: np.ndarray = field(repr=False)
    _dcm: np.ndarray = field(repr=False)
    _com: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for a in (self.cops, self.step_t0, self.step_t1, self.xi_eos, self.blend, self._ts, self._T, self._dcm):
            a.flags.writeable = False
        if self._com is not None:
            self._com.flags.writeable = False

    def _at(self, table: np.ndarray, t) -> np.ndarray:
        """``table`` at time(s) ``t``: (4,) for a scalar, (K, 4) for any other ``t`` (raveled)."""
        tt = np.asarray(t, dtype=float)
        flat = tt.reshape(-1)
        out = _evaluate(table, self._ts, self._T, self.omega, _piece_index(self._ts, flat), flat)
        return out[0] if tt.ndim == 0 else out

    def dcm(self, t) -> tuple[np.ndarray, np.ndarray]:
        """DCM ``xi`` and its rate ``xi_dot`` at time(s) ``t``: arrays (2,) or (K, 2)."""
        out = self._at(self._dcm, t)
        return out[..., :2], out[..., 2:]

    def com(self, t) -> tuple[np.ndarray, np.ndarray]:
        """CoM position and velocity (x-y), ``c_dot = omega (xi - c)``, at time(s) ``t``."""
        if self._com is None:
            raise PlanError("this plan was replanned without a CoM state: pass com= to replan()")
        out = self._at(self._com, t)
        return out[..., :2], out[..., 2:]

    def cop(self, t) -> np.ndarray:
        """CoP reference ``p = xi - xi_dot / omega`` (eq. 11)."""
        xi, xid = self.dcm(t)
        return xi - xid / self.omega

    @property
    def t_end(self) -> float:
        """End of the last blend window: from then on the reference stands still."""
        return float(self.blend[-1, 1]) if len(self.blend) else float(self.step_t0[0])

    def in_blend(self, t) -> np.ndarray:
        """True where ``t`` lies inside a DSP (Hermite) window."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        return np.any((tt[:, None] >= self.blend[None, :, 0]) & (tt[:, None] < self.blend[None, :, 1]), axis=1)


def end_of_step_dcm(cops: np.ndarray, durations: np.ndarray, omega: float) -> np.ndarray:
    """Backward recursion of eq. 9: end-of-step DCM of each step (M, 2)."""
    cops = np.asarray(cops, dtype=float)[:, :2]
    decay = np.exp(-omega * np.asarray(durations, dtype=float))
    xi = np.empty_like(cops)
    xi[-1] = cops[-1]
    xi[-2:-1] = cops[-1]  # (M >= 2) the plan ends standing on the last CoP
    for i in range(len(cops) - 2, 0, -1):
        xi[i - 1] = cops[i] + decay[i] * (xi[i] - cops[i])
    return xi


@dataclass(frozen=True)
class _Steps:
    """A plan's steps and the value table (S, 6, 2) of its DCM pieces (starts ts, exponentials' T)."""

    cops: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    xi_eos: np.ndarray
    blend: np.ndarray
    ts: np.ndarray
    T: np.ndarray
    dcm: np.ndarray


def _dcm_pieces(omega: float, cops, bounds, t_first: float, t_ds: float, split: float, standing_start: bool) -> _Steps:
    """Eqs. 9-14 as pieces: eq. 10 on each step, a Hermite segment on each DSP window."""
    cops = np.array(cops, dtype=float)[:, :2]
    bounds = np.array(bounds, dtype=float).reshape(-1)
    M = len(cops)
    if M < 2:
        raise PlanError("a DCM plan needs at least two steps (a start and a final CoP)")
    if len(bounds) != M - 1:
        raise PlanError(f"{M} steps need {M - 1} step boundaries, got {len(bounds)}")
    if not (np.isfinite(cops).all() and np.isfinite(bounds).all() and math.isfinite(t_first)):
        raise PlanError("the CoP references and step times must be finite")
    t0 = np.concatenate([[t_first], bounds])
    t1 = np.concatenate([bounds, [math.inf]])
    short = t1[1:-1] - t0[1:-1] <= t_ds
    if short.any():
        i = int(np.argmax(short)) + 1
        raise PlanError(f"step {i}: duration {t1[i] - t0[i]:.3f} s is not longer than the double support {t_ds:.3f} s")
    xi_eos = end_of_step_dcm(cops, t1 - t0, omega)
    d = xi_eos - cops  # eq. 10: xi = r_i + exp(omega (t - t1_i)) d_i
    # the DSP windows [ta, tb] around the boundaries, from eq. 10 of the step before to that of the step after
    ta, tb = bounds - split * t_ds, bounds + (1 - split) * t_ds
    if standing_start:
        ta[0] = t_first
    ea = np.exp(omega * (ta - bounds))[:, None] * d[:-1]
    xa, va = cops[:-1] + ea, omega * ea
    if standing_start:
        xa[0], va[0] = cops[0], 0.0  # the first window starts at rest
    eb = np.exp(omega * (tb - t1[1:]))[:, None] * d[1:]
    # pieces: eq. 10 of step 0, window 0, eq. 10 of step 1, ..., window M-2, eq. 10 of step M-1
    S = 2 * M - 1
    table = np.zeros((S, 6, 2))
    table[0::2, 0] = cops
    table[0::2, _GROW] = d
    table[1::2, :4] = _hermite(xa, va, cops[1:] + eb, omega * eb, (tb - ta)[:, None])
    ts, T = np.empty(S), np.full(S, math.inf)  # (the Hermite pieces have no exponential)
    ts[0] = t_first
    ts[2::2] = tb
    ts[1::2] = ta
    T[0::2] = t1
    first = 1 if standing_start else 0  # a standing start begins with window 0
    blend = np.stack([ta, tb], axis=1)
    return _Steps(cops, t0, t1, xi_eos, blend, ts[first:], T[first:], table[first:])


def _fade_in(steps: _Steps, t: float, converge: float, delta: np.ndarray) -> _Steps:
    """The DCM pieces plus the offset ``delta`` fading out: all of it before ``t``, then the Hermite
    segment (eqs. 12-14) from (delta, slope 0) to (0, slope 0) over ``[t, t + converge]``, then none.
    The pieces are cut at ``t`` and ``t + converge``, each re-expanded about its start."""
    ts = steps.ts
    starts = np.union1d(ts, [t, t + converge])
    src = _piece_index(ts, starts)  # the piece each new one is cut from
    table = steps.dcm[src]
    table[:, :4] = _shift(table[:, :4], starts - ts[src])
    zero = np.zeros((1, 2))
    fade = _hermite(delta[None], zero, zero, zero, np.array([[converge]]))
    before = starts < t
    fading = ~before & (starts < t + converge)
    table[before, 0] += delta
    table[fading, :4] += _shift(fade, starts[fading] - t)
    return _Steps(steps.cops, steps.t0, steps.t1, steps.xi_eos, steps.blend, starts, steps.T[src], table)


def _plan(steps: _Steps, omega: float, com_through: tuple[float, np.ndarray] | None) -> DcmPlan:
    """The plan of these pieces; with ``com_through = (t, c)``, its CoM passes through ``c`` at ``t``."""
    dcm = _with_rate(steps.dcm, omega)
    com = None if com_through is None else _com_table(steps.ts, steps.T, dcm, omega, *com_through)
    return DcmPlan(
        omega=float(omega), cops=steps.cops, step_t0=steps.t0, step_t1=steps.t1, xi_eos=steps.xi_eos,
        blend=steps.blend, _ts=steps.ts, _T=steps.T, _dcm=dcm, _com=com,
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
    t_first = float(step_t0[0])
    steps = _dcm_pieces(omega, cops, np.asarray(step_t1)[:-1], t_first, t_ds, split, standing_start=True)
    return _plan(steps, omega, (t_first, steps.cops[0]))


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
    """A new reference from time ``t`` for the remaining steps, starting at the measured DCM.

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
    t = float(t)
    dur = np.asarray(durations, dtype=float)
    t0 = t if t_first is None else float(t_first)
    bounds = t0 + np.cumsum(dur[:-1])
    steps = _dcm_pieces(omega, cops, bounds, t0, t_ds, split, standing_start=False)
    now = np.array([t])
    xi_nominal = _evaluate(steps.dcm, steps.ts, steps.T, omega, _piece_index(steps.ts, now), now)[0]
    delta = np.asarray(xi_measured, dtype=float)[:2] - xi_nominal
    if not np.isfinite(delta).all():
        raise PlanError(f"replan at t={t:.3f} s: measured DCM is not finite ({xi_measured})")
    Tc = float(converge) if converge is not None else max(float(bounds[0]) - t if len(bounds) else 0.5, 0.2)
    if not (Tc > 0 and math.isfinite(Tc)):
        raise PlanError(f"replan: converge must be a positive finite time (s), got {converge}")
    steps = _fade_in(steps, t, Tc, delta)
    return _plan(steps, omega, None if com is None else (t, np.asarray(com, dtype=float)[:2]))
