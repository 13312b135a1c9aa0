"""CoP realisation: how the balance part's CoP command becomes targets of a position-controlled robot.

A kinematic task stack on stiff position servos cannot command a CoP: the real CoP follows from
where the CoM target sits relative to the body, through a lightly damped servo compliance. An
implementation of :class:`CopRealisation` turns the CoP command into the task stack's CoM target.

:class:`ComOffset` keeps the plan's (stable) LIPM CoM reference ``c_ref`` and commands
``c_cmd = c_ref - (p_cmd - p_ref) / kappa + k_ff (c_ref - p_ref)``: the first term realises the
CoP change the balance part asks for (``controller.cop_gain = kappa``, 1/m), the second
pre-compensates the sway of the servo compliance (``controller.compliance_ff = k_ff``, about
``omega^2 / omega_servo^2``). Integrating the LIPM under the commanded CoP, or re-anchoring the
reference on the measured CoM, fell within seconds in our measurements. World frame x-y, m.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class CopRealisation(Protocol):
    """Maps the CoP command to the task stack's horizontal CoM target."""

    def com_target(self, com_ref: np.ndarray, cop_cmd: np.ndarray, cop_ref: np.ndarray) -> np.ndarray:
        """CoM target x-y (2,) from the reference CoM ``com_ref``, the CoP command and the reference CoP."""


class ComOffset:
    """``c_cmd = c_ref - (p_cmd - p_ref) / kappa + k_ff (c_ref - p_ref)`` (see the module docstring)."""

    def __init__(self, kappa: float, k_ff: float):
        self.kappa = float(kappa)
        self.k_ff = float(k_ff)

    def com_target(self, com_ref: np.ndarray, cop_cmd: np.ndarray, cop_ref: np.ndarray) -> np.ndarray:
        return com_ref - (cop_cmd - cop_ref) / self.kappa + self.k_ff * (com_ref - cop_ref)
