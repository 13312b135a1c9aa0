"""Gait state: the footsteps, their contact times, the swings and the step boundaries as they adapt.

:mod:`wbc_dcm.footsteps` plans a walk once (a :class:`~wbc_dcm.footsteps.GaitPlan`); while walking
the controller changes it: step adaptation moves a footstep and retimes the swing, a touchdown
fixes where a foot really landed, a late landing on rough ground extends the single support.
:class:`GaitState` holds that mutable state and the operations that change it, so every change of
the gait happens in one place and bumps :attr:`GaitState.version` (caches of derived things, such
as the contact schedule of :mod:`wbc_dcm.contacts`, compare it).

Indexing (shared with :mod:`wbc_dcm.footsteps` and :mod:`wbc_dcm.dcm_planner`): footsteps
``0`` (left) and ``1`` (right) are the initial stance, one more per swing; swing ``k`` (0-based
here) is step ``k + 1`` of the DCM plan; ``bounds[i]`` is the end of step ``i`` in the
instant-transfer model (``M - 1`` of them). Frames: world, z up; a footstep's position is its sole
centre (m), its ``yaw`` its heading (rad), its ``tilt`` the rotation taking world z to the ground
normal under it (identity on flat ground). Times in seconds from the start of the scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from .footsteps import GaitPlan, foothold_grade, sole_foothold, stance_cop


class Side(str, Enum):
    """A foot. Its value is the name the scenario files and logs use (``"left"``, ``"right"``)."""

    LEFT = "left"
    RIGHT = "right"

    @property
    def other(self) -> "Side":
        return Side.RIGHT if self is Side.LEFT else Side.LEFT

    @property
    def frame(self) -> str:
        """The sole frame of this foot in the robot model (``left_foot`` / ``right_foot``)."""
        return f"{self.value}_foot"

    @property
    def sign(self) -> float:
        """+1 for the left foot, -1 for the right: the side of the body along the lateral axis."""
        return 1.0 if self is Side.LEFT else -1.0

    @property
    def index(self) -> int:
        """0 for the left foot, 1 for the right: the column of per-foot log arrays."""
        return 0 if self is Side.LEFT else 1


class HeightMap(Protocol):
    """What the controller may read of the ground in known-terrain mode (world frame, m)."""

    def height_at(self, x, y): ...

    def plane_under(self, x: float, y: float, yaw: float, length: float, width: float) -> tuple[float, np.ndarray]:
        """Height at the sole centre and the unit normal of the plane under a sole rectangle."""

    def edge_under(self, x: float, y: float, yaw: float, length: float, width: float) -> bool:
        """Whether a step edge (a riser) lies under a sole rectangle."""


@dataclass
class Swing:
    """The ``side`` foot moves from footstep ``src`` to footstep ``dst`` while it stands on ``stance``,
    from ``t_lift`` to ``t_land`` (both shift when the gait is retimed)."""

    side: Side
    src: int
    dst: int
    stance: int
    t_lift: float
    t_land: float


# Blind on uneven ground, the footstep after a landing is expected on the plane the landed sole came
# to rest on (GaitState.place). Over the nominal footsteps of the random +-5 cm ground (seeds 1-20,
# the true planes under the soles) that plane predicts the next footstep's tilt within 2.7 degrees
# and its height within 3.2 mm on average, against 4.8 degrees and 8.6 mm for level ground at the
# last landing's height; its slope shrunk to 0.85 of itself does best (2.6 degrees, 3.1 mm).
GROUND_SLOPE_SHARE = 0.85
# rad (14 degrees): the steepest ground expected (a sole tipping over reads far steeper); blind seeds
# 1-20 walked as many with 0.10 or 0.15 rad (12 of 20 each, 12 at 0.25 before the one-sole-length reach)
GROUND_TILT_MAX = 0.25


def tilt_rotation(normal: np.ndarray) -> np.ndarray:
    """Smallest rotation taking world z to the unit ``normal`` (a sole lying on a slope)."""
    import pinocchio as pin

    z = np.array([0.0, 0.0, 1.0])
    return pin.Quaternion.FromTwoVectors(z, np.asarray(normal, dtype=float)).matrix()


def rotation_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) by ``yaw`` (rad) about world z."""
    import pinocchio as pin

    return pin.rpy.rpyToMatrix(0.0, 0.0, yaw)


def pose(position: np.ndarray, yaw: float, tilt: np.ndarray | None = None) -> np.ndarray:
    """4x4 world pose of a sole at ``position`` with heading ``yaw``, on ground tilted by ``tilt``."""
    import pinocchio as pin

    T = np.eye(4)
    T[:3, :3] = rotation_z(yaw)
    if tilt is not None:
        T[:3, :3] = tilt @ T[:3, :3]
    T[:3, 3] = position
    return T


class GaitState:
    """Footsteps, contact intervals, swings and step boundaries of a walk, and their operations.

    Arrays (F footsteps): ``positions`` (F, 3), ``yaws`` (F,), ``tilts`` (F, 3, 3), ``sides``
    (list of :class:`Side`), contact interval ``t_start``/``t_end`` (F,) (``inf`` while a foot
    stays); ``swings`` (list of :class:`Swing`); ``bounds`` (M - 1,) step boundaries. ``current``
    maps each side to the footstep it stands on (or left from); ``k`` is the current or next swing.
    ``touchdowns`` lists ``(t, side, landed position (3,), aimed position (3,))`` as the
    controller measured them.
    """

    def __init__(self, plan: GaitPlan, sole_size: tuple[float, float], height_map: HeightMap | None = None,
                 cop_inset: float = 0.0, measured_ground: bool = False):
        self.nominal = plan
        self.measured_ground = measured_ground  # blind on uneven ground: heights and tilts from the landings
        self.cop_inset = cop_inset  # see footsteps.stance_cop
        self.sole_size = (float(sole_size[0]), float(sole_size[1]))
        self.height_map = height_map
        self._free = None if height_map is None else sole_foothold(height_map, self.sole_size)  # see move_footsteps
        fs = plan.footsteps
        self.positions = np.array([f.position for f in fs], dtype=float)
        self.yaws = np.array([f.yaw for f in fs], dtype=float)
        self.tilts = np.tile(np.eye(3), (len(fs), 1, 1))
        self.sides = [Side(f.side) for f in fs]
        self.t_start = np.array([f.t_start for f in fs], dtype=float)
        self.t_end = np.array([f.t_end for f in fs], dtype=float)
        self.swings = [Swing(Side(w.side), w.src, w.dst, w.stance, w.t_lift, w.t_land) for w in plan.swings]
        self.bounds = plan.step_t1[:-1].astype(float).copy()
        self.t_ds, self.split = plan.t_ds, plan.ds_split
        self.current = {Side.LEFT: 0, Side.RIGHT: 1}
        self.k = 0
        self.touchdowns: list[tuple[float, Side, np.ndarray]] = []
        self.adaptations: list[tuple[float, int, float, float, float]] = []  # see adaptation_table
        self.version = 0  # bumped by every change
        self.timing_version = 0  # bumped by every change of contact times
        self._poses: dict[int, np.ndarray] = {}  # footstep -> pose, for this version (read 4-5 times a tick)
        self._poses_version = -1
        self.fit_ground(2)

    # -- reading ---------------------------------------------------------------------------
    @property
    def swing(self) -> Swing | None:
        """The swing under way or next (None once the walk has ended)."""
        return self.swings[self.k] if self.k < len(self.swings) else None

    def foot_pose(self, i: int) -> np.ndarray:
        """World pose (4x4, read-only: copy it to change it) of footstep ``i`` as the controller
        believes it; built once per :attr:`version`."""
        if self._poses_version != self.version:
            self._poses, self._poses_version = {}, self.version
        T = self._poses.get(i)
        if T is None:
            T = self._poses[i] = pose(self.positions[i], float(self.yaws[i]), self.tilts[i])
            T.flags.writeable = False
        return T

    def stance_pose(self, side: Side) -> np.ndarray:
        """World pose of the footstep the ``side`` foot stands on."""
        return self.foot_pose(self.current[side])

    def step_cops(self) -> np.ndarray:
        """CoP reference ``r_i`` of every step (M, 2): the initial stance between both feet, each
        swing's stance sole centre (moved ``cop_inset`` inward: :func:`~wbc_dcm.footsteps.stance_cop`),
        the final stance between both feet (see :mod:`footsteps`)."""
        last = {side: i for i, side in enumerate(self.sides)}
        first = 0.5 * (self.positions[0, :2] + self.positions[1, :2])
        end = 0.5 * (self.positions[last[Side.LEFT], :2] + self.positions[last[Side.RIGHT], :2])
        stance = [stance_cop(self.positions[w.stance], float(self.yaws[w.stance]), w.side.other.value, self.cop_inset)
                  for w in self.swings]
        return np.vstack([first, *stance, end])

    def steps_from(self, i: int, count: int) -> tuple[np.ndarray, np.ndarray, float]:
        """CoP references, durations (the last made infinite: the plan ends standing) and start time
        of ``count`` steps from step ``i``, for a replan of the DCM reference. In the final stance
        (``i`` the last step) they start from the step before: a plan needs a start and a final
        CoP, and the last transfer ends on the final one (a landing's long settle window,
        ``swing.settle_time``, can end there)."""
        cops = self.step_cops()
        i = min(i, len(cops) - 2)
        t0 = np.concatenate([[self.nominal.step_t0[0]], self.bounds])
        t1 = np.concatenate([self.bounds, [math.inf]])
        sel = slice(i, min(i + count, len(cops)))
        durations = (t1 - t0)[sel]
        durations[-1] = math.inf
        return cops[sel], durations, float(t0[i])

    def step_index(self, t: float) -> int:
        """The step under way at ``t`` for replanning: the instant-transfer step, or the previous
        one while ``t`` lies in the DSP window straddling the start of a step."""
        j = int(np.searchsorted(self.bounds, t, side="right"))
        if j > 0 and t < self.bounds[j - 1] + (1 - self.split) * self.t_ds:
            j -= 1
        return j

    def table(self) -> np.ndarray:
        """(F, 7) footsteps: side (0 left, 1 right), x, y, z, yaw, t_start, t_end."""
        side = np.array([s.index for s in self.sides], dtype=float)
        return np.column_stack([side, self.positions, self.yaws, self.t_start, self.t_end])

    def adaptation_table(self) -> np.ndarray:
        """(n, 5) step adaptations: time, swing index (0-based), new touchdown time, new x, y."""
        return np.array(self.adaptations, dtype=float).reshape(-1, 5)

    def touchdown_table(self) -> np.ndarray:
        """(n, 8) touchdowns: side (0 left, 1 right), time, where the foot was measured to land
        (x, y, z) and where the controller aimed it (x, y, z: the footstep as it stood then)."""
        rows = [[s.index, t, *p, *aimed] for t, s, p, aimed in self.touchdowns]
        return np.array(rows, dtype=float).reshape(-1, 8)

    # -- changing --------------------------------------------------------------------------
    def _changed(self, timing: bool) -> None:
        self.version += 1
        if timing:
            self.timing_version += 1

    def fit_ground(self, first: int) -> None:
        """Known terrain: height and sole tilt of footsteps ``first ..`` from the height map (the
        initial stance stays as it stands). Flat ground without a map: nothing to do."""
        if self.height_map is None:
            return
        L, W = self.sole_size
        for i in range(max(first, 2), len(self.positions)):
            z, n = self.height_map.plane_under(self.positions[i, 0], self.positions[i, 1], self.yaws[i], L, W)
            self.positions[i, 2] = z
            self.tilts[i] = tilt_rotation(n)

    def move_footsteps(self, first: int, delta_xy: np.ndarray) -> None:
        """Shift footstep ``first`` and every later one by ``delta_xy`` (m) on the ground, heights
        and tilts from the map (a landing's kinematic height drifts by millimetres a step and would
        tilt the whole plan). On a map with step edges a later footstep stays where the plan put it
        if the shift would stand it nearer an edge (:func:`~wbc_dcm.footsteps.foothold_grade`): its place was chosen
        on the map. (Steps seed 24: the first two landings, each a few mm short, and their settling
        carried the footstep after them 3.2 cm back, onto the first riser.)"""
        delta_xy = np.asarray(delta_xy, dtype=float)
        later = self.positions[first + 1:, :2]
        keep = np.zeros(len(later), bool)
        if self.height_map is not None and np.any(delta_xy):
            for j, p in enumerate(later):
                yaw = float(self.yaws[first + 1 + j])
                keep[j] = foothold_grade(self._free, *(p + delta_xy), yaw) < foothold_grade(self._free, *p, yaw)
        self.positions[first, :2] += delta_xy
        later[~keep] += delta_xy
        self.fit_ground(first)
        self._changed(timing=False)

    def shift_events(self, t_from: float, delta: float) -> None:
        """Move every gait event at or after ``t_from`` (lift-offs, touchdowns, step boundaries,
        contact intervals) by ``delta`` seconds."""
        if delta == 0.0:
            return
        eps = 1e-9
        for w in self.swings[self.k:]:
            if w.t_lift >= t_from - eps:
                w.t_lift += delta
            if w.t_land >= t_from - eps:
                w.t_land += delta
        self.bounds[self.bounds >= t_from - eps] += delta
        self.t_start[self.t_start >= t_from - eps] += delta
        later = np.isfinite(self.t_end) & (self.t_end >= t_from - eps)
        self.t_end[later] += delta
        self._changed(timing=True)

    def adapt(self, t: float, target_xy: np.ndarray, step_end: float) -> None:
        """Step adaptation at ``t`` of the current swing: its step now ends at ``step_end`` (s, the
        instant-transfer boundary; its touchdown and every later event move with it) and it lands
        on ``target_xy`` (every later footstep moves with it)."""
        swing = self.swing
        self.shift_events(swing.t_land, step_end - float(self.bounds[self.k + 1]))
        self.move_footsteps(swing.dst, np.asarray(target_xy, dtype=float) - self.positions[swing.dst, :2])
        if self.measured_ground:  # the landing moved on the ground the stance sole expects
            self.extend_ground(swing.stance, swing.dst)
        self.adaptations.append((t, self.k, swing.t_land, *self.positions[swing.dst, :2]))

    def place(self, i: int, pose: np.ndarray) -> None:
        """Footstep ``i`` stands where its sole was measured (``pose``, 4x4 world): its x, y (every
        later footstep moves with it) and heading (the later ones keep theirs: the walk turns back);
        on ground the controller does not know (``measured_ground``) also its height and tilt, and
        the plan continues on that ground (:meth:`extend_ground`)."""
        pose = np.asarray(pose, dtype=float)
        self.yaws[i] = float(np.arctan2(pose[1, 0], pose[0, 0]))
        self.move_footsteps(i, pose[:2, 3] - self.positions[i, :2])
        if self.measured_ground:
            self.positions[i, 2] = pose[2, 3]
            self.tilts[i] = pose[:3, :3] @ rotation_z(self.yaws[i]).T
            self.extend_ground(i)

    def extend_ground(self, i: int, nxt: int | None = None) -> None:
        """Ground the controller does not know: the footsteps from ``nxt`` (default ``i + 1``) on are
        expected on the plane footstep ``i`` stands on (its height and tilt), that plane's slope
        shrunk by ``GROUND_SLOPE_SHARE`` and bounded at ``GROUND_TILT_MAX`` (see there), and
        followed one sole length at most (a sole's plane says nothing of the ground farther off):
        footstep ``nxt`` lies on it, tilted as it, and the later ones at its height until their turn
        comes."""
        nxt = i + 1 if nxt is None else nxt
        self._changed(timing=False)
        if nxt >= len(self.positions):
            return
        n = self.tilts[i][:, 2]  # the plane's normal (world)
        slope = GROUND_SLOPE_SHARE * n[:2] / n[2]  # the ground rises by -slope . d over a horizontal d
        steepest = np.tan(GROUND_TILT_MAX)
        if np.hypot(*slope) > steepest:
            slope *= steepest / np.hypot(*slope)
        d = self.positions[nxt, :2] - self.positions[i, :2]
        reach = self.sole_size[0]
        if np.hypot(*d) > reach:
            d *= reach / np.hypot(*d)
        self.positions[nxt:, 2] = self.positions[i, 2] - slope @ d
        self.tilts[nxt] = tilt_rotation(np.array([slope[0], slope[1], 1.0]) / np.sqrt(1.0 + slope @ slope))

    def lower(self, i: int, dz: float) -> None:
        """Footstep ``i`` ``dz`` m lower: its landed sole has not found the ground yet. On ground the
        controller does not know (``measured_ground``) the later footsteps, expected on that
        ground, follow."""
        if self.measured_ground:
            self.positions[i:, 2] -= dz
        else:
            self.positions[i, 2] -= dz
        self._changed(timing=False)

    def touchdown(self, t: float, swing: Swing, landed: np.ndarray) -> None:
        """``swing`` has ended at ``t``: its foot stands on footstep ``swing.dst`` where it was
        measured (``landed``, the sole's pose 4x4: :meth:`place`), and the rest of the plan continues
        from there (the error is not accumulated)."""
        aimed = self.positions[swing.dst].copy()
        self.place(swing.dst, landed)
        self.current[swing.side] = swing.dst
        self.t_start[swing.dst] = min(self.t_start[swing.dst], t)
        self.touchdowns.append((t, swing.side, self.positions[swing.dst].copy(), aimed))
        self.k += 1
        self._changed(timing=True)
