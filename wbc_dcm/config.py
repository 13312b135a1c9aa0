"""Scenario configuration: TOML files, ``--set`` overrides and validation, done once.

A scenario (``scenarios/<name>.toml``) names its robot, its gait, its controller settings, its
sensor noise, an optional push and terrain, and the seed of every random draw. Loading goes::

    raw TOML dict  --(--set a.b=value, TOML-parsed)-->  merged dict
        --(the robot's robot.toml [controller] table underneath)-->  --(validate)-->  Scenario

so a controller setting comes from, lowest first: the ``ControllerConfig`` defaults, the robot's
``[controller]`` table (settings that depend on its servos and feet), the scenario file, ``--set``.

Validation is strict: an unknown key (the valid ones are listed), a wrong type, a non-finite or an
out-of-range value raises :class:`~wbc_dcm.errors.ConfigError` with one line naming the dotted key,
so the CLI can exit 2 without a traceback.

All quantities SI (m, s, N, rad). Each dataclass field documents its unit and range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .resources import data_dir, find_robot_toml


# ---- limits that keep every run's memory and time bounded (checked before any work) ----------
# Simulated seconds of one run: the log grows by ~0.3 MB a simulated second (measured: peak RSS 185
# MB at 2 s, 188 MB at 12 s), so 600 s stays well under 1 GB; 30x the shipped 20 s scenarios.
MAX_RUN_DURATION = 600.0
MAX_TERRAIN_SPAN = 100.0  # m, size and origin of a terrain: far beyond any walk of MAX_RUN_DURATION
MAX_BODY_REACH = 2.0  # m, a push point in its body's frame: beyond any humanoid's link
MAX_PUSH_FORCE = 1e6  # N a component: 10 kN s in 10 ms, 100x more than any push is recovered from


def _f(default, lo=None, hi=None, *, lo_open=False, doc=""):
    """Field with a numeric range checked at load time."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc})


def _auto(default, lo=None, hi=None, *, lo_open=False, doc=""):
    """Numeric field that may also be ``"auto"``: derived from the robot model (its doc says how)."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc, "auto": True})


def _choice(default, choices, doc=""):
    return field(default=default, metadata={"choices": tuple(choices), "doc": doc})


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict:
    return typing.get_type_hints(cls)


class _Checked:
    """Every scenario dataclass checks its own fields when it is made (by :func:`build` or by
    ``dataclasses.replace``): a value out of its range raises ConfigError naming ``SECTION + name``."""

    SECTION: typing.ClassVar[str] = ""

    def __post_init__(self):
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            if f.metadata.get("internal") or dataclasses.is_dataclass(hints[f.name]):
                continue
            default = f.default if f.default is not dataclasses.MISSING else None
            _check_value(self.SECTION + f.name, getattr(self, f.name), hints[f.name], dict(f.metadata), default)


@dataclass(frozen=True)
class GaitConfig(_Checked):
    """Gait parameters (paper section 5 defaults: 0.8 s steps, 0.1 m long, 0.14 m wide, 0.025 m swing).

    Timing model (eqs. 8-14): step ``i`` lasts ``step_duration`` in the instant-transfer model of
    eqs. 8-10; the double support (DSP) of duration ``double_support_ratio * step_duration`` straddles
    each step boundary, ``double_support_split`` of it before the boundary. The default ratio 0.25
    (0.2 s of 0.8 s) is the human share (about 20 % of a step, 10 % of a gait cycle per transfer),
    long enough for the Hermite blend of eqs. 12-14 to move the CoP between the feet smoothly and for
    a touchdown to settle, short enough to leave 0.6 s of swing for the 0.1 m steps.
    """

    SECTION = 'gait.'

    step_duration: float = _f(0.8, 0.2, 5.0, doc="s, t_step of one step (SSP + DSP)")
    double_support_ratio: float = _f(0.25, 0.05, 0.9, doc="share of a step spent in double support")
    double_support_split: float = _f(0.5, 0.0, 1.0, doc="share of the DSP before the step boundary")
    step_length: float = _f(0.10, -0.5, 0.5, doc="m, forward advance of each footstep")
    step_width: float = _f(0.14, 0.0, 0.6, lo_open=True, doc="m, lateral distance between the feet")
    swing_height: float = _f(0.025, 0.0, 0.3, doc="m, apex of the swing foot above its path")
    cop_inset: float = _f(0.0, 0.0, 0.1, doc=(
        "m, each single support's CoP reference lies this far inside the stance sole's centre, toward the "
        "body's centre line: a narrower DCM sway leaves room on the sole's outer side for a push toward it "
        "(measured with the CoP tracking loop: 0.02 m recovered -25 N s mid right support on seeds 0-3, 0 m "
        "not, but the lateral CoP tracking doubled to 15 mm rms; 0 is the paper's plan)"))
    n_steps: int = _f(22, 1, 1000, doc="number of steps (swings); the last one closes the feet")
    first_swing: str = _choice("right", ("left", "right"), doc="foot that swings first")
    initial_double_support: float = _f(1.4, 0.2, 30.0, doc="s, standing double support before the first step")
    final_settle: float = _f(1.5, 0.0, 30.0, doc="s, standing still after the last step")
    direction: float = _f(0.0, -math.pi, math.pi, doc="rad, walking direction (yaw) in the world")
    com_height: float = _f(0.0, 0.0, 3.0, doc="m, LIPM height z_c; 0 takes the robot's nominal")


@dataclass(frozen=True)
class MpcConfig(_Checked):
    """DCM-MPC (eqs. 15-25): horizon, sampling period and the weights q (DCM) and s (CoP)."""

    SECTION = 'controller.mpc.'

    horizon: int = _f(30, 2, 400, doc="number of stages")
    margin: float = _f(0.0075, 0.0, 0.2, doc=(
        "m: the stage polygons are the soles' hull shrunk by this much, so a CoP on an edge is still inside the "
        "real sole by the CoP loop's tracking error. 0.015 before: on biped12 (sole 0.22 x 0.12 m) push-map "
        "cells meeting issue 14's minimum, seed 0, 8 -> 10 of 12 (-x at 25 % 30 -> 50 N s, +y at 25 % 25 -> 35), "
        "seed 1 10 -> 10; cells at 45 N s forward and backward on both seeds 3 -> 4 of 6. 0.005 gave the same "
        "minimum but lost the short +40 N s forward push on seed 0 (tests/test_robust.py), 0.0075 keeps it"))
    dt: float = _f(0.02, 0.001, 0.5, lo_open=True, doc="s, stage period T of eq. 17")
    q: float = _f(1.0, 0.0, 1e9, lo_open=True, doc="DCM tracking weight (eq. 31)")
    s: float = _f(2.0, 0.0, 1e9, lo_open=True, doc="CoP deviation weight (eq. 31)")
    kind: str = _choice("dcm", ("dcm", "zmp", "zmp_fixed"), doc=(
        "dcm: the paper's DCM-MPC; zmp: the cart-table ZMP preview MPC in its place, sharing the DCM loop's step "
        "adaptation and CoP realisation; zmp_fixed: the baseline as the paper ran it (Fig. 10), the ZMP MPC on "
        "fixed footsteps and timing (no step adaptation, no early lift-off)"))
    zmp_horizon: int = _f(75, 2, 400, doc="stages of the ZMP MPC's preview (kind = zmp, zmp_fixed; 1.5 s at 0.02 s)")


@dataclass(frozen=True)
class StepConfig(_Checked):
    """Step-duration and step-location adaptation limits."""

    SECTION = 'controller.step.'

    min_duration: float = _f(0.3, 0.05, 5.0, doc="s, shortest single support after adaptation")
    max_duration: float = _f(1.2, 0.1, 10.0, doc="s, longest single support after adaptation")
    max_length: float = _f(0.35, 0.0, 1.0, lo_open=True, doc="m, largest forward/backward step")
    min_width: float = _f(0.13, 0.0, 1.0, doc="m, narrowest lateral foot distance (no crossing; > the sole width)")
    max_width: float = _f(0.40, 0.0, 1.5, lo_open=True, doc="m, widest lateral foot distance")
    dead_band: tuple = _f((0.05, 0.04), 0.0, 1.0, doc=(
        "m (forward, lateral) DCM error ignored by adaptation. Forward 0.05, not the sole's 0.08 CoP slack: "
        "after a sagittal push the estimated DCM error is about half the true one for 0.2 s (a 30 N s push: "
        "47-77 mm estimated, 121 mm true), so at 0.08 the swing in flight was never retargeted (biped12 push "
        "map seed 0, +x 25/25/30 -> 30/35/35 N s, -x 25/25/25 -> 35/35/25); flat walking never reaches 0.035"))
    until_phase: float = _f(0.8, 0.0, 1.0, doc="share of a swing after which it is no longer adapted")
    min_swing_left: float = _f(0.15, 0.0, 1.0, doc="s of swing kept after an adaptation (the foot must get there)")
    swing_speed: float = _f(1.5, 0.0, 100.0, doc=(
        "m/s, fastest mean speed over the ground an adapted swing may ask of the sole: a landing farther from the "
        "sole than this times the swing left gets the time to get there (0: no limit). Measured (biped12, push "
        "map seeds 0-1, the plant's true CoM fed to the controller): without it a +30 N s push at mid support was "
        "answered by a 0.35 m step due 0.165 s later; the sole landed 0.155 s late, the stance sole rolled over its "
        "toe first, and the robot fell (+x 50 %: 20 N s recovered, 40 with 1.0-1.5 m/s)"))
    inward_late_phase: float = _f(0.3, 0.0, 1.0, doc=(
        "a disturbance toward the stance side starting past this share of a swing leaves it unadapted "
        "(the next swing adapts; measured: -15 N s recovered 1/3 -> 3/3 seeds)"))
    early_liftoff: bool = field(default=True, metadata={"doc": (
        "in double support, lift the next swing foot at once when the estimated DCM leaves the support "
        "polygon forward or backward by more than half the forward dead band")})


@dataclass(frozen=True)
class SwingConfig(_Checked):
    """The swing foot in flight and its touchdown."""

    SECTION = 'controller.swing.'

    retarget_speed: float = _f(3.0, 0.0, 100.0, lo_open=True, doc="m/s, fastest motion of the landing target when adaptation moves it")
    contact_load: float = _f(0.25, 0.01, 1.0, doc="share of m g on the swing sole that is a contact")
    early_contact_phase: float = _f(0.6, 0.0, 1.0, doc=(
        "share of a swing after which a contact ends it early, once its landing target has reached the footstep"))
    settle_time: float = _f(0.15, 0.0, 2.0, doc=(
        "s after a touchdown during which the landed sole's position is re-measured "
        "(a retargeted swing landed ~5 cm before where it came to rest)"))
    late_descent: float = _f(0.15, 0.0, 2.0, doc=(
        "m/s: uneven ground, or a swing sole lagging its target (``lag_tolerance``): a swing that found no ground "
        "on time keeps descending ..."))
    late_max: float = _f(0.06, 0.0, 0.5, doc="m ... at most this far below its target")
    lag_tolerance: float = _f(0.03, 0.0, 1.0, lo_open=True, doc=(
        "m, horizontal distance of the measured swing sole behind its target beyond which the foot is held up "
        "(``lag_lift``) and a swing at its planned end keeps going instead of landing in the air (a retargeted "
        "swing lagged its target by 15-20 cm and touched down 18 cm short under a +40 N s push)"))
    lag_lift: float = _f(0.4, 0.0, 10.0, doc=(
        "m of extra sole height per m of lag beyond ``lag_tolerance`` in the second half of a swing; 0 holds "
        "the apex height instead"))
    lag_lift_max: float = _f(0.06, 0.0, 0.5, doc="m, the most ``lag_lift`` raises the swing sole")


@dataclass(frozen=True)
class CopLoopConfig(_Checked):
    """The CoP tracking loop (``cop_mode = "tracking"``, :class:`wbc_dcm.cop_realisation.CopTracking`)."""

    SECTION = 'controller.cop_loop.'

    bandwidth: float | str = _auto("auto", 0.0, 200.0, lo_open=True, doc=(
        "rad/s, closed-loop bandwidth of each sole's CoP; auto: 8 omega (omega^2 = g / h; 28 rad/s on biped12: "
        "measured on flat seeds, 20-40 rad/s gave the lowest single-support error, 50 oscillated)"))
    release: float = _f(0.05, 0.001, 5.0, doc="s, time constant of a lifted sole's ankle offsets returning to zero")
    limit: float | str = _auto("auto", 0.0, 1.0, lo_open=True, doc=(
        "rad, largest ankle offset of the loop per axis; auto: the offset whose torque moves the CoP by three "
        "quarters of the half sole length, 0.75 (L / 2) m g / kp_ankle (0.020 rad on biped12). The loop corrects "
        "the realisation's errors; a push is the balance part's and the servos' to answer (measured: with 0.15 rad "
        "the loop cancelled the servos' own push response and +40, -25 N s fell). Blind on uneven ground "
        "(terrain.known = false) auto is blind_limit"))
    min_load: float = _f(0.05, 0.0, 1.0, doc="share of m g below which a sole's CoP is not tracked (its CoP is noise)")
    blind_limit: float = _f(0.25, 0.0, 1.0, doc=(
        "rad, blind on uneven ground (terrain.known = false): the loop's largest ankle offset per axis when limit is "
        "auto. There a footstep's tilt is only what its sole came to rest at, and a sole left on its heel or toe "
        "edge has to turn onto the ground under it, which the known-ground bound (0.02 rad) does not allow. Blind "
        "seeds 1-20: 0.25 walked 18 of 20, 0.1 16, the known-ground bound 8"))


@dataclass(frozen=True)
class EstimatorConfig(_Checked):
    """State estimation (wbc_dcm.ekf, wbc_dcm.attitude, wbc_dcm.sensors): the EKF's pendulum model,
    its noises and initial spread, the attitude filter's gains, the raw estimator's low-pass."""

    SECTION = 'controller.estimator.'

    pendulum: str = _choice("variable", ("variable", "fixed"), doc=(
        "EKF pendulum: variable = omega^2 (g + c_z'') / (c_z - p_z) with the CoP's height and the measured "
        "vertical acceleration; fixed = g / (c_z - z_ground) with the anchor sole's height"))
    sigma_c_kin: float = _f(2.5e-3, 0.0, 1.0, lo_open=True, doc=(
        "m, kinematic CoM noise (1e-3 rad encoders over ~0.8 m legs: 2-3 mm)"))
    sigma_p_ft: float = _f(8e-3, 0.0, 1.0, lo_open=True, doc="m, CoP noise of the sole force-torque sensors")
    sigma_acc: float = _f(0.3, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, IMU acceleration noise as the EKF sees it (the trunk's jolts on stiff servos included): "
        "0.1 let a start-up jolt blow the estimate up; 1.0 noticed pushes too late"))
    sigma_acc_model: float = _f(0.7, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, horizontal acceleration model error (arms, angular momentum, unmodelled forces), process noise. "
        "It sets how fast the velocity estimate follows a push: after -30 N s at 25 % of the right single support "
        "(seed 0) the DCM estimate was 45 mm rms off the truth over 0.4 s at 0.5, 25 mm at 1. Push map (seeds "
        "0-3, with step.swing_speed): -x at 75 % 25 -> 55 N s from 0.5 to 0.7; 1.0 gained more backward but lost "
        "forward (the short +30..+40 N s pushes of tests/test_robust.py fell on 5 of 6 runs) and blind terrain"))
    sigma_cop_walk: float = _f(0.2, 0.0, 10.0, lo_open=True, doc=(
        "m/sqrt(s), CoP random walk: how fast the realised CoP may leave the command"))
    tau_cop: float = _f(0.02, 0.0, 1.0, lo_open=True, doc="s, time constant of the realised CoP following the command")
    init_std_com: float = _f(0.02, 0.0, 1.0, lo_open=True, doc="m, initial standard deviation of the CoM position")
    init_std_vel: float = _f(0.05, 0.0, 10.0, lo_open=True, doc=(
        "m/s, initial standard deviation of the CoM velocity (the robot starts at rest). 0.2 made the "
        "first 35 ms of every walk oscillate at the tick's Nyquist rate: the estimate followed each tick's "
        "kinematic noise into the velocity, the CoP command alternated up to +-95 mm, and both soles left "
        "the ground for 15 ms (biped12 flat seed 0). 0.1 is stable; 0.05 keeps a margin"))
    init_std_cop: float = _f(0.03, 0.0, 1.0, lo_open=True, doc="m, initial standard deviation of the CoP")
    raw_tau_vel: float = _f(0.03, 0.0, 1.0, lo_open=True, doc=(
        "s, low-pass of the raw estimator's finite-difference CoM velocity (controller.ekf = false)"))
    cop_min_force: float = _f(30.0, 0.0, 1e4, lo_open=True, doc="N, total sole normal force below which no CoP is measured")
    attitude_kp: float = _f(0.3, 0.0, 100.0, doc=(
        "rad/s, attitude filter's gain on the gravity error (1 / kp: the time over which the accelerometer "
        "corrects the gyro's integral). Measured with the filter started from the feet: 0.1 let the estimate "
        "drift on known terrain (seeds 1-16: 14 upright, DCM estimation RMSE 28.5 mm mean), 0.3 did not (15, "
        "18.5 mm), 1.0 follows the walking sway (flat seeds 0-3: 11-13 mm against 7-11 at 0.3)"))
    attitude_ki: float = _f(0.03, 0.0, 100.0, doc="rad/s^2, attitude filter's integral gain (gyro bias)")
    attitude_kinematic: float = _f(1.0, 0.0, 100.0, doc=(
        "rad/s, gain of the stance sole's orientation (its footstep's, seen through the encoders) on the attitude "
        "filter; 0: gyro and accelerometer alone (yaw drifts with the gyro bias)"))
    attitude_edge_margin: float = _f(0.02, 0.0, 1.0, doc=(
        "m, the stance sole's orientation corrects the attitude filter only while that sole's own CoP (its "
        "force-torque reading) lies at least this far inside the sole's edges: a sole loaded at its edge may be "
        "tipping over it (a push, a bump), and a tipping sole's footstep orientation is not the sole's (0: always)"))
    attitude_gate: float = _f(2.0, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, the attitude filter ignores the accelerometer while | |f| - g | exceeds this (jolts, impacts)"))
    attitude_max_error: float = _f(0.1, 0.0, 3.2, lo_open=True, doc=(
        "rad, the attitude filter ignores an accelerometer reading more than this off its estimate "
        "(the start-up jolts read 15-20 degrees off and, averaged in, moved the kinematic CoM 4-6 mm a tick)"))
    attitude_start_age: float = _f(0.1, 0.0, 100.0, lo_open=True, doc=(
        "s, started on the accelerometer (attitude_kinematic = 0, or no loaded sole at the start; with the feet it "
        "starts from their view of the trunk), the attitude filter is a running average of the level with gain 1 / (start_age + t): "
        "0.1 s halved the tilt error of the standing start against 0 (one jolty reading set the level; "
        "measured on flat and terrain recordings), 1 s left it 2-3x higher on terrain"))


@dataclass(frozen=True)
class ControllerConfig(_Checked):
    """Closed-loop controller settings."""

    SECTION = 'controller.'

    dt: float = _f(0.005, 0.001, 0.1, doc="s, control period: MPC, step adaptation, task stack (a multiple of sim.dt)")
    estimator_dt: float = _f(0.0, 0.0, 0.1, doc="s, sensor processing and EKF period, a divisor of dt (0: dt)")
    ekf: bool = field(default=True, metadata={"doc": "run the MPC on the EKF estimate (else raw)"})
    step_adaptation: bool = field(default=True, metadata={"doc": "adapt step duration and location"})
    weight_tuning: bool = field(default=False, metadata={"doc": "EKF tuning of q, s (eqs. 29-30)"})
    cop_mode: str = _choice("tracking", ("tracking", "com_offset"), doc=(
        "tracking: the measured CoP follows the balance part's command (foot damping on the sole sensors, "
        "over the CoM-offset feedforward); com_offset: the open-loop CoM-offset mapping alone"))
    cop_gain: float | str = _auto("auto", 0.0, 100.0, lo_open=True, doc=(
        "kappa: CoM offset -(p_cmd - p_ref) / kappa realising a CoP change; auto: omega_s^2 / omega^2 - 1 with "
        "omega_s^2 = kp_ankle / (m h^2), omega^2 = g / h (wbc_dcm.cop_realisation)"))
    compliance_ff: float | str = _auto("auto", -1.0, 1.0, doc=(
        "k_ff: CoM command + k_ff (c_ref - p_ref) against servo sway; auto: omega^2 / (omega_s^2 - omega^2)"))
    cop_loop: CopLoopConfig = field(default_factory=lambda: CopLoopConfig())
    replan_steps: int = _f(12, 2, 1000, doc="steps kept in a replan of the DCM reference (truncation error ~exp(-omega 10 T))")
    anchor_hysteresis: float = _f(0.3, 0.0, 2.0, doc=(
        "double support: share of m g by which the other sole must carry more to become the kinematic anchor"))
    ground_tau: float = _f(0.4, 0.0, 10.0, lo_open=True, doc="s, low-pass of the support height the CoM height follows (terrain)")
    mpc: MpcConfig = field(default_factory=MpcConfig)
    step: StepConfig = field(default_factory=StepConfig)
    swing: SwingConfig = field(default_factory=SwingConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def tick(self) -> float:
        """s, the loop's period: the controller's step reads the sensors and runs the estimator
        every tick, and decides (MPC, adaptation, task stack) every ``dt / tick``-th one."""
        return self.estimator_dt if self.estimator_dt > 0 else self.dt


@dataclass(frozen=True)
class NoiseConfig(_Checked):
    """Sensor noise (standard deviations) and biases; realistic defaults for a small humanoid."""

    SECTION = 'noise.'

    encoder: float = _f(5e-4, 0.0, 1.0, doc="rad, joint encoder noise")
    gyro: float = _f(5e-3, 0.0, 10.0, doc="rad/s, gyro noise")
    gyro_bias: float = _f(2e-3, 0.0, 1.0, doc="rad/s, std of the constant gyro bias drawn per run")
    accel: float = _f(0.05, 0.0, 100.0, doc="m/s^2, accelerometer noise")
    accel_bias: float = _f(0.02, 0.0, 10.0, doc="m/s^2, std of the constant accelerometer bias")
    force: float = _f(2.0, 0.0, 1000.0, doc="N, force-torque sensor force noise")
    torque: float = _f(0.3, 0.0, 100.0, doc="N m, force-torque sensor torque noise")


@dataclass(frozen=True)
class PushConfig(_Checked):
    """An external force on a named body at a point (body frame), for a duration.

    A scenario holds a list of pushes (:attr:`Scenario.pushes`): TOML ``[[push]]`` entries, each of
    which acts; or one ``[push]`` table, which acts when ``enabled``."""

    SECTION = 'push.'

    enabled: bool = True
    body: str = field(default="right_hip_roll", metadata={
        "doc": "a body of the robot, or <left|right>_<leg joint kind> for the body that joint moves"})
    point: tuple = _f((0.0, 0.0, 0.0), -MAX_BODY_REACH, MAX_BODY_REACH, doc="m, point of application in the body's frame")
    time: float = _f(9.0, 0.0, MAX_RUN_DURATION, doc="s, start of the push (the whole push must lie inside the run)")
    duration: float = _f(0.01, 0.0, 10.0, lo_open=True, doc="s")
    force: tuple = _f((0.0, 1500.0, 0.0), -MAX_PUSH_FORCE, MAX_PUSH_FORCE, doc="N, world frame")


@dataclass(frozen=True)
class TerrainConfig(_Checked):
    """Ground: flat, a seeded random heightfield, seeded steps, or a height grid from a ``.npy`` file.

    ``random``: ``amplitude``, ``correlation``, ``cell``, ``band``; ``steps``: ``max_rise``,
    ``tread``; both: ``size``, ``origin``, ``flat_radius`` and ``seed`` (see :mod:`wbc_dcm.terrain`).
    """

    SECTION = 'terrain.'

    kind: str = _choice("flat", ("flat", "random", "steps", "file"),
                        doc="flat: a plane; random: rough heightfield; steps: flat treads with risers; file: a .npy grid")
    amplitude: float = _f(0.05, 0.0, 0.5, doc="m, random: heights span [-amplitude, +amplitude] over the walked band")
    correlation: float = _f(0.4, 0.01, 10.0, doc="m, random: correlation length of the roughness")
    cell: float = _f(0.02, 0.001, 1.0, lo_open=True, doc="m, heightfield cell size (steps: of the drawn grid only)")
    band: float = _f(0.5, 0.0, 100.0, lo_open=True,
                     doc="m, random: width of the walked band (centred on the start's y) that spans the amplitude")
    max_rise: float = _f(0.04, 0.0, 0.5, doc="m, steps: each tread's height differs from the one before by U[-max_rise, +max_rise]")
    tread: tuple = _f((0.25, 0.5), doc="m (min, max) steps: tread depth along x, drawn uniformly")
    seed: int = _f(-1, -1, 2**32 - 1, doc="seed of the terrain's draw; -1: the scenario's seed")
    size: tuple = _f((3.6, 1.0), 0.0, MAX_TERRAIN_SPAN, doc="m (x, y) extent of the map (its grid: size / cell + 1 points a side)")
    origin: tuple = _f((-0.6, -0.5), -MAX_TERRAIN_SPAN, MAX_TERRAIN_SPAN, doc="m, world (x, y) of the map's corner (sample [0, 0])")
    flat_radius: float = _f(0.3, 0.0, 10.0, doc="m, flat patch under the start stance (steps: the first tread's end x)")
    file: str = field(default="", metadata={"doc": "kind = file: path of a (ny, nx) .npy height grid (m)"})
    known: bool = field(default=True, metadata={"doc": "the controller reads the map (footstep heights and tilts)"})


@dataclass(frozen=True)
class SimConfig(_Checked):
    """Physics plant settings."""

    SECTION = 'sim.'

    dt: float = _f(0.001, 1e-4, 0.01, doc="s, MuJoCo timestep (implicitfast integrator)")


@dataclass(frozen=True)
class Scenario(_Checked):
    """A validated scenario. ``duration = 0`` means: until the plan has ended and settled."""

    SECTION = ''

    name: str = "unnamed"
    description: str = ""
    robot: str = "biped12"
    seed: int = _f(0, 0, 2**32 - 1)
    duration: float = _f(0.0, 0.0, MAX_RUN_DURATION, doc="s of simulated time; 0: the whole plan")
    gait: GaitConfig = field(default_factory=GaitConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    pushes: tuple = field(default=(), metadata={"internal": True, "doc": "the pushes that act (PushConfig each)"})
    source: str = field(default="", metadata={"internal": True})

    def __post_init__(self):
        super().__post_init__()
        for i, p in enumerate(self.pushes):
            if not isinstance(p, PushConfig):
                raise ConfigError(f"push[{i}]: expected a PushConfig, got {short_repr(p)}")
        validate(self)

    @property
    def push(self) -> PushConfig:
        """The first push (``summary.json``'s ``push``), or a disabled one when there is none."""
        return self.pushes[0] if self.pushes else PushConfig(enabled=False)


# ----------------------------------------------------------------------------------------------
# loading and validation


SHOWN_CHARS = 40  # a value in an error message is cut to this many characters (the line stays one line)


def short_repr(value: Any) -> str:
    """``repr`` of a user's value for a one-line message: numbers in short form, long values cut."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**15:
        text = f"{float(value):.3e}" if abs(value) < 10**308 else f"an integer of {len(str(abs(value)))} digits"
    else:
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _check_value(key: str, value: Any, ftype: Any, meta: dict, default: Any) -> Any:
    if meta.get("auto"):
        if value == "auto":
            return value
        if isinstance(value, str):
            raise ConfigError(f"{key}: expected a number or \"auto\", got {value!r}")
        ftype = float
    if ftype is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {short_repr(value)}")
        return value
    if ftype in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {short_repr(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {short_repr(value)}")
        if ftype is int and not (isinstance(value, int) or value.is_integer()):
            raise ConfigError(f"{key}: expected an integer, got {short_repr(value)}")
        lo, hi = meta.get("lo"), meta.get("hi")
        # compared before any conversion: a 300-digit TOML integer is neither turned into a float
        # (OverflowError) nor printed whole
        if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
            op = ">" if meta.get("lo_open") else ">="
            raise ConfigError(f"{key}: must be {op} {lo}, got {short_repr(value)}")
        if hi is not None and value > hi:
            raise ConfigError(f"{key}: must be <= {hi}, got {short_repr(value)}")
        try:
            value = ftype(value)
        except OverflowError:
            raise ConfigError(f"{key}: must be finite, got {short_repr(value)}") from None
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {short_repr(value)}")
        return value
    if ftype is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {short_repr(value)}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{key}: must be one of {', '.join(choices)}, got {short_repr(value)}")
        return value
    if ftype is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list of {len(default)} numbers, got {short_repr(value)}")
        if len(value) != len(default):
            raise ConfigError(f"{key}: expected {len(default)} numbers, got {len(value)}")
        out = []
        for v in value:
            try:
                ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
            except OverflowError:  # an integer beyond any float
                ok = False
            if not ok:
                raise ConfigError(f"{key}: expected finite numbers, got {short_repr(value)}")
            out.append(float(v))
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and min(out) < lo) or (hi is not None and max(out) > hi):
            raise ConfigError(f"{key}: each number must be in [{lo}, {hi}], got {short_repr(value)}")
        return tuple(out)
    raise TypeError(f"unsupported field type {ftype} for {key}")


def check_number(key: str, value: Any, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> float:
    """A finite number in [lo, hi] (``(lo, hi]`` with ``lo_open``) for a command-line option ``key``,
    checked like a scenario field: ConfigError naming ``key`` otherwise."""
    return _check_value(key, value, float, {"lo": lo, "hi": hi, "lo_open": lo_open}, None)


def build(cls: type, data: dict, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a dict, rejecting unknown keys, wrong types and bad ranges."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'scenario'}: expected a table, got {short_repr(data)}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix.rstrip(".") or "top level"
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown key; valid keys in {where}: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            continue
        ftype = hints[name]
        key = prefix + name
        if dataclasses.is_dataclass(ftype):
            kwargs[name] = build(ftype, data[name], key + ".")
        else:
            default = f.default if f.default is not dataclasses.MISSING else None
            kwargs[name] = _check_value(key, data[name], ftype, dict(f.metadata), default)
    return cls(**kwargs)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``a.b.c=value`` (value TOML-parsed; a bare word is taken as a string)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        raise ConfigError(f"--set {key}: value nested too deeply") from None
    return key.split("."), value


def _dotted(overrides: dict, prefix: str = "") -> list[tuple[list[str], Any]]:
    """``(path, value)`` of every leaf of a nested dict of overrides (keys may be dotted)."""
    out = []
    for k, v in overrides.items():
        if not isinstance(k, str) or not k or any(not part for part in k.split(".")):
            raise ConfigError(f"override {prefix}{k!r}: expected a dotted key of the scenario")
        key = prefix + k
        if isinstance(v, dict) and v:
            out += _dotted(v, key + ".")
        else:
            out.append((key.split("."), v))
    return out


def apply_overrides(data: dict, overrides: list[str] | dict) -> dict:
    """Apply overrides to a raw scenario dict (a copy is returned): ``--set`` strings
    ``key=value`` (value TOML-parsed), or a nested dict (``{"push": {"time": 6.0}}``, keys may be
    dotted: ``{"push.time": 6.0}``). A list (e.g. of pushes) replaces what it lands on."""
    import copy

    out = copy.deepcopy(data)
    if isinstance(overrides, dict):
        pairs = _dotted(overrides)
    else:
        if isinstance(overrides, str):
            raise ConfigError(f"overrides: expected a list of key=value strings or a dict, got {short_repr(overrides)}")
        pairs = [parse_override(text) for text in overrides or []]
    for path, value in pairs:
        node = out
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{'.'.join(path)}: {part} is not a table")
            node = nxt
        node[path[-1]] = value
    return out


def read_toml(path: Path, label: str) -> dict:
    """The table of a TOML file; ConfigError starting with ``label`` (the file, as the message should
    name it) if it cannot be read, is not UTF-8 or is not TOML."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{label}: not UTF-8 text (byte {e.start}); TOML files are UTF-8") from None
    except OSError as e:
        raise ConfigError(f"{label}: cannot read: {e.strerror}") from None
    except (tomllib.TOMLDecodeError, RecursionError) as e:
        raise ConfigError(f"{label}: not valid TOML: {e or 'nested too deeply'}") from None


def find_scenario(name_or_path: str) -> Path:
    """A shipped scenario by name (``flat``, ``push``, ``terrain``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == ".toml":
        raise ConfigError(f"scenario file {name_or_path}: not found")
    shipped = data_dir("scenarios") / f"{name_or_path}.toml"
    if shipped.is_file():  # a shipped name wins over a folder of that name (e.g. a run's output)
        return shipped
    names = ", ".join(sorted(s.stem for s in data_dir("scenarios").glob("*.toml")))
    raise ConfigError(f"scenario {name_or_path!r}: unknown; shipped scenarios: {names} (or give a .toml path)")


def _pushes(raw: Any) -> tuple:
    """The pushes of a scenario's raw ``push``: a ``[push]`` table (one push, acting if
    ``enabled``), a list of tables (``[[push]]``: each acts unless ``enabled = false``), or none."""
    if raw is None:
        return ()
    if isinstance(raw, dict):
        p = build(PushConfig, {"enabled": False, **raw}, "push.")
        return (p,) if p.enabled else ()
    if not isinstance(raw, list):
        raise ConfigError(f"push: expected a table or a list of tables, got {short_repr(raw)}")
    pushes = tuple(build(PushConfig, entry, f"push[{i}].") for i, entry in enumerate(raw))
    return tuple(p for p in pushes if p.enabled)


def load_scenario(name_or_path: str, overrides: list[str] | dict | None = None) -> Scenario:
    """Load, override and validate a scenario (see module docstring). ``overrides``: ``--set``
    strings ``key=value`` or a nested dict, with the same validation (:func:`apply_overrides`)."""
    path = find_scenario(name_or_path)
    data = read_toml(path, f"scenario file {path}")
    data = apply_overrides(data, overrides or [])
    data.setdefault("name", path.stem)
    robot = data.get("robot", Scenario.robot)
    if isinstance(robot, str):  # (a wrong type is reported by build below)
        ctrl = data.get("controller", {})
        if isinstance(ctrl, dict):
            toml = find_robot_toml(robot)
            data["controller"] = _merged(robot_controller_table(toml, read_toml(toml, str(toml))), ctrl)
    pushes = _pushes(data.pop("push", None))
    return dataclasses.replace(build(Scenario, data), pushes=pushes, source=str(path))


def robot_controller_table(toml: Path, raw: dict) -> dict:
    """The ``[controller]`` table of a robot.toml (``raw``: the file's tables), checked like a
    scenario's (same keys and ranges); errors name the file and the key.

    Servo stiffness, mass and foot size make some controller settings robot-specific; a robot.toml
    gives them here and :func:`load_scenario` puts them under the scenario's own values:
    ``ControllerConfig`` defaults < robot.toml ``[controller]`` < scenario file < ``--set``.
    """
    tab = raw.get("controller", {})
    if not isinstance(tab, dict):
        raise ConfigError(f"{toml}: [controller] must be a table, got {type(tab).__name__}")
    try:
        build(ControllerConfig, tab, "controller.")
    except ConfigError as e:  # "controller.<key>: why" -> this file's "[controller.<key>]: why"
        key, _, why = str(e).partition(": ")
        raise ConfigError(f"{toml}: [{key}] {why}") from None
    return tab


def _merged(under: dict, over: dict) -> dict:
    """``over`` on top of ``under``, table by table (copies; neither is changed)."""
    out = dict(under)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _multiple(x: float, unit: float) -> bool:
    """``x`` is a whole number (>= 1) of ``unit``."""
    return x >= unit and math.isclose(x / unit, round(x / unit), abs_tol=1e-9)


def validate(sc: Scenario, sole_size: tuple[float, float] | None = None, com_height: float | None = None) -> None:
    """Cross-field checks; ``sole_size`` (length, width) of the robot enables the foot checks,
    ``com_height`` (m, the robot's nominal) the check of the LIPM height the plan will use."""
    g = sc.gait
    if com_height is not None and g.com_height == 0:
        hi = _meta(GaitConfig, "com_height")["hi"]
        if not (isinstance(com_height, (int, float)) and 0 < com_height <= hi):
            raise ConfigError(f"robot com_height: the LIPM height must be in (0, {hi}] m (gait.com_height's range), "
                              f"got {short_repr(com_height)}")
    if g.step_duration * (1 - g.double_support_ratio) < 0.1:
        raise ConfigError("gait.double_support_ratio: leaves less than 0.1 s of single support")
    if g.initial_double_support < g.double_support_ratio * g.step_duration * (1 - g.double_support_split):
        raise ConfigError("gait.initial_double_support: shorter than the first double support")
    if not _multiple(sc.controller.dt, sc.sim.dt):
        raise ConfigError(f"controller.dt: must be a multiple of sim.dt ({sc.sim.dt})")
    e = sc.controller.estimator_dt
    if e > 0 and not (_multiple(e, sc.sim.dt) and _multiple(sc.controller.dt, e)):
        raise ConfigError(f"controller.estimator_dt: must be a multiple of sim.dt ({sc.sim.dt}) that divides "
                          f"controller.dt ({sc.controller.dt}), or 0")
    st = sc.controller.step
    if st.min_duration > st.max_duration:
        raise ConfigError("controller.step.min_duration: larger than controller.step.max_duration")
    if st.min_width > st.max_width:
        raise ConfigError("controller.step.min_width: larger than controller.step.max_width")
    from .terrain import check_config

    check_config(sc.terrain)
    _validate_terrain(sc.terrain)
    if sole_size is not None:
        length, width = sole_size
        if g.step_width < width:
            raise ConfigError(
                f"gait.step_width: {g.step_width} m is smaller than the foot width {width} m (the soles would overlap)"
            )


def run_duration(sc: Scenario, plan_end: float, duration: float | None = None) -> float:
    """The simulated seconds of a run (``duration`` given, else the scenario's, else the plan's end
    ``plan_end`` plus ``gait.final_settle``), checked: at least one controller tick, at most
    :data:`MAX_RUN_DURATION`, and any push wholly inside it. ConfigError naming the key."""
    if duration is not None:
        key = "--duration"
        T = check_number(key, duration, 0.0, MAX_RUN_DURATION, lo_open=True)
    elif sc.duration > 0:
        key, T = "duration", sc.duration
    else:
        key, T = "gait.n_steps", plan_end + sc.gait.final_settle
        if T > MAX_RUN_DURATION:
            raise ConfigError(f"gait.n_steps: the plan lasts {T:.0f} s, more than a run's {MAX_RUN_DURATION:.0f} s "
                              "(fewer steps, or set duration)")
    tick = sc.controller.tick
    if T < tick:
        raise ConfigError(f"{key}: {T!r} s is shorter than one controller tick ({tick} s)")
    for i, p in enumerate(sc.pushes):
        if p.time + p.duration > T + 1e-9:
            where = "push.time" if len(sc.pushes) == 1 else f"push[{i}].time"
            raise ConfigError(f"{where}: the push ({p.time} s + {p.duration} s) ends after the run ({T:.3f} s)")
    return T


def _meta(cls: type, name: str) -> dict:
    return dict(next(f for f in dataclasses.fields(cls) if f.name == name).metadata)


def _validate_terrain(t: TerrainConfig) -> None:
    """Cross-field checks of ``[terrain]`` (its memory bounds: :func:`wbc_dcm.terrain.check_config`)."""
    if not 0.0 < t.tread[0] <= t.tread[1]:
        raise ConfigError(f"terrain.tread: expected 0 < min <= max, got {list(t.tread)}")
    if min(t.size) <= 0.0:
        raise ConfigError(f"terrain.size: expected two lengths > 0, got {list(t.size)}")
    if t.kind in ("random", "steps") and min(t.size) < 2 * t.cell:
        raise ConfigError(f"terrain.size: {list(t.size)} m is less than two cells ({t.cell} m) across")


def to_dict(sc: Scenario) -> dict:
    """The scenario as a plain dict (for logs and summaries)."""
    return {**dataclasses.asdict(sc), "push": dataclasses.asdict(sc.push)}
