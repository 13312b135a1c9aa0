"""Timing of the DCM-MPC with binding constraints (``wbc-dcm bench --json``: ``mpc_bound_us``).

The state timed is a straight walk at the controller's defaults (0.8 s steps, 25 % double support,
0.10 m long, 0.14 m wide, 0.22 x 0.12 m soles, CoM height 0.78 m, MPC stages of 0.02 s, control
tick 5 ms) seen 0.3 s into a right single support: the horizon covers the rest of that support, the
double support (the hull of both soles) and the next left sole (more steps at 60 and 120 stages).
The CoP reference is the stance sole's centre, moving linearly across each double support; the DCM
reference is the exact ZOH recursion of eq. 18 run backward from far beyond the horizon (a
dynamically consistent, bounded reference). The estimated DCM is displaced 6 cm outward (-y, away
from the next foot): the unconstrained law would put the CoP 12 cm off the sole centre, so the
optimum holds the CoP on the sole's outer edge over the first 16 stages at 30 stages (checked by
the tests).

Two timings of a bound solve, as the controller calls it (every tick, warm started from the last):
``fixed`` solves the same state again and again; ``moving`` replays 20 consecutive ticks (0.1 s) of
the closed loop on the exact LIPM from that state (the reference, the stage polygons and the DCM all
move; the active set changes), cyclically. Wall-clock medians on this machine, never asserted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .lipm import GRAVITY, padded_halfspaces, support_polygon
from .mpc import DcmMpc, dcm_zoh, stage_slack

COM_HEIGHT = 0.78  # m, biped12's nominal LIPM height
SOLE = (0.22, 0.12)  # m, sole length x width
STEP_DURATION = 0.8  # s, single support + double support
DOUBLE_SUPPORT = 0.2  # s
STEP_LENGTH = 0.10  # m
STEP_WIDTH = 0.14  # m
STAGE_DT = 0.02  # s, the controller's MPC stage period
CONTROL_DT = 0.005  # s, the controller's tick (the MPC is solved every tick)
Q, S = 1.0, 2.0  # the controller's default weights
T_START = 0.3  # s into the first (right) single support
DCM_ERROR = (0.0, -0.06)  # m, estimated minus reference DCM: outward, so the CoP saturates
POLY_ROWS = 8  # rows per stage polygon, as the controller pads them
MOVING_TICKS = 20  # control ticks of the moving case (0.1 s)
TAIL_STAGES = 200  # stages beyond the horizon the backward DCM recursion starts from (e^-57)
ACTIVE_TOL = 1e-7  # m: a row whose slack is within this of 0 counts as on the polygon's edge
PROXSUITE_MIN_REPEAT = 5  # proxsuite solves timed at least (at 120 stages one takes ~50 ms)


@dataclass(frozen=True)
class MpcProblem:
    """One MPC tick's inputs (the arguments of :meth:`DcmMpc.solve`)."""

    xi0: np.ndarray  # (2,)
    xi_ref: np.ndarray  # (N+1, 2)
    cop_ref: np.ndarray  # (N, 2)
    A: np.ndarray  # (N, POLY_ROWS, 2)
    b: np.ndarray  # (N, POLY_ROWS)


def walk_omega() -> float:
    return float(np.sqrt(GRAVITY / COM_HEIGHT))


def _footstep(i: int) -> np.ndarray:
    """Footstep i: right feet at even i (y < 0), left at odd i."""
    return np.array([i * STEP_LENGTH, 0.5 * STEP_WIDTH * (1.0 if i % 2 else -1.0)])


def walking_problem(horizon: int = 30, t: float = T_START, xi0: np.ndarray | None = None) -> MpcProblem:
    """The MPC inputs at time t of the walk (see the module docstring); xi0 defaults to the
    reference DCM plus DCM_ERROR."""
    n_all = horizon + TAIL_STAGES
    t_single = STEP_DURATION - DOUBLE_SUPPORT
    cop = np.empty((n_all, 2))
    A = np.empty((horizon, POLY_ROWS, 2))
    b = np.empty((horizon, POLY_ROWS))
    for k in range(n_all):
        tk = t + STAGE_DT * k
        i = int(tk // STEP_DURATION)
        into = tk - i * STEP_DURATION
        if into < t_single:
            cop[k] = _footstep(i)
            contacts = [_footstep(i)]
        else:
            a = (into - t_single) / DOUBLE_SUPPORT
            cop[k] = (1.0 - a) * _footstep(i) + a * _footstep(i + 1)
            contacts = [_footstep(i), _footstep(i + 1)]
        if k < horizon:
            A[k], b[k] = padded_halfspaces(support_polygon([(c, 0.0) for c in contacts], *SOLE), POLY_ROWS)
    f, g = dcm_zoh(walk_omega(), STAGE_DT)
    xi = np.empty((n_all + 1, 2))
    xi[-1] = cop[-1]
    for k in range(n_all - 1, -1, -1):  # xi_k from xi_{k+1} = f xi_k + g p_k (eq. 18)
        xi[k] = (xi[k + 1] - g * cop[k]) / f
    xi_ref = xi[: horizon + 1].copy()
    x0 = xi_ref[0] + np.asarray(DCM_ERROR) if xi0 is None else np.asarray(xi0, dtype=float)
    return MpcProblem(x0, xi_ref, cop[:horizon].copy(), A, b)


def make_mpc(horizon: int, **kwargs) -> DcmMpc:
    """The MPC as the controller builds it (solved every tick: warm start unshifted)."""
    return DcmMpc(walk_omega(), STAGE_DT, horizon, q=Q, s=S, n_poly_rows=POLY_ROWS, warm_start_shift=0, **kwargs)


def moving_problems(horizon: int = 30, ticks: int = MOVING_TICKS) -> list[MpcProblem]:
    """``ticks`` consecutive control ticks of the closed loop on the exact LIPM from the bound
    state: each tick applies the MPC's first CoP for CONTROL_DT."""
    mpc = make_mpc(horizon)
    decay = float(np.exp(walk_omega() * CONTROL_DT))
    out = [walking_problem(horizon)]
    for i in range(1, ticks):
        p = mpc.solve(*_args(out[-1])).cop[0]
        xi = p + decay * (out[-1].xi0 - p)
        out.append(walking_problem(horizon, T_START + i * CONTROL_DT, xi))
    return out


def _args(pr: MpcProblem) -> tuple:
    return pr.xi0, pr.xi_ref, pr.cop_ref, pr.A, pr.b


def _median_us(mpc: DcmMpc, problems: list[MpcProblem], repeat: int, reset: bool = False) -> float:
    """Median wall time (us) of mpc.solve over ``repeat`` calls cycling through ``problems``."""
    mpc.solve(*_args(problems[0]))
    times = np.empty(repeat)
    for i in range(repeat):
        args = _args(problems[i % len(problems)])
        if reset:
            mpc.reset()
        t0 = time.perf_counter()
        mpc.solve(*args)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def time_bound_solve(horizon: int = 30, repeat: int = 200) -> dict:
    """Timings (us, medians of ``repeat`` solves) of the MPC on the bound state and beside it.

    Keys: ``mpc_bound_us`` (the fixed bound state, warm started, as the controller calls it),
    ``mpc_bound_moving_us`` (the moving case), ``mpc_bound_cold_us`` (the fixed state, warm start
    forgotten before each solve), ``mpc_unconstrained_us`` (the same tick on the reference DCM: the
    eq. 25 shortcut), ``mpc_bound_active`` (constraint rows active at the fixed state's optimum),
    ``mpc_bound_stages`` (stages with a row active), ``mpc_bound_iterations`` (iterations of a warm
    solve of the fixed state: 0, its own active set is optimal), ``mpc_bound_cold_iterations``, ``mpc_bound_moving_active`` and
    ``mpc_bound_moving_iterations`` (means over the moving ticks), ``proxsuite_bound_us`` and
    ``proxsuite_bound_moving_us`` (the same with ``solver="proxsuite"``; fewer repeats at long
    horizons, where one solve takes milliseconds), ``proxsuite_bound_iterations``.
    """
    fixed = walking_problem(horizon)
    moving = moving_problems(horizon)
    on_ref = walking_problem(horizon, xi0=fixed.xi_ref[0])
    out: dict = {"horizon": horizon}
    mpc = make_mpc(horizon)
    out["mpc_unconstrained_us"] = _median_us(mpc, [on_ref], repeat)
    out["mpc_bound_us"] = _median_us(mpc, [fixed], repeat)
    sol = mpc.solve(*_args(fixed))
    out["mpc_bound_active"] = sol.n_active
    out["mpc_bound_stages"] = int(np.sum(np.any(stage_slack(fixed.A, fixed.b, sol.cop) > -ACTIVE_TOL, axis=1)))
    out["mpc_bound_iterations"] = sol.iterations
    mpc.reset()
    out["mpc_bound_cold_iterations"] = mpc.solve(*_args(fixed)).iterations
    out["mpc_bound_cold_us"] = _median_us(mpc, [fixed], repeat, reset=True)
    out["mpc_bound_moving_us"] = _median_us(mpc, moving, repeat)
    mpc.reset()
    sols = [mpc.solve(*_args(pr)) for pr in moving]
    out["mpc_bound_moving_active"] = float(np.mean([s.n_active for s in sols]))
    out["mpc_bound_moving_iterations"] = float(np.mean([s.iterations for s in sols[1:]]))
    prox = make_mpc(horizon, solver="proxsuite")
    n = max(PROXSUITE_MIN_REPEAT, repeat // (horizon // 30 + 1) ** 2)  # its time grows ~ N^2
    out["proxsuite_bound_us"] = _median_us(prox, [fixed], n)
    out["proxsuite_bound_iterations"] = prox.solve(*_args(fixed)).iterations
    out["proxsuite_bound_moving_us"] = _median_us(prox, moving, n)
    return out

