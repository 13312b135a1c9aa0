"""Sweeps: a scenario run over the product of grid values and seeds on a Dask ``distributed``
cluster, one row per run into a Parquet dataset that a rerun completes.

>>> from wbc_dcm import sweep
>>> runs = sweep.plan("push", grid={"push.force": [[0, 1500, 0], [0, -1500, 0]]}, seeds=[0, 1],
...                   fixed={"duration": 10.0})
>>> with sweep.cluster(workers=2) as client:                 # a LocalCluster of 2 processes
...     rows = sweep.execute(runs, "s.parquet", client)      # list of dicts, in the order of runs
>>> import pandas; pandas.read_parquet("s.parquet")          # the same rows as a DataFrame

(In a script, start a local cluster under ``if __name__ == "__main__":``: its worker processes
are spawned and import the script's main module.)

``wbc-dcm sweep SCENARIO --grid 'KEY=[V1, V2]' --seeds A-B --set KEY=VALUE --out DIR`` is this
from the command line (:func:`cmd_sweep`); ``wbc-dcm study`` runs its studies on it
(:mod:`wbc_dcm.studies`).

Runs. A :class:`Run` is a scenario (a shipped name, or a TOML file's absolute path), its parameters
(dotted scenario keys -> TOML values: the grid's values of this run and every ``--set``) and a
seed. Each run loads the scenario with those ``key=value`` overrides (``seed=N`` last), simulates
it and returns its ``summary.json`` dict. Its identity, :attr:`Run.run_id`, is a hash of the
scenario, the parameters (numbers as floats, so ``1500`` and ``1500.0`` are one run) and the seed:
the same run has the same id in every sweep and on every machine, which is what resuming relies on.

Rows. One row per run: ``run_id``, ``scenario``, one column per parameter, named by its key
(``push.force``), ``seed``, one column per summary key (a summary key that names a parameter
column is left out: the parameter is what made it), any column a study derives (``derive``), and
``error`` last: None for a run that finished, else why it did not. A run that raised (a bad value,
a crash, a lost worker) is a row too, its figures empty. A list or table value (a parameter such
as ``push.force``, the summary's ``push``) is stored as its JSON text, so columns stay scalar and
can be grouped on.

Dataset. ``DIR/part-NNNNNN-XXXXXXXX.parquet``, one file per batch of finished runs (written when
``batch`` runs have finished, default one per worker slot, or at the first run that finishes
:data:`FLUSH_SECONDS` after the last part), each written to a hidden temporary file and renamed
into place, so a reader (``pandas.read_parquet``,
which skips hidden files) never sees half a file and a killed sweep loses at most the batch in
flight. Rerun with the same ``DIR``, a sweep runs only the runs whose ``run_id`` has no row yet:
it adds the missing rows and replaces none (a failed run keeps its row; delete the dataset's
files to run everything again). One sweep at a time writes to a dataset.

Builds. A row also names the code that made it: ``build`` (:func:`build_id`, the package version
and, in a git checkout, its commit, ``-dirty`` with uncommitted changes). The run id leaves it out,
so a rerun after a code change still reuses the old rows; ``wbc-dcm sweep`` and ``wbc-dcm study``
then say how many of the reused rows another build made (:func:`other_builds`).

Schema. Parquet readers take a dataset's columns from its first file, so the first part file
(in name order) always holds the union of every part's columns: a batch that brings a new column,
or the first value of a column that was empty so far, rewrites the first part with the widened
schema (same rows, temporary file and rename). Types are Arrow's of the values (bool, int64,
float64, string); an int column that meets a float becomes float64, and two types that do not
meet (say float and string) make the column a string.

Cluster. ``cluster(workers=N)``: a ``LocalCluster`` of N worker processes of one thread each on
127.0.0.1 (MuJoCo and PlaCo hold the GIL: processes, not threads; one run per process at a time).
``cluster(scheduler=ADDRESS)``: a running scheduler (``dask scheduler``; its workers started with
``dask worker ADDRESS --nthreads 1``, e.g. by ``dask-jobqueue`` on a SLURM cluster, see the README).
Workers need this package installed and, for a scenario given as a path, that path readable.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import hashlib
import itertools
import json
import math
import os
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from .errors import ConfigError, WbcError

FLUSH_SECONDS = 60.0  # s: a run finishing this long after the last part writes the rows so far (bounds a kill's loss)
PART_GLOB = "part-*.parquet"
RESERVED = ("run_id", "scenario", "seed", "build", "error")  # columns of every row, never a parameter's name
EXTRA_HINT = "pip install 'wbc-dcm[sweep]'"


# ---- what to run -----------------------------------------------------------------------------------


def _need(module: str):
    """Import one of the sweep extra's modules, or say how to install it (a WbcError)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise WbcError(f"sweeps need {module.split('.')[0]}: {EXTRA_HINT}") from None


def toml_value(v: Any) -> str:
    """``v`` (bool, int, float, str, list, dict) as TOML text, the inverse of tomllib's values."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"value {v!r}: not a TOML value")


def _canonical(v: Any) -> Any:
    """``v`` with every number a float (``1500`` and ``1500.0`` name the same run)."""
    if isinstance(v, bool) or isinstance(v, str) or v is None:
        return v
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_canonical(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _canonical(x) for k, x in v.items()}
    return v


def scenario_ref(name_or_path: str) -> str:
    """The scenario as a run names it: a shipped name as it is, a TOML file as its absolute path."""
    from .config import find_scenario
    from .resources import data_dir

    p = find_scenario(str(name_or_path))
    if p.resolve().parent == data_dir("scenarios").resolve():
        return p.stem
    return str(p.resolve())


@dataclass
class Run:
    """One simulation of a sweep: ``scenario`` with the ``params`` overrides and ``seed``."""

    scenario: str
    params: dict = field(default_factory=dict)
    seed: int = 0

    @property
    def run_id(self) -> str:
        """A stable 16-hex-digit identity of (scenario, params, seed) (see the module docstring)."""
        ident = {"scenario": self.scenario, "params": _canonical(self.params), "seed": int(self.seed)}
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]

    def overrides(self) -> list[str]:
        """The ``key=value`` overrides of :func:`wbc_dcm.config.load_scenario`, the seed last."""
        return [f"{k}={toml_value(v)}" for k, v in self.params.items()] + [f"seed={int(self.seed)}"]


def parse_assignment(text: str, option: str = "--set") -> tuple[str, Any]:
    """``KEY=VALUE`` (VALUE TOML-parsed, a bare word a string) -> ``(KEY, value)``."""
    from .config import parse_override

    try:
        path, value = parse_override(text)
    except ConfigError as e:
        raise ConfigError(str(e).replace("--set", option, 1)) from None
    key = ".".join(path)
    if key in RESERVED:
        hint = " (use --seeds)" if key == "seed" else ""
        raise ConfigError(f"{option} {text!r}: {key} is set by the sweep itself{hint}")
    return key, value


def parse_grid(text: str) -> tuple[str, list]:
    """``KEY=[V1, V2, ...]`` (a TOML array of the values to try) -> ``(KEY, [V1, V2, ...])``."""
    key, values = parse_assignment(text, "--grid")
    if not isinstance(values, list) or not values:
        raise ConfigError(f"--grid {text!r}: expected KEY=[V1, V2, ...], a non-empty TOML array")
    return key, values


def parse_seeds(text: str) -> list[int]:
    """``A-B`` (inclusive), ``N``, or a comma list of those, e.g. ``0-3,7`` -> ``[0, 1, 2, 3, 7]``."""
    seeds: list[int] = []
    for part in str(text).split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise ConfigError(f"--seeds {text!r}: expected A-B, N or a comma list of them (integers >= 0)") from None
        if lo < 0 or hi < lo:
            raise ConfigError(f"--seeds {text!r}: expected 0 <= A <= B in A-B")
        seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    return seeds


def plan(scenario: str, grid: dict[str, list] | None = None, seeds: Iterable[int] = (0,),
         fixed: dict | None = None) -> list[Run]:
    """The runs of a sweep: every combination of the ``grid`` values (in the grid's order, the last
    key fastest) with every seed, each with the ``fixed`` values too. The scenario and every
    combination are loaded once here, so a bad key or value is a ConfigError before any run."""
    from .config import load_scenario

    grid, fixed = dict(grid or {}), dict(fixed or {})
    both = sorted(set(grid) & set(fixed))
    if both:
        raise ConfigError(f"--grid and --set both give {both[0]}")
    ref = scenario_ref(scenario)
    seeds = list(seeds)
    if not seeds:
        raise ConfigError("--seeds: no seed")
    runs = []
    for values in itertools.product(*grid.values()):
        params = {**dict(zip(grid, values)), **fixed}
        runs += [Run(ref, params, s) for s in seeds]
    for r in runs[:: len(seeds)]:  # every combination once (the seed changes no key's validity)
        load_scenario(r.scenario, r.overrides())
    return runs


# ---- one run, in a worker ------------------------------------------------------------------------------


_ROBOTS: dict = {}


def _robot(name: str):
    """The worker process's loaded robot of this name (loaded once per process)."""
    if name not in _ROBOTS:
        from .robot import load_robot

        _ROBOTS[name] = load_robot(name)
    return _ROBOTS[name]


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0]}" if msg else type(e).__name__


@functools.lru_cache(maxsize=None)
def build_id() -> str:
    """The code this process runs: ``wbc_dcm.__version__``, and in a git checkout ``+g`` and the
    commit's first 12 hex digits, ``-dirty`` when the package's files differ from it (one ``git``
    call per process; without git, or outside a checkout, the version alone)."""
    from . import __version__

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=here, capture_output=True,
                               text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+g{commit[:12]}{'-dirty' if dirty else ''}"


def other_builds(builds: dict[str, str | None], run_ids, build: str | None = None) -> dict[str, int]:
    """Of the rows of ``run_ids`` in ``builds`` (:meth:`Dataset.builds`), how many each build other
    than ``build`` (default this process's, :func:`build_id`) made; rows without a build count as
    ``"unknown"``."""
    if not run_ids:
        return {}  # (nothing reused: no git call)
    build = build_id() if build is None else build
    made_by = (builds.get(rid, build) for rid in run_ids)  # (a run id the dataset lacks: this build's)
    return dict(collections.Counter(b or "unknown" for b in made_by if b != build))


def other_builds_text(counts: dict[str, int]) -> str:
    """``another build made N (build: n, ...; this is B)``, for a warning about reused rows."""
    listed = ", ".join(f"{b}: {n}" for b, n in sorted(counts.items()))
    return f"another build made {sum(counts.values())} ({listed}; this is {build_id()})"


def execute_run(run: Run, derive: Callable | None = None) -> dict:
    """Simulate one run (in a worker): ``{"summary": dict, "derived": dict}``, or ``{"error": str}``
    when it raised. ``derive(result)`` (a module-level function: it travels to the workers) adds
    columns computed from the :class:`~wbc_dcm.sim.RunResult`, e.g. from its log."""
    try:
        from .config import load_scenario
        from .sim import simulate

        sc = load_scenario(run.scenario, run.overrides())
        res = simulate(sc, _robot(sc.robot))
        return {"summary": res.summary, "derived": derive(res) if derive is not None else {}, "build": build_id()}
    except Exception as e:  # noqa: BLE001  (a failed run is a row, never lost)
        return {"error": _one_line(e), "build": build_id()}


# ---- rows and the dataset ---------------------------------------------------------------------------


def _plain(v: Any) -> Any:
    """A cell: numpy scalars as Python's, lists and tables as their JSON text."""
    if hasattr(v, "tolist") and not isinstance(v, (list, tuple, dict)):
        v = v.tolist()  # numpy scalar or array
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x))
    return v


def make_row(run: Run, result: dict) -> dict:
    """The dataset row of ``run`` from :func:`execute_run`'s ``result`` (see the module docstring)."""
    row: dict = {"run_id": run.run_id, "scenario": run.scenario}
    row.update({k: _plain(v) for k, v in run.params.items()})
    row["seed"] = int(run.seed)
    row["build"] = result.get("build")
    summary = result.get("summary") or {}
    for k, v in summary.items():
        if k not in row and k != "error":
            row[k] = _plain(v)
    for k, v in (result.get("derived") or {}).items():
        if k not in RESERVED:
            row[k] = _plain(v)
    row["error"] = result.get("error") or summary.get("error")
    return row


def _column(values: list):
    """An Arrow array of ``values`` (None is null); values of no common type become their text."""
    pa = _need("pyarrow")
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if v is None else str(v) for v in values], pa.string())


def _field_type(a, b):
    """The type a column of types ``a`` and ``b`` gets (see the module docstring's Schema)."""
    pa = _need("pyarrow")
    if a == b:
        return a
    try:
        return pa.unify_schemas([pa.schema([("c", a)]), pa.schema([("c", b)])], promote_options="permissive").field("c").type
    except (pa.ArrowInvalid, pa.ArrowTypeError, NotImplementedError):
        return pa.string()


def unify(old, new):
    """``old``'s columns (types widened where ``new`` needs it), then ``new``'s new ones."""
    pa = _need("pyarrow")
    if old is None:
        return new
    fields = [pa.field(f.name, _field_type(f.type, new.field(f.name).type) if f.name in new.names else f.type)
              for f in old]
    fields += [f for f in new if f.name not in old.names]
    return pa.schema(fields)


def conform(table, schema):
    """``table`` with exactly ``schema``'s columns and types (a missing column: nulls)."""
    pa = _need("pyarrow")
    cols = []
    for f in schema:
        if f.name in table.column_names:
            c = table.column(f.name)
            cols.append(c if c.type == f.type else c.cast(f.type))
        else:
            cols.append(pa.nulls(len(table), f.type))
    return pa.Table.from_arrays(cols, schema=schema)


@contextlib.contextmanager
def _signals_deferred():
    """SIGINT and SIGTERM held back for the block (main thread only), delivered after it."""
    import signal
    import threading

    held = {signal.SIGINT, signal.SIGTERM}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class Dataset:
    """A sweep's Parquet dataset: a folder of part files (see the module docstring)."""

    def __init__(self, path):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"--out {self.path}: exists and is not a folder (a sweep writes a folder of Parquet parts)")
        if self.path.is_dir():
            other = sorted(p.name for p in self.path.iterdir()
                           if not p.name.startswith((".", "_")) and not p.match(PART_GLOB))
            if other:
                raise ConfigError(f"--out {self.path}: not a sweep dataset (holds {other[0]}); give a new or a sweep's folder")

    def parts(self) -> list[Path]:
        """The part files, in name order (the first holds the dataset's schema)."""
        return sorted(self.path.glob(PART_GLOB)) if self.path.is_dir() else []

    def schema(self):
        parts = self.parts()
        return _need("pyarrow.parquet").read_schema(parts[0]) if parts else None

    def run_ids(self) -> set[str]:
        """The ``run_id`` of every row."""
        return set(self.builds())

    def builds(self) -> dict[str, str | None]:
        """Each row's ``run_id`` -> the ``build`` that made it (None for rows from before builds
        were recorded)."""
        pq = _need("pyarrow.parquet")
        out: dict[str, str | None] = {}
        for p in self.parts():
            cols = ["run_id"] + (["build"] if "build" in pq.read_schema(p).names else [])
            t = pq.read_table(p, columns=cols).to_pydict()
            out.update(zip(t["run_id"], t.get("build", [None] * len(t["run_id"]))))
        return out

    def rows(self) -> list[dict]:
        """Every row (dicts, the dataset's columns)."""
        parts = self.parts()
        if not parts:
            return []
        ds = _need("pyarrow.dataset")
        return ds.dataset([str(p) for p in parts], schema=self.schema(), format="parquet").to_table().to_pylist()

    def append(self, rows: list[dict]) -> Path | None:
        """Write ``rows`` as a new part file (widening the first part's schema if needed); Ctrl-C
        and SIGTERM wait until it is written, so a batch is on disk once or not at all."""
        if not rows:
            return None
        with _signals_deferred():
            return self._append(rows)

    def _append(self, rows: list[dict]) -> Path:
        pa = _need("pyarrow")
        pq = _need("pyarrow.parquet")
        names = list(dict.fromkeys(k for r in rows for k in r))
        names = [n for n in names if n != "error"] + ["error"]
        table = pa.Table.from_arrays([_column([r.get(n) for r in rows]) for n in names], names=names)
        parts = self.parts()
        old = pq.read_schema(parts[0]) if parts else None
        schema = unify(old, table.schema)
        if old is not None and not schema.equals(old):  # the first part carries the dataset's columns
            self._write(conform(pq.read_table(parts[0]), schema), parts[0])
        seq = int(parts[-1].name.split("-")[1]) + 1 if parts else 0
        out = self.path / f"part-{seq:06d}-{uuid.uuid4().hex[:8]}.parquet"
        self._write(conform(table, schema), out)
        return out

    def _write(self, table, path: Path) -> None:
        """Write a whole file or nothing: a hidden temporary file, renamed into place."""
        pq = _need("pyarrow.parquet")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
        try:
            pq.write_table(table, tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


# ---- running ---------------------------------------------------------------------------------------


MAX_WORKERS = 64  # processes of a local cluster: each runs one simulation on one core


def check_workers(workers: int | None) -> None:
    """A clear error for a ``--workers`` outside 1..MAX_WORKERS (None: the default, one per core)."""
    if workers is not None and not 1 <= workers <= MAX_WORKERS:
        raise ConfigError(f"--workers: must be in 1..{MAX_WORKERS}, got {workers}")


def add_cluster_options(parser, *workers_flags: str) -> None:
    """A command's choice of cluster (see :func:`cluster`): ``--workers N`` (or ``workers_flags``)
    for a local one, or ``--scheduler ADDRESS``, not both."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument(*(workers_flags or ("--workers",)), dest="workers", type=int,
                   help=f"processes of the local cluster, 1..{MAX_WORKERS} (default: one per core)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://127.0.0.1:8786")


@contextlib.contextmanager
def cluster(workers: int | None = None, scheduler: str | None = None, timeout: float = 30.0):
    """A ``distributed.Client``: of a running ``scheduler`` (an address), else of a LocalCluster of
    ``workers`` processes (default: one per core), one thread each, on 127.0.0.1, closed on exit."""
    distributed = _need("distributed")
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise WbcError(f"--scheduler {scheduler}: cannot connect ({_one_line(e)})") from None
        with client:
            yield client
        return
    check_workers(workers)
    n = workers or os.cpu_count() or 1
    import logging

    with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=logging.ERROR) as lc, \
            distributed.Client(lc) as client:
        yield client


def slots(client) -> int:
    """Runs the cluster runs at once (its workers' threads)."""
    return max(1, sum(client.nthreads().values()))


def execute(runs: list[Run], out, client, *, derive: Callable | None = None, batch: int | None = None,
            progress: bool = True, bar=None, desc: str = "sweep") -> list[dict]:
    """Run every ``run`` that has no row in the dataset ``out`` yet on ``client``, appending rows as
    they finish; returns the rows of all ``runs`` (old and new), in the order of ``runs``.

    ``batch``: rows per part file (default: the cluster's slots); ``bar``: a tqdm bar to advance
    (its total grows by this call's runs), else one of its own when ``progress``."""
    distributed = _need("distributed")
    from . import progress as prog

    ds = Dataset(out)
    done = ds.run_ids()
    todo = list({r.run_id: r for r in runs if r.run_id not in done}.values())
    own_bar = bar is None
    if own_bar:
        bar = prog.bar(len({r.run_id for r in runs}), desc=desc, unit="run", enabled=progress)
        bar.update(len({r.run_id for r in runs}) - len(todo))
    else:
        bar.total = (bar.total or 0) + len(todo)
        bar.refresh()
    batch = batch or slots(client)
    by_key = {f"wbc-run-{r.run_id}": r for r in todo}
    futures = [client.submit(execute_run, r, derive, key=k, pure=False) for k, r in by_key.items()]
    buffer: list[dict] = []
    failed = 0
    flushed = time.monotonic()
    try:
        for fut in distributed.as_completed(futures):
            run = by_key[fut.key]
            try:
                result = fut.result()
            except Exception as e:  # noqa: BLE001  (a lost worker, a result that did not arrive)
                result = {"error": _one_line(e)}
            row = make_row(run, result)
            failed += row["error"] is not None
            buffer.append(row)
            fut.release()
            bar.update(1)
            if failed:
                bar.set_postfix_str(f"failed {failed}", refresh=False)
            if len(buffer) >= batch or time.monotonic() - flushed >= FLUSH_SECONDS:
                full, buffer = buffer, []  # (an interrupt during the write must not write them twice)
                ds.append(full)
                flushed = time.monotonic()
    finally:
        ds.append(buffer)  # also when interrupted: what finished is kept
        with contextlib.suppress(Exception):  # (a lost scheduler must not hide why we stopped)
            client.cancel([f for f in futures if not f.done()])
        if own_bar:
            bar.close()
    wanted = {r.run_id for r in runs}
    by_id = {r["run_id"]: r for r in ds.rows() if r["run_id"] in wanted}
    return [by_id[r.run_id] for r in runs]


# ---- the command line ------------------------------------------------------------------------------


def cmd_sweep(args) -> int:
    import signal

    check_workers(args.workers)
    if args.batch is not None and args.batch < 1:
        raise ConfigError(f"--batch: must be >= 1, got {args.batch}")
    grid = dict(parse_grid(g) for g in args.grid)
    if len(grid) != len(args.grid):
        raise ConfigError("--grid: a key is given twice")
    fixed = dict(parse_assignment(s) for s in args.overrides)
    seeds = parse_seeds(args.seeds)
    runs = plan(args.scenario, grid, seeds, fixed)
    ds = Dataset(args.out)
    _need("distributed")
    builds = ds.builds()
    done = builds.keys() & {r.run_id for r in runs}
    print(f"sweep {args.scenario}: {len(runs)} runs ({len(runs) // len(seeds)} combinations x {len(seeds)} seeds), "
          f"{len(done)} already in {args.out}", file=sys.stderr)
    other = other_builds(builds, done)
    if other:
        print(f"warning: of those rows {other_builds_text(other)}; they are not run again: give a new --out to "
              "run them with this code", file=sys.stderr)

    def stop(signum, frame):  # SIGTERM ends like Ctrl-C: the finished rows are written first
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop)
    try:
        with cluster(args.workers, args.scheduler) as client:
            many = max(client.nthreads().values(), default=1)
            if many > 1:
                print(f"note: workers with {many} threads run {many} simulations in one process, which the GIL "
                      "serialises: start them with --nthreads 1", file=sys.stderr)
            rows = execute(runs, args.out, client, batch=args.batch, progress=not args.quiet, desc=f"sweep {args.scenario}")
    finally:
        signal.signal(signal.SIGTERM, old)
    failed = sum(r["error"] is not None for r in rows)
    print(f"{len(rows)} rows ({len(rows) - len(done)} new, {failed} failed) -> {args.out}")
    for r in rows:
        if r["error"] is not None:
            print(f"  failed: seed {r['seed']} " + " ".join(f"{k}={r[k]}" for k in {**grid, **fixed}) + f": {r['error']}",
                  file=sys.stderr)
    return 0


def register(sub, subcommand) -> None:
    """The ``wbc-dcm sweep`` subcommand, made by the CLI's ``subcommand(sub, name, func, ...)``."""
    p = subcommand(
        sub, "sweep", cmd_sweep,
        help="run a scenario over a grid of values and seeds on a Dask cluster; rows into a Parquet dataset",
        description="Run SCENARIO for every combination of the --grid values and every seed on a Dask distributed\n"
        "cluster (a LocalCluster of --workers processes, or --scheduler ADDRESS); one row per run (the grid and\n"
        "--set values, the seed, the summary's figures, error) into the Parquet dataset --out. Rerun with the\n"
        "same --out to finish an interrupted sweep: only the runs without a row are run.",
        epilog="examples:\n"
        "  wbc-dcm sweep push --grid 'push.force=[[0, 1500, 0], [0, -1500, 0]]' --seeds 0-1 --workers 2 --out s.parquet\n"
        "  wbc-dcm sweep flat --grid 'gait.step_length=[0.08, 0.10, 0.12]' --grid 'controller.mpc.q=[0.5, 1, 2]' "
        "--seeds 0-2 --set duration=8 --out lengths.parquet\n"
        "  wbc-dcm sweep push --grid 'push.time=[8.8, 9.0, 9.2]' --seeds 0-4 --scheduler tcp://10.0.0.5:8786 --out t.parquet\n"
        "  python -c \"import pandas; print(pandas.read_parquet('s.parquet'))\"",
    )
    p.add_argument("scenario", help="shipped scenario name (flat, push, terrain) or path to a .toml")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=[V1, V2, ...]",
                   help="a dotted scenario key and the TOML array of its values to try (repeatable: the product)")
    p.add_argument("--seeds", default="0", metavar="A-B", help="seeds of every combination: A-B inclusive, N, or a comma list (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="fix a dotted scenario key for every run, a TOML value (repeatable)")
    p.add_argument("--out", "-o", required=True, help="the Parquet dataset (a folder); an existing sweep's is completed")
    add_cluster_options(p, "--workers", "-j")
    p.add_argument("--batch", type=int, help="finished runs per part file (default: one per worker)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
