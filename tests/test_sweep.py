"""Sweeps on a Dask cluster (wbc_dcm.sweep) and the studies' recovered-on-k-of-n logic.

Runs are kept to 1 s of simulated time (``--set duration=1.0``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("distributed")

from conftest import free_port, run_cli  # noqa: E402

from wbc_dcm import studies, sweep  # noqa: E402
from wbc_dcm.errors import ConfigError  # noqa: E402

GRID = "push.force=[[0, 1500, 0], [0, -1500, 0]]"
SHORT = "duration=1.0"


# ---- without a cluster -------------------------------------------------------------------------------


def test_run_identity_is_stable_and_ignores_number_spelling_and_key_order():
    a = sweep.Run("push", {"push.force": [0, 1500, 0], "duration": 1}, 3)
    b = sweep.Run("push", {"duration": 1.0, "push.force": [0.0, 1500.0, 0.0]}, 3)
    assert a.run_id == b.run_id and len(a.run_id) == 16
    others = [sweep.Run("push", {"push.force": [0, 1500, 0], "duration": 1}, 4),
              sweep.Run("flat", {"push.force": [0, 1500, 0], "duration": 1}, 3),
              sweep.Run("push", {"push.force": [0, -1500, 0], "duration": 1}, 3)]
    assert len({a.run_id, *(r.run_id for r in others)}) == 4
    # the overrides load the scenario with these very values, the seed last
    from wbc_dcm.config import load_scenario

    sc = load_scenario("push", a.overrides())
    assert tuple(sc.push.force) == (0.0, 1500.0, 0.0) and sc.duration == 1.0 and sc.seed == 3


def test_plan_is_the_product_and_bad_input_fails_before_any_run():
    runs = sweep.plan("push", {"push.force": [[0, 1500, 0], [0, -1500, 0]], "controller.ekf": [True, False]},
                      sweep.parse_seeds("0-2"), {"duration": 1.0})
    assert len(runs) == 12 and len({r.run_id for r in runs}) == 12
    assert all(r.params["duration"] == 1.0 for r in runs)
    assert sweep.parse_seeds("0-3,7,2") == [0, 1, 2, 3, 7]
    for bad in ("3-1", "a-b", "-2"):
        with pytest.raises(ConfigError, match="--seeds"):
            sweep.parse_seeds(bad)
    with pytest.raises(ConfigError, match="--grid .*TOML array"):
        sweep.parse_grid("push.time=9.0")
    with pytest.raises(ConfigError, match="use --seeds"):
        sweep.parse_grid("seed=[1, 2]")
    with pytest.raises(ConfigError, match="gait.step_lenght"):  # an unknown key, from load_scenario
        sweep.plan("flat", {"gait.step_lenght": [0.1, 0.2]})


def test_schema_widening_keeps_every_value_readable(tmp_path):
    """A first part of failed rows, then figures, then a column whose type changes: pandas reads
    every row with every column (the first part carries the union of the columns)."""
    ds = sweep.Dataset(tmp_path / "d")
    ds.append([{"run_id": "a", "seed": 0, "error": "boom"}])
    ds.append([{"run_id": "b", "seed": 1, "fell": False, "fall_time": None, "steps": 3, "error": None}])
    ds.append([{"run_id": "c", "seed": 2, "fell": True, "fall_time": 1.25, "steps": 2.5, "error": None}])
    ds.append([{"run_id": "d", "seed": 3, "fell": True, "fall_time": "late", "steps": 1, "error": None}])
    df = pd.read_parquet(tmp_path / "d").set_index("run_id")
    assert list(df.index) == ["a", "b", "c", "d"]
    assert df.loc["a", "error"] == "boom" and pd.isna(df.loc["b", "error"])
    assert df.loc["b", "steps"] == 3 and df.loc["c", "steps"] == 2.5  # int64 widened to float64
    assert [None if pd.isna(v) else v for v in df["fall_time"]] == [None, None, "1.25", "late"]  # float, string: string
    assert ds.run_ids() == {"a", "b", "c", "d"}


def test_dataset_refuses_a_folder_that_is_not_one(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not a sweep dataset"):
        sweep.Dataset(tmp_path)
    with pytest.raises(ConfigError, match="not a folder"):
        sweep.Dataset(tmp_path / "notes.txt")


def test_rows_name_their_build_and_a_rerun_says_which_reused_rows_another_build_made(tmp_path):
    """Every row carries ``build`` (this checkout: the version, its commit, ``-dirty`` with
    uncommitted changes). A sweep rerun on a dataset whose row another build made reuses the row
    (its run id leaves the build out) and says so; rows without a build (older datasets) count as
    unknown."""
    import re

    from wbc_dcm import __version__

    b = sweep.build_id()
    assert re.fullmatch(re.escape(__version__) + r"(\+g[0-9a-f]{12}(-dirty)?)?", b), b
    run = sweep.Run("push", {"push.force": [0, 1500, 0], "duration": 1.0}, 0)
    assert sweep.make_row(run, {"error": "x", "build": b})["build"] == b
    out = tmp_path / "s"
    ds = sweep.Dataset(out)
    ds.append([sweep.make_row(run, {"summary": {"steps": 3}, "build": "0.0.1+gdeadbeef0000"})])
    assert ds.builds() == {run.run_id: "0.0.1+gdeadbeef0000"}
    assert sweep.other_builds(ds.builds(), {run.run_id}) == {"0.0.1+gdeadbeef0000": 1}
    assert sweep.other_builds(ds.builds(), {run.run_id}, build="0.0.1+gdeadbeef0000") == {}
    assert sweep.other_builds(ds.builds(), {"another"}) == {}
    old = sweep.Dataset(tmp_path / "old")
    old.append([{k: v for k, v in sweep.make_row(run, {"summary": {"steps": 3}}).items() if k != "build"}])
    assert sweep.other_builds(old.builds(), {run.run_id}) == {"unknown": 1}
    rc, so, se = run_cli("sweep", "push", "--grid", "push.force=[[0, 1500, 0]]", "--seeds", "0", "--set", SHORT,
                         "--workers", "1", "--out", str(out), "-q")
    assert rc == 0, se
    assert "1 already in" in se and "(0 new, 0 failed)" in so
    assert "of those rows another build made 1 (0.0.1+gdeadbeef0000: 1; this is " + b + ")" in se


def test_recovered_needs_three_steps_after_the_push_and_k_of_n_climbs_the_ladder():
    ok = {"error": None, "fell": False, "steps_after_push": 3}
    assert studies.recovered(ok)
    assert not studies.recovered({**ok, "steps_after_push": 2})  # standing on the spot it was pushed to
    assert not studies.recovered({**ok, "fell": True})
    assert not studies.recovered({**ok, "error": "SolverError: ..."})
    assert not studies.recovered({"error": "KilledWorker", "fell": None, "steps_after_push": None})
    ladder = (5, 10, 15, 20)
    # 3 seeds: every seed up to 10, two of three at 15, none at 20
    assert studies.largest_recovered(ladder, {5: 3, 10: 3, 15: 2, 20: 0}, 3) == 10
    assert studies.largest_recovered(ladder, {5: 3, 10: 2, 15: 3}, 3) == 5  # every smaller rung too
    assert studies.largest_recovered(ladder, {5: 2}, 3) == 0
    assert studies.largest_recovered(ladder, {5: 1, 10: 1, 15: 1, 20: 1}, 1) == 20


# ---- on a local cluster -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def client():
    with sweep.cluster(workers=2) as c:
        yield c


def test_cli_sweep_writes_one_row_per_run_and_a_killed_sweep_resumes(tmp_path):
    """The issue's sweep, 1 s runs, stopped by SIGTERM once a first part is on disk: the finished rows
    are kept (exit 130, or 0 if it had finished); the rerun adds only the missing rows and leaves
    the parts there alone. 4 rows with the grid key, seed and the summary's columns; a row's figures
    are its run's own (a direct simulate() of the same run agrees to the bit)."""
    out = tmp_path / "s.parquet"
    args = ["sweep", "push", "--grid", GRID, "--seeds", "0-1", "--workers", "2", "--out", str(out), "--set", SHORT, "-q"]
    p = subprocess.Popen([sys.executable, "-m", "wbc_dcm.cli", *args, "--batch", "1"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("part-*.parquet")) and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.05)
        p.send_signal(signal.SIGTERM)
        so, se = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode in (0, 130), se
    parts = sorted(out.glob("part-*.parquet"))
    kept = {q: q.stat().st_mtime_ns for q in parts[1:]}  # (the first part may widen: same rows)
    before = pd.read_parquet(out)
    assert 1 <= len(before) <= 4 and before["run_id"].nunique() == len(before)

    rc, so, se = run_cli(*args)
    assert rc == 0, se
    assert f"{len(before)} already in" in se and f"({4 - len(before)} new, 0 failed)" in so
    assert {q: q.stat().st_mtime_ns for q in parts[1:]} == kept  # replaces none
    df = pd.read_parquet(out)
    assert len(df) == 4 and df["run_id"].nunique() == 4 and set(before["run_id"]) <= set(df["run_id"])
    # (a column all null in the parts read before is read as objects; once a value arrives, as floats)
    def na_as_none(d):
        return d.astype(object).where(d.notna(), None)

    pd.testing.assert_frame_equal(na_as_none(df.set_index("run_id").loc[before["run_id"]]),
                                  na_as_none(before.set_index("run_id")))
    assert sorted(zip(df["push.force"], df["seed"])) == [("[0, -1500, 0]", 0), ("[0, -1500, 0]", 1),
                                                          ("[0, 1500, 0]", 0), ("[0, 1500, 0]", 1)]
    assert df["error"].isna().all()

    from wbc_dcm.config import load_scenario
    from wbc_dcm.robot import load_robot
    from wbc_dcm.sim import simulate

    run = sweep.Run("push", {"push.force": [0, -1500, 0], "duration": 1.0}, 1)
    s = simulate(load_scenario("push", run.overrides()), load_robot("biped12")).summary
    row = df.set_index("run_id").loc[run.run_id]
    assert set(s) - {"scenario", "error"} <= set(df.columns)
    for k in ("steps", "max_dcm_error", "rms_com_error", "min_cop_margin", "estimation_rmse", "distance"):
        assert row[k] == s[k], k
    assert json.loads(row["push"])["impulse"] == pytest.approx(s["push"]["impulse"])


def test_a_failed_run_is_a_row_with_the_same_columns(client, tmp_path):
    runs = sweep.plan("push", {"push.body": ["right_hip_roll", "no_such_body"]}, [0], {"duration": 1.0})
    rows = sweep.execute(runs, tmp_path / "f", client, batch=1, progress=False)
    ok, bad = rows
    assert ok["error"] is None and ok["steps"] is not None and ok["push.body"] == "right_hip_roll"
    assert bad["error"].startswith("ConfigError: push.body") and "no_such_body" in bad["error"]
    assert bad["steps"] is None and bad["max_dcm_error"] is None and bad["seed"] == 0
    df = pd.read_parquet(tmp_path / "f")
    assert set(ok) == set(bad) == set(df.columns)
    # a rerun runs nothing: the failed run has its row
    assert sweep.execute(runs, tmp_path / "f", client, progress=False) == rows


def test_push_outcome_counts_the_touchdowns_after_the_push(client, tmp_path):
    """steps_after_push (the summary's, in the run's row) against the touchdowns of the same run
    simulated here."""
    from wbc_dcm.config import load_scenario
    from wbc_dcm.robot import load_robot
    from wbc_dcm.sim import simulate

    run = sweep.Run("push", {"push.time": 2.0, "push.force": [0.0, 500.0, 0.0], "duration": 4.0}, 0)
    (row,) = sweep.execute([run], tmp_path / "p", client, progress=False)
    res = simulate(load_scenario("push", run.overrides()), load_robot("biped12"))
    td = res.log["touchdowns"][:, 0]
    assert row["steps_after_push"] == int((td > 2.01).sum()) >= 2


# ---- on a cluster of separate processes ---------------------------------------------------------------




def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)  # its own session: the worker and its nanny's child
            p.wait()


def test_sweep_on_a_scheduler_and_two_workers(tmp_path):
    """``dask scheduler`` and two ``dask worker --nthreads 1`` processes on loopback, as a cluster
    would start them; the sweep connects with --scheduler and each worker runs one of the two runs."""
    dask_cli = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    kw = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, cwd=tmp_path)
    procs = [subprocess.Popen([*dask_cli, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], **kw)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                                           "--host", "127.0.0.1", "--no-dashboard"], **kw))
        from distributed import Client

        with Client(addr, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
            out = tmp_path / "c.parquet"
            rc, so, se = run_cli("sweep", "push", "--grid", GRID, "--seeds", "0", "--scheduler", addr, "--out", str(out),
                                 "--set", SHORT, "-q")
            assert rc == 0, se
            df = pd.read_parquet(out)
            assert len(df) == 2 and df["error"].isna().all() and (df["steps"] >= 0).all()
            loaded = c.run(lambda: sorted(sweep._ROBOTS))  # each worker process loaded the robot for its run
            assert sorted(loaded.values()) == [["biped12"], ["biped12"]]
    finally:
        _stop(procs)
    assert all(p.poll() is not None for p in procs)


def test_cli_errors_are_one_line(tmp_path, capsys):
    from wbc_dcm.cli import main

    def err(*args):
        assert main(["sweep", "push", *args]) == 2
        return capsys.readouterr().err

    assert err("--grid", "push.force=[0, 1500, 0]x", "--out", str(tmp_path / "e")).count("\n") == 1
    e = err("--grid", "push.time=[9.0]", "--seeds", "4-2", "--out", str(tmp_path / "e"))
    assert "--seeds" in e and e.count("\n") == 1
    (tmp_path / "x.txt").write_text("")
    assert "not a folder" in err("--grid", "push.time=[9.0]", "--out", str(tmp_path / "x.txt"))
    assert "--workers" in err("--grid", "push.time=[9.0]", "--workers", "0", "--out", str(tmp_path / "e"))
    assert not (tmp_path / "e").exists()


def test_study_ekf_runs_its_four_variants_on_the_engine(client, tmp_path):
    """study ekf: EKF on (variable and fixed pendulum omega), raw with and without step adaptation,
    each over the seeds; the rows (one per run, in OUT) carry the settings the summary reports."""
    # 2 s: the first single support (from 1.58 s) gives the centre-line figure something to average
    data = studies.ekf_comparison(seeds=(0, 1), client=client, out=tmp_path / "ekf.parquet", progress=False,
                                  overrides=["duration=2.0"])
    assert list(data["variants"]) == ["ekf", "ekf_fixed_omega", "raw", "raw_fixed_steps"]
    assert all(data[k]["runs"] == 2 and data[k]["fell"] == 0 for k in data["variants"])
    df = pd.read_parquet(tmp_path / "ekf.parquet")
    assert len(df) == 8
    assert sorted(zip(df["controller.ekf"], df["controller.step_adaptation"], df["ekf"], df["step_adaptation"])) == \
        sorted([(False, False, False, False)] * 2 + [(False, True, False, True)] * 2 + [(True, True, True, True)] * 4)
    assert sorted(df["controller.estimator.pendulum"].dropna()) == ["fixed", "fixed"]
    ekf = df[df["controller.ekf"] & df["controller.estimator.pendulum"].isna()]
    assert data["ekf"]["cop_centerline_dev"] == pytest.approx(ekf["cop_centerline_dev"].mean())
    assert data["reused_rows"] == 0
    table = studies.report("ekf", data).splitlines()
    assert len(table) == 6 and table[-1].split()[:4] == ["raw_fixed_steps", "False", "False", "-"]
    assert table[3].split()[:4] == ["ekf_fixed_omega", "True", "True", "fixed"]
    again = studies.ekf_comparison(seeds=(0, 1), client=client, out=tmp_path / "ekf.parquet", progress=False,
                                   overrides=["duration=2.0"])
    assert again["reused_rows"] == 8 and again["raw"] == data["raw"]  # nothing run again
