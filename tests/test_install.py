"""A plain (non-editable) ``pip install .`` ships the data folders under ``wbc_dcm`` and no generic
top-level package; run from another directory, the installed copy finds its scenarios and robots."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    target = tmp_path_factory.mktemp("site")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(target), str(ROOT)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.fail(f"pip install . failed: {r.stderr[-2000:]}")
    return target


def test_no_generic_top_level_names(installed):
    top = {p.name for p in installed.iterdir() if not p.name.endswith((".dist-info", ".egg-info"))}
    assert "wbc_dcm" in top
    assert not top & {"robots", "viz", "tasks", "scenarios", "tests", "examples"}, top
    for rel in ("robots/biped12/robot.toml", "robots/biped12/biped12.urdf", "robots/talos/robot.toml",
                "scenarios/flat.toml", "scenarios/push.toml", "scenarios/terrain.toml", "viz/__init__.py"):
        assert (installed / "wbc_dcm" / rel).is_file(), rel


def test_installed_copy_runs_from_elsewhere(installed, tmp_path):
    code = (
        "import wbc_dcm, sys; from wbc_dcm.resources import data_dir; "
        "print(wbc_dcm.__file__); print(data_dir('scenarios')); "
        "from wbc_dcm.cli import main; sys.exit(main(['plan', '--scenario', 'flat', '--out', 'p.npz']))"
    )
    env = {"PYTHONPATH": str(installed), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(str(installed)) and lines[1].startswith(str(installed))
    assert (tmp_path / "p.npz").is_file()
