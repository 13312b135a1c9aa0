"""Footstep planner: from gait parameters, a start stance and a direction, the footsteps and their timing.

Timing convention (shared with :mod:`wbc_dcm.dcm_planner`). Steps are indexed ``i = 0 .. M-1``:

- step 0: the initial standing double support, CoP reference ``r_0`` midway between both feet,
  lasting ``gait.initial_double_support``;
- steps ``1 .. n`` (``n = gait.n_steps``): one per swing; the CoP reference ``r_i`` is the stance
  sole centre while the other foot swings; each lasts ``gait.step_duration`` in the
  instant-transfer model of eqs. 8-10;
- step ``n + 1`` (= ``M - 1``): the final standing double support, CoP midway between both feet,
  of infinite duration (the plan ends standing still).

Step ``i`` runs from ``step_t0[i]`` to ``step_t1[i] = step_t0[i+1]``. Around every boundary
``b_i = step_t1[i]`` lies a double support (DSP) window ``[b_i - a T_ds, b_i + (1 - a) T_ds]``
(``T_ds = double_support_ratio * step_duration``, ``a = double_support_split``); the first window
starts at the plan start instead (standing start). Contact follows: swing ``k`` lifts off at the end
of window ``k-1`` and lands at the start of window ``k``. The last swing places the foot beside the
other one, so ``n`` steps of length ``L`` advance the feet by ``(n - 1) L``.

Frames: world z up, x forward, y left; a footstep's ``position`` is its sole centre (m) and ``yaw``
its heading (rad). Times in seconds from the start of the scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .config import GaitConfig
from .errors import PlanError


@dataclass(frozen=True)
class Footstep:
    """One contact of one foot: where (sole centre, yaw) and when (touchdown to lift-off)."""

    side: str
    position: np.ndarray
    yaw: float
    t_start: float
    t_end: float = math.inf


@dataclass(frozen=True)
class Swing:
    """Swing ``k`` (1-based): the ``side`` foot moves from footstep ``src`` to footstep ``dst``."""

    k: int
    side: str
    src: int
    dst: int
    stance: int
    t_lift: float
    t_land: float


@dataclass
class GaitPlan:
    """Footsteps, per-step CoP references and timing (see module docstring for the indexing)."""

    footsteps: list[Footstep]
    swings: list[Swing]
    cops: np.ndarray  # (M, 2) CoP reference r_i of each step
    step_t0: np.ndarray  # (M,)
    step_t1: np.ndarray  # (M,), inf for the last
    t_ds: float
    ds_split: float
    sole_size: tuple[float, float] = (0.22, 0.12)
    extras: dict = field(default_factory=dict)

    @property
    def durations(self) -> np.ndarray:
        """``t_i^step`` of each step (inf for the last)."""
        return self.step_t1 - self.step_t0

    @property
    def t_end(self) -> float:
        """Time at which the last double support ends (the robot then stands still)."""
        return float(self.step_t1[-2] + (1 - self.ds_split) * self.t_ds)

    def contacts_at(self, t: float) -> list[int]:
        """Indices of the footsteps in contact at time ``t``."""
        return [i for i, f in enumerate(self.footsteps) if f.t_start <= t < f.t_end]

    def swing_at(self, t: float) -> Swing | None:
        """The swing under way at ``t``, or None in double support."""
        for s in self.swings:
            if s.t_lift <= t < s.t_land:
                return s
        return None

    def step_index(self, t: float) -> int:
        """Index ``i`` of the step (instant-transfer model) containing ``t``."""
        return int(min(np.searchsorted(self.step_t1, t, side="right"), len(self.step_t1) - 1))


def stance_cop(position, yaw: float, side: str, inset: float) -> np.ndarray:
    """The CoP reference (2,) of a single support on the ``side`` foot at ``position`` (heading
    ``yaw``): the sole centre moved ``inset`` (m) toward the body's centre line (``gait.cop_inset``)."""
    lat = np.array([-math.sin(yaw), math.cos(yaw)])
    return np.asarray(position, dtype=float)[:2] - (1.0 if side == "left" else -1.0) * inset * lat


FOOTHOLD_SEARCH = 0.12  # m: how far a landing may move along the walk to keep its sole off a step edge
# the shifts tried, nearest first, forward before backward (0.01 m apart)
FOOTHOLD_SHIFTS = sorted((0.01 * i for i in range(-12, 13)), key=lambda d: (abs(d), -d))


def plan_footsteps(
    gait: GaitConfig,
    start: tuple[float, float] = (0.0, 0.0),
    sole_size: tuple[float, float] = (0.22, 0.12),
    height: Callable[[float, float], float] | None = None,
    t_start: float = 0.0,
    foothold: Callable[[float, float, float], bool] | None = None,
) -> GaitPlan:
    """Plan ``gait.n_steps`` straight steps along ``gait.direction`` from a stance centred at ``start``.

    ``height(x, y)``, if given, sets each footstep's z (known terrain); otherwise z = 0.
    ``foothold(x, y, yaw)``, if given, says whether a sole may stand there (known terrain: not
    across a step edge); a landing where it may not moves along the walking direction to the
    nearest place where it may, within ``FOOTHOLD_SEARCH`` (nearest first, forward on a tie).
    """
    n = gait.n_steps
    if n < 1:
        raise PlanError("gait.n_steps: at least one step is needed")
    T = gait.step_duration
    t_ds = gait.double_support_ratio * T
    a = gait.double_support_split
    if t_ds >= T:
        raise PlanError("gait.double_support_ratio: double support must be shorter than a step")
    fwd = np.array([math.cos(gait.direction), math.sin(gait.direction)])
    lat = np.array([-fwd[1], fwd[0]])
    start = np.asarray(start, dtype=float)
    hw = 0.5 * gait.step_width
    z = (lambda x, y: 0.0) if height is None else height

    def pos(x_fwd: float, sign: float) -> np.ndarray:
        xy = start + x_fwd * fwd + sign * hw * lat
        return np.array([xy[0], xy[1], float(z(xy[0], xy[1]))])

    def landing(x_fwd: float, sign: float) -> np.ndarray:
        if foothold is not None:
            for d in FOOTHOLD_SHIFTS:
                xy = start + (x_fwd + d) * fwd + sign * hw * lat
                if foothold(xy[0], xy[1], gait.direction):
                    return pos(x_fwd + d, sign)
        return pos(x_fwd, sign)

    sign = {"left": 1.0, "right": -1.0}
    other = {"left": "right", "right": "left"}
    t_bound = t_start + gait.initial_double_support + T * np.arange(n + 1)  # b_0 .. b_n
    lift = t_bound[:-1] + (1 - a) * t_ds
    land = t_bound[1:] - a * t_ds

    # footsteps: 0 = left, 1 = right initial; then one per landing
    contacts: list[dict] = [
        dict(side="left", position=pos(0.0, 1.0), yaw=gait.direction, t_start=t_start, t_end=math.inf),
        dict(side="right", position=pos(0.0, -1.0), yaw=gait.direction, t_start=t_start, t_end=math.inf),
    ]
    current = {"left": 0, "right": 1}
    swings: list[Swing] = []
    stance_cops = []
    side = gait.first_swing
    for k in range(1, n + 1):
        stance = current[other[side]]
        stance_cops.append(stance_cop(contacts[stance]["position"], gait.direction, other[side], gait.cop_inset))
        x_land = k * gait.step_length if k < n else (n - 1) * gait.step_length
        src = current[side]
        contacts[src]["t_end"] = float(lift[k - 1])
        contacts.append(
            dict(side=side, position=landing(x_land, sign[side]), yaw=gait.direction, t_start=float(land[k - 1]), t_end=math.inf)
        )
        dst = len(contacts) - 1
        swings.append(Swing(k, side, src, dst, stance, float(lift[k - 1]), float(land[k - 1])))
        current[side] = dst
        side = other[side]
    footsteps = [Footstep(**c) for c in contacts]
    first = 0.5 * (footsteps[0].position[:2] + footsteps[1].position[:2])
    last = 0.5 * (footsteps[current["left"]].position[:2] + footsteps[current["right"]].position[:2])
    cops = np.vstack([first, np.array(stance_cops), last])
    step_t0 = np.concatenate([[t_start], t_bound])
    step_t1 = np.concatenate([t_bound, [math.inf]])
    return GaitPlan(footsteps, swings, cops, step_t0, step_t1, t_ds, a, tuple(sole_size))
