"""Balance: from the estimated state and the DCM reference, the CoP the robot should apply now.

Two implementations of one small protocol (:class:`Balance`), each owning its own state:

- :class:`DcmMpcBalance`, the paper's controller (section 4, eqs. 15-25): the DCM-MPC of
  :mod:`wbc_dcm.mpc` tracks the reference DCM over a receding horizon with the CoP of every stage
  inside that stage's support polygon; optionally the paper's EKF tunes its weights (eqs. 29-30).
- :class:`ZmpMpcBalance`, the paper's baseline (Figure 10): the cart-table ZMP preview MPC of
  :mod:`wbc_dcm.zmp_mpc`, solved once per stage from the estimated CoM and its own acceleration
  (preview control keeps the acceleration as internal state), integrated under its first jerk in
  between; its command is the cart-table ZMP ``c - c_ddot / omega^2``.

Both read the reference from the current :class:`~wbc_dcm.dcm_planner.DcmPlan` and the polygons
from the :class:`~wbc_dcm.contacts.ContactSchedule`. World frame, SI units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .config import ControllerConfig
from .contacts import ContactSchedule, SupportPolygon
from .dcm_planner import DcmPlan
from .ekf import Estimate, WeightTuner
from .mpc import DcmMpc
from .zmp_mpc import ZmpMpc


@dataclass(frozen=True)
class BalanceCommand:
    """One balance decision: ``cop`` (2,) the CoP to apply now; the reference at this time
    (``dcm_ref``, ``cop_ref`` (2,)); the ``support`` polygon now; the solver's ``status`` and how
    many polygon rows were active at its optimum (``active``; 0 when no constraint binds)."""

    cop: np.ndarray
    dcm_ref: np.ndarray
    cop_ref: np.ndarray
    support: SupportPolygon
    status: str
    active: int


class Balance(Protocol):
    """Chooses the CoP command of a control period."""

    def command(self, t: float, estimate: Estimate, plan: DcmPlan, schedule: ContactSchedule) -> BalanceCommand: ...


def _reference(plan: DcmPlan, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference DCM and CoP (eq. 11: ``p = xi - xi_dot / omega``) at ``times``, (K, 2) each."""
    xi, xi_dot = plan.dcm(times)
    return xi, xi - xi_dot / plan.omega


class DcmMpcBalance:
    """The DCM-MPC of eqs. 15-25 on the stage times ``t + k T`` (see the module docstring).

    Solved every control period ``dt``, faster than its stage period ``T``: the warm start is not
    shifted then. With ``weight_tuning`` the paper's EKF over (q, s) updates the weights once per
    stage period from the DCM error realised since the last update.
    """

    def __init__(self, omega: float, cfg: ControllerConfig):
        m = cfg.mpc
        self.mpc = DcmMpc(omega, m.dt, m.horizon, q=m.q, s=m.s, warm_start_shift=1 if cfg.dt >= m.dt else 0)
        self.offsets = m.dt * np.arange(m.horizon + 1)  # stage times from now
        self.tuner = WeightTuner.for_mpc(self.mpc) if cfg.weight_tuning else None
        self.ticks_per_stage = max(1, round(m.dt / cfg.dt))
        self._calls = 0
        self._tuned_error = None  # the DCM error at the last weight update

    def command(self, t: float, estimate: Estimate, plan: DcmPlan, schedule: ContactSchedule) -> BalanceCommand:
        N = self.mpc.horizon
        times = t + self.offsets
        xi_ref, cop_ref = _reference(plan, times)
        if self.tuner is not None and self._calls % self.ticks_per_stage == 0:
            self._tune(estimate.dcm - xi_ref[0])
        self._calls += 1
        support, A, b = schedule.horizon(times[:N])
        sol = self.mpc.solve(estimate.dcm, xi_ref, cop_ref[:N], A, b)
        return BalanceCommand(sol.cop[0], xi_ref[0], cop_ref[0], support, sol.status, sol.n_active)

    def _tune(self, error: np.ndarray) -> None:
        """Paper eqs. 29-30: one EKF step over (q, s) from the error one stage period ago to now."""
        if self._tuned_error is not None:
            q, s = self.tuner.update(self._tuned_error, error)
            self.mpc.set_weights(q=q, s=s)
        self._tuned_error = error


class ZmpMpcBalance:
    """The cart-table ZMP preview MPC baseline (see the module docstring)."""

    def __init__(self, omega: float, cfg: ControllerConfig, cop0: np.ndarray):
        m = cfg.mpc
        self.omega = omega
        self.zmp = ZmpMpc(omega, m.dt, m.zmp_horizon)
        self.offsets = m.dt * np.arange(1, m.zmp_horizon + 1)  # z_1 .. z_N at t + k T
        self.ticks_per_stage = max(1, round(m.dt / cfg.dt))
        self._calls = 0
        self._cop = np.asarray(cop0, dtype=float)
        self._solved = None  # (t0, state (3, 2) at t0, first jerk (2,), status, active rows)

    def _state_at(self, t: float) -> np.ndarray:
        """(c, c_dot, c_ddot) (3, 2) of the last solve's state at ``t`` under its first jerk."""
        t0, (c, v, a), j = self._solved[:3]
        h = t - t0
        return np.array([c + v * h + a * h**2 / 2 + j * h**3 / 6, v + a * h + j * h**2 / 2, a + j * h])

    def command(self, t: float, estimate: Estimate, plan: DcmPlan, schedule: ContactSchedule) -> BalanceCommand:
        w2 = self.omega**2
        if self._solved is None or self._calls % self.ticks_per_stage == 0:
            if self._solved is None:
                acc = w2 * (estimate.com[:2] - self._cop)  # the LIPM's acceleration under the last CoP
            else:
                acc = self._state_at(t)[2]
            times = t + self.offsets
            _, zmp_ref = _reference(plan, times)
            _, A, b = schedule.horizon(times)
            s0 = np.array([estimate.com[:2], estimate.com_vel[:2], acc])
            sol = self.zmp.solve(s0, zmp_ref, A, b)
            self._solved = (t, s0, sol.first_jerk, sol.status, sol.n_active)
        self._calls += 1
        c, _, a = self._state_at(t)
        self._cop = c - a / w2
        xi_ref, cop_ref = _reference(plan, np.array([t]))
        return BalanceCommand(self._cop, xi_ref[0], cop_ref[0], schedule.at(t), self._solved[3], self._solved[4])


def make_balance(omega: float, cfg: ControllerConfig, cop0: np.ndarray) -> Balance:
    """The balance controller ``controller.mpc.kind`` names: ``dcm`` (the paper's) or the ZMP MPC
    (``zmp``, ``zmp_fixed``: the same balance part; the controller keeps the footsteps fixed for
    ``zmp_fixed``)."""
    if cfg.mpc.kind in ("zmp", "zmp_fixed"):
        return ZmpMpcBalance(omega, cfg, cop0)
    return DcmMpcBalance(omega, cfg)
