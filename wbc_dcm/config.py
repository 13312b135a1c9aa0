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
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .resources import data_dir


def _f(default, lo=None, hi=None, *, lo_open=False, doc=""):
    """Field with a numeric range checked at load time."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc})


def _choice(default, choices, doc=""):
    return field(default=default, metadata={"choices": tuple(choices), "doc": doc})


@dataclass(frozen=True)
class GaitConfig:
    """Gait parameters (paper section 5 defaults: 0.8 s steps, 0.1 m long, 0.14 m wide, 0.025 m swing).

    Timing model (eqs. 8-14): step ``i`` lasts ``step_duration`` in the instant-transfer model of
    eqs. 8-10; the double support (DSP) of duration ``double_support_ratio * step_duration`` straddles
    each step boundary, ``double_support_split`` of it before the boundary. The default ratio 0.25
    (0.2 s of 0.8 s) is the human share (about 20 % of a step, 10 % of a gait cycle per transfer),
    long enough for the Hermite blend of eqs. 12-14 to move the CoP between the feet smoothly and for
    a touchdown to settle, short enough to leave 0.6 s of swing for the 0.1 m steps.
    """

    step_duration: float = _f(0.8, 0.2, 5.0, doc="s, t_step of one step (SSP + DSP)")
    double_support_ratio: float = _f(0.25, 0.05, 0.9, doc="share of a step spent in double support")
    double_support_split: float = _f(0.5, 0.0, 1.0, doc="share of the DSP before the step boundary")
    step_length: float = _f(0.10, -0.5, 0.5, doc="m, forward advance of each footstep")
    step_width: float = _f(0.14, 0.0, 0.6, lo_open=True, doc="m, lateral distance between the feet")
    swing_height: float = _f(0.025, 0.0, 0.3, doc="m, apex of the swing foot above its path")
    n_steps: int = _f(22, 1, 1000, doc="number of steps (swings); the last one closes the feet")
    first_swing: str = _choice("right", ("left", "right"), doc="foot that swings first")
    initial_double_support: float = _f(1.4, 0.2, 30.0, doc="s, standing double support before the first step")
    final_settle: float = _f(1.5, 0.0, 30.0, doc="s, standing still after the last step")
    direction: float = _f(0.0, -math.pi, math.pi, doc="rad, walking direction (yaw) in the world")
    com_height: float = _f(0.0, 0.0, 3.0, doc="m, LIPM height z_c; 0 takes the robot's nominal")


@dataclass(frozen=True)
class MpcConfig:
    """DCM-MPC (eqs. 15-25): horizon, sampling period and the weights q (DCM) and s (CoP)."""

    horizon: int = _f(30, 2, 400, doc="number of stages")
    dt: float = _f(0.02, 0.001, 0.5, lo_open=True, doc="s, stage period T of eq. 17")
    q: float = _f(1.0, 0.0, 1e9, lo_open=True, doc="DCM tracking weight (eq. 31)")
    s: float = _f(2.0, 0.0, 1e9, lo_open=True, doc="CoP deviation weight (eq. 31)")
    kind: str = _choice("dcm", ("dcm", "zmp"), doc="dcm: the paper's DCM-MPC; zmp: the cart-table ZMP MPC baseline (Fig. 10)")
    zmp_horizon: int = _f(75, 2, 400, doc="stages of the ZMP MPC's preview (kind = zmp; 1.5 s at 0.02 s)")


@dataclass(frozen=True)
class StepConfig:
    """Step-duration and step-location adaptation limits."""

    min_duration: float = _f(0.3, 0.05, 5.0, doc="s, shortest single support after adaptation")
    max_duration: float = _f(1.2, 0.1, 10.0, doc="s, longest single support after adaptation")
    max_length: float = _f(0.35, 0.0, 1.0, lo_open=True, doc="m, largest forward/backward step")
    min_width: float = _f(0.13, 0.0, 1.0, doc="m, narrowest lateral foot distance (no crossing; > the sole width)")
    max_width: float = _f(0.40, 0.0, 1.5, lo_open=True, doc="m, widest lateral foot distance")
    dead_band: tuple = _f((0.08, 0.04), doc="m (forward, lateral) DCM error ignored by adaptation")


@dataclass(frozen=True)
class EstimatorConfig:
    """State estimation (wbc_dcm.ekf, wbc_dcm.attitude, wbc_dcm.sensors): the EKF's pendulum model,
    its noises and initial spread, the attitude filter's gains, the raw estimator's low-pass."""

    pendulum: str = _choice("variable", ("variable", "fixed"), doc=(
        "EKF pendulum: variable = omega^2 (g + c_z'') / (c_z - p_z) with the CoP's height and the measured "
        "vertical acceleration; fixed = g / (c_z - z_ground) with the anchor sole's height"))
    sigma_c_kin: float = _f(2.5e-3, 0.0, 1.0, lo_open=True, doc=(
        "m, kinematic CoM noise (1e-3 rad encoders over ~0.8 m legs: 2-3 mm)"))
    sigma_p_ft: float = _f(8e-3, 0.0, 1.0, lo_open=True, doc="m, CoP noise of the sole force-torque sensors")
    sigma_acc: float = _f(0.3, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, IMU acceleration noise as the EKF sees it (the trunk's jolts on stiff servos included): "
        "0.1 let a start-up jolt blow the estimate up; 1.0 noticed pushes too late"))
    sigma_acc_model: float = _f(0.5, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, horizontal acceleration model error (arms, angular momentum, unmodelled forces), process noise"))
    sigma_cop_walk: float = _f(0.2, 0.0, 10.0, lo_open=True, doc=(
        "m/sqrt(s), CoP random walk: how fast the realised CoP may leave the command"))
    tau_cop: float = _f(0.02, 0.0, 1.0, lo_open=True, doc="s, time constant of the realised CoP following the command")
    init_std_com: float = _f(0.02, 0.0, 1.0, lo_open=True, doc="m, initial standard deviation of the CoM position")
    init_std_vel: float = _f(0.2, 0.0, 10.0, lo_open=True, doc="m/s, initial standard deviation of the CoM velocity")
    init_std_cop: float = _f(0.03, 0.0, 1.0, lo_open=True, doc="m, initial standard deviation of the CoP")
    raw_tau_vel: float = _f(0.03, 0.0, 1.0, lo_open=True, doc=(
        "s, low-pass of the raw estimator's finite-difference CoM velocity (controller.ekf = false)"))
    cop_min_force: float = _f(30.0, 0.0, 1e4, lo_open=True, doc="N, total sole normal force below which no CoP is measured")
    attitude_kp: float = _f(0.1, 0.0, 100.0, doc=(
        "rad/s, attitude filter's gain on the gravity error (1 / kp: the time over which the accelerometer "
        "corrects the gyro's integral)"))
    attitude_ki: float = _f(0.03, 0.0, 100.0, doc="rad/s^2, attitude filter's integral gain (gyro bias)")
    attitude_gate: float = _f(2.0, 0.0, 100.0, lo_open=True, doc=(
        "m/s^2, the attitude filter ignores the accelerometer while | |f| - g | exceeds this (jolts, impacts)"))
    attitude_max_error: float = _f(0.1, 0.0, 3.2, lo_open=True, doc=(
        "rad, the attitude filter ignores an accelerometer reading more than this off its estimate "
        "(the start-up jolts read 15-20 degrees off and, averaged in, moved the kinematic CoM 4-6 mm a tick)"))
    attitude_start_age: float = _f(0.1, 0.0, 100.0, lo_open=True, doc=(
        "s, the attitude filter starts as a running average of the level with gain 1 / (start_age + t): "
        "0.1 s halved the tilt error of the standing start against 0 (one jolty reading set the level; "
        "measured on flat and terrain recordings), 1 s left it 2-3x higher on terrain"))


@dataclass(frozen=True)
class ControllerConfig:
    """Closed-loop controller settings."""

    dt: float = _f(0.005, 0.001, 0.1, doc="s, control period: MPC, step adaptation, task stack (a multiple of sim.dt)")
    estimator_dt: float = _f(0.0, 0.0, 0.1, doc="s, sensor processing and EKF period, a divisor of dt (0: dt)")
    ekf: bool = field(default=True, metadata={"doc": "run the MPC on the EKF estimate (else raw)"})
    step_adaptation: bool = field(default=True, metadata={"doc": "adapt step duration and location"})
    weight_tuning: bool = field(default=False, metadata={"doc": "EKF tuning of q, s (eqs. 29-30)"})
    cop_gain: float = _f(4.0, 0.0, 100.0, lo_open=True, doc="kappa (dimensionless): CoM offset -(p_cmd - p_ref)/kappa realising a CoP")
    compliance_ff: float = _f(0.2, -1.0, 1.0, doc="feedforward k: CoM command + k (c_ref - p_ref) against servo sway")
    mpc: MpcConfig = field(default_factory=MpcConfig)
    step: StepConfig = field(default_factory=StepConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def tick(self) -> float:
        """s, the loop's period: the controller's step reads the sensors and runs the estimator
        every tick, and decides (MPC, adaptation, task stack) every ``dt / tick``-th one."""
        return self.estimator_dt if self.estimator_dt > 0 else self.dt


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise (standard deviations) and biases; realistic defaults for a small humanoid."""

    encoder: float = _f(5e-4, 0.0, 1.0, doc="rad, joint encoder noise")
    gyro: float = _f(5e-3, 0.0, 10.0, doc="rad/s, gyro noise")
    gyro_bias: float = _f(2e-3, 0.0, 1.0, doc="rad/s, std of the constant gyro bias drawn per run")
    accel: float = _f(0.05, 0.0, 100.0, doc="m/s^2, accelerometer noise")
    accel_bias: float = _f(0.02, 0.0, 10.0, doc="m/s^2, std of the constant accelerometer bias")
    orientation: float = _f(2e-3, 0.0, 1.0, doc="rad, IMU orientation noise")
    force: float = _f(2.0, 0.0, 1000.0, doc="N, force-torque sensor force noise")
    torque: float = _f(0.3, 0.0, 100.0, doc="N m, force-torque sensor torque noise")


@dataclass(frozen=True)
class PushConfig:
    """An external force on a named body at a point (body frame), for a duration."""

    enabled: bool = False
    body: str = field(default="right_hip_roll", metadata={
        "doc": "a body of the robot, or <left|right>_<leg joint kind> for the body that joint moves"})
    point: tuple = (0.0, 0.0, 0.0)
    time: float = _f(9.0, 0.0, 1e6, doc="s, start of the push")
    duration: float = _f(0.01, 0.0, 10.0, lo_open=True, doc="s")
    force: tuple = (0.0, 1500.0, 0.0)


@dataclass(frozen=True)
class TerrainConfig:
    """Ground: flat, a seeded random heightfield, or a height grid loaded from a ``.npy`` file."""

    kind: str = _choice("flat", ("flat", "random", "file"))
    amplitude: float = _f(0.05, 0.0, 0.5, doc="m, heights span [-amplitude, +amplitude]")
    correlation: float = _f(0.4, 0.01, 10.0, doc="m, correlation length of the roughness")
    cell: float = _f(0.02, 0.001, 1.0, lo_open=True, doc="m, heightfield cell size")
    size: tuple = (3.6, 1.0)
    origin: tuple = (-0.6, -0.5)
    flat_radius: float = _f(0.3, 0.0, 10.0, doc="m, flat patch under the start stance")
    file: str = ""
    known: bool = True


@dataclass(frozen=True)
class SimConfig:
    """Physics plant settings."""

    dt: float = _f(0.001, 1e-4, 0.01, doc="s, MuJoCo timestep (implicitfast integrator)")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``duration = 0`` means: until the plan has ended and settled."""

    name: str = "unnamed"
    description: str = ""
    robot: str = "biped12"
    seed: int = _f(0, 0, 2**32 - 1)
    duration: float = _f(0.0, 0.0, 1e5, doc="s of simulated time; 0: the whole plan")
    gait: GaitConfig = field(default_factory=GaitConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    push: PushConfig = field(default_factory=PushConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = field(default="", metadata={"internal": True})


# ----------------------------------------------------------------------------------------------
# loading and validation


def _check_value(key: str, value: Any, ftype: Any, meta: dict, default: Any) -> Any:
    if ftype is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if ftype in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if ftype is int and not (isinstance(value, int) or float(value).is_integer()):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        value = ftype(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
            op = ">" if meta.get("lo_open") else ">="
            raise ConfigError(f"{key}: must be {op} {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise ConfigError(f"{key}: must be <= {hi}, got {value!r}")
        return value
    if ftype is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{key}: must be one of {', '.join(choices)}, got {value!r}")
        return value
    if ftype is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list of {len(default)} numbers, got {value!r}")
        if len(value) != len(default):
            raise ConfigError(f"{key}: expected {len(default)} numbers, got {len(value)}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{key}: expected finite numbers, got {value!r}")
            out.append(float(v))
        return tuple(out)
    raise TypeError(f"unsupported field type {ftype} for {key}")


def build(cls: type, data: dict, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a dict, rejecting unknown keys, wrong types and bad ranges."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'scenario'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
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
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``--set`` overrides to a raw scenario dict (a copy is returned)."""
    import copy

    out = copy.deepcopy(data)
    for text in overrides or []:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{'.'.join(path)}: {part} is not a table")
            node = nxt
        node[path[-1]] = value
    return out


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


def load_scenario(name_or_path: str, overrides: list[str] | None = None) -> Scenario:
    """Load, override and validate a scenario (see module docstring)."""
    path = find_scenario(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"scenario file {path}: invalid TOML: {e}") from None
    data = apply_overrides(data, overrides or [])
    data.setdefault("name", path.stem)
    robot = data.get("robot", Scenario.robot)
    if isinstance(robot, str):  # (a wrong type is reported by build below)
        from .robot import robot_controller_defaults

        ctrl = data.get("controller", {})
        if isinstance(ctrl, dict):
            data["controller"] = _merged(robot_controller_defaults(robot), ctrl)
    sc = build(Scenario, data)
    sc = dataclasses.replace(sc, source=str(path))
    validate(sc)
    return sc


def _merged(under: dict, over: dict) -> dict:
    """``over`` on top of ``under``, table by table (copies; neither is changed)."""
    out = dict(under)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _multiple(x: float, unit: float) -> bool:
    """``x`` is a whole number (>= 1) of ``unit``."""
    return x >= unit and math.isclose(x / unit, round(x / unit), abs_tol=1e-9)


def validate(sc: Scenario, sole_size: tuple[float, float] | None = None) -> None:
    """Cross-field checks; ``sole_size`` (length, width) of the robot enables the foot checks."""
    g = sc.gait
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
    if sc.terrain.kind == "file" and not sc.terrain.file:
        raise ConfigError("terrain.file: required when terrain.kind = \"file\"")
    if sole_size is not None:
        length, width = sole_size
        if g.step_width < width:
            raise ConfigError(
                f"gait.step_width: {g.step_width} m is smaller than the foot width {width} m (the soles would overlap)"
            )


def to_dict(sc: Scenario) -> dict:
    """The scenario as a plain dict (for logs and summaries)."""
    return dataclasses.asdict(sc)
