"""wbc-dcm: robust humanoid walking based on the divergent component of motion (DCM).

The package's face, for scripts and notebooks::

    from wbc_dcm import load_scenario, simulate, load_robot, TaskStack, Viewer

    sc = load_scenario("push", {"push": [{"time": 6.0, "force": [0, 2000, 0]}]})
    result = simulate(sc, "biped12", on_tick=lambda state: ...)
    result.summary["fell"], result.log["com"]

``import wbc_dcm`` stays light: the names above are imported on first use, so MuJoCo is loaded
only when a simulation starts and Meshcat only when a viewer does.

Modules, one idea each (the controller side imports numpy, pinocchio/placo and proxsuite only):
:mod:`~wbc_dcm.lipm` (LIPM, support polygons), :mod:`~wbc_dcm.footsteps` and :mod:`~wbc_dcm.gait`
(footsteps, timing, the gait as it adapts), :mod:`~wbc_dcm.dcm_planner` (DCM reference),
:mod:`~wbc_dcm.contacts` (support segments), :mod:`~wbc_dcm.balance` (DCM-MPC / ZMP baseline),
:mod:`~wbc_dcm.cop_realisation`, :mod:`~wbc_dcm.swing`, :mod:`~wbc_dcm.step_adaptation`,
:mod:`~wbc_dcm.ekf`, :mod:`~wbc_dcm.sensors`, :mod:`~wbc_dcm.task_stack`,
:mod:`~wbc_dcm.controller`; the plant (:mod:`~wbc_dcm.plant`, the only MuJoCo code), the runner
(:mod:`~wbc_dcm.sim`) and the viewer (:mod:`wbc_dcm.viz`, the only Meshcat code).

Conventions (used everywhere): SI units; world frame z up, x forward at start, y to the left; time
``t`` in seconds from the start of the scenario; 2-D ground quantities (DCM, CoP, footstep x-y) are
arrays of shape ``(2,)`` or ``(K, 2)``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

from .errors import ConfigError, PlanError, SolverError, StateError, WbcError  # noqa: F401,E402

_LAZY = {
    "load_scenario": "wbc_dcm.config",
    "Scenario": "wbc_dcm.config",
    "simulate": "wbc_dcm.sim",
    "RunResult": "wbc_dcm.sim",
    "load_robot": "wbc_dcm.robot",
    "TaskStack": "wbc_dcm.task_stack",
    "Viewer": "wbc_dcm.viz.viewer",
}

__all__ = [*_LAZY, "ConfigError", "PlanError", "SolverError", "StateError", "WbcError"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'wbc_dcm' has no attribute {name!r}")
