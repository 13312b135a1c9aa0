"""``wbc-dcm reproduce``: the paper's evidence regenerated from the code, as one self-contained page.

Every number and figure of the report is computed by the run that writes it (never read from an
earlier run or a stored table): the paper's three simulations (flat, the push at 9 s in the middle
of the right single support, terrain) with the DCM-MPC, drawn as the paper's Figures 7-9 (the
CoM's coronal, sagittal and vertical motion of the three runs, red / blue / green, beside their
plans); the ZMP baselines under the push and on terrain (Fig. 10); the real ZMP (the CoP from the
sole wrenches) with and without the EKF and its distance from the stance sole's centre line
(Fig. 11); the two CoP realisations (``controller.cop_mode``); the push-recovery map beside the
LIPM capturability bounds and PlaCo's own open-loop walker; terrain seeds; one table of every
headline figure with the command that makes it; timing.

Sections (:data:`SECTIONS`, ``--only`` picks some): ``sims`` (1), ``zmp`` (2), ``ekf`` (3),
``cop`` (4), ``push-map`` (5), ``terrain`` (6), the headline table (7, always), ``bench`` (8; the
report's own time is always given).

Runs. Single runs (a scenario, its overrides and a seed: a :class:`wbc_dcm.sweep.Run`) go to the
sweep engine's Dask cluster, each at most once (the sections share them: the flat DCM-MPC run of
seed 0 is Fig. 7's red curve, the EKF table's first row and the CoP table's tracking row); the
push maps climb their ladders on the same cluster (:func:`wbc_dcm.studies.push_map`, and
:func:`placo_push_map` for PlaCo's walker), each in a thread of its own, so that the cluster's
workers stay busy. The benchmark runs last, in this process, with the cluster closed.

Profiles (:class:`Profile`): :data:`FULL` (seeds 0-2, the studies' ladder, terrain seeds 1-16)
and :data:`QUICK` (``--quick``: seed 0, the push maps at mid support on a two-rung ladder, one terrain
seed, fewer variants; the same sections).

Output: ``DIR/report.html`` (images embedded as base64 PNG), ``DIR/report.md`` (the same text and
tables, the images as PNG files beside it) and ``DIR/report.json`` (every figure as data), written
into a hidden temporary folder beside ``DIR`` and renamed into place when whole
(:class:`wbc_dcm.outputs.RunFolder`): an existing report is kept (the new one goes to ``DIR-1``
...) unless ``--force``.

Units: SI in the data; the tables say cm, mm, N s where they use them. World frame x forward, y
left, z up.
"""

from __future__ import annotations

import base64
import concurrent.futures
import html
import io
import json
import math
import os
import platform
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import studies
from .errors import ConfigError

SECTIONS = ("sims", "zmp", "ekf", "cop", "push-map", "terrain", "bench")
# The paper gives no magnitude for its push; 25 N s (2500 N for 10 ms) toward +y is the README's push run
PAPER_PUSH_FORCE = (0.0, 2500.0, 0.0)
MPC_KINDS = {  # controller.mpc.kind -> how the report names it
    "dcm": "DCM-MPC (the paper's controller)",
    "zmp": "ZMP preview MPC in the DCM loop (shares its step adaptation and CoP realisation)",
    "zmp_fixed": "ZMP preview MPC on fixed footsteps and timing (the paper's baseline)",
}
KIND_COLORS = {"dcm": "tab:red", "zmp": "tab:blue", "zmp_fixed": "tab:green"}
SIM_COLORS = {"flat": "tab:red", "push": "tab:blue", "terrain": "tab:green"}  # the paper's Figs. 7-9
# EKF variants (Fig. 11): the paper's pair, the raw estimate without adaptation, the paper's weight tuning
EKF_VARIANTS = {
    "ekf": ({}, "MPC + EKF (the default)"),
    "raw": ({"controller.ekf": False}, "MPC on the raw estimate, with step adaptation"),
    "raw_fixed_steps": ({"controller.ekf": False, "controller.step_adaptation": False},
                        "MPC on the raw estimate, without step adaptation"),
    "ekf_weight_tuning": ({"controller.weight_tuning": True}, "MPC + EKF with the paper's weight tuning (eqs. 29-30)"),
}
COP_MODES = {"tracking": "CoP tracking loop (foot damping on the sole sensors; the default)",
             "com_offset": "CoM-offset mapping alone (open loop)"}
LOG_KEYS = ("t", "com", "com_plan", "com_cmd", "dcm", "dcm_ref", "cop", "cop_cmd", "fz", "feet_pos", "feet_yaw",
            "touchdowns", "sole_size", "push_time")  # what the figures read of a run's log
# s of the flat walk Fig. 11 shows: five steps after the first, before the raw estimate with step adaptation
# has walked off its plan (it fell at 6.7 s on seed 0 when this was written; the whole-run figures are in the table)
FIG11_WINDOW = (2.2, 6.2)
COP_WINDOW = (5.0, 9.0)  # s of the flat walk the CoP-realisation figure shows: five steps in steady walking
FIG_DPI = 90  # pixels per inch of the report's images (a 12 x 4 in figure: 1080 x 360 pixels)


@dataclass(frozen=True)
class Profile:
    """How much a report runs: ``seeds`` of every multi-seed figure, the push maps' impulse
    ``ladder`` (N s) at the ``phases`` of the right single support (the ZMP baselines' maps: at
    mid support only, toward ``zmp_directions``), ``terrain_seeds`` (section 6), the ZMP baselines'
    scenarios ``mpc_scenarios`` (their terrain runs on ``mpc_terrain_seeds``), the ``ekf_variants``
    (keys of :data:`EKF_VARIANTS`), the ``cop_scenarios`` of both CoP realisations, and the
    benchmark's repeats and simulated seconds."""

    name: str
    seeds: tuple
    ladder: tuple
    phases: tuple
    terrain_seeds: tuple
    mpc_terrain_seeds: tuple
    mpc_scenarios: tuple
    zmp_directions: tuple
    ekf_variants: tuple
    cop_scenarios: tuple
    bench_repeat: int
    bench_duration: float
    bench_mpc_repeat: int


FULL = Profile("full", seeds=studies.DEFAULT_SEEDS, ladder=studies.LADDER, phases=(0.25, 0.5, 0.75),
               terrain_seeds=tuple(range(1, 17)), mpc_terrain_seeds=studies.TERRAIN_SEEDS,
               mpc_scenarios=("flat", "push", "terrain"), zmp_directions=("+y", "-y"),
               ekf_variants=tuple(EKF_VARIANTS), cop_scenarios=("flat", "push"),
               bench_repeat=3, bench_duration=6.0, bench_mpc_repeat=200)
# --quick: a look at every section in a few minutes (CI runs it); each figure from seed 0 only, the push
# maps at mid support on a two-rung ladder (the ZMP maps, in both profiles, toward +-y: the paper's push is lateral)
QUICK = Profile("quick", seeds=(0,), ladder=(20, 40), phases=(0.5,), terrain_seeds=(1,), mpc_terrain_seeds=(1,),
                mpc_scenarios=("push", "terrain"), zmp_directions=("+y", "-y"),
                ekf_variants=("ekf", "raw", "raw_fixed_steps"), cop_scenarios=("flat",),
                bench_repeat=1, bench_duration=3.0, bench_mpc_repeat=50)


# ---- in the workers ----------------------------------------------------------------------------------


def simulate_run(run, keep_log: bool) -> dict:
    """One closed-loop run in a worker: ``{"summary", "derived", "log"}`` (``log``: the
    :data:`LOG_KEYS` arrays when ``keep_log``), or ``{"error": str}`` when it raised."""
    try:
        from .config import load_scenario
        from .sim import simulate
        from .sweep import _robot

        sc = load_scenario(run.scenario, run.overrides())
        res = simulate(sc, _robot(sc.robot))
        log = {k: np.asarray(res.log[k]) for k in LOG_KEYS if k in res.log} if keep_log else None
        return {"summary": res.summary, "derived": cop_tracking(res.log), "log": log}
    except Exception as e:  # noqa: BLE001  (a failed run is reported, never lost)
        return {"error": f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"}


def placo_run(params: dict, duration: float) -> dict:
    """PlaCo's open-loop walker (:func:`wbc_dcm.placo_walk.walk`) on the push scenario with the
    overrides ``params``, for ``duration`` s: its summary with ``error`` (None, or why it raised)."""
    try:
        from .config import load_scenario
        from .placo_walk import walk
        from .sweep import Run, _robot

        sc = load_scenario("push", Run("push", params, 0).overrides())
        return {**walk(sc, _robot(sc.robot), duration=duration), "error": None}
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {e}"}


# ---- measures of a log -------------------------------------------------------------------------------


def cop_tracking(log: dict) -> dict:
    """The true CoP minus the balance part's command (``cop - cop_cmd``) per axis: rms and mean (m)
    in single and double support (:func:`wbc_dcm.sim.support_masks`), keys ``cop_{ss,ds}_{rms,mean}_{x,y}``."""
    from .sim import support_masks

    err = np.asarray(log["cop"], float) - np.asarray(log["cop_cmd"], float)
    ss, ds = support_masks(log)
    ok = np.all(np.isfinite(err), axis=1)
    out = {}
    for phase, mask in (("ss", ss & ok), ("ds", ds & ok)):
        e = err[mask]
        for j, ax in enumerate("xy"):
            out[f"cop_{phase}_rms_{ax}"] = float(np.sqrt(np.mean(e[:, j] ** 2))) if len(e) else None
            out[f"cop_{phase}_mean_{ax}"] = float(np.mean(e[:, j])) if len(e) else None
    return out


def stance_centre(log: dict, axis: int) -> np.ndarray:
    """The stance sole's centre coordinate ``axis`` (0 x, 1 y) in single support, nan elsewhere."""
    from .sim import CONTACT_FORCE

    loaded = np.asarray(log["fz"], float) > CONTACT_FORCE
    i = np.argmax(loaded, axis=1)
    c = np.asarray(log["feet_pos"], float)[np.arange(len(i)), i, axis]
    return np.where(loaded.sum(axis=1) == 1, c, np.nan)


# ---- the runs of a report ----------------------------------------------------------------------------


class Runner:
    """Single runs on the cluster, each at most once: :meth:`add` returns the run's identity;
    :meth:`start` submits them; :meth:`result` waits for one (its dict from :func:`simulate_run`)."""

    def __init__(self, client):
        self.client = client
        self.runs: dict = {}  # run_id -> [Run, keep_log]
        self.futures: dict = {}

    def add(self, scenario: str, params: dict, seed: int, log: bool = False) -> str:
        from .sweep import Run, scenario_ref

        run = Run(scenario_ref(scenario), dict(params), int(seed))
        entry = self.runs.setdefault(run.run_id, [run, False])
        entry[1] |= log
        return run.run_id

    def check(self) -> None:
        """Every run's scenario loads (a ConfigError names the bad key before any work)."""
        from .config import load_scenario

        for run, _ in self.runs.values():
            load_scenario(run.scenario, run.overrides())

    def start(self) -> None:
        for rid, (run, keep) in self.runs.items():
            if rid not in self.futures:
                self.futures[rid] = self.client.submit(simulate_run, run, keep, key=f"wbc-report-{rid}", pure=False)

    def result(self, rid: str) -> dict:
        try:
            return self.futures[rid].result()
        except Exception as e:  # noqa: BLE001  (a lost worker)
            return {"error": f"{type(e).__name__}: {e}"}

    def row(self, rid: str) -> dict:
        """The run as a study's row: its summary, derived columns and ``error``."""
        r = self.result(rid)
        s = dict(r.get("summary") or {})
        return {**s, **(r.get("derived") or {}), "error": r.get("error") or s.get("error")}

    def log(self, rid: str) -> dict | None:
        return self.result(rid).get("log")


def placo_push_map(client, robot_name: str, phases, ladder, settle: float = 4.0, on_rung=None) -> dict:
    """PlaCo's open-loop walker under the push map's pushes (the directions and phases of
    :func:`wbc_dcm.studies.push_map`), the ladder climbed while it recovers (the same rule,
    :func:`wbc_dcm.studies.recovered`). It reads no sensor, so a seed changes nothing: one run a rung.
    ``on_rung(impulse, cells, runs)`` as in :func:`wbc_dcm.studies.push_map`.
    Returns ``{"table": [{direction, phase, largest, recovered: {J: bool}}], "runs": n}``."""
    from .config import load_scenario
    from .robot import load_robot

    robot = load_robot(robot_name)
    sc = load_scenario("push", [f'robot="{robot_name}"'])
    configs = [(d, ph) for d in studies.DIRECTIONS for ph in phases]
    times = {c: studies.capturability(robot, studies.DIRECTIONS[c[0]], c[1], sc)["time"] for c in configs}
    rec: dict = {c: {} for c in configs}
    alive, runs = list(configs), 0
    for J in ladder:
        if not alive:
            break
        if on_rung is not None:
            on_rung(J, len(alive), len(alive))
        futs = {}
        for c in alive:
            d, t = studies.DIRECTIONS[c[0]], times[c]
            F = J / sc.push.duration
            params = {"robot": robot_name, "push.time": t, "push.force": [F * d[0], F * d[1], 0.0], "duration": t + settle}
            futs[c] = client.submit(placo_run, params, t + settle, pure=False)
        for c, f in futs.items():
            try:
                row = f.result()
            except Exception as e:  # noqa: BLE001
                row = {"error": str(e)}
            rec[c][J] = studies.recovered(row)
            runs += 1
        alive = [c for c in alive if rec[c][J]]
    table = [{"direction": d, "phase": ph,
              "largest": studies.largest_recovered(ladder, {J: int(v) for J, v in rec[(d, ph)].items()}, 1),
              "recovered": {f"{J:g}": v for J, v in rec[(d, ph)].items()}} for d, ph in configs]
    return {"table": table, "runs": runs}


HEARTBEAT = 60.0  # s between two progress lines while the push maps climb their ladders


@dataclass
class Job:
    """A long piece of work (a push map) run in a thread: its name, result and duration (s)."""

    name: str
    future: concurrent.futures.Future | None = None
    seconds: float | None = None
    rung: str = "starting"  # where its ladder is, for the progress lines

    def climbing(self, impulse: float, cells: int, runs: int) -> None:
        self.rung = f"{impulse:g} N s, {cells} cells climbing ({runs} runs)"


def _seed_text(seeds) -> str:
    return studies._seed_range(list(seeds))


def _toml(v) -> str:
    from .sweep import toml_value

    return toml_value(v)


def _set(params: dict) -> str:
    """``--set`` options of ``params`` as one shell-quoted string."""
    return " ".join(f"--set '{k}={_toml(v)}'" for k, v in params.items())


# ---- collecting the data -------------------------------------------------------------------------------


class Collect:
    """Everything a report shows, computed on one cluster (see the module docstring)."""

    def __init__(self, profile: Profile, sections, client, say):
        self.p, self.sections, self.client, self.say = profile, set(sections), client, say
        self.runner = Runner(client)
        self.jobs: dict[str, Job] = {}
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="report")
        self.stopped = False  # set when the report is abandoned (a signal): the jobs' last rows are lost workers
        self.ids: dict = {}

    def want(self, *names) -> bool:
        return any(n in self.sections for n in names)

    # -- what runs ------------------------------------------------------------------------------------
    def plan(self) -> None:
        p, add = self.p, self.runner.add
        push = {"push.force": list(PAPER_PUSH_FORCE)}
        ids = self.ids
        if self.want("sims"):
            ids["sims"] = {"flat": add("flat", {}, 0, log=True), "push": add("push", push, 0, log=True),
                           "terrain": add("terrain", {}, p.mpc_terrain_seeds[0], log=True)}
        if self.want("zmp"):
            z = ids["zmp"] = {}
            for kind in MPC_KINDS:
                kp = {} if kind == "dcm" else {"controller.mpc.kind": kind}
                for scn in p.mpc_scenarios:
                    seeds = p.mpc_terrain_seeds if scn == "terrain" else p.seeds
                    z[(scn, kind)] = [add(scn, {**(push if scn == "push" else {}), **kp}, s,
                                          log=scn != "flat" and s == seeds[0]) for s in seeds]
        if self.want("ekf"):
            ids["ekf"] = {v: [add("flat", params, s, log=s == p.seeds[0]) for s in p.seeds]
                          for v, (params, _) in EKF_VARIANTS.items() if v in p.ekf_variants}
        if self.want("cop"):
            ids["cop"] = {}
            for scn in p.cop_scenarios:
                for m in COP_MODES:
                    params = {**(push if scn == "push" else {}), **({} if m == "tracking" else {"controller.cop_mode": m})}
                    ids["cop"][(scn, m)] = [add(scn, params, s, log=s == p.seeds[0] and scn == "flat") for s in p.seeds]
        if self.want("terrain"):
            ids["terrain"] = {(s, a): add("terrain", {} if a else {"controller.step_adaptation": False}, s, log=a)
                              for s in p.terrain_seeds for a in (True, False)}
        self.runner.check()

    def start(self) -> None:
        """Push maps first (their ladders are the long poles), then every single run."""
        p = self.p
        if self.want("push-map"):
            self._job("push map (DCM-MPC)", lambda job: studies.push_map(
                phases=p.phases, seeds=p.seeds, ladder=p.ladder, client=self.client, progress=False, on_rung=job.climbing))
            self._job("push map (PlaCo open loop)", lambda job: placo_push_map(self.client, "biped12", p.phases, p.ladder,
                                                                               on_rung=job.climbing))
        if self.want("zmp"):
            for kind, adapt in (("zmp", True), ("zmp_fixed", False)):
                ov = [f'controller.mpc.kind="{kind}"', f"controller.step_adaptation={str(adapt).lower()}"]
                self._job(f"push map ({kind})", lambda job, ov=ov: studies.push_map(
                    phases=(0.5,), directions=p.zmp_directions, seeds=p.seeds, ladder=p.ladder, client=self.client,
                    overrides=ov, progress=False, on_rung=job.climbing))
        self.runner.start()
        self.say(f"{len(self.runner.runs)} single runs and {len(self.jobs)} push maps submitted to the cluster")

    def _job(self, name: str, fn) -> None:
        """Run ``fn(job)`` in a thread; ``job.climbing`` is its ladder's progress callback."""
        job = self.jobs[name] = Job(name)

        def run():
            t0 = time.perf_counter()
            out = fn(job)
            self.jobs[name].seconds = time.perf_counter() - t0
            if not self.stopped:
                self.say(f"{name}: done ({out.get('runs', '?')} runs, {self.jobs[name].seconds / 60:.1f} min)")
            return out

        job.future = self.pool.submit(run)

    def wait(self) -> None:
        """Until every run is done, saying how far it is every :data:`HEARTBEAT` s."""
        import distributed

        futs = list(self.runner.futures.values())
        done, last = 0, time.perf_counter()
        for _ in distributed.as_completed(futs):
            done += 1
            if time.perf_counter() - last > HEARTBEAT or done == len(futs):
                last = time.perf_counter()
                self.say(f"single runs: {done} of {len(futs)} done")
        pending = {j.future: j for j in self.jobs.values()}
        while pending:
            finished, _ = concurrent.futures.wait(pending, timeout=HEARTBEAT, return_when="FIRST_COMPLETED")
            for f in finished:
                pending.pop(f).future.result()  # (a job's error is raised here)
            if pending and not finished:
                busy = sum(len(v) for v in self.client.processing().values())
                self.say(f"still climbing ({busy} runs on the workers): "
                         + "; ".join(f"{j.name} at {j.rung}" for j in pending.values()))
        self.pool.shutdown()

    def job(self, name: str) -> dict:
        return self.jobs[name].future.result()


# ---- figures ---------------------------------------------------------------------------------------------


def _figure(size):
    from .plots import ShownFigure

    return ShownFigure(figsize=size)


def _fell_mark(ax, log, summary, y, color):
    if summary.get("fell") and len(log["t"]):
        ax.plot(log["t"][-1], y[-1], "x", color=color, ms=9, mew=2)


def com_figure(logs: dict, summaries: dict, axis: int, fig_n: int):
    """Figs. 7-9 as the paper draws them: the true CoM along ``axis`` (1 coronal y, 0 sagittal x,
    2 height z) of the three simulations (red flat, blue push, green terrain), each beside its
    plan (x, y: the plan made before walking; z: the task stack's CoM height command), dashed."""
    what = {1: "coronal plane (y)", 0: "sagittal plane (x)", 2: "height (z)"}[axis]
    fig = _figure((12, 4))
    ax = fig.add_subplot(1, 1, 1)
    for name, log in logs.items():
        c = SIM_COLORS[name]
        ax.plot(log["t"], log["com"][:, axis], color=c, lw=1.2, label=f"simulation: {name}")
        ref = log["com_plan"][:, axis] if axis < 2 else log["com_cmd"][:, 2]
        ax.plot(log["t"], ref, color=c, lw=0.8, ls="--", alpha=0.7, label=f"{name}: {'plan' if axis < 2 else 'command'}")
        _fell_mark(ax, log, summaries[name], log["com"][:, axis], c)
    if "push" in logs and "push_time" in logs["push"]:
        ax.axvline(float(logs["push"]["push_time"]), color="m", lw=0.8, ls=":", label="push")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"CoM {'yxz'[[1, 0, 2].index(axis)]} [m]")
    ax.set_title(f"Fig. {fig_n}. Displacement of the CoM: {what}")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def zmp_figure(logs: dict, summaries: dict):
    """Fig. 10 as the paper draws it: (a) CoM y and (b) CoM z under the push, (c) CoM y and (d)
    CoM z on terrain, for the DCM-MPC and both ZMP baselines (x: where a run fell)."""
    fig = _figure((12, 7))
    axes = fig.subplots(2, 2)
    for r, scn in enumerate(("push", "terrain")):
        for c, axis in enumerate((1, 2)):
            ax = axes[r, c]
            for kind in reversed(MPC_KINDS):  # the DCM-MPC drawn last, on top
                log = logs.get((scn, kind))
                if log is None or not len(log["t"]):
                    continue
                s = summaries[(scn, kind)]
                lab = f"{kind}" + (f" (fell at {s['fall_time']:.1f} s)" if s.get("fell") else "")
                ax.plot(log["t"], log["com"][:, axis], color=KIND_COLORS[kind], lw=1.0, label=lab)
                _fell_mark(ax, log, s, log["com"][:, axis], KIND_COLORS[kind])
            ax.set_title(f"({'abcd'[2 * r + c]}) {scn}: CoM {'y (coronal)' if axis == 1 else 'z (height)'}")
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"CoM {'y' if axis == 1 else 'z'} [m]")
            ax.legend(fontsize=7)
    fig.suptitle("Fig. 10. ZMP against DCM: dcm = DCM-MPC; zmp = ZMP MPC in the DCM loop; zmp_fixed = ZMP MPC on "
                 "fixed footsteps (the paper's baseline)", fontsize=9)
    fig.tight_layout()
    return fig


def _window(log: dict, window) -> np.ndarray:
    return (log["t"] >= window[0]) & (log["t"] <= window[1])


def ekf_figure(logs: dict, summaries: dict, window=FIG11_WINDOW):
    """Fig. 11 over ``window`` s: the real ZMP (true CoP) (a) coronal and (b) sagittal with and
    without the EKF, the stance sole's centre beside it (grey), and (c) the CoP's distance from the
    stance sole's centre line (the legend: its mean over the whole run)."""
    from .sim import centre_line_offset

    fig = _figure((12, 9))
    axes = fig.subplots(3, 1, sharex=True)
    colors = {"raw_fixed_steps": "tab:blue", "raw": "tab:orange", "ekf": "tab:red"}  # drawn in this order
    ref = logs.get("ekf")
    for j, axis in enumerate((1, 0)):
        ax = axes[j]
        if ref is not None:
            w = _window(ref, window)
            ax.plot(ref["t"][w], stance_centre(ref, axis)[w], color="0.5", lw=5, alpha=0.5,
                    label="stance sole centre (MPC + EKF run)")
        for v in colors:
            log = logs.get(v)
            if log is not None and len(log["t"]):
                w = _window(log, window)
                ax.plot(log["t"][w], log["cop"][w, axis], color=colors[v], lw=1.2 if v == "ekf" else 0.7,
                        label=EKF_VARIANTS[v][1])
        plane = "coronal plane (y)" if axis else "sagittal plane (x)"
        ax.set_title(f"Fig. 11({'ab'[j]}). Real ZMP (CoP from the sole wrenches), {plane}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"CoP {'y' if axis else 'x'} [m]")
        ax.legend(fontsize=7, ncol=2)
    ax = axes[2]
    for v in colors:
        log = logs.get(v)
        if log is not None and len(log["t"]):
            w = _window(log, window)
            ax.plot(log["t"][w], 1e3 * centre_line_offset(log)[w], color=colors[v], lw=1.2 if v == "ekf" else 0.7,
                    label=f"{v}: mean |distance| over the run {1e3 * summaries[v]['cop_centerline_dev']:.1f} mm")
    ax.axhline(0.0, color="0.5", lw=1)
    ax.set_title("(c) the CoP's lateral distance from the stance sole's centre line, single support (+ left)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [mm]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def cop_figure(logs: dict, window=COP_WINDOW):
    """The true CoP against the balance part's command, x and y, in both CoP realisations (flat,
    seed 0) over ``window`` s of walking (shaded: double support)."""
    from .sim import support_masks

    fig = _figure((12, 6))
    axes = fig.subplots(2, 2, sharex=True)
    for c, (mode, log) in enumerate(logs.items()):
        t = log["t"]
        w = (t >= window[0]) & (t <= window[1])
        _, ds = support_masks(log, guard=0.0)
        for r, axis in enumerate((1, 0)):
            ax = axes[r, c]
            ax.fill_between(t[w], 0, 1, where=ds[w], color="0.9", transform=ax.get_xaxis_transform(), lw=0)
            ax.plot(t[w], log["cop_cmd"][w, axis], color="tab:purple", lw=1.0, label="cop_cmd (the MPC's CoP)")
            ax.plot(t[w], log["cop"][w, axis], color="k", lw=0.7, label="true CoP")
            ax.set_title(f"{mode}: CoP {'y' if axis else 'x'}", fontsize=9)
            ax.set_ylabel(f"{'y' if axis else 'x'} [m]")
            if r == 1:
                ax.set_xlabel("t [s]  (grey: double support)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def push_map_figure(ours: dict, placo: dict | None):
    """Largest impulse recovered per direction, one panel per phase of the right single support:
    DCM-MPC with and without step adaptation, PlaCo's open-loop walker, the LIPM bounds (lines)."""
    phases = sorted({r["phase"] for r in ours["table"]})
    fig = _figure((12, 4))
    axes = fig.subplots(1, len(phases), sharey=True, squeeze=False)[0]
    pl = {(r["direction"], r["phase"]): r["largest"] for r in (placo or {}).get("table", [])}
    dirs = list(studies.DIRECTIONS)
    x = np.arange(len(dirs))
    for ax, ph in zip(axes, phases):
        rows = {r["direction"]: r for r in ours["table"] if r["phase"] == ph}
        ax.bar(x - 0.27, [rows[d]["with_adaptation"] for d in dirs], 0.27, color="tab:red", label="DCM-MPC, adaptation")
        ax.bar(x, [rows[d]["without_adaptation"] for d in dirs], 0.27, color="tab:orange", label="DCM-MPC, fixed steps")
        if pl:
            ax.bar(x + 0.27, [pl.get((d, ph), 0.0) for d in dirs], 0.27, color="tab:gray", label="PlaCo open loop")
        for i, d in enumerate(dirs):
            ax.hlines(rows[d]["lipm_zero_step"], i - 0.45, i + 0.45, color="k", lw=1.2, label="LIPM 0-step" if i == 0 else None)
            ax.hlines(rows[d]["lipm_one_step"], i - 0.45, i + 0.45, color="k", lw=1.2, ls="--",
                      label="LIPM 1-step" if i == 0 else None)
        ax.set_xticks(x, dirs)
        ax.set_title(f"push at {100 * ph:.0f} % of the right single support", fontsize=9)
        ax.set_xlabel("direction")
    axes[0].set_ylabel("largest impulse recovered [N s]")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def terrain_figure(logs: dict, summaries: dict):
    """CoM x against time on every terrain seed (step adaptation on); x: a fall."""
    fig = _figure((12, 4))
    ax = fig.add_subplot(1, 1, 1)
    cmap = __import__("matplotlib").colormaps["viridis"]
    seeds = sorted(logs)
    for i, s in enumerate(seeds):
        log, c = logs[s], cmap(i / max(1, len(seeds) - 1))
        if len(log["t"]):
            ax.plot(log["t"], log["com"][:, 0], color=c, lw=0.9, label=f"seed {s}")
            _fell_mark(ax, log, summaries[s], log["com"][:, 0], c)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("CoM x [m]")
    ax.set_title("terrain seeds: CoM x (sagittal), step adaptation on (x: fell)")
    ax.legend(fontsize=7, ncol=8)
    fig.tight_layout()
    return fig


# ---- the document -------------------------------------------------------------------------------------


@dataclass
class Section:
    """One section of the report: a title, and blocks (paragraphs, tables, images) in order."""

    key: str
    title: str
    blocks: list = field(default_factory=list)

    def text(self, s: str) -> None:
        self.blocks.append(("p", s))

    def table(self, header: list, rows: list) -> None:
        self.blocks.append(("table", header, rows))

    def image(self, name: str, fig, caption: str) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=FIG_DPI)
        self.blocks.append(("img", name, buf.getvalue(), caption))


def _f(v, scale: float = 1.0, fmt: str = ".1f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{format(v * scale, fmt)}{unit}"


def cm(v) -> str:
    return _f(v, 100.0, unit=" cm")


def mm(v) -> str:
    return _f(v, 1000.0, unit=" mm")


def _outcome(row: dict) -> str:
    if row.get("error"):
        return f"stopped: {row['error']}"
    if row.get("fell"):
        return f"fell at {row['fall_time']:.2f} s"
    return "upright"


def _falls(rows) -> str:
    return f"{sum(bool(r.get('fell') or r.get('error')) for r in rows)}/{len(rows)}"


def _mean_sd(rows, key, fmt) -> str:
    vals = [r.get(key) for r in rows]
    vals = [float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    if not vals:
        return "-"
    return fmt(float(np.mean(vals))) + (f" (spread {fmt(max(vals) - min(vals))})" if len(vals) > 1 else "")


class Report:
    """The report's sections and its headline table, built from a :class:`Collect`."""

    def __init__(self, data: Collect, profile: Profile, quick_flag: str):
        self.d, self.p, self.q = data, profile, quick_flag
        self.sections: list[Section] = []
        self.headline: list[list[str]] = []  # [section, figure, value, command]
        self.data: dict = {}  # report.json

    def head(self, section: str, what: str, value: str, command: str) -> None:
        self.headline.append([section, what, value, f"`{command}`"])

    def seeds_opt(self, seeds=None) -> str:
        return f"--seeds {_seed_text(seeds or self.p.seeds)}"

    # -- 1 ----------------------------------------------------------------------------------------------
    def sims(self) -> None:
        r = self.d.runner
        ids = self.d.ids["sims"]
        sec = Section("sims", "1. The paper's three simulations with the DCM-MPC (Figs. 7-9)")
        rows = {k: r.row(v) for k, v in ids.items()}
        logs = {k: r.log(v) for k, v in ids.items()}
        push = f"--set 'push.force={_toml(list(PAPER_PUSH_FORCE))}'"
        cmds = {"flat": "wbc-dcm run flat", "push": f"wbc-dcm run push {push}",
                "terrain": f"wbc-dcm run terrain --seed {self.p.mpc_terrain_seeds[0]}"}
        sec.text("Simulation 1 walks 22 steps of 0.10 m on flat ground; simulation 2 is the same walk pushed for 10 ms on "
                 f"the right hip at 9 s, in the middle of the right single support, with {PAPER_PUSH_FORCE[1] / 100:g} N s "
                 "toward +y (the paper gives no magnitude); simulation 3 walks over a seeded +-5 cm heightfield (known "
                 f"terrain, seed {self.p.mpc_terrain_seeds[0]}). Seed 0 for flat and push. Colours as in the paper: red "
                 "simulation 1, blue 2, green 3; dashed: each run's plan (the DCM plan's CoM, made before walking) or, "
                 "for the height, the task stack's CoM command.")
        table = []
        for k, row in rows.items():
            table.append([k, f"`{cmds[k]}`", _outcome(row), str(row.get("steps", "-")),
                          _f(row.get("distance"), fmt=".2f", unit=" m"),
                          cm(row.get("max_dcm_error")), cm(row.get("max_dcm_error_plan")), cm(row.get("rms_com_error_plan")),
                          mm(row.get("estimation_rmse")), mm(row.get("cop_centerline_dev"))])
            self.head("1", f"{k}: outcome, steps, distance", f"{_outcome(row)}, {row.get('steps')} steps, "
                      f"{_f(row.get('distance'), fmt='.2f', unit=' m')}", cmds[k])
            self.head("1", f"{k}: max DCM error against the reference / the plan",
                      f"{cm(row.get('max_dcm_error'))} / {cm(row.get('max_dcm_error_plan'))}", cmds[k])
            self.head("1", f"{k}: CoM rms error against the plan; DCM estimation RMSE",
                      f"{cm(row.get('rms_com_error_plan'))}; {mm(row.get('estimation_rmse'))}", cmds[k])
        sec.table(["simulation", "command", "outcome", "steps", "distance", "max DCM err (ref)", "max DCM err (plan)",
                   "CoM rms err (plan)", "DCM est. RMSE", "CoP from centre line"], table)
        sec.text("Definitions: the DCM error against the reference is the true DCM minus the current reference, "
                 "which is re-anchored at every step adaptation; against the plan it is the true DCM minus the plan "
                 "made before walking. CoM rms error against the plan: the true CoM minus the plan's CoM.")
        if all(v is not None for v in logs.values()):
            summ = {k: rows[k] for k in rows}
            for axis, n in ((1, 7), (0, 8), (2, 9)):
                sec.image(f"fig{n}", com_figure(logs, summ, axis, n),
                          f"Fig. {n}: the true CoM of the three simulations ({('sagittal', 'coronal', 'height')[axis]})")
        self.data["sims"] = rows
        self.sections.append(sec)

    # -- 2 ----------------------------------------------------------------------------------------------
    def zmp(self) -> None:
        r, p = self.d.runner, self.p
        ids = self.d.ids["zmp"]
        sec = Section("zmp", "2. The ZMP baselines against the DCM-MPC (Fig. 10)")
        sec.text("Three balance controllers in the same loop, plant and sensors: " + "; ".join(
            f"<b>{k}</b>: {v}" for k, v in MPC_KINDS.items()) + ". The zmp_fixed variant is the comparison the paper "
            "makes; zmp replaces only the MPC and keeps everything else of the DCM loop.")
        rows = {k: [r.row(i) for i in v] for k, v in ids.items()}
        push_s = f"'push.force={_toml(list(PAPER_PUSH_FORCE))}'"
        table = []
        for (scn, kind), rs in rows.items():
            seeds = p.mpc_terrain_seeds if scn == "terrain" else p.seeds
            rec = (f"{sum(studies.recovered(x) for x in rs)}/{len(rs)}" if scn == "push" else "-")
            table.append([scn, kind, _seed_text(seeds), _falls(rs), rec, _mean_sd(rs, "steps", lambda v: f"{v:.1f}"),
                          _mean_sd(rs, "max_dcm_error", cm), _mean_sd(rs, "rms_dcm_error", cm),
                          _mean_sd(rs, "cop_centerline_dev", mm), _mean_sd(rs, "min_cop_margin", mm)])
            grid = "--grid 'controller.mpc.kind=[\"dcm\", \"zmp\", \"zmp_fixed\"]'"
            cmd = (f"wbc-dcm sweep {scn} {grid} {'--set ' + push_s + ' ' if scn == 'push' else ''}"
                   f"--seeds {_seed_text(seeds)} --out runs/mpc-{scn}")
            self.head("2", f"{scn}, {kind}: falls; max DCM error (mean over seeds)",
                      f"{_falls(rs)}; {_mean_sd(rs, 'max_dcm_error', cm)}" + (f"; recovered {rec}" if scn == "push" else ""),
                      cmd)
        sec.table(["scenario", "mpc.kind", "seeds", "falls", "push recovered", "steps", "max DCM err", "rms DCM err",
                   "CoP from centre line", "min CoP margin"], table)
        sec.text(f"The push is {PAPER_PUSH_FORCE[1] / 100:g} N s toward +y at 9 s; recovered: upright to the end and at "
                 f"least {studies.RECOVERY_STEPS} touchdowns after the push. Means over the seeds, with the spread "
                 "(largest minus smallest) when there are several.")
        sec.text(self._differences(rows))
        maps = {}
        for kind in ("zmp", "zmp_fixed"):
            name = f"push map ({kind})"
            if name in self.d.jobs:
                maps[kind] = {x["direction"]: x for x in self.d.job(name)["table"]}
        ours = self.d.jobs.get("push map (DCM-MPC)")
        ours = {x["direction"]: x for x in self.d.job("push map (DCM-MPC)")["table"] if x["phase"] == 0.5} if ours else {}
        if maps:
            t2 = []
            for d in p.zmp_directions:
                cells = [d]
                if ours:
                    cells.append(f"{ours[d]['with_adaptation']:g}")
                cells += [f"{maps[k][d]['with_adaptation']:g}" for k in maps]
                t2.append(cells)
            sec.text(f"Push map at 50 % of the right single support toward {', '.join(p.zmp_directions)}: the largest "
                     f"impulse (N s) recovered on every seed ({_seed_text(p.seeds)}) with every smaller rung of the ladder "
                     f"{list(p.ladder)}.")
            sec.table(["direction"] + (["dcm (adaptation)"] if ours else []) + [f"{k}" for k in maps], t2)
            for kind in maps:
                adapt = "true" if kind == "zmp" else "false"
                cmd = (f"wbc-dcm study push-map {self.seeds_opt()} --set 'controller.mpc.kind=\"{kind}\"' "
                       f"--set controller.step_adaptation={adapt}")
                self.head("2", f"push map at 50 %, {kind} ({' '.join(p.zmp_directions)}, N s)",
                          " / ".join(f"{maps[kind][d]['with_adaptation']:g}" for d in p.zmp_directions), cmd)
        logs = {k: r.log(v[0]) for k, v in ids.items() if k[0] in ("push", "terrain")}
        summ = {k: rows[k][0] for k in logs}
        if all(v is not None for v in logs.values()):
            sec.image("fig10", zmp_figure(logs, summ), f"Fig. 10: CoM y and z of the three controllers under the push "
                      f"(seed {p.seeds[0]}) and on terrain (seed {p.mpc_terrain_seeds[0]})")
        self.data["zmp"] = {f"{s}/{k}": v for (s, k), v in rows.items()}
        self.sections.append(sec)

    @staticmethod
    def _differences(rows: dict) -> str:
        """Where the DCM-MPC and a ZMP baseline differ by more than the seed spread (the larger of
        the two ranges over seeds), in falls or max DCM error; or that they do not."""
        found = []
        for (scn, kind), rs in rows.items():
            if kind == "dcm":
                continue
            base = rows[(scn, "dcm")]
            for key, label, fmt in (("fell", "falls", str), ("max_dcm_error", "max DCM error", cm)):
                a = [float(bool(x.get("fell") or x.get("error"))) if key == "fell" else x.get(key) for x in base]
                b = [float(bool(x.get("fell") or x.get("error"))) if key == "fell" else x.get(key) for x in rs]
                a = [v for v in a if v is not None and math.isfinite(v)]
                b = [v for v in b if v is not None and math.isfinite(v)]
                if len(a) < 2 or len(b) < 2:
                    continue
                spread = max(max(a) - min(a), max(b) - min(b))
                if abs(np.mean(a) - np.mean(b)) > spread:
                    found.append(f"{scn}, dcm against {kind}: {label} {np.mean(a):.3g} against {np.mean(b):.3g} "
                                 f"(seed spread {spread:.3g})")
        if not found:
            n = min(len(v) for v in rows.values())
            return ("No case here where the DCM-MPC and a ZMP baseline differ by more than the seed spread"
                    + (" (one seed: no spread to compare with; run the full report)." if n < 2 else "."))
        return "Cases where they differ by more than the seed spread: " + "; ".join(found) + "."

    # -- 3 ----------------------------------------------------------------------------------------------
    def ekf(self) -> None:
        r, p = self.d.runner, self.p
        ids = self.d.ids["ekf"]
        sec = Section("ekf", "3. The real ZMP with and without the EKF (Fig. 11)")
        sec.text("The paper's measure (Fig. 11) is where the real ZMP lies in the stance sole: here the mean lateral "
                 "distance of the true CoP from the stance sole's centre line in single support. The raw estimate is "
                 "the measured kinematics without the EKF; with step adaptation on, its noise can set off adaptations.")
        rows = {v: [r.row(i) for i in ids[v]] for v in ids}
        table = []
        for v, rs in rows.items():
            table.append([v, EKF_VARIANTS[v][1], _falls(rs), _mean_sd(rs, "estimation_rmse", mm),
                          _mean_sd(rs, "max_dcm_error", cm), _mean_sd(rs, "cop_centerline_dev", mm),
                          _mean_sd(rs, "min_cop_margin", mm), _mean_sd(rs, "adaptations", lambda x: f"{x:.0f}"),
                          _mean_sd(rs, "steps", lambda x: f"{x:.1f}")])
        sec.table(["variant", "what", "falls", "DCM est. RMSE", "max DCM err", "CoP from centre line", "min CoP margin",
                   "adaptations", "steps"], table)
        cmd = f"wbc-dcm study ekf {self.seeds_opt()}"
        for v in ("ekf", "raw", "raw_fixed_steps"):
            self.head("3", f"flat, {v}: CoP from the sole centre line; est. RMSE; falls",
                      f"{_mean_sd(rows[v], 'cop_centerline_dev', mm)}; {_mean_sd(rows[v], 'estimation_rmse', mm)}; "
                      f"{_falls(rows[v])}", cmd)
        if "ekf_weight_tuning" in rows:
            wt = rows["ekf_weight_tuning"]
            self.head("3", "flat, EKF with the paper's weight tuning: CoP from centre line; max DCM error; falls",
                      f"{_mean_sd(wt, 'cop_centerline_dev', mm)}; {_mean_sd(wt, 'max_dcm_error', cm)}; {_falls(wt)}",
                      f"wbc-dcm sweep flat --set controller.weight_tuning=true {self.seeds_opt()} --out runs/weight-tuning")
        sec.text(f"Means over seeds {_seed_text(p.seeds)} of the flat walk; the study `{cmd}` runs the first three "
                 "variants (the same simulations).")
        logs = {v: r.log(ids[v][0]) for v in ("ekf", "raw", "raw_fixed_steps")}
        if all(v is not None for v in logs.values()):
            sec.image("fig11", ekf_figure(logs, {v: rows[v][0] for v in logs}),
                      f"Fig. 11: the real ZMP with and without the EKF (flat, seed {p.seeds[0]}, "
                      f"{FIG11_WINDOW[0]:g}-{FIG11_WINDOW[1]:g} s)")
        self.data["ekf"] = rows
        self.sections.append(sec)

    # -- 4 ----------------------------------------------------------------------------------------------
    def cop(self) -> None:
        from .sim import CONTACT_CHANGE

        r, p = self.d.runner, self.p
        ids = self.d.ids["cop"]
        sec = Section("cop", "4. CoP realisation: tracking loop against the CoM-offset mapping")
        sec.text("The true CoP (from the plant's contact forces) minus the balance part's CoP command (`cop_cmd`, the "
                 f"MPC's first stage), per axis, in single and double support, {1e3 * CONTACT_CHANGE:.0f} ms around "
                 "each contact change left out: rms and mean over the run, then the mean over seeds. " + "; ".join(
                     f"<b>{k}</b>: {v}" for k, v in COP_MODES.items()) + ".")
        table = []
        for (scn, mode), rid in ids.items():
            rs = [r.row(i) for i in rid]
            cells = [scn, mode, _falls(rs)]
            for ph in ("ss", "ds"):
                for stat in ("rms", "mean"):
                    cells.append(" / ".join(_mean_sd(rs, f"cop_{ph}_{stat}_{a}", mm) for a in "xy"))
            table.append(cells)
            self.head("4", f"{scn}, cop_mode {mode}: CoP - cop_cmd in single support, rms x / y (mean of seeds)",
                      cells[3], f"wbc-dcm reproduce {self.q}--only cop")
            if scn == "flat" and mode == "tracking":
                self.head("4", "flat, tracking: CoP - cop_cmd in double support, rms x / y", cells[5],
                          f"wbc-dcm reproduce {self.q}--only cop")
        sec.table(["scenario", "cop_mode", "falls", "single support rms x / y", "single support mean x / y",
                   "double support rms x / y", "double support mean x / y"], table)
        sec.text(f"Seeds {_seed_text(p.seeds)}; the push is the paper's ({PAPER_PUSH_FORCE[1] / 100:g} N s toward +y at 9 s). "
                 "A run's log.npz holds `cop`, `cop_cmd` and `fz` to check any figure: `wbc-dcm run flat --set "
                 "'controller.cop_mode=\"com_offset\"'`.")
        logs = {m: r.log(ids[("flat", m)][0]) for m in COP_MODES}
        if all(v is not None for v in logs.values()):
            sec.image("fig_cop", cop_figure(logs), f"The true CoP against the MPC's command (flat, seed {p.seeds[0]}, "
                      f"{COP_WINDOW[0]:g}-{COP_WINDOW[1]:g} s)")
        self.data["cop"] = {f"{s}/{m}": [r.row(i) for i in v] for (s, m), v in ids.items()}
        self.sections.append(sec)

    # -- 5 ----------------------------------------------------------------------------------------------
    def push_map(self) -> None:
        p = self.p
        ours = self.d.job("push map (DCM-MPC)")
        placo = self.d.job("push map (PlaCo open loop)")
        sec = Section("push-map", "5. Push-recovery map beside the LIPM bounds and PlaCo's open-loop walker")
        phases = ", ".join(f"{100 * x:.0f}" for x in p.phases)
        sec.text(f"10 ms pushes on the right hip toward +-x and +-y at {phases} % of the right single support that "
                 f"contains 9 s, the impulse ladder {list(p.ladder)} N s climbed while a seed recovers. A push counts as "
                 f"recovered when {ours['recovered_when']}. DCM-MPC: the largest impulse recovered on all seeds "
                 f"({_seed_text(p.seeds)}) with every smaller rung, and the rungs above as recovered-on-k-of-n; "
                 "LIPM bounds: 0-step (the DCM stays over the stance sole) and 1-step (one step within the step limits "
                 "after the shortest allowed swing). PlaCo: its own pattern generator walking the same gait open loop "
                 "in the same plant; it reads no sensor, so the seed changes nothing and it runs once a rung.")
        pl = {(x["direction"], x["phase"]): x for x in placo["table"]}
        table = []
        for x in ours["table"]:
            c = pl[(x["direction"], x["phase"])]
            table.append([x["direction"], f"{100 * x['phase']:.0f} %", f"{x['push_time']:.3f}",
                          f"{x['with_adaptation']:g}", studies._above(x, "with_adaptation"),
                          f"{x['without_adaptation']:g}", studies._above(x, "without_adaptation"),
                          f"{c['largest']:g}", f"{x['lipm_zero_step']:.1f}", f"{x['lipm_one_step']:.1f}"])
        sec.table(["direction", "phase", "push time [s]", "adaptation", "above: J:k/n", "fixed steps", "above: J:k/n",
                   "PlaCo open loop", "LIPM 0-step", "LIPM 1-step"], table)
        sec.text(f"{ours['runs']} closed-loop runs and {placo['runs']} PlaCo runs.")
        for x in ours["table"]:
            if x["phase"] == 0.5:
                c = pl[(x["direction"], 0.5)]
                self.head("5", f"push map {x['direction']} at 50 %: adaptation / fixed steps / LIPM 0-step / 1-step (N s)",
                          f"{x['with_adaptation']:g} / {x['without_adaptation']:g} / {x['lipm_zero_step']:.1f} / "
                          f"{x['lipm_one_step']:.1f}", f"wbc-dcm study push-map {self.seeds_opt()}")
                self.head("5", f"push map {x['direction']} at 50 %: PlaCo open loop (N s)", f"{c['largest']:g}",
                          f"wbc-dcm reproduce {self.q}--only push-map")
        sec.image("fig_push_map", push_map_figure(ours, placo), "The push map: bars the largest impulse recovered, "
                  "lines the LIPM capturability bounds")
        self.data["push_map"] = {"dcm": ours, "placo": placo}
        self.sections.append(sec)

    # -- 6 ----------------------------------------------------------------------------------------------
    def terrain(self) -> None:
        r, p = self.d.runner, self.p
        ids = self.d.ids["terrain"]
        sec = Section("terrain", "6. Terrain seeds")
        sec.text("The terrain scenario (+-5 cm heightfield, correlation 0.4 m, known heights) on each seed, with and "
                 "without step adaptation.")
        table, up = [], {True: 0, False: 0}
        for s in p.terrain_seeds:
            cells = [str(s)]
            for a in (True, False):
                row = r.row(ids[(s, a)])
                up[a] += not (row.get("fell") or row.get("error"))
                cells += [_outcome(row), str(row.get("steps", "-")), _f(row.get("distance"), fmt=".2f", unit=" m"),
                          cm(row.get("max_dcm_error"))]
            table.append(cells)
        sec.table(["seed", "adaptation: outcome", "steps", "distance", "max DCM err", "fixed steps: outcome", "steps",
                   "distance", "max DCM err"], table)
        n = len(p.terrain_seeds)
        sec.text(f"Upright: {up[True]} of {n} with step adaptation, {up[False]} of {n} without.")
        self.head("6", f"terrain seeds {_seed_text(p.terrain_seeds)}: upright with / without adaptation",
                  f"{up[True]}/{n} / {up[False]}/{n}", f"wbc-dcm study terrain --seeds {_seed_text(p.terrain_seeds)}")
        logs = {s: r.log(ids[(s, True)]) for s in p.terrain_seeds}
        if all(v is not None for v in logs.values()):
            sec.image("fig_terrain", terrain_figure(logs, {s: r.row(ids[(s, True)]) for s in p.terrain_seeds}),
                      "CoM x on every terrain seed, step adaptation on")
        self.data["terrain"] = {f"{s}/{'adapt' if a else 'fixed'}": r.row(i) for (s, a), i in ids.items()}
        self.sections.append(sec)

    # -- 7, 8 -------------------------------------------------------------------------------------------
    def headline_section(self) -> None:
        sec = Section("headline", "7. Every headline figure and the command that makes it")
        sec.text("Each figure of this report with the command that reproduces it alone (the same simulations, so the "
                 "same numbers on this machine; another CPU may round differently and flip a borderline outcome). "
                 + ("This is the quick report: one seed and a coarse ladder; the study commands climb their full "
                    "ladder, so a push-map cell there can be higher. " if self.p is QUICK else ""))
        sec.table(["section", "figure", "value", "command"], self.headline)
        self.sections.insert(len(self.sections) - (1 if self.sections and self.sections[-1].key == "timing" else 0), sec)

    def timing(self, bench: dict | None, clock: dict) -> None:
        sec = Section("timing", "8. Timing")
        rows = [["report wall time", f"{clock['wall'] / 60:.1f} min"],
                ["CPU time, this process and the cluster's workers", f"{clock['cpu'] / 60:.1f} min"],
                ["workers", str(clock["workers"])], ["cores", str(os.cpu_count())],
                ["load average at the start / end (1 min)", f"{clock['load0']:.1f} / {clock['load1']:.1f}"],
                ["profile", self.p.name], ["machine", f"{platform.machine()}, {platform.processor() or platform.system()}"]]
        rows += [[f"push map job: {j.name}", f"{(j.seconds or 0) / 60:.1f} min"] for j in self.d.jobs.values()]
        if bench:
            rows.append(["benchmark (after the runs, nothing else of the report running)", f"{bench['seconds']:.0f} s"])
        sec.table(["what", "value"], rows)
        if bench:
            b = bench["figures"]
            cmd = f"wbc-dcm bench --only loop --only reference --only mpc --only plan --repeat {self.p.bench_repeat} " \
                  f"--duration {self.p.bench_duration:g}"
            keys = [("loop_rtf", "closed loop, real-time factor", ".2f"), ("tick_us", "one 5 ms control tick, us", ".0f"),
                    ("controller_us", "controller step, us", ".0f"), ("mpc_us", "MPC solve in the loop, us", ".0f"),
                    ("ekf_us", "EKF step, us", ".0f"), ("cop_loop_us", "CoP realisation (CoP loop), us", ".0f"),
                    ("wbc_us", "task stack solve, us", ".0f"),
                    ("physics_us", "physics step (1 kHz), us", ".0f"),
                    ("physics_rtf", "physics alone, real-time factor", ".1f"),
                    ("mpc_bound_us", "MPC with binding constraints (30 stages), us", ".0f"),
                    ("plan_us", "whole DCM plan, us", ".0f"),
                    ("reference_rtf", "PlaCo's walker (replanned), real-time factor", ".2f"),
                    ("loop_vs_reference", "closed loop / PlaCo's walker speed", ".2f"),
                    ("reference_steps", "PlaCo's walker on flat: touchdowns", "d"),
                    ("reference_distance", "PlaCo's walker on flat: distance, m", ".2f"),
                    ("reference_max_dcm_error", "PlaCo's walker on flat: max DCM error against its plan, m", ".3f")]
            sec.table(["figure", "value"], [[lab, format(b[k], f)] for k, lab, f in keys if b.get(k) is not None])
            sec.text(f"Made by `{cmd}` (the fastest of {self.p.bench_repeat} runs of the loop and of PlaCo's walker). On "
                     "a shared machine these figures vary from run to run by up to 2x: read them with the load above.")
            for k in ("loop_rtf", "reference_rtf"):
                if b.get(k) is not None:
                    self.head("8", dict((a, l) for a, l, _ in keys)[k], f"{b[k]:.2f}", cmd)
            for k in ("reference_steps", "reference_distance", "reference_max_dcm_error"):
                if b.get(k) is not None:
                    self.head("8", dict((a, l) for a, l, _ in keys)[k], format(b[k], dict((a, f) for a, _, f in keys)[k]),
                              "wbc-dcm bench --only reference")
        self.data["timing"] = {"clock": clock, "bench": bench}
        self.sections.append(sec)

    # -- output -------------------------------------------------------------------------------------------
    def title(self) -> str:
        return f"wbc-dcm: the paper's evidence, reproduced ({self.p.name} report)"

    def html(self, stamp: str) -> str:
        out = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(self.title())}</title>",
               f"<style>{CSS}</style></head><body>", f"<h1>{html.escape(self.title())}</h1>",
               f"<p class='meta'>{_inline_html(stamp)}</p><nav><ul>"]
        out += [f"<li><a href='#{s.key}'>{html.escape(s.title)}</a></li>" for s in self.sections]
        out.append("</ul></nav>")
        for s in self.sections:
            out.append(f"<section id='{s.key}'><h2>{html.escape(s.title)}</h2>")
            for b in s.blocks:
                if b[0] == "p":
                    out.append(f"<p>{_inline_html(b[1])}</p>")
                elif b[0] == "table":
                    head = "".join(f"<th>{html.escape(h)}</th>" for h in b[1])
                    out.append(f"<table><thead><tr>{head}</tr></thead><tbody>")
                    out += ["<tr>" + "".join(f"<td>{_inline_html(str(c))}</td>" for c in row) + "</tr>" for row in b[2]]
                    out.append("</tbody></table>")
                else:
                    _, name, png, cap = b
                    data = base64.b64encode(png).decode("ascii")
                    out.append(f"<figure><img alt='{html.escape(name)}' src='data:image/png;base64,{data}'>"
                               f"<figcaption>{html.escape(cap)}</figcaption></figure>")
            out.append("</section>")
        out.append("</body></html>")
        return "\n".join(out)

    def markdown(self, stamp: str) -> tuple[str, dict]:
        """The report as Markdown, and its images (file name -> PNG bytes) to write beside it."""
        out, images = [f"# {self.title()}", "", stamp, ""], {}
        for s in self.sections:
            out += [f"## {s.title}", ""]
            for b in s.blocks:
                if b[0] == "p":
                    out += [b[1].replace("<b>", "**").replace("</b>", "**"), ""]
                elif b[0] == "table":
                    out.append("| " + " | ".join(b[1]) + " |")
                    out.append("|" + "---|" * len(b[1]))
                    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in b[2]]
                    out.append("")
                else:
                    _, name, png, cap = b
                    images[f"{name}.png"] = png
                    out += [f"![{cap}]({name}.png)", ""]
        return "\n".join(out), images


CSS = """body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.85em}th,td{border:1px solid #bbb;padding:2px 6px;text-align:left}
th{background:#eee}code{background:#f4f4f4;padding:0 2px;font-size:0.95em}figure{margin:0.8em 0}
img{max-width:100%}figcaption{font-size:0.85em;color:#555}.meta{color:#666;font-size:0.85em}"""


def _inline_html(text: str) -> str:
    """``text`` escaped, with Markdown's backtick code spans as <code> and <b> kept."""
    parts = text.split("`")
    out = []
    for i, part in enumerate(parts):
        e = html.escape(part).replace("&lt;b&gt;", "<b>").replace("&lt;/b&gt;", "</b>")
        out.append(f"<code>{e}</code>" if i % 2 else e)
    return "".join(out)


# ---- benchmark, clock, folder ---------------------------------------------------------------------------


def run_bench(profile: Profile) -> dict:
    """The timing figures of ``wbc-dcm bench`` (plan, MPC, loop, reference) on flat."""
    from . import bench

    t0 = time.perf_counter()
    b = {**bench.bench_plan("flat"), **bench.bench_mpc(repeat=profile.bench_mpc_repeat)}
    b.update(bench._fastest(lambda: bench.bench_loop("flat", profile.bench_duration), profile.bench_repeat, "loop_rtf"))
    b.update(bench.bench_reference("flat", profile.bench_repeat))
    b["loop_vs_reference"] = b["loop_rtf"] / b["reference_rtf"]
    return {"figures": b, "seconds": time.perf_counter() - t0}


def _cpu_self() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


REPORT_FILES = frozenset({"report.html", "report.md", "report.json"})


def _report_folder(target, force: bool):
    """A :class:`wbc_dcm.outputs.RunFolder` whose ``--force`` replaces a report folder (its three
    files and PNG images), never a folder of anything else."""
    from .outputs import RunFolder

    class ReportFolder(RunFolder):
        def _check_replaceable(self) -> None:
            if not self.target.is_dir():
                return
            other = sorted(p.name for p in self.target.iterdir()
                           if not p.is_file() or not (p.name in REPORT_FILES or p.suffix == ".png"))
            if other:
                raise ConfigError(f"--force: {self.target} is not a report folder (it holds {other[0]!r}); not replacing it")

    return ReportFolder(target, force=force)


# ---- the command ----------------------------------------------------------------------------------------


def reproduce(out, profile: Profile = FULL, sections=SECTIONS, workers=None, scheduler=None, force=False,
              say=print) -> Path:
    """Make the report into ``out`` (see the module docstring); returns the folder it went to."""
    from . import sweep
    from .outputs import SignalGuard, atomic_file

    sweep._need("distributed")
    folder = _report_folder(out, force).prepare()
    t0, c0, load0 = time.perf_counter(), _cpu_self(), os.getloadavg()[0]
    quick_flag = "--quick " if profile is QUICK else ""

    def note(msg: str) -> None:
        el = time.perf_counter() - t0
        say(f"[{int(el // 60):02d}:{int(el % 60):02d}] {msg}")
        sys.stdout.flush()

    with SignalGuard():
        try:
            note(f"reproduce ({profile.name}): sections {', '.join(sections)}; starting the cluster")
            with sweep.cluster(workers, scheduler) as client:
                n_workers = len(client.nthreads())
                data = Collect(profile, sections, client, note)
                data.plan()
                data.start()
                try:
                    data.wait()
                except BaseException:
                    data.stopped = True  # (the cluster closes next: its runs' rows in the threads are errors)
                    raise
                worker_cpu = sum(client.run(_cpu_self).values())  # each worker process's own CPU time
                note("every run done; drawing the figures")
                rep = Report(data, profile, quick_flag)
                for key, build in (("sims", rep.sims), ("zmp", rep.zmp), ("ekf", rep.ekf), ("cop", rep.cop),
                                   ("push-map", rep.push_map), ("terrain", rep.terrain)):
                    if key in data.sections:
                        build()
            bench = None
            if "bench" in data.sections:
                note("benchmark (the cluster closed)")
                bench = run_bench(profile)
            clock = {"wall": time.perf_counter() - t0, "cpu": _cpu_self() - c0 + worker_cpu, "workers": n_workers,
                     "load0": load0, "load1": os.getloadavg()[0]}
            rep.timing(bench, clock)
            rep.headline_section()
            cmd = " ".join(["wbc-dcm reproduce", *(["--quick"] if profile is QUICK else []),
                            *(f"--only {s}" for s in sections if set(sections) != set(SECTIONS))])
            stamp = (f"Made by `{cmd}`"
                     + f" on {time.strftime('%Y-%m-%d %H:%M')}, in {clock['wall'] / 60:.1f} min ({clock['cpu'] / 60:.1f} min "
                     f"of CPU, {n_workers} workers). Every number below was computed by that run.")
            page = rep.html(stamp)
            md, images = rep.markdown(stamp)
            for name, text in (("report.html", page), ("report.md", md),
                               ("report.json", json.dumps(rep.data, indent=1, default=_json_default) + "\n")):
                with atomic_file(folder.file(name)) as tmp:
                    tmp.write_text(text)
            for name, png in images.items():
                with atomic_file(folder.file(name)) as tmp:
                    tmp.write_bytes(png)
            where = folder.commit()
        except BaseException:
            folder.discard()
            raise
    note(f"report -> {where}/report.html (and report.md, report.json)")
    return where


def _json_default(v):
    if hasattr(v, "tolist"):
        return v.tolist()
    return str(v)


def cmd_reproduce(args) -> int:
    """``wbc-dcm reproduce``: exit 0 with the report in place; a signal (SIGTERM, SIGINT, SIGHUP)
    leaves no report and exits 128 + its number."""
    from .outputs import Interrupted
    from .sweep import check_workers

    check_workers(args.workers)
    sections = tuple(s for s in SECTIONS if s in (args.only or SECTIONS))
    try:
        reproduce(args.out, QUICK if args.quick else FULL, sections, workers=args.workers, scheduler=args.scheduler,
                  force=args.force, say=(lambda m: None) if args.quiet else print)
    except Interrupted as e:
        print(f"wbc-dcm: {e}; no report written", file=sys.stderr)
        return 128 + e.signum
    return 0


def register(sub, subcommand) -> None:
    """The ``wbc-dcm reproduce`` subcommand, made by the CLI's ``subcommand(sub, name, func, ...)``."""
    p = subcommand(
        sub, "reproduce", cmd_reproduce,
        help="rerun the paper's simulations and studies; write one self-contained report (HTML, Markdown)",
        description="Run the paper's three simulations with the DCM-MPC and the ZMP baselines, the EKF and CoP\n"
        "realisation variants, the push map (beside the LIPM bounds and PlaCo's open-loop walker), terrain\n"
        "seeds and the benchmark; draw Figures 7-11 as the paper does; write OUT/report.html (images embedded),\n"
        "OUT/report.md (images beside it) and OUT/report.json. Every number is computed by this run.",
        epilog="examples:\n  wbc-dcm reproduce --out runs/report\n  wbc-dcm reproduce --quick --out /tmp/quick\n"
        "  wbc-dcm reproduce --only push-map --only zmp --workers 2 --force",
    )
    p.add_argument("--out", "-o", default="runs/report", help="report folder (default runs/report); if it holds a report "
                   "already, the new one goes to OUT-1 ... unless --force")
    p.add_argument("--quick", action="store_true", help="seed 0 only, the push maps at mid support on a two-rung "
                   "ladder, one terrain seed, the same sections (a few minutes)")
    p.add_argument("--only", action="append", choices=SECTIONS, help="only these sections (repeatable); the headline "
                   "table and the report's own timing are always there")
    p.add_argument("--force", action="store_true", help="replace the report in --out (once the new one is whole)")
    from .sweep import add_cluster_options

    add_cluster_options(p)
    p.add_argument("--quiet", "-q", action="store_true", help="no progress lines")
