"""Fuzzing the doors (hypothesis, derandomized, bounded): scenario overrides, robot.toml files,
terrain arrays and replay logs through the loaders and ``wbc-dcm plan``. Each example must end in
exit 0 (or a loaded object) with finite output, or in exit 2 / a WbcError with one line: never a
traceback, never a hang.

Python and numpy code runs in this process (bounded by the input limits it checks: a plan has at
most 1e6 samples); the one door into native code that a fuzzed robot.toml can reach (Pinocchio
building the model, ``wbc-dcm robots``) runs in a subprocess with a timeout.
"""

import contextlib
import io
import os
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from wbc_dcm.errors import WbcError

# examples per door: a few seconds each in CI; WBC_DCM_FUZZ_SCALE=50 fuzzes 50x longer by hand
SCALE = int(os.environ.get("WBC_DCM_FUZZ_SCALE", "1"))
FUZZ = settings(deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _cli(*args) -> tuple[int, str, str]:
    """``wbc-dcm ARGS`` in this process: (status, stdout, stderr). Any exception but the CLI's own
    exit propagates (a traceback is a failure)."""
    from wbc_dcm.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:  # argparse's own exit 2 (an option it cannot parse)
            code = e.code
    return code, out.getvalue(), err.getvalue()


def _one_error_line(err: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wbc-dcm: error: ") and "Traceback" not in err, err


# ---- values -------------------------------------------------------------------------------------

NUMBERS = st.one_of(
    st.integers(-5, 2000),
    st.integers(),  # including far beyond any float
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-10, 10),
    st.sampled_from([0, 1e-300, 1e-9, 1e308, -0.0, 5e-324]),
)


def _toml_number(x) -> str:
    if isinstance(x, float):
        return {"inf": "inf", "-inf": "-inf", "nan": "nan"}.get(repr(x), repr(x))
    return str(x)


TOML_VALUES = st.one_of(
    NUMBERS.map(_toml_number),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=12).map(lambda s: '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'),
    st.lists(NUMBERS.map(_toml_number), max_size=4).map(lambda v: "[" + ", ".join(v) + "]"),
    st.sampled_from(["{}", "{a = 1}", "[[1], 2]", "1979-05-27", "'x'", "[", "= =", ""]),
    st.text(max_size=8),  # anything: taken as a bare string if it is no TOML
)


@lru_cache(maxsize=None)
def _scenario_keys() -> tuple[str, ...]:
    import dataclasses

    from wbc_dcm.config import Scenario

    def walk(cls, prefix):
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            table = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
            if dataclasses.is_dataclass(table):
                yield from walk(type(table), prefix + f.name + ".")
            else:
                yield prefix + f.name

    from wbc_dcm.config import PushConfig

    push = tuple(f"push.{f.name}" for f in dataclasses.fields(PushConfig))  # the scenario's first push
    return tuple(walk(Scenario, "")) + push + ("gait.no_such_key", "nosuch", "gait")


# ---- scenario overrides through `wbc-dcm plan` ----------------------------------------------------


@settings(FUZZ, max_examples=60 * SCALE)
@given(overrides=st.lists(st.tuples(st.sampled_from(_scenario_keys()), TOML_VALUES), min_size=1, max_size=3),
       dt=st.one_of(st.just(0.005), st.floats(allow_nan=True, allow_infinity=True)))
def test_fuzz_scenario_overrides_through_plan(overrides, dt):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "plan.npz"
        sets = [a for k, v in overrides for a in ("--set", f"{k}={v}")]
        code, stdout, err = _cli("plan", "--scenario", "flat", *sets, f"--dt={dt!r}", "--out", out)
        if code == 2:
            _one_error_line(err)
            assert not out.exists()
            return
        assert code == 0, err
        plan = np.load(out)
        for k in ("t", "dcm", "dcm_vel", "cop", "com", "com_vel", "omega", "com_height", "step_cop"):
            assert np.all(np.isfinite(plan[k])), k
        assert np.all(np.isfinite(plan["footsteps"][:, :6]))  # (the last contacts end at t = inf)
        assert 0 < len(plan["t"]) <= 1_000_000


# ---- robot.toml files ---------------------------------------------------------------------------


@lru_cache(maxsize=None)
def _biped_toml() -> str:
    from wbc_dcm.robot import load_robot

    src = load_robot("biped12").toml_path
    return src.read_text().replace('urdf = "biped12.urdf"', f'urdf = "{src.parent / "biped12.urdf"}"')


@st.composite
def robot_tomls(draw) -> bytes:
    """biped12's robot.toml with a few lines changed: a value replaced, a line dropped, an unknown
    key added under a table, or raw bytes appended."""
    lines = _biped_toml().splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["value", "value", "drop", "key", "bytes"]))
        if kind == "value" and "=" in lines[i] and not lines[i].lstrip().startswith("#"):
            lines[i] = lines[i].split("=", 1)[0] + "= " + draw(TOML_VALUES)
        elif kind == "drop":
            del lines[i]
        elif kind == "key":
            lines.insert(i + 1, f"{draw(st.sampled_from(['head', 'middle', 'color', 'kp', 'parent', 'x']))} = "
                                f"{draw(TOML_VALUES)}")
        elif kind == "bytes":
            return ("\n".join(lines) + "\n").encode() + draw(st.binary(min_size=1, max_size=8))
    return ("\n".join(lines) + "\n").encode()


@settings(FUZZ, max_examples=60 * SCALE)
@given(text=robot_tomls())
def test_fuzz_robot_toml_through_load_and_plan(text):
    from wbc_dcm.config import load_scenario
    from wbc_dcm.plan_export import export
    from wbc_dcm.robot import load_robot

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "robot.toml"
        p.write_bytes(text)
        try:
            spec = load_robot(p)
            sc = load_scenario("flat", [f"robot={repr(str(p))}", "gait.n_steps=3"])
            plan = export(sc, spec, dt=0.01)
        except WbcError as e:
            assert str(e) and "\n" not in str(e)
            return
        for k in ("dcm", "com", "cop"):
            assert np.all(np.isfinite(plan[k])), k


@settings(FUZZ, max_examples=3)
@given(text=robot_tomls())
def test_fuzz_robot_toml_through_the_native_model(text):
    """``wbc-dcm robots --robot FILE`` builds the Pinocchio model (native code): in a subprocess,
    bounded by a timeout."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "robot.toml"
        p.write_bytes(text)
        r = subprocess.run([sys.executable, "-m", "wbc_dcm.cli", "robots", "--robot", str(p)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode in (0, 2), r.stderr
        if r.returncode == 2:
            _one_error_line(r.stderr)
        else:
            assert len(r.stdout.splitlines()) == 2


# ---- terrain arrays -----------------------------------------------------------------------------

GRID_DTYPES = st.sampled_from([np.float64, np.float32, np.int16, np.uint8, np.bool_, np.complex128,
                               np.dtype("<U3"), np.dtype([("a", "f8"), ("b", "i4")])])
ANY_ARRAYS = GRID_DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0,
                                                                               max_side=12)))


@st.composite
def walk_sized_grids(draw) -> np.ndarray:
    """Grids near the size of the flat walk (1.2 m x 4 m at 2 cm), flat or not, with a few bad points."""
    ny, nx = draw(st.integers(40, 70)), draw(st.integers(150, 220))
    h = np.full((ny, nx), draw(st.sampled_from([0.0, 0.0, 0.003, 0.02, -0.5, 2.0])))
    for _ in range(draw(st.integers(0, 2))):
        h[draw(st.integers(0, ny - 1)), draw(st.integers(0, nx - 1))] = draw(st.floats(allow_nan=True))
    return h


@settings(FUZZ, max_examples=80 * SCALE)
@given(h=st.one_of(ANY_ARRAYS, walk_sized_grids()),
       cell=st.sampled_from([0.02, 0.05, 0.001]),
       origin=st.sampled_from([(-0.6, -0.5), (0.0, 0.0), (-1.0, -1.0)]))
def test_fuzz_terrain_arrays_through_the_loader_and_the_walk(biped, h, cell, origin):
    from wbc_dcm.config import load_scenario
    from wbc_dcm.plan_export import footstep_array, make_plan
    from wbc_dcm.terrain import MAX_HEIGHT, check_covers, load_terrain_file

    gait, _ = make_plan(load_scenario("flat"), biped)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "ground.npy"
        np.save(p, h)
        try:
            ter = load_terrain_file(str(p), cell, origin)
            check_covers(ter, footstep_array(gait), biped.sole_size)
        except WbcError as e:
            assert str(e).startswith("terrain") and "\n" not in str(e)
            return
    assert ter.heights.dtype == np.float64 and np.all(np.isfinite(ter.heights))
    assert np.abs(ter.heights).max() <= MAX_HEIGHT


# ---- replay logs --------------------------------------------------------------------------------


@lru_cache(maxsize=None)
def _base_log() -> dict:
    from wbc_dcm.robot import load_robot
    from wbc_dcm.viz.replay import fake_log

    return fake_log(load_robot("biped12"), duration=0.5, terrain=True)


@st.composite
def replay_logs(draw) -> dict:
    from wbc_dcm.viz.replay import LOG_SCHEMA

    log = dict(_base_log())
    K = len(log["t"])
    keys = sorted(set(LOG_SCHEMA) | set(log))
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(keys))
        action = draw(st.sampled_from(["drop", "replace", "nan", "empty"]))
        if action == "drop":
            log.pop(key, None)
        elif action == "empty":
            log[key] = np.zeros((0,) + np.shape(log.get(key, np.zeros(0)))[1:])
        elif action == "nan" and key in log and log[key].dtype.kind == "f" and log[key].size:
            a = np.array(log[key], dtype=float)
            a.flat[draw(st.integers(0, a.size - 1))] = np.nan
            log[key] = a
        else:
            side = st.sampled_from([K, K - 1, 0, 1, 2, 3, 7])
            shape = tuple(draw(st.lists(side, max_size=3)))
            log[key] = draw(hnp.arrays(draw(GRID_DTYPES), shape))
    return log


@settings(FUZZ, max_examples=80 * SCALE)
@given(log=replay_logs(), fps=st.sampled_from([30.0, 7.0, 240.0]))
def test_fuzz_replay_logs_through_the_loader_and_the_frames(log, fps):
    from wbc_dcm.viz.replay import frames_from_log, load_log

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "log.npz"
        np.savez(p, **log)
        try:
            loaded = load_log(p)
        except WbcError as e:
            assert "\n" not in str(e)
            return
    frames = list(frames_from_log(loaded, fps))
    assert frames and all(np.isfinite(f["t"]) for f in frames)
    assert all(np.all(np.isfinite(f["qpos"])) for f in frames)


def test_the_fuzzed_keys_are_the_scenarios():
    """(the override fuzzer draws every scenario key, nested tables included)"""
    keys = _scenario_keys()
    assert {"gait.n_steps", "controller.mpc.horizon", "controller.step.dead_band", "push.time", "terrain.size",
            "duration", "seed"} <= set(keys)
    from wbc_dcm.config import load_scenario

    sc = load_scenario("flat")
    for k in keys[:-3]:  # each a field of the loaded scenario
        obj = sc
        for part in k.split("."):
            obj = getattr(obj, part)
