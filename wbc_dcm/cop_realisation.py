"""CoP realisation: how the balance part's CoP command becomes targets of a position-controlled robot.

A kinematic task stack on stiff position servos cannot command a CoP directly: the real CoP
follows from where the CoM target sits relative to the body, through the servos' compliance, and
from the torques the ankle servos apply. An implementation of :class:`CopRealisation` turns the CoP
command into the task stack's CoM target and into offsets of the ankle servo targets.

:class:`ComOffset` (``controller.cop_mode = "com_offset"``) keeps the plan's (stable) LIPM CoM
reference ``c_ref`` and commands ``c_cmd = c_ref - (p_cmd - p_ref) / kappa + k_ff (c_ref - p_ref)``:
the first term realises the CoP change the balance part asks for, the second pre-compensates the
sway of the servo compliance. Both gains come from one model, the body as an inverted pendulum of
mass ``m`` at height ``h`` on its ankle servo of stiffness ``kp``: with ``omega^2 = g / h`` and
``omega_s^2 = kp / (m h^2)``, a CoM reference offset ``delta`` pulls the body at ``omega_s`` and
shifts the CoP by ``-(omega_s^2 - omega^2) / omega^2 delta``, so ``kappa = omega_s^2 / omega^2 - 1``
(``controller.cop_gain = "auto"``), and the sway the servo lets through is
``k_ff = omega^2 / (omega_s^2 - omega^2) = 1 / kappa`` (``controller.compliance_ff = "auto"``).
It is open loop: nothing reads the measured CoP.

:class:`CopTracking` (``controller.cop_mode = "tracking"``, the default) adds foot damping control
on the measured CoP (Kajita et al. 2010; Caron et al. 2019, the LIPM stabilizer of mc_rtc): the CoP
command is distributed between the loaded soles (:func:`distribute`), and each loaded sole's ankle
pitch and roll servo targets integrate its CoP error. Loop model: an ankle target offset ``d`` adds
the servo torque ``kp d`` about the joint axis, which the ground balances by moving that sole's CoP
by ``kp J d / f_z`` (``J``: the ankle axes in the sole frame, ``f_z`` the sole's normal load); an
integral law ``d_dot = (omega_c f_z / kp) J^-1 e`` then closes the CoP loop at the bandwidth
``omega_c`` (``controller.cop_loop.bandwidth``). Its authority is bounded
(``controller.cop_loop.limit``): the loop corrects the realisation's errors, and a push is left to
the balance part and to the servos' own response, which an unbounded loop cancels. Blind on uneven
ground the bound is ``controller.cop_loop.blind_limit``, an order of magnitude wider: a footstep's
tilt there is only what its sole came to rest at, and a sole left on its heel or toe edge has to
turn onto the ground under it; once its footstep has taken the tilt it came to rest at, its offsets
are that footstep's (:meth:`CopTracking.absorb`). In double
support the load shares are controlled too (foot force difference control, Kajita et al. 2010):
the soles' height targets move apart by ``dz``, ``dz_dot = omega_c (Delta f_wanted - Delta f) / k``
with ``k`` the legs' vertical stiffness on their servos (:func:`wbc_dcm.robot.leg_stiffness`). An unloaded
(swinging) sole's offsets return to zero with the time constant ``controller.cop_loop.release``
so that it lands flat. The DCM feedback stays in the balance part: this loop only makes the
measured CoP follow its command.

World frame x-y (m) unless said; sole frames x forward, z out of the ground.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .gait import Side
from .lipm import GRAVITY


@dataclass(frozen=True)
class FootState:
    """What the CoP realisation knows of one sole: its world ``pose`` (4x4, from kinematics), its
    normal load ``fz`` (N), the ``cop`` (2,) of its own wrench on its sole plane (nan when
    unloaded), and whether the plan has it in contact (``planned``)."""

    pose: np.ndarray
    fz: float
    cop: np.ndarray
    planned: bool


@dataclass(frozen=True)
class Realised:
    """``com`` (2,): the task stack's horizontal CoM target; ``ankle`` (side -> (pitch, roll) rad):
    offsets added to the ankle servo targets after the task stack; ``lift`` (side -> m): offsets of
    the stance soles' height targets in the task stack (double-support load control);
    ``cop_targets`` (side -> (2,)): the CoP each loaded sole is asked for (empty when open loop)."""

    com: np.ndarray
    ankle: dict
    lift: dict
    cop_targets: dict


class CopRealisation(Protocol):
    """Maps the CoP command to the task stack's CoM target and ankle servo offsets."""

    def realise(self, com_ref: np.ndarray, cop_cmd: np.ndarray, cop_ref: np.ndarray,
                feet: dict[Side, FootState]) -> Realised: ...

    def absorb(self, side: Side) -> None:
        """The ``side`` sole's footstep has taken the tilt that sole came to rest at (blind walking):
        whatever ankle offsets turned it are that footstep's now."""


def pendulum_gains(mass: float, height: float, ankle_kp: float) -> tuple[float, float]:
    """``(kappa, k_ff)`` of the body as an inverted pendulum on its ankle servo (module docstring)."""
    w2, ws2 = GRAVITY / height, ankle_kp / (mass * height**2)
    if ws2 <= w2:
        raise ValueError(f"ankle servo kp {ankle_kp} N m/rad cannot hold {mass:.1f} kg at {height} m "
                         f"(kp / (m h^2) = {ws2:.2f} <= g / h = {w2:.2f})")
    return ws2 / w2 - 1.0, w2 / (ws2 - w2)


def model_gains(cfg, mass: float, height: float, ankle_kp: float, sole_length: float, blind: bool = False) -> dict:
    """The CoP realisation's gains for a robot: ``cop_gain`` (kappa), ``compliance_ff``, the CoP
    loop's ``bandwidth`` (rad/s) and ``limit`` (rad), each the configured number or, for ``"auto"``,
    the formula of the module docstring and of :class:`~wbc_dcm.config.CopLoopConfig`; ``blind``
    (uneven ground without a map): an auto ``limit`` is ``cop_loop.blind_limit``."""
    kappa, k_ff = pendulum_gains(mass, height, ankle_kp)
    omega = float(np.sqrt(GRAVITY / height))

    def pick(value, auto):
        return float(auto) if value == "auto" else float(value)

    return {"cop_gain": pick(cfg.cop_gain, kappa), "compliance_ff": pick(cfg.compliance_ff, k_ff),
            "bandwidth": pick(cfg.cop_loop.bandwidth, BANDWIDTH_PER_OMEGA * omega),
            "limit": pick(cfg.cop_loop.limit, cfg.cop_loop.blind_limit if blind
                          else LIMIT_SHARE * 0.5 * sole_length * mass * GRAVITY / ankle_kp)}


LIFT_LIMIT = 0.01  # m, largest height difference of the soles' targets the load control may ask
LIMIT_SHARE = 0.75  # the CoP loop's auto authority, in half sole lengths of CoP shift
BANDWIDTH_PER_OMEGA = 8.0  # the CoP loop's auto bandwidth in units of the pendulum's omega (measured: 30 rad/s on biped12)


def local_cop(force: np.ndarray, torque: np.ndarray) -> tuple[np.ndarray, float]:
    """CoP (2,) in the sole frame (x, y from the sole centre) and normal load (N) of one sole from
    its force-torque reading (sole frame, about the sole centre; the ground's reaction is minus the
    reading): ``n x tau / f_n`` with ``tau = -torque`` the reaction's moment and ``n = e_z``; the
    CoP is nan and the load 0 when the sole carries no load."""
    fn = -float(force[2])  # the reaction along the sole's normal
    if fn <= 0.0:
        return np.full(2, np.nan), 0.0
    return np.array([torque[1], -torque[0]]) / fn, fn


def world_cop(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """A sole-frame CoP (2,) of :func:`local_cop` carried to world x-y on the sole's plane by the
    sole's pose (4x4); nan stays nan."""
    return pose[:2, 3] + pose[:2, :2] @ local


def distribute(target: np.ndarray, centres: dict) -> tuple[dict, dict]:
    """Split a desired CoP ``target`` (2,) between two loaded soles with centres ``centres`` (side ->
    (2,)): the load share ``alpha`` of the left sole from the target's projection on the segment
    between the centres (clamped to [0, 1]), and each sole's CoP target offset from its centre by
    the residual, so that ``alpha p_L + (1 - alpha) p_R = target``. Returns (shares, CoP targets)."""
    cl, cr = centres[Side.LEFT], centres[Side.RIGHT]
    d = cl - cr
    alpha = min(max(float((target - cr) @ d / (d @ d)), 0.0), 1.0)
    residual = target - (alpha * cl + (1 - alpha) * cr)
    return {Side.LEFT: alpha, Side.RIGHT: 1 - alpha}, {Side.LEFT: cl + residual, Side.RIGHT: cr + residual}


class ComOffset:
    """The open-loop CoM-offset mapping (see the module docstring)."""

    def __init__(self, kappa: float, k_ff: float):
        self.kappa = float(kappa)
        self.k_ff = float(k_ff)

    def com_target(self, com_ref: np.ndarray, cop_cmd: np.ndarray, cop_ref: np.ndarray) -> np.ndarray:
        return com_ref - (cop_cmd - cop_ref) / self.kappa + self.k_ff * (com_ref - cop_ref)

    def realise(self, com_ref, cop_cmd, cop_ref, feet) -> Realised:
        return Realised(self.com_target(com_ref, cop_cmd, cop_ref), {side: np.zeros(2) for side in Side},
                        {side: 0.0 for side in Side}, {})

    def absorb(self, side: Side) -> None:
        """No ankle offsets here: nothing to hand over."""


class CopTracking(ComOffset):
    """Foot damping on the measured CoP on top of the CoM-offset feedforward (module docstring).

    ``axes`` (side -> (2, 2)): ``J``, the CoP shift per unit ankle (pitch, roll) torque over the
    load, in the sole frame; ``ankle_kp`` (N m/rad); ``bandwidth`` (rad/s); ``release`` (s);
    ``limit`` (rad) on each offset; ``sole`` (length, width) and ``margin`` (m): CoP targets stay
    that far inside the sole; ``min_load`` (N): a sole carrying less is not tracked.
    """

    def __init__(self, kappa: float, k_ff: float, axes: dict, ankle_kp: float, leg_stiffness: float, bandwidth: float,
                 release: float, limit: float, sole: tuple[float, float], margin: float, min_load: float, dt: float):
        super().__init__(kappa, k_ff)
        self.leg_stiffness = leg_stiffness
        self.dz = 0.0  # height difference of the soles' targets, left minus right (m)
        self.J_inv = {side: np.linalg.inv(J) for side, J in axes.items()}
        self.ankle_kp, self.bandwidth, self.release, self.limit = ankle_kp, bandwidth, release, limit
        self.half = np.array([0.5 * sole[0] - margin, 0.5 * sole[1] - margin])
        self.min_load, self.dt = min_load, dt
        self.release_decay = float(np.exp(-dt / release))  # one control period of the release's decay
        self.offsets = {side: np.zeros(2) for side in Side}

    def absorb(self, side: Side) -> None:
        """The ``side`` sole's footstep has taken the tilt that sole came to rest at: the task
        stack's target holds its offsets now, which return to zero."""
        self.offsets[side] = np.zeros(2)

    def _inside(self, pose: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``p`` (2,) clamped into the sole rectangle shrunk by the margin."""
        R2, c = pose[:2, :2], pose[:2, 3]
        local = (R2.T @ (p - c)).clip(-self.half, self.half)
        return c + R2 @ local

    def realise(self, com_ref, cop_cmd, cop_ref, feet) -> Realised:
        """Distribute the command between the loaded soles (double support: their load shares
        through the foot force difference control), then one integration step of each loaded sole's
        ankle offsets toward its CoP target; a swinging sole's offsets decay."""
        loaded = [s for s in Side if feet[s].planned and feet[s].fz > self.min_load]
        if len(loaded) == 2:
            shares, targets = distribute(cop_cmd, {s: feet[s].pose[:2, 3] for s in Side})
            # foot force difference control: lower the sole that should carry more (its leg pushes harder)
            total = feet[Side.LEFT].fz + feet[Side.RIGHT].fz
            wanted = (shares[Side.LEFT] - shares[Side.RIGHT]) * total
            measured = feet[Side.LEFT].fz - feet[Side.RIGHT].fz
            self.dz = min(max(self.dz - self.dt * self.bandwidth * (wanted - measured) / self.leg_stiffness,
                              -LIFT_LIMIT), LIFT_LIMIT)
        else:
            targets = {s: cop_cmd for s in loaded}
            self.dz *= self.release_decay
        targets = {s: self._inside(feet[s].pose, p) for s, p in targets.items()}
        for side in Side:
            d = self.offsets[side]
            if side in targets and np.isfinite(feet[side].cop).all():
                foot = feet[side]
                error = foot.pose[:2, :2].T @ (targets[side] - foot.cop)  # sole frame
                gain = self.bandwidth * foot.fz / self.ankle_kp
                d = (d + self.dt * gain * (self.J_inv[side] @ error)).clip(-self.limit, self.limit)
            elif not feet[side].planned:  # swinging: back to zero, to land flat
                d = d * self.release_decay
            self.offsets[side] = d
        lift = {Side.LEFT: 0.5 * self.dz, Side.RIGHT: -0.5 * self.dz}
        return Realised(self.com_target(com_ref, cop_cmd, cop_ref), dict(self.offsets), lift, targets)
