"""The one user-facing error family of wbc-dcm.

Every error a user can cause (bad scenario file, unknown robot, infeasible gait, NaN state, QP
failure) is raised as a :class:`WbcError` subclass with a one-line message naming the key, file,
robot or tick at fault. The CLI turns any ``WbcError`` into exit status 2 and that one line, never a
traceback.
"""

from __future__ import annotations


class WbcError(Exception):
    """Base class: a one-line message that says what failed and where."""


class ConfigError(WbcError):
    """A scenario, task or robot configuration is invalid (key, type, range or path)."""


class PlanError(WbcError):
    """A gait cannot be planned as asked (infeasible timing or footsteps)."""


class SolverError(WbcError):
    """A QP (MPC, step adaptation or task stack) failed or produced a non-finite result."""


class StateError(WbcError):
    """A state or measurement became non-finite; raised instead of passing NaN on."""
