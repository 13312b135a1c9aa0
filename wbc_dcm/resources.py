"""Where the shipped data folders live, editable or not.

The repository keeps ``robots/``, ``tasks/``, ``scenarios/`` and ``viz/`` at its top level; the
distribution installs them as the sub-packages ``wbc_dcm.robots`` etc. (see ``pyproject.toml``), so
``importlib.resources`` finds them in both an editable and a plain ``pip install .``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import ConfigError


def data_dir(kind: str) -> Path:
    """Folder of a shipped data kind: ``"robots"``, ``"tasks"``, ``"scenarios"`` or ``"viz"``."""
    if kind not in ("robots", "tasks", "scenarios", "viz"):
        raise ValueError(f"unknown data kind {kind!r}")
    return Path(str(resources.files(f"wbc_dcm.{kind}")))


def list_robots() -> list[str]:
    """Names of the shipped robots (folders of ``data_dir("robots")`` with a ``robot.toml``)."""
    return sorted(p.parent.name for p in data_dir("robots").glob("*/robot.toml"))


def find_robot_toml(name_or_path: str | Path) -> Path:
    """The ``robot.toml`` of a shipped robot's name, of a folder holding one, or a path to one."""
    if not str(name_or_path).strip():
        raise ConfigError(f"robot: empty name (known: {', '.join(list_robots())}, or a path to a robot.toml)")
    p = Path(name_or_path)
    shipped = data_dir("robots") / str(name_or_path) / "robot.toml"
    bare_name = not isinstance(name_or_path, Path) and p.suffix != ".toml" and len(p.parts) == 1
    if bare_name and shipped.is_file() and not (p / "robot.toml").is_file():
        return shipped  # a shipped name wins over a folder of that name without a robot.toml
    if not bare_name or p.exists():
        p = p / "robot.toml" if p.is_dir() else p
        if not p.is_file():
            raise ConfigError(f"robot file {p} not found")
        return p.resolve()
    if not shipped.is_file():
        raise ConfigError(f"unknown robot {str(name_or_path)!r} (known: {', '.join(list_robots())})")
    return shipped
