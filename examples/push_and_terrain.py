"""A push-and-terrain test script, the kind to copy and adapt.

Builds the push scenario with two pushes from a dict (+20 N s at 6 s, -15 N s at 10 s), runs it with
a per-tick callback, checks that both pushes acted and that the robot stayed up; then walks a few
seeds of uneven ground and prints how each went. Run: ``python examples/push_and_terrain.py``.
"""

from __future__ import annotations

import numpy as np

from wbc_dcm import load_scenario, simulate


def two_pushes() -> None:
    pushes = [{"time": 6.0, "force": [0.0, 2000.0, 0.0]},   # 10 ms: +20 N s toward the left
              {"time": 10.0, "force": [0.0, -1500.0, 0.0]}]  # -15 N s toward the right
    sc = load_scenario("push", {"push": pushes, "duration": 14.0})
    ticks = []
    worst_tilt = [0.0]

    def on_tick(state) -> None:
        ticks.append(state.t)
        worst_tilt[0] = max(worst_tilt[0], float(state.truth["tilt"]))  # the plant's truth, for our own check

    result = simulate(sc, on_tick=on_tick)
    s, log = result.summary, result.log
    print(f"{len(ticks)} control ticks, fell: {s['fell']}, steps {s['steps']}, worst trunk tilt "
          f"{np.degrees(worst_tilt[0]):.1f} deg")
    for p in s["pushes"]:
        acted = log["push_active"][(log["t"] > p["time"]) & (log["t"] <= p["time"] + p["duration"] + 0.005)]
        print(f"  push at {p['time']:.1f} s: {p['impulse']:.0f} N s on {p['body']}, acted: {bool(acted.any())}")
    assert not s["fell"], s["fall_reason"]


def terrain(seeds=(1, 2, 3)) -> None:
    for seed in seeds:
        s = simulate(load_scenario("terrain", {"seed": seed})).summary
        outcome = f"fell at {s['fall_time']:.1f} s ({s['fall_reason']})" if s["fell"] else "upright"
        print(f"terrain seed {seed}: {outcome}, {s['steps']} steps, {s['distance']:.2f} m")


if __name__ == "__main__":
    two_pushes()
    terrain()
