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


def measure(workers: int, runs, out: str) -> tuple[float, float, float]:
    """For the sweep of ``runs`` on a LocalCluster of ``workers`` processes: the seconds the cluster
    took to start, the seconds of :func:`~wbc_dcm.sweep.execute` (the workers' first imports
    included), and the mean number of simulations in flight (their summed ``wall_time`` over the
    execution's: near ``workers`` when the engine runs them side by side, however loaded the machine)."""
    from wbc_dcm import sweep

    t0 = time.perf_counter()
    with sweep.cluster(workers=workers) as client:
        t1 = time.perf_counter()
        rows = sweep.execute(runs, out, client, progress=False)
        t2 = time.perf_counter()
    failed = sum(r["error"] is not None for r in rows)
    if failed:
        raise SystemExit(f"{failed} runs failed")
    return t1 - t0, t2 - t1, sum(r["wall_time"] for r in rows) / (t2 - t1)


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
    runs_s: dict = {1: [], 2: []}
    total_s: dict = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeat):  # interleaved, so both see the same spells of load
            for n in (1, 2):
                start, wall, in_flight = measure(n, runs, os.path.join(d, f"w{n}-{i}"))
                runs_s[n].append(wall)
                total_s[n].append(start + wall)
                print(f"  {n} worker(s): cluster start {start:5.1f} s, runs {wall:6.1f} s ({60 * len(runs) / wall:5.1f} "
                      f"runs/min), {in_flight:.2f} simulations in flight on average (load average {os.getloadavg()[0]:.1f})")
    r, t = ({n: min(v) for n, v in x.items()} for x in (runs_s, total_s))
    print(f"  throughput 2 workers / 1 worker, fastest of {args.repeat} each: {r[1] / r[2]:.2f}x "
          f"({t[1] / t[2]:.2f}x with the cluster's start)")


if __name__ == "__main__":
    main()
