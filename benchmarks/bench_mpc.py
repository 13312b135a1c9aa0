"""Micro-benchmarks of the controller-side QPs: prints microseconds per solve.

Run: ``python benchmarks/bench_mpc.py``. First the DCM-MPC on the bound walking state of
:mod:`wbc_dcm.mpc_timing` (what ``wbc-dcm bench --json`` reports as ``mpc_bound_us``) at 30, 60
and 120 stages, with the active-set solver and with proxsuite. Then a self-contained straight walk
(0.8 s steps, 0.10 m length, 0.14 m width, 0.22 x 0.12 m soles) with the DCM reference from the
backward recursion (paper eqs. 8-10, SSP only) and a lateral push, closed-loop on the exact LIPM so
the CoP constraints become active. Numbers are wall-clock on this machine; tests never assert on
them.
"""

from __future__ import annotations

import time

import numpy as np

from wbc_dcm.ekf import DcmEkf
from wbc_dcm.mpc import DcmMpc
from wbc_dcm.mpc_timing import time_bound_solve
from wbc_dcm.step_adaptation import StepAdapter
from wbc_dcm.zmp_mpc import ZmpMpc

G = 9.81
Z_C = 0.78
OMEGA = np.sqrt(G / Z_C)
T_STEP = 0.8
HALF_SOLE = np.array([0.11, 0.06])


def walking_reference(n_steps: int = 12, length: float = 0.10, width: float = 0.14):
    feet = np.array([[i * length, (width / 2) * (1 if i % 2 else -1)] for i in range(n_steps)])
    feet[-1, 0] = feet[-2, 0]
    eos = np.empty_like(feet)
    eos[-1] = feet[-1]
    decay = np.exp(-OMEGA * T_STEP)
    for i in range(n_steps - 2, -1, -1):
        eos[i] = feet[i + 1] + decay * (eos[i + 1] - feet[i + 1])

    def at(t: np.ndarray):
        i = np.clip((t // T_STEP).astype(int), 0, n_steps - 1)
        t_end = (i + 1) * T_STEP
        xi = feet[i] + np.exp(OMEGA * (t - t_end))[:, None] * (eos[i] - feet[i])
        return xi, feet[i]

    return at, n_steps * T_STEP


def box_polygon(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    A = np.broadcast_to(a, (len(centres), 4, 2)).copy()
    b = np.stack(
        [centres[:, 0] + HALF_SOLE[0], -centres[:, 0] + HALF_SOLE[0],
         centres[:, 1] + HALF_SOLE[1], -centres[:, 1] + HALF_SOLE[1]], axis=1)
    return A, b


def bench_mpc(horizon: int, dt: float, ticks: int = 180, push_dv: float = 0.1, skip: bool = True,
              solver: str = "active_set") -> dict:
    ref, t_end = walking_reference()
    mpc = DcmMpc(OMEGA, dt, horizon, q=1.0, s=0.1, skip_qp_when_inactive=skip, solver=solver)
    xi = ref(np.array([0.0]))[0][0].copy()
    times, iters, active, qp_times = [], [], 0, []
    for k in range(ticks):
        t = k * dt
        ts = t + dt * np.arange(horizon + 1)
        xi_ref, cop_ref = ref(ts)
        A, b = box_polygon(cop_ref[:horizon])
        t0 = time.perf_counter()
        sol = mpc.solve(xi, xi_ref, cop_ref[:horizon], A, b)
        times.append(time.perf_counter() - t0)
        if sol.status != "UNCONSTRAINED_OPTIMAL":
            qp_times.append(times[-1])
        iters.append(sol.iterations)
        p = sol.cop[0]
        active += bool(np.any(A[0] @ p >= b[0] - 1e-6))
        xi = p + np.exp(OMEGA * dt) * (xi - p)
        if k == ticks // 3:
            xi = xi + np.array([0.0, push_dv / OMEGA])
    t = np.array(times) * 1e6
    tq = np.array(qp_times) * 1e6 if qp_times else np.array([np.nan])
    return dict(median=np.median(t), p90=np.percentile(t, 90), max=t.max(),
                iters=np.mean(iters), active=active / ticks, qp_frac=len(qp_times) / ticks,
                qp_median=np.median(tq))


def bench_step_adaptation(solves: int = 2000) -> dict:
    sa = StepAdapter(OMEGA, T_min=0.3, T_max=1.0, max_length=0.4, min_width=0.06, max_width=0.4)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(solves):
        xi = np.array([0.05, -0.02]) + rng.normal(0.0, 0.03, 2)
        t0 = time.perf_counter()
        sa.solve(0.3, xi, np.array([0.0, -0.07]), 0.0, "left", np.array([0.1, 0.07]), 0.5,
                 np.array([-0.03, -0.04]))
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e6
    return dict(median=np.median(t), p90=np.percentile(t, 90), max=t.max())


def bench_ekf(steps: int = 5000) -> dict:
    ekf = DcmEkf(dt=0.001)
    ekf.reset(np.array([0.0, 0.0, Z_C]))
    rng = np.random.default_rng(0)
    times = []
    for _ in range(steps):
        c = np.array([0.0, 0.0, Z_C]) + rng.normal(0, 0.002, 3)
        t0 = time.perf_counter()
        ekf.step(c, rng.normal(0, 0.005, 2), True, rng.normal(0, 0.1, 3), np.zeros(2))
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e6
    return dict(median=np.median(t), p90=np.percentile(t, 90), max=t.max())


def bench_zmp_mpc(horizon: int = 32, dt: float = 0.05, ticks: int = 140) -> dict:
    ref, _ = walking_reference()
    mpc = ZmpMpc(OMEGA, dt, horizon)
    state = np.zeros((3, 2))
    state[0] = ref(np.array([0.0]))[1][0]
    times, iters = [], []
    for k in range(ticks):
        ts = (k + 1 + np.arange(horizon)) * dt
        cop_ref = ref(ts)[1]
        A, b = box_polygon(cop_ref)
        t0 = time.perf_counter()
        sol = mpc.solve(state, cop_ref, A, b)
        times.append(time.perf_counter() - t0)
        iters.append(sol.iterations)
        state = sol.next_state
    t = np.array(times) * 1e6
    return dict(median=np.median(t), p90=np.percentile(t, 90), max=t.max(), iters=np.mean(iters))


def main() -> None:
    print("DcmMpc on the bound walking state (mpc_timing; medians, us; 'moving': 20 closed-loop ticks):")
    for horizon in (30, 60, 120):
        r = time_bound_solve(horizon, repeat=200)
        print(f"  N={horizon:3d}: unconstrained {r['mpc_unconstrained_us']:6.1f}; bound {r['mpc_bound_us']:6.1f} "
              f"({r['mpc_bound_active']} rows active, {r['mpc_bound_iterations']} iterations), "
              f"moving {r['mpc_bound_moving_us']:6.1f} ({r['mpc_bound_moving_iterations']:.1f} iterations), "
              f"cold {r['mpc_bound_cold_us']:6.1f} ({r['mpc_bound_cold_iterations']} iterations); "
              f"proxsuite bound {r['proxsuite_bound_us']:8.1f}, moving {r['proxsuite_bound_moving_us']:8.1f}")
    print("DcmMpc, closed-loop walk with a lateral push (one solve per MPC period over 7 s):")
    for horizon, dt in ((20, 0.05), (25, 0.04), (30, 0.03), (40, 0.02)):
        ticks = int(7.0 / dt)
        r = bench_mpc(horizon, dt, ticks=ticks)
        a = bench_mpc(horizon, dt, ticks=ticks, skip=False, solver="proxsuite")
        print(f"  N={horizon:2d} T={dt:.2f}s: median {r['median']:5.0f} us, p90 {r['p90']:5.0f} us, "
              f"max {r['max']:5.0f} us; QP solved on {100 * r['qp_frac']:.0f}% of ticks "
              f"(median {r['qp_median']:5.0f} us there); first-stage CoP on a bound {100 * r['active']:.0f}%; "
              f"proxsuite every tick: median {a['median']:5.0f} us, {a['iters']:.1f} iterations")
    r = bench_zmp_mpc()
    print(f"ZmpMpc N=32 T=0.05s (walk, SSP polygons): median {r['median']:6.0f} us, p90 {r['p90']:6.0f} us, "
          f"max {r['max']:6.0f} us, {r['iters']:.1f} iterations")
    r = bench_step_adaptation()
    print(f"StepAdapter: median {r['median']:6.0f} us, p90 {r['p90']:6.0f} us, max {r['max']:6.0f} us")
    r = bench_ekf()
    print(f"DcmEkf.step: median {r['median']:6.0f} us, p90 {r['p90']:6.0f} us, max {r['max']:6.0f} us")


if __name__ == "__main__":
    main()
