"""Parameter studies behind the paper's comparisons: push-recovery map, EKF on/off, DCM-MPC against
the ZMP MPC baseline, terrain seeds; over several seeds, on the sweep engine.

Every run of a study is a row of the study's Parquet dataset (:mod:`wbc_dcm.sweep`: a Dask cluster,
rows as runs finish, a rerun with the same ``out`` finishes an interrupted study without redoing
a run); the study's table is made from the rows and returned as a plain dict; ``wbc-dcm study
NAME`` prints it and writes ``DIR/NAME.json`` beside the rows in ``DIR/NAME.parquet``. A row is
reused whenever its run (scenario, values, seed) is already there, whatever code made it: after
changing the controller, give a new ``out`` (the table's ``reused_rows`` counts them, and
``reused_other_builds`` those another build made, by build: :func:`wbc_dcm.sweep.build_id`).

Seeds: push and terrain outcomes flip on rounding, so every figure is over ``seeds`` (default
:data:`DEFAULT_SEEDS`, three) and a recovery is reported as recovered-on-k-of-n.

Recovered (push runs): the robot does not fall and the controller does not stop before the
scenario ends (``settle`` s after the push), and it takes at least :data:`RECOVERY_STEPS` more
steps (touchdowns of either sole, from the log's ``touchdowns``) after the push has ended: still
walking, not standing on the spot it was pushed to.

Push map: for each push direction (+y, -y, +x, -x) and phase of the right single support (25, 50,
75 %), with and without step adaptation, the impulse ladder is climbed while at least one seed
recovers; each rung reports k of n seeds recovered, and ``with_adaptation`` / ``without_adaptation``
is the largest impulse (N s) that was recovered on every seed with every smaller rung. Beside
them the LIPM capturability bounds (0-step: the DCM stays over the stance sole; 1-step: one step
within the step limits after the shortest allowed swing).
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

DIRECTIONS = {"+y": (0.0, 1.0), "-y": (0.0, -1.0), "+x": (1.0, 0.0), "-x": (-1.0, 0.0)}
LADDER = (5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 60)
DEFAULT_SEEDS = (0, 1, 2)
TERRAIN_SEEDS = (1, 2, 3)  # terrain seed 0 is the flat-start map of the scenario file; 1-3 are drawn maps
RECOVERY_STEPS = 3  # touchdowns after the push that make "still walking" (module docstring)
METRICS = ("max_dcm_error", "rms_dcm_error", "rms_com_error", "estimation_rmse", "cop_centerline_dev",
           "min_cop_margin", "steps", "distance", "adaptations", "real_time_factor")
ZMP_NOTE = ("the ZMP baseline replaces the DCM-MPC only: it shares the DCM loop's step adaptation and its "
            "CoP realisation (CoM-offset mapping), so it is not the paper's fixed-footstep ZMP preview controller")


# ---- per run, in the workers ---------------------------------------------------------------------


def recovered(row: dict) -> bool:
    """A push run's row is recovered (module docstring): upright to the end, no error, and at least
    :data:`RECOVERY_STEPS` touchdowns after the push (the summary's ``steps_after_push``)."""
    return (row.get("error") is None and row.get("fell") is False
            and (row.get("steps_after_push") or 0) >= RECOVERY_STEPS)


def largest_recovered(ladder, counts: dict, n: int) -> float:
    """The largest rung of ``ladder`` recovered on all ``n`` seeds together with every smaller rung
    (``counts``: rung -> seeds recovered; a rung not run counts as none); 0 if the first is not."""
    best = 0.0
    for J in ladder:
        if counts.get(J, 0) < n:
            break
        best = float(J)
    return best


def _mean(rows: list[dict], key: str):
    vals = [r.get(key) for r in rows]
    vals = [float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def _falls(rows: list[dict]) -> int:
    return sum(bool(r.get("fell") or r.get("error")) for r in rows)


def aggregate(rows: list[dict]) -> dict:
    """Means over seeds of :data:`METRICS` and the falls (or stops) as a count, with ``runs``."""
    return {**{m: _mean(rows, m) for m in METRICS}, "fell": _falls(rows), "runs": len(rows),
            "fall_times": [r.get("fall_time") for r in rows]}


# ---- the engine: one cluster, one dataset, one bar per study -------------------------------------------


class Engine:
    """Runs of one study: a Dask client, the study's Parquet dataset and one progress bar.
    ``Engine(out=None, client=None, workers=None, scheduler=None, progress=True, desc="study")``;
    ``out=None`` keeps the rows in a temporary folder (no resuming)."""

    def __init__(self, out=None, client=None, workers=None, scheduler=None, progress=True, desc="study"):
        self._stack = contextlib.ExitStack()
        self.out = out
        self.client = client
        self.options = (workers, scheduler)
        self.progress, self.desc = progress, desc
        self.bar = None
        self.reused = 0  # runs whose rows were already in ``out`` (an earlier, interrupted or finished, study)
        self.other_builds = collections.Counter()  # of those, how many each other build made (sweep.other_builds)

    def __enter__(self):
        from . import progress as prog
        from . import sweep

        if self.out is None:
            self.out = Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="wbc-study-"))) / "rows"
        if self.client is None:
            self.client = self._stack.enter_context(sweep.cluster(*self.options))
        self.bar = self._stack.enter_context(prog.bar(0, desc=self.desc, unit="run", enabled=self.progress, delay=0.5))
        return self

    def __exit__(self, *exc):
        return self._stack.__exit__(*exc)

    def run(self, runs) -> list[dict]:
        """The rows of ``runs`` (see :func:`wbc_dcm.sweep.execute`), in their order."""
        from . import sweep

        builds = sweep.Dataset(self.out).builds()
        done = {r.run_id for r in runs} & builds.keys()
        self.reused += len(done)
        self.other_builds.update(sweep.other_builds(builds, done))
        return sweep.execute(runs, self.out, self.client, bar=self.bar)

    def reuse(self) -> dict:
        """A study table's ``reused_rows`` and ``reused_other_builds`` (the module docstring)."""
        return {"reused_rows": self.reused, "reused_other_builds": dict(self.other_builds)}


@contextlib.contextmanager
def _engine(engine: Engine | None, **kw):
    if engine is not None:
        yield engine
        return
    with Engine(**kw) as e:
        yield e


def _fixed(overrides) -> dict:
    """``key=value`` strings (``--set``) as the sweep's fixed parameters."""
    from .sweep import parse_assignment

    return dict(parse_assignment(o) for o in overrides)


# ---- push map ----------------------------------------------------------------------------------------


def _push_time(gait, phase: float) -> float:
    """Time at ``phase`` of the right single support that contains the scenario's push time."""
    for s in gait.swings:
        if s.side == "left" and s.t_lift <= 9.0 < s.t_land:
            return s.t_lift + phase * (s.t_land - s.t_lift)
    raise ValueError("no left swing at 9 s")


def capturability(robot, direction: tuple, phase: float, sc=None) -> dict:
    """LIPM bounds (N s) on a push in ``direction`` at ``phase`` of the right single support."""
    from .config import load_scenario
    from .lipm import foot_corners
    from .plan_export import make_plan

    sc = sc or load_scenario("push")
    gait, plan = make_plan(sc, robot)
    t = _push_time(gait, phase)
    sw = gait.swing_at(t)
    f = gait.footsteps[sw.stance].position[:2]
    d = np.asarray(direction, float)
    xi0 = plan.dcm(t)[0]
    import pinocchio as pin

    from .robot import pin_model

    mass = float(pin.computeTotalMass(pin_model(robot)))
    corners = foot_corners(f, gait.footsteps[sw.stance].yaw, *robot.sole_size)
    edge = float(np.max(corners @ d))  # farthest CoP along d
    w = plan.omega
    j0 = max(0.0, mass * w * (edge - xi0 @ d))
    st = sc.controller.step
    T_min = max(st.min_duration - (t - sw.t_lift), 0.15) + gait.ds_split * gait.t_ds
    half = 0.5 * (robot.sole_size[0] if abs(d[0]) > 0.5 else robot.sole_size[1])
    side = 1.0 if sw.side == "left" else -1.0
    if abs(d[0]) > 0.5:
        reach = st.max_length
    else:
        reach = st.max_width if d[1] * side > 0 else -st.min_width  # no crossing toward the stance side
    # capture after one step: the DCM at touchdown (CoP on the far edge meanwhile) over the new sole
    e = math.exp(w * T_min)
    delta = (f @ d + reach + half - edge) / e - (xi0 @ d - edge)
    j1 = max(j0, mass * w * delta)
    return {"time": float(t), "zero_step": float(j0), "one_step": float(j1)}


def push_map(robot_name: str = "biped12", phases=(0.25, 0.5, 0.75), directions=None, ladder=LADDER,
             settle: float = 4.0, seeds=DEFAULT_SEEDS, overrides=(), workers: int | None = None,
             scheduler: str | None = None, client=None, out=None, progress: bool = True,
             engine: Engine | None = None, on_rung: Callable[[float, int, int], None] | None = None) -> dict:
    """The push map of the module docstring over ``seeds``; ``overrides``: extra ``key=value``
    settings of every run; ``settle``: simulated seconds after the push (the scenario's end);
    ``on_rung(impulse, cells, runs)``: called as each rung of the ladder starts, with the cells
    (direction, phase, adaptation) still climbing and the runs that rung submits."""
    from .config import load_scenario
    from .plan_export import make_plan
    from .robot import load_robot
    from .sweep import Run, scenario_ref

    robot = load_robot(robot_name)
    sc = load_scenario("push", [f'robot="{robot_name}"'])
    gait, _ = make_plan(sc, robot)
    directions = list(directions or DIRECTIONS)
    seeds = [int(s) for s in seeds]
    fixed = {"robot": robot_name, **_fixed(overrides)}
    scenario = scenario_ref("push")
    configs = [(dname, ph, adapt) for dname in directions for ph in phases for adapt in (True, False)]
    counts: dict = {c: {} for c in configs}
    alive = list(configs)
    runs = 0
    with _engine(engine, client=client, workers=workers, scheduler=scheduler, out=out, progress=progress,
                 desc="push map") as eng:
        for J in ladder:
            if not alive:
                break
            level = []
            for c in alive:
                dname, ph, adapt = c
                d = DIRECTIONS[dname]
                t = _push_time(gait, ph)
                F = J / sc.push.duration
                params = {"push.time": t, "push.force": [F * d[0], F * d[1], 0.0], "duration": t + settle,
                          "controller.step_adaptation": adapt, **fixed}
                level += [(c, Run(scenario, params, s)) for s in seeds]
            if on_rung is not None:
                on_rung(J, len(alive), len(level))
            rows = eng.run([r for _, r in level])
            runs += len(rows)
            for (c, _), row in zip(level, rows):
                counts[c][J] = counts[c].get(J, 0) + recovered(row)
            alive = [c for c in alive if counts[c][J] > 0]
        reuse = eng.reuse()
    n = len(seeds)
    table = []
    for dname in directions:
        for ph in phases:
            cap = capturability(robot, DIRECTIONS[dname], ph, sc)
            row = {"direction": dname, "phase": ph}
            for adapt, name in ((True, "with_adaptation"), (False, "without_adaptation")):
                k = counts[(dname, ph, adapt)]
                row[name] = largest_recovered(ladder, k, n)
                row[f"{name}_recovered"] = {f"{J:g}": f"{k[J]}/{n}" for J in ladder if J in k}
            row.update(lipm_zero_step=round(cap["zero_step"], 1), lipm_one_step=round(cap["one_step"], 1),
                       push_time=round(cap["time"], 3))
            table.append(row)
    return {"robot": robot_name, "ladder": list(ladder), "seeds": seeds, "settle": settle,
            "recovered_when": f"no fall or stop before the end ({settle:g} s after the push) and >= {RECOVERY_STEPS} "
            "touchdowns after the push", "runs": runs, **reuse, "table": table}


# ---- the other studies ---------------------------------------------------------------------------------


def _runs(scenario: str, variants: dict[str, dict], seeds, fixed: dict):
    """Runs of each variant (name -> parameters) on every seed: ``[(variant, Run)]``."""
    from .sweep import Run, scenario_ref

    ref = scenario_ref(scenario)
    return [(name, Run(ref, {**params, **fixed}, int(s))) for name, params in variants.items() for s in seeds]


def _by_variant(pairs, rows) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for (name, _), row in zip(pairs, rows):
        out.setdefault(name, []).append(row)
    return out


def mpc_comparison(seeds=DEFAULT_SEEDS, workers: int | None = None, scheduler: str | None = None, client=None,
                   out=None, progress: bool = True, overrides=(), push_ladder=LADDER) -> dict:
    """The DCM-MPC against the cart-table ZMP MPC baseline (paper Figure 10), in the same loop: flat
    walking over ``seeds`` (tracking, CoP centre-line distance and margin) and the push map at mid
    right support (both adaptation settings) over the same seeds."""
    kinds = ("dcm", "zmp")
    fixed = _fixed(overrides)
    pairs = _runs("flat", {k: {"controller.mpc.kind": k} for k in kinds}, seeds, fixed)
    result: dict = {"seeds": [int(s) for s in seeds], "note": ZMP_NOTE}
    with Engine(out=out, client=client, workers=workers, scheduler=scheduler, progress=progress, desc="study mpc") as eng:
        flat = _by_variant(pairs, eng.run([r for _, r in pairs]))
        for k in kinds:
            pm = push_map(phases=(0.5,), seeds=seeds, ladder=push_ladder, engine=eng,
                          overrides=[*overrides, f'controller.mpc.kind="{k}"'])
            result[k] = {"flat": aggregate(flat[k]), "push_map": pm["table"], "runs": len(flat[k]) + pm["runs"]}
        result.update(eng.reuse())
    return result


EKF_VARIANTS = {  # name -> parameters: the paper's Fig. 11 pair, the raw estimate without step adaptation, and
    # the EKF with the fixed pendulum omega^2 = g / (c_z - z_ground) in place of the variable one (uneven ground)
    "ekf": {"controller.ekf": True, "controller.step_adaptation": True},
    "ekf_fixed_omega": {"controller.ekf": True, "controller.step_adaptation": True, "controller.estimator.pendulum": "fixed"},
    "raw": {"controller.ekf": False, "controller.step_adaptation": True},
    "raw_fixed_steps": {"controller.ekf": False, "controller.step_adaptation": False},
}


def ekf_comparison(scenario: str = "flat", seeds=DEFAULT_SEEDS, workers: int | None = None,
                   scheduler: str | None = None, client=None, out=None, progress: bool = True, overrides=()) -> dict:
    """EKF on against off (raw measurements), the latter with and without step adaptation, and the
    EKF with a fixed pendulum omega (:data:`EKF_VARIANTS`) on ``scenario``: DCM estimation error,
    tracking, and the paper's measure (Fig. 11), the CoP's mean distance from the stance sole's
    centre line in single support (``cop_centerline_dev``), with the CoP margin."""
    pairs = _runs(scenario, EKF_VARIANTS, seeds, _fixed(overrides))
    with Engine(out=out, client=client, workers=workers, scheduler=scheduler, progress=progress, desc="study ekf") as eng:
        by = _by_variant(pairs, eng.run([r for _, r in pairs]))
    return {"scenario": scenario, "seeds": [int(s) for s in seeds], **eng.reuse(),
            "variants": {k: dict(v) for k, v in EKF_VARIANTS.items()},
            **{k: aggregate(by[k]) for k in EKF_VARIANTS}}


def terrain_sweep(seeds=TERRAIN_SEEDS, workers: int | None = None, scheduler: str | None = None, client=None,
                  out=None, progress: bool = True, overrides=()) -> dict:
    """Terrain seeds with and without step adaptation (known terrain): one row per run, and the
    upright count per setting."""
    variants = {a: {"controller.step_adaptation": a} for a in (True, False)}
    pairs = _runs("terrain", variants, seeds, _fixed(overrides))
    with Engine(out=out, client=client, workers=workers, scheduler=scheduler, progress=progress, desc="study terrain") as eng:
        rows = eng.run([r for _, r in pairs])
        reuse = eng.reuse()
    keys = ("fell", "fall_time", "error", "steps", "distance", "max_dcm_error", "rms_dcm_error", "min_cop_margin",
            "adaptations")
    table = [{"seed": run.seed, "step_adaptation": a, **{k: row.get(k) for k in keys}}
             for (a, run), row in zip(pairs, rows)]
    table.sort(key=lambda r: (r["seed"], not r["step_adaptation"]))
    upright = {("with_adaptation" if a else "without_adaptation"):
               f"{sum(not (r['fell'] or r['error']) for r in table if r['step_adaptation'] == a)}/{len(seeds)}"
               for a in (True, False)}
    return {"seeds": [int(s) for s in seeds], **reuse, "upright": upright, "rows": table}


def report(name: str, data: dict) -> str:
    """The printed table of study ``name`` (``push-map``, ``mpc``, ``ekf``, ``terrain``) from its dict."""
    out: list[str] = []
    if name == "push-map":
        n = len(data["seeds"])
        out.append(f"push map on {data['robot']} ({data['runs']} runs, seeds {_seed_range(data['seeds'])}): largest impulse "
                   f"(N s) recovered on {n} of {n} seeds with every smaller one; then the next rungs as recovered-on-k-of-{n}")
        out.append(f"  recovered: {data['recovered_when']}")
        out.append(f"{'dir':>4} {'phase':>5} {'adapt':>6} {'fixed':>6} {'LIPM 0-step':>11} {'LIPM 1-step':>11}   "
                   "adapt k-of-n above / fixed k-of-n above")
        for r in data["table"]:
            out.append(f"{r['direction']:>4} {r['phase']:5.2f} {r['with_adaptation']:6.0f} {r['without_adaptation']:6.0f} "
                       f"{r['lipm_zero_step']:11.1f} {r['lipm_one_step']:11.1f}   {_above(r, 'with_adaptation')} / "
                       f"{_above(r, 'without_adaptation')}")
    elif name == "mpc":
        out.append(f"DCM-MPC against the ZMP MPC baseline (flat: mean over seeds {_seed_range(data['seeds'])}; push map: "
                   f"mid right support, largest impulse recovered on every seed)")
        out.append(f"  note: {data['note']}")
        out.append(f"{'mpc':>4} {'flat max DCM err':>16} {'rms':>6} {'CoP centre-line':>15} {'CoP margin':>10} {'falls':>5} "
                   f"{'RTF':>5}   push map adapt / fixed (N s): +y -y +x -x")
        for k in ("dcm", "zmp"):
            f = data[k]["flat"]
            pm = {r["direction"]: r for r in data[k]["push_map"]}
            cells = "  ".join(f"{pm[d]['with_adaptation']:.0f}/{pm[d]['without_adaptation']:.0f}" for d in ("+y", "-y", "+x", "-x"))
            out.append(f"{k:>4} {_cm(f['max_dcm_error']):>13} cm {_cm(f['rms_dcm_error']):>3} cm {_mm(f['cop_centerline_dev']):>12} mm "
                       f"{_mm(f['min_cop_margin']):>7} mm {f['fell']:2d}/{f['runs']} {_num(f['real_time_factor']):>5}   {cells}")
    elif name == "ekf":
        out.append(f"EKF on/off on {data['scenario']} (mean over seeds {_seed_range(data['seeds'])}); Fig. 11: the CoP's mean "
                   "distance from the stance sole's centre line in single support")
        out.append(f"{'variant':>16} {'ekf':>5} {'adapt':>5} {'omega':>8} {'est. rmse':>9} {'max DCM err':>11} "
                   f"{'CoP centre-line':>15} {'CoP margin':>10} {'steps':>5} {'falls':>5}")
        for k, v in data["variants"].items():
            r = data[k]
            omega = v.get("controller.estimator.pendulum", "variable") if v["controller.ekf"] else "-"
            out.append(f"{k:>16} {str(v['controller.ekf']):>5} {str(v['controller.step_adaptation']):>5} {omega:>8} "
                       f"{_cm(r['estimation_rmse']):>6} cm {_cm(r['max_dcm_error']):>8} cm {_mm(r['cop_centerline_dev']):>12} mm "
                       f"{_mm(r['min_cop_margin']):>7} mm {_num(r['steps']):>5} {r['fell']:2d}/{r['runs']}")
    else:
        for r in data["rows"]:
            dist = f"{r['distance']:.2f}" if r["distance"] is not None else "-"
            dcm = f"{r['max_dcm_error']:.3f}" if r["max_dcm_error"] is not None else "-"
            out.append(f"seed {r['seed']} adaptation {str(r['step_adaptation']):5s}: fell {r['fell']} steps {r['steps']} "
                       f"distance {dist} m max DCM error {dcm} m" + (f"  ({r['error']})" if r["error"] else ""))
        out.append(f"upright: with adaptation {data['upright']['with_adaptation']}, without {data['upright']['without_adaptation']}")
    return "\n".join(out)


def _seed_range(seeds) -> str:
    if len(seeds) > 1 and list(seeds) == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


def _num(v, scale: float = 1.0, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v * scale, fmt)


def _cm(v) -> str:
    return _num(v, 100.0)


def _mm(v) -> str:
    return _num(v, 1000.0)


def _above(row: dict, name: str) -> str:
    """The rungs above the all-seeds largest as ``J:k/n`` (the recovered-on-k-of-n of the ladder)."""
    rec = row[f"{name}_recovered"]
    cells = [f"{J}:{k}" for J, k in rec.items() if float(J) > row[name]]
    return " ".join(cells) or "-"


def write(out: Path, name: str, data: dict) -> Path:
    """``out/NAME.json`` (the study's table), written whole: a temporary file renamed into place."""
    import os

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    tmp = out / f".{name}.json.tmp"
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)
    return path
