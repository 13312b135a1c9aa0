"""Sweep throughput with 1 and with 2 worker processes: prints runs per minute and their ratio.

Run: ``python benchmarks/bench_sweep.py [--seeds 0-3] [--duration 0] [--repeat 2]``. The
sweep is the issue's (``push``, ``push.force`` = +-15 N s) over the seeds, the full scenario unless
``--duration`` (s) is given. Each worker count runs the whole sweep into a fresh dataset, the
cluster's start included (what a user waits for), ``--repeat`` times, interleaved; the ratio of
the fastest of each is what a second core buys. Wall-clock on a shared machine: run it when the
machine is otherwise idle; tests never assert on it.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time


def measure(workers: int, runs, out: str) -> tuple[float, float]:
    """Seconds for the sweep of ``runs`` on a LocalCluster of ``workers`` processes, and the mean
    number of simulations in flight (their summed ``wall_time`` over the sweep's: near ``workers``
    when the engine runs them side by side, however loaded the machine)."""
    from wbc_dcm import sweep

    t0 = time.perf_counter()
    with sweep.cluster(workers=workers) as client:
        rows = sweep.execute(runs, out, client, progress=False)
    wall = time.perf_counter() - t0
    failed = sum(r["error"] is not None for r in rows)
    if failed:
        raise SystemExit(f"{failed} runs failed")
    return wall, sum(r["wall_time"] for r in rows) / wall


def main() -> None:
    from wbc_dcm import sweep

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-3", help="seeds (default 0-3: 8 runs)")
    ap.add_argument("--duration", type=float, default=0.0, help="simulated seconds of each run (0: the whole scenario)")
    ap.add_argument("--repeat", type=int, default=2, help="sweeps per worker count, interleaved; the fastest counts")
    args = ap.parse_args()
    fixed = {"duration": args.duration} if args.duration > 0 else {}
    runs = sweep.plan("push", {"push.force": [[0, 1500, 0], [0, -1500, 0]]}, sweep.parse_seeds(args.seeds), fixed)
    print(f"{len(runs)} runs of push ({args.duration or 'whole scenario'} s), load average {os.getloadavg()[0]:.1f}")
    walls: dict = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeat):  # interleaved, so both see the same spells of load
            for n in (1, 2):
                wall, in_flight = measure(n, runs, os.path.join(d, f"w{n}-{i}"))
                walls[n].append(wall)
                print(f"  {n} worker(s): {wall:6.1f} s, {60 * len(runs) / wall:5.1f} runs/min, "
                      f"{in_flight:.2f} simulations in flight on average (load average {os.getloadavg()[0]:.1f})")
    best = {n: min(w) for n, w in walls.items()}
    print(f"  throughput 2 workers / 1 worker, fastest of {args.repeat} each: {best[1] / best[2]:.2f}x")


if __name__ == "__main__":
    main()
