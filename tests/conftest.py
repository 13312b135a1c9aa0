import os
import sys

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def biped():
    from wbc_dcm.robot import load_robot

    return load_robot("biped12")


def run_cli(*args, cwd=None):
    """Run the installed console entry point in a subprocess: (returncode, stdout, stderr)."""
    import subprocess

    r = subprocess.run([sys.executable, "-m", "wbc_dcm.cli", *args], capture_output=True, text=True, cwd=cwd)
    return r.returncode, r.stdout, r.stderr
