"""Where the shipped data folders live, editable or not.

The repository keeps ``robots/``, ``tasks/``, ``scenarios/`` and ``viz/`` at its top level; the
distribution installs them as the sub-packages ``wbc_dcm.robots`` etc. (see ``pyproject.toml``), so
``importlib.resources`` finds them in both an editable and a plain ``pip install .``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def data_dir(kind: str) -> Path:
    """Folder of a shipped data kind: ``"robots"``, ``"tasks"``, ``"scenarios"`` or ``"viz"``."""
    if kind not in ("robots", "tasks", "scenarios", "viz"):
        raise ValueError(f"unknown data kind {kind!r}")
    return Path(str(resources.files(f"wbc_dcm.{kind}")))
