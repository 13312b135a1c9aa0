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


def free_port() -> int:
    """A loopback port nobody listens on now (the OS picks it; released before use)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
