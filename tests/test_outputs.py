"""Transactional outputs (wbc_dcm.outputs): a run folder is whole under its name or absent; an
earlier run survives a rerun into its folder, a signal while the log is written, and a concurrent
run aimed at the same folder."""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from wbc_dcm.cli import main
from wbc_dcm.errors import ConfigError
from wbc_dcm.outputs import Interrupted, RunFolder, SignalGuard, atomic_file, check_file_target

RUN = ["run", "flat", "--duration", "0.5", "--quiet"]


def _tree(folder):
    """{relative path: bytes} of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _hidden(parent):
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


# ---- RunFolder, atomic_file, SignalGuard (no simulation) ---------------------------------------


def _write_run(target, text, force=False):
    f = RunFolder(target, force=force).prepare()
    assert f.tmp.parent == target.parent and f.tmp.name.startswith(f".{target.name}.tmp-")
    (f.file("log.npz")).write_text(text)
    return f


def test_commit_never_overwrites_and_names_the_new_folder(tmp_path):
    target = tmp_path / "prev"
    assert _write_run(target, "first").commit() == target
    second = _write_run(target, "second")
    assert second.commit() == tmp_path / "prev-1"
    assert (target / "log.npz").read_text() == "first" and (tmp_path / "prev-1" / "log.npz").read_text() == "second"
    assert _write_run(target, "forced", force=True).commit() == target
    assert (target / "log.npz").read_text() == "forced"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prev", "prev-1"]  # the replaced run's copy is gone
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="--force: .*home is not a run folder .*notes.txt"):
        RunFolder(tmp_path / "home", force=True).prepare()
    assert (tmp_path / "home" / "notes.txt").read_text() == "mine"


def test_runs_committing_at_once_each_get_a_whole_folder(tmp_path):
    """Eight folders renamed onto one name from eight threads at the same moment: eight names,
    each folder holding exactly its own file (the rename either takes a name whole or fails)."""
    target = tmp_path / "same"
    folders = [_write_run(target, f"run {i}") for i in range(8)]
    start = threading.Barrier(len(folders))
    got = {}

    def commit(i):
        start.wait()
        got[i] = folders[i].commit()

    threads = [threading.Thread(target=commit, args=(i,)) for i in range(len(folders))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got.values())) == 8
    for i, where in got.items():
        assert _tree(where) == {"log.npz": f"run {i}".encode()}
    assert _hidden(tmp_path) == []


def test_abandon_keeps_what_the_run_had_with_the_reason(tmp_path):
    target = tmp_path / "r"
    f = _write_run(target, "partial")
    where = f.abandon("interrupted by SIGTERM", {"scenario": "flat"})
    assert where == tmp_path / "r.incomplete"
    s = json.loads((where / "summary.json").read_text())
    assert s == {"scenario": "flat", "incomplete": True, "reason": "interrupted by SIGTERM"}
    assert (where / "log.npz").read_text() == "partial"
    assert _write_run(target, "again").abandon("error") == tmp_path / "r.incomplete-1"
    assert not target.exists()


def test_prepare_refuses_bad_places_before_any_work(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="--out: .*file is in the way"):
        RunFolder(tmp_path / "file" / "run").prepare()
    with pytest.raises(ConfigError, match="--out: .* is a file"):
        RunFolder(tmp_path / "file").prepare()
    with pytest.raises(ConfigError, match="--out: cannot write in /proc"):
        RunFolder("/proc/wbc-dcm-run").prepare()
    with pytest.raises(ConfigError, match="--record: .*file is in the way"):
        check_file_target(tmp_path / "file" / "walk.html", "--record")
    with pytest.raises(ConfigError, match="--out: .* is a folder"):
        check_file_target(tmp_path, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_atomic_file_is_whole_or_absent(tmp_path):
    p = tmp_path / "plan.npz"
    p.write_bytes(b"earlier")
    with pytest.raises(RuntimeError):
        with atomic_file(p) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("stopped while writing")
    assert p.read_bytes() == b"earlier" and sorted(x.name for x in tmp_path.iterdir()) == ["plan.npz"]
    with atomic_file(p) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        tmp.write_bytes(b"new")
    assert p.read_bytes() == b"new" and oct(p.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    old = os.umask(0)
    os.umask(old)
    return old


def test_signal_guard_raises_then_defers_then_restores():
    before = signal.getsignal(signal.SIGTERM)
    with SignalGuard() as g:
        with pytest.raises(Interrupted, match="SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)  # (the handler runs at the next bytecode; never reached)
    assert signal.getsignal(signal.SIGTERM) is before
    with SignalGuard() as g:
        g.defer()
        os.kill(os.getpid(), signal.SIGINT)  # recorded only
        assert g.signum == signal.SIGINT and g.exit_status == 130
        with pytest.raises(Interrupted):  # a second signal stops the writing too
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)


# ---- wbc-dcm run ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """One finished 0.5 s run (made once); each test copies it as its "earlier run"."""
    out = tmp_path_factory.mktemp("earlier") / "prev"
    assert main(RUN + ["--out", str(out)]) == 0
    return out


def _copy_earlier(earlier_run, tmp_path):
    out = tmp_path / "prev"
    shutil.copytree(earlier_run, out)
    return out, _tree(out)


def test_rerun_into_the_same_folder_keeps_the_earlier_run(earlier_run, tmp_path, capsys):
    out, first = _copy_earlier(earlier_run, tmp_path)
    assert set(first) == {"log.npz", "summary.json", "plots.png"}
    assert main(RUN + ["--out", str(out), "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert f"results -> {out}-1/" in printed and f"{out} holds an earlier run" in printed
    assert _tree(out) == first
    assert json.loads((tmp_path / "prev-1" / "summary.json").read_text())["seed"] == 1
    assert _hidden(tmp_path) == []


def test_sigterm_while_the_log_is_written_keeps_the_earlier_run(earlier_run, tmp_path, monkeypatch, capsys):
    """The signal is sent from inside numpy's savez of log.npz: the earlier run is untouched, the
    new one lands in NAME.incomplete with a whole log and the reason, and the exit status is 143."""
    out, first = _copy_earlier(earlier_run, tmp_path)
    capsys.readouterr()
    savez, calls = np.savez, []

    def savez_interrupted(file, **arrays):
        calls.append(sorted(arrays))
        os.kill(os.getpid(), signal.SIGTERM)  # delivered at the next bytecode: inside the write
        savez(file, **arrays)

    monkeypatch.setattr(np, "savez", savez_interrupted)
    code = main(RUN + ["--out", str(out)])
    monkeypatch.undo()
    assert code == 143 and len(calls) == 1 and "qpos" in calls[0]
    err = capsys.readouterr().err
    assert "interrupted by SIGTERM while the results were written" in err and len(err.strip().splitlines()) == 1
    assert _tree(out) == first
    inc = tmp_path / "prev.incomplete"
    s = json.loads((inc / "summary.json").read_text())
    assert s["incomplete"] is True and s["reason"] == "interrupted by SIGTERM while the results were written"
    assert sorted(p.name for p in inc.iterdir()) == ["log.npz", "summary.json"]  # no plot after the signal
    assert len(np.load(inc / "log.npz")["t"]) == 100  # whole: 0.5 s at 200 Hz
    assert not (tmp_path / "prev-1").exists() and _hidden(tmp_path) == []


def test_sigterm_during_the_run_says_it_is_incomplete(earlier_run, tmp_path):
    """A real SIGTERM from outside, once the run is under way: exit 143, one line, the earlier run
    intact, the new one's partial results under NAME.incomplete with the reason."""
    out, first = _copy_earlier(earlier_run, tmp_path)
    p = subprocess.Popen([sys.executable, "-m", "wbc_dcm.cli", "run", "flat", "--duration", "30", "--quiet",
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not any(n.startswith(".prev.tmp-") for n in _hidden(tmp_path)):  # outputs checked, work begun
            assert time.monotonic() < deadline and p.poll() is None
            time.sleep(0.05)
        time.sleep(1.5)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 143, err
    assert "Traceback" not in err and "interrupted by SIGTERM" in err and len(err.strip().splitlines()) == 1
    assert _tree(out) == first
    s = json.loads((tmp_path / "prev.incomplete" / "summary.json").read_text())
    assert s["incomplete"] is True and s["reason"].startswith("interrupted by SIGTERM")
    assert _hidden(tmp_path) == []


def test_two_runs_at_once_into_one_folder_do_not_mix(tmp_path):
    """Two processes started together with the same --out (flat and push, both 0.5 s): both exit
    0, each prints its own folder, and each folder's summary and log are of one run."""
    out = tmp_path / "same"
    cmds = [["run", "flat"], ["run", "push", "--set", "push.enabled=false"]]
    procs = [subprocess.Popen([sys.executable, "-m", "wbc_dcm.cli", *c, "--duration", "0.5", "--quiet", "--out",
                               str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in results]
    printed = {line.split("results -> ")[1].split("/ ")[0] for o, _ in results for line in o.splitlines()
               if line.startswith("results -> ")}
    assert printed == {str(out), f"{out}-1"}
    scenarios = set()
    for folder in (out, tmp_path / "same-1"):
        s = json.loads((folder / "summary.json").read_text())
        log = np.load(folder / "log.npz")
        assert str(log["scenario"]) == s["scenario"] and len(log["t"]) == 100
        assert (folder / "plots.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        scenarios.add(s["scenario"])
    assert scenarios == {"flat", "push"} and _hidden(tmp_path) == []


def test_a_signalled_process_that_does_not_stop_is_ended():
    """The first signal arms faulthandler's C watchdog: a process that keeps running after it
    (here a busy loop; in life a native call that never returns) ends after STOP_GRACE s."""
    code = ("import os, signal, time\n"
            "from wbc_dcm import outputs\n"
            "outputs.STOP_GRACE = 0.5\n"
            "with outputs.SignalGuard() as g:\n"
            "    g.defer()\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    t = time.monotonic()\n"
            "    while time.monotonic() - t < 60: pass\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Timeout" in r.stderr, r.stderr
    assert time.monotonic() - t0 < 30
