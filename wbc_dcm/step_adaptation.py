"""Step location and timing adaptation QP (Khadiv et al. 2016/2020, "Walking control based on step
timing adaptation"), the paper's "the controller changes the landing point ... by optimizing the
step time" (Zhang et al. 2022, sections 5-6).

During a single support on a stance CoP p, the DCM obeys eq. 8: xi(t) = p + e^{omega t}(xi_0 - p).
From the measured DCM xi_meas, with T the remaining time of the step and tau = e^{omega T}, the DCM
at the end of the step is

    xi_eos = (xi_meas - p) tau + p,

and we write it as the next footstep u plus a DCM offset b: u + b = (xi_meas - p) tau + p. This is
linear in the decision variables x = [u_x, u_y, tau, b_x, b_y] given xi_meas and p. The QP:

    min  w_u |u - u_nom|^2 + w_tau (tau - tau_nom)^2 + w_b |b - b_nom|^2
    s.t. u + b - (xi_meas - p) tau = p                                  (2 equalities)
         -max_back <= e_fwd . (u - f) <= max_length                     (stance-foot yaw frame)
         min_width <= s e_lat . (u - f) <= max_width, s = +1 left swing, -1 right swing
         e^{omega T_lo} <= tau <= e^{omega T_hi}
         |e_fwd . b| <= b_max[0], |e_lat . b| <= b_max[1]               (optional viability box)

with f the stance foot position, e_fwd = (cos yaw, sin yaw), e_lat = (-sin yaw, cos yaw),
T_lo = max(T_min - t_elapsed, min_remaining), T_hi = max(T_max - t_elapsed, T_lo); T_min/T_max
bound the whole step duration. ``min_width`` is the no-crossing margin: the swing foot stays on its
own side of the stance foot by at least that much. u_nom, T_nom and b_nom = xi_eos_nom - u_nom come
from the nominal plan, so on the plan the QP returns the plan exactly.

Solved with proxsuite (dense, n = 5, n_eq = 2, n_in = 5), built once, warm started. A dead band
(:func:`outside_band`) keeps the adaptation off for ordinary tracking error: a closed-loop study
measured that without one, adaptation on the measured DCM fired on normal tracking error and the
robot fell on flat ground; a band about the CoP slack inside the sole (4 cm lateral, 8 cm forward)
fixed it.

Frames and units: world frame, x forward, y left; metres, seconds, radians (yaw about z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from proxsuite import proxqp

from .config import StepConfig
from .errors import ConfigError, SolverError
from .footsteps import FOOTHOLD_SEARCH, foothold_grade

_INF = 1e20
_REACH_ITERATIONS = 3  # QP solves of one adaptation at most: each round gives the swing the time its landing needs


@dataclass(frozen=True)
class StepAdaptation:
    """Result: next footstep u (2,) [m], remaining step time T_remaining [s], end-of-step DCM
    offset b (2,) [m] (xi_eos = u + b), and whether it differs from the nominal (1 mm / 1 ms)."""

    u: np.ndarray
    T_remaining: float
    b: np.ndarray
    changed: bool


def _frame(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c, s]), np.array([-s, c])


def outside_band(error, band, yaw: float = 0.0) -> bool:
    """True when a DCM error (2,) [m, world] leaves the dead band ``band`` = (forward, lateral)
    half-widths [m] in the stance foot's yaw frame (``yaw`` rad)."""
    fwd, lat = _frame(yaw)
    e = np.asarray(error, dtype=float)
    return bool(abs(fwd @ e) > band[0] or abs(lat @ e) > band[1])


class StepAdapter:
    """Step location + timing QP; see the module docstring.

    Args:
        omega: LIPM frequency [1/s].
        T_min, T_max: bounds of the whole single-support duration [s].
        max_length: largest forward step from the stance foot, stance yaw frame [m].
        min_width: smallest lateral distance to the stance foot on the swing side (no-crossing
            margin) [m].
        max_width: largest lateral distance [m].
        max_back: largest backward step [m] (default: max_length).
        min_remaining: floor on the remaining time of the step [s].
        w_u, w_tau, w_b: weights on (u - u_nom)^2 [1/m^2], (tau - tau_nom)^2, (b - b_nom)^2 [1/m^2].
        b_max: optional (forward, lateral) bound on |b| in the stance yaw frame [m]; with it the QP
            can be infeasible (DCM not capturable in one step), which raises SolverError.
    """

    def __init__(
        self,
        omega: float,
        T_min: float,
        T_max: float,
        max_length: float,
        min_width: float,
        max_width: float,
        max_back: float | None = None,
        min_remaining: float = 0.05,
        w_u: float = 1.0,
        w_tau: float = 0.01,
        w_b: float = 10.0,
        b_max: tuple[float, float] | None = None,
    ) -> None:
        if not (np.isfinite(omega) and omega > 0):
            raise ConfigError(f"step adaptation: omega must be finite and > 0, got {omega}")
        if not (0 < T_min <= T_max and np.isfinite(T_max)):
            raise ConfigError(f"step adaptation: need 0 < T_min <= T_max, got {T_min}, {T_max}")
        if max_back is None:
            max_back = max_length
        if not (max_length > 0 and max_back >= 0 and 0 <= min_width < max_width):
            raise ConfigError(
                "step adaptation: need max_length > 0, max_back >= 0, 0 <= min_width < max_width, got "
                f"{max_length}, {max_back}, {min_width}, {max_width}"
            )
        for name, v in (("w_u", w_u), ("w_tau", w_tau), ("w_b", w_b), ("min_remaining", min_remaining)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"step adaptation: {name} must be finite and > 0, got {v}")
        if b_max is not None and not (len(b_max) == 2 and min(b_max) >= 0):
            raise ConfigError(f"step adaptation: b_max must be two values >= 0, got {b_max}")
        self.omega = float(omega)
        self.T_min, self.T_max = float(T_min), float(T_max)
        self.max_length, self.max_back = float(max_length), float(max_back)
        self.min_width, self.max_width = float(min_width), float(max_width)
        self.min_remaining = float(min_remaining)
        self.b_max = None if b_max is None else np.asarray(b_max, dtype=float)
        self._w = np.array([w_u, w_u, w_tau, w_b, w_b], dtype=float)
        self._H = 2.0 * np.diag(self._w)
        self._Aeq = np.zeros((2, 5))
        self._Aeq[:, :2] = np.eye(2)
        self._Aeq[:, 3:] = np.eye(2)
        self._C = np.zeros((5, 5))
        self._C[2, 2] = 1.0
        self._qp = proxqp.dense.QP(5, 2, 5)
        self._qp.settings.eps_abs = 1e-9
        self._qp.settings.eps_rel = 0.0
        self._qp.settings.max_iter = 1000
        self._initialised = False
        self._x_prev: np.ndarray | None = None

    def tau_bounds(self, t_elapsed: float, min_remaining: float | None = None) -> tuple[float, float]:
        """Bounds on tau = e^{omega T_remaining} given the time already spent in the step (and
        ``min_remaining``, a larger least remaining time than the QP's own, if given)."""
        floor = self.min_remaining if min_remaining is None else max(min_remaining, self.min_remaining)
        lo = max(self.T_min - t_elapsed, floor)
        hi = max(self.T_max - t_elapsed, lo)
        return float(np.exp(self.omega * lo)), float(np.exp(self.omega * hi))

    def solve(
        self,
        t_elapsed: float,
        xi_meas,
        stance_cop,
        stance_yaw: float,
        side: str,
        u_nom,
        T_nom_remaining: float,
        b_nom,
        stance_foot=None,
        fwd_bounds: tuple[float, float] | None = None,
        min_remaining: float | None = None,
    ) -> StepAdaptation:
        """Adapt the next step.

        Args:
            t_elapsed: time since the start of the current single support [s].
            xi_meas: (2,) measured/estimated DCM [m].
            stance_cop: (2,) CoP p of the stance foot used in the DCM prediction [m].
            stance_yaw: stance-foot yaw [rad] (frame of the step box).
            side: side of the SWING foot, "left" or "right".
            u_nom: (2,) nominal next footstep [m].
            T_nom_remaining: nominal remaining time of the step [s].
            b_nom: (2,) nominal end-of-step DCM offset xi_eos_nom - u_nom [m].
            stance_foot: (2,) stance foot position the step box is relative to (default: stance_cop).
            fwd_bounds: optional (lo, hi) [m] on e_fwd . u (world frame), intersected with the step
                box: the stretch of ground along the walk the landing must stay on (a tread).
            min_remaining: optional least remaining time of the step [s], raising the QP's own
                (``StepAdaptationPolicy``'s reach bound: the time the swinging sole needs).
        Raises SolverError on non-finite inputs, an infeasible QP or a failed solve.
        """
        if side not in ("left", "right"):
            raise SolverError(f"step adaptation: side must be 'left' or 'right', got {side!r}")
        xi = np.asarray(xi_meas, dtype=float).reshape(2)
        p = np.asarray(stance_cop, dtype=float).reshape(2)
        u_nom = np.asarray(u_nom, dtype=float).reshape(2)
        b_nom = np.asarray(b_nom, dtype=float).reshape(2)
        f = p if stance_foot is None else np.asarray(stance_foot, dtype=float).reshape(2)
        scalars = np.array([t_elapsed, stance_yaw, T_nom_remaining], dtype=float)
        if not all(np.isfinite(a).all() for a in (xi, p, u_nom, b_nom, f, scalars)):
            raise SolverError(f"step adaptation: non-finite input at t_elapsed={t_elapsed}")
        tau_lo, tau_hi = self.tau_bounds(t_elapsed, min_remaining)
        tau_nom = float(np.exp(self.omega * T_nom_remaining))
        x_nom = np.array([u_nom[0], u_nom[1], tau_nom, b_nom[0], b_nom[1]])
        g = -2.0 * self._w * x_nom
        self._Aeq[:, 2] = -(xi - p)
        beq = p
        fwd, lat = _frame(stance_yaw)
        C = self._C
        C[0, :2] = fwd
        C[1, :2] = lat
        C[3, 3:] = fwd
        C[4, 3:] = lat
        sgn = 1.0 if side == "left" else -1.0
        lat_lo, lat_hi = (self.min_width, self.max_width) if sgn > 0 else (-self.max_width, -self.min_width)
        l = np.array([fwd @ f - self.max_back, lat @ f + lat_lo, tau_lo, -_INF, -_INF])
        u = np.array([fwd @ f + self.max_length, lat @ f + lat_hi, tau_hi, _INF, _INF])
        if fwd_bounds is not None:
            l[0], u[0] = max(l[0], fwd_bounds[0]), min(u[0], fwd_bounds[1])
            if l[0] > u[0]:
                raise SolverError(f"step adaptation: the landing's stretch {fwd_bounds} lies outside the step box")
        if self.b_max is not None:
            l[3:] = -self.b_max
            u[3:] = self.b_max
        qp = self._qp
        if not self._initialised:
            qp.init(self._H, g, self._Aeq, beq, C, l, u)
            self._initialised = True
        else:
            qp.update(g=g, A=self._Aeq, b=beq, C=C, l=l, u=u)
        if self._x_prev is None:
            qp.settings.initial_guess = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.solve()
        else:
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            qp.solve()
        info = qp.results.info
        x = np.asarray(qp.results.x, dtype=float).copy()
        if info.status != proxqp.QPSolverOutput.PROXQP_SOLVED or not np.isfinite(x).all():
            self._x_prev = None
            raise SolverError(
                f"step adaptation: proxsuite returned {info.status.name} at t_elapsed={t_elapsed:.3f} s "
                f"(xi_meas={xi.round(3).tolist()}, stance_cop={p.round(3).tolist()}): "
                "no footstep and timing within the bounds captures the DCM"
            )
        viol = max(float(np.max(C @ x - u)), float(np.max(l - C @ x)), float(np.max(np.abs(self._Aeq @ x - beq))))
        if viol > 1e-5:
            self._x_prev = None
            raise SolverError(f"step adaptation: solution violates its bounds by {viol:.2e} at t_elapsed={t_elapsed:.3f} s")
        self._x_prev = x
        tau = float(np.clip(x[2], tau_lo, tau_hi))
        T_rem = float(np.log(tau) / self.omega)
        changed = bool(np.max(np.abs(x[:2] - u_nom)) > 1e-3 or abs(T_rem - T_nom_remaining) > 1e-3)
        return StepAdaptation(u=x[:2].copy(), T_remaining=T_rem, b=x[3:].copy(), changed=changed)


def foothold_stretch(foothold: Callable[[float, float, float, float], bool], point, yaw: float,
                     search: float = FOOTHOLD_SEARCH, spacing: float = 0.01) -> tuple[float, float] | None:
    """The stretch ``(lo, hi)`` of ``e_fwd . u`` (m, world frame) nearest to ``point`` (2,) along the
    heading ``yaw`` where ``foothold(x, y, yaw, clearance)`` lets a sole stand: one with
    ``footsteps.FOOTHOLD_CLEARANCE`` from every edge (grade 2 of ``foothold_grade``) if there is one
    within ``search``, else any free one (grade 1);
    None if no place within ``search`` is free. Sampled every ``spacing``."""
    fwd, _ = _frame(yaw)
    point = np.asarray(point, dtype=float)
    offsets = spacing * np.arange(-round(search / spacing), round(search / spacing) + 1)
    grades = np.array([foothold_grade(foothold, *(point + d * fwd), yaw) for d in offsets])
    for least in (2, 1):
        ok = grades >= least
        if ok.any():
            i = int(np.flatnonzero(ok)[np.argmin(np.abs(offsets[ok]))])
            lo = hi = i
            while lo > 0 and ok[lo - 1]:
                lo -= 1
            while hi < len(ok) - 1 and ok[hi + 1]:
                hi += 1
            base = float(fwd @ point)
            return base + float(offsets[lo]), base + float(offsets[hi])
    return None


class StepAdaptationPolicy:
    """When and how the swing under way is adapted (``controller.step``), around :class:`StepAdapter`.

    Every control period of a swing (up to ``until_phase`` of it), when the estimated DCM leaves
    the dead band around the reference, the QP chooses the landing point and the end of the step
    so the DCM ends the step at its nominal offset from the new footstep. Bounds are on the whole
    step of the instant-transfer model (single support + DSP), and at least ``min_swing_left`` of
    swing is kept after an adaptation (the foot must be able to get there).
    A landing the swinging sole cannot reach in the time left at ``swing_speed`` (m/s over the
    ground) is solved again with that time as the least remaining (the DCM then runs on for longer,
    so the landing moves: a few rounds settle it). A disturbance toward
    the stance side that starts past ``inward_late_phase`` of the swing leaves it unadapted: this
    swing cannot catch it (no crossing), and shortening it would only hand the support to the far
    foot sooner; the next swing (the other foot) adapts (measured: -15 N s recovered on 1/3 ->
    3/3 seeds). QP failures leave the step as planned and are counted in ``failures``.
    """

    def __init__(self, omega: float, cfg: StepConfig, t_ds: float, ds_split: float, replan_steps: int,
                 foothold: Callable[[float, float, float, float], bool] | None = None):
        self.omega = omega
        self.foothold = foothold  # known steps: where a sole may land (footsteps.sole_foothold)
        self.cfg = cfg
        self.replan_steps = replan_steps
        self.ds_part = ds_split * t_ds  # the share of the DSP inside a step of the instant-transfer model
        self.qp = StepAdapter(omega, cfg.min_duration + t_ds, cfg.max_duration + t_ds, cfg.max_length, cfg.min_width,
                              cfg.max_width, min_remaining=cfg.min_swing_left + self.ds_part)
        self.failures: list[tuple[float, str]] = []  # (t, message) of QPs that failed
        self._onset: tuple[float, bool] | None = None  # (phase, inward) where this swing's disturbance began

    def new_swing(self) -> None:
        self._onset = None

    def propose(self, t: float, phase: float, gait, plan, xi: np.ndarray,
                swing_xy: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
        """The new landing point (2,) and step end (s) of ``gait``'s swing under way at phase
        ``phase`` for the estimated DCM ``xi``, or None to keep the step; ``swing_xy`` (2,): where the
        swinging sole is (its measured position), for the reach bound (none without it)."""
        from .dcm_planner import end_of_step_dcm

        cfg, swing = self.cfg, gait.swing
        if phase >= cfg.until_phase:
            return None
        yaw = float(gait.yaws[swing.stance])
        error = xi - plan.dcm(t)[0]
        if not outside_band(error, cfg.dead_band, yaw):
            return None
        fwd, lat = _frame(yaw)
        inward = float(swing.side.sign * lat @ error) < -cfg.dead_band[1] and abs(float(fwd @ error)) < cfg.dead_band[0]
        if self._onset is None:
            self._onset = (phase, inward)
        if inward and self._onset[1] and self._onset[0] > cfg.inward_late_phase:
            return None
        step = gait.k + 1  # the DCM-plan step of this swing
        cops, durations, t_start = gait.steps_from(step, self.replan_steps)
        u_nom = gait.positions[swing.dst, :2].copy()
        b_nom = end_of_step_dcm(cops, durations, self.omega)[0] - u_nom
        step_end = float(gait.bounds[step])

        def solve(fwd_bounds=None) -> StepAdaptation | None:
            try:
                res, need = None, None
                for _ in range(_REACH_ITERATIONS):
                    res = self.qp.solve(t - t_start, xi, cops[0], yaw, swing.side.value, u_nom, step_end - t, b_nom,
                                        stance_foot=gait.positions[swing.stance, :2], fwd_bounds=fwd_bounds,
                                        min_remaining=need)
                    if swing_xy is None or cfg.swing_speed <= 0.0:
                        break
                    # the sole must get there: at least the distance over swing_speed, and the DSP's share
                    need = float(np.linalg.norm(res.u - swing_xy)) / cfg.swing_speed + self.ds_part
                    if res.T_remaining >= need - 1e-3:
                        break
                return res
            except SolverError as e:
                self.failures.append((t, str(e)))
                return None

        res = solve()
        if res is None or not res.changed:
            return None
        if self.foothold is not None and not self.foothold(res.u[0], res.u[1], yaw, 0.0):
            # the landing would stand across a step edge: solve again on the tread nearest to it
            stretch = foothold_stretch(self.foothold, res.u, yaw)
            res = None if stretch is None else solve(stretch)
            if res is None:
                return None
        return res.u, t + res.T_remaining
