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
# the shifts tried (0.01 m apart)
FOOTHOLD_SHIFTS = tuple(0.01 * i for i in range(-12, 13))
# m: the clearance a landing should keep between its sole and a step edge, fore and aft. Landings
# miss their aim by 8 mm rms along the walk (101 landings of 7 steps and terrain runs, mean
# -0.6 mm), up to 2-3.5 cm on long steps, and a sole that comes down with its toe or heel on a rim
# tips over it (steps seeds 1, 7 and 21 fell after such landings).
FOOTHOLD_CLEARANCE = 0.03
# The footholds are chosen together (see choose_footholds): each cost is in m^2, a squared
# deviation of a step's length from its nominal one. A sole across an edge costs as much as a step
# 1 m off; a sole nearer an edge than FOOTHOLD_CLEARANCE as one 0.2 m off, so the plan keeps the
# clearance unless that needs a step 0.2 m longer (measured, steps seeds 1-20: 6 of 20 walked at
# 0.07 m, 10 at 0.14, 11 at 0.2 and beyond, where no plan changes any more; 3 on the former
# build); each metre a landing moves off its nominal place costs a tenth of one of step.
FOOTHOLD_COST_EDGE = 1.0
FOOTHOLD_COST_NEAR = 0.2 ** 2
FOOTHOLD_COST_SHIFT = 0.1


def sole_foothold(height_map, sole_size: tuple[float, float]) -> Callable[[float, float, float, float], bool]:
    """The ``foothold(x, y, yaw, clearance)`` of :func:`plan_footsteps` on a known height map (the
    controller's ``HeightMap``): whether a sole centred at ``x, y``, turned by ``yaw`` and grown by
    ``clearance`` (m) fore and aft, has no step edge under it. Edges that drop away count as much as
    rising ones: a sole whose toe landed at a drop's rim tipped over it (steps seed 1: the true CoP
    stuck at the rim, the robot fell back; seeds 1-20 walked 10 with both kinds kept at a
    distance, 8 with rising rims only)."""
    length, width = sole_size

    def foothold(x: float, y: float, yaw: float, clearance: float) -> bool:
        return not height_map.edge_under(x, y, yaw, length + 2.0 * clearance, width)

    return foothold


def foothold_grade(foothold: Callable[[float, float, float, float], bool], x: float, y: float, yaw: float) -> int:
    """How well a sole may stand at ``x, y`` turned by ``yaw`` (``foothold``: see :func:`sole_foothold`):
    2 with ``FOOTHOLD_CLEARANCE`` from every step edge, 1 across none but nearer one, 0 across one."""
    if foothold(x, y, yaw, FOOTHOLD_CLEARANCE):
        return 2
    return 1 if foothold(x, y, yaw, 0.0) else 0


def choose_footholds(nominal: np.ndarray, cost: Callable[[int, float], float]) -> np.ndarray:
    """Shifts ``d_k`` (m, along the walk) of the landings ``k = 1 .. n`` at ``nominal[k]`` (m along
    the walk, ``nominal[0]`` the start stance, which does not move), chosen together by dynamic
    programming over ``FOOTHOLD_SHIFTS``. They minimise

        sum_k (x_k - x_{k-1} - (nominal_k - nominal_{k-1}))^2 + FOOTHOLD_COST_SHIFT d_k^2 + cost(k, d_k)

    with ``x_k = nominal_k + d_k``: the landings alternate feet, so ``x_k - x_{k-1}`` is step ``k``'s
    length, and a tread too short for one nominal step spreads its shift over the steps around it
    instead of making one step 0.2 m long. ``cost(k, d)`` is the foothold's own cost (m^2)."""
    d = np.asarray(FOOTHOLD_SHIFTS)
    n = len(nominal) - 1
    total = np.zeros(1)  # best cost of landings 1 .. k ending at each shift of landing k
    prev_d = np.zeros(1)  # the start stance does not move
    back = []
    for k in range(1, n + 1):
        own = np.array([cost(k, dk) for dk in d]) + FOOTHOLD_COST_SHIFT * d ** 2
        step = (d[:, None] - prev_d[None, :]) ** 2  # (this shift, previous shift): the step's change
        options = total[None, :] + step
        best = np.argmin(options, axis=1)
        back.append(best)
        total = options[np.arange(len(d)), best] + own
        prev_d = d
    shifts = np.zeros(n)
    j = int(np.argmin(total))
    for k in range(n, 0, -1):
        shifts[k - 1] = d[j]
        j = int(back[k - 1][j])
    return shifts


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
    ``foothold(x, y, yaw, clearance)``, if given, says whether a sole grown by ``clearance`` (m) fore
    and aft may stand there (known terrain: not across a step edge); the landings then move along
    the walking direction, by at most ``FOOTHOLD_SEARCH``, to places chosen together
    (:func:`choose_footholds`): off the edges, ``FOOTHOLD_CLEARANCE`` from them where a tread allows,
    with step lengths as even as the treads let them be.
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

    sign = {"left": 1.0, "right": -1.0}
    other = {"left": "right", "right": "left"}
    sides = [gait.first_swing if k % 2 else other[gait.first_swing] for k in range(1, n + 1)]
    nominal = np.array([0.0] + [k * gait.step_length if k < n else (n - 1) * gait.step_length for k in range(1, n + 1)])
    shifts = np.zeros(n)
    if foothold is not None:
        grade_cost = (FOOTHOLD_COST_EDGE, FOOTHOLD_COST_NEAR, 0.0)  # by foothold_grade

        def cost(k: int, d: float) -> float:
            xy = start + (nominal[k] + d) * fwd + sign[sides[k - 1]] * hw * lat
            return grade_cost[foothold_grade(foothold, xy[0], xy[1], gait.direction)]
        shifts = choose_footholds(nominal, cost)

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
        x_land = nominal[k] + shifts[k - 1]
        src = current[side]
        contacts[src]["t_end"] = float(lift[k - 1])
        contacts.append(
            dict(side=side, position=pos(x_land, sign[side]), yaw=gait.direction, t_start=float(land[k - 1]), t_end=math.inf)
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
