"""Robot description: ``robot.toml`` -> :class:`RobotSpec` -> URDF text -> ``placo.HumanoidRobot``.

A robot is a folder with a ``robot.toml`` (see ``robots/biped12/robot.toml`` for every key) that
points at a URDF. Nothing here is robot specific: a new humanoid needs only a new ``robot.toml``.

- The 12 leg joints are ordered left then right, each ``hip_yaw, hip_roll, hip_pitch, knee,
  ankle_pitch, ankle_roll`` (:data:`KINDS`). Every other movable joint is listed either under
  ``[locked]`` or under ``[free]``, with its angle (rad). :func:`urdf_text` turns locked joints into
  fixed ones, so both Pinocchio/PlaCo and MuJoCo see the same floating-base model: 18 DoF, plus one
  per free joint. A free joint (e.g. Talos's arms in ``robots/talos_arms``) starts at its ``[free]``
  angle, is driven by a position servo in the plant and moved by the task stack's extra tasks;
  :attr:`RobotSpec.joints` is the actuated order, the 12 leg joints then the free ones.
- Frames ``trunk``, ``left_foot``, ``right_foot`` (what ``placo.HumanoidRobot`` needs): the foot
  frames sit at the sole centre, z up (normal out of the ground), x forward. A frame is an existing
  URDF link, or a new massless link fixed to ``parent`` at ``xyz`` (m) / ``rpy`` (rad, URDF order).
  More frames may be named the same way (e.g. ``left_hand``), for tasks to act on.
- Units SI; world z up, x forward, y left.

Also here, once: the MuJoCo <-> Pinocchio state conventions (:func:`wxyz_to_xyzw`,
:func:`xyzw_to_wxyz`, :class:`JointMap`). MuJoCo ``qpos`` = ``[x y z qw qx qy qz, joints...]``,
Pinocchio ``q`` = ``[x y z qx qy qz qw, joints...]``; joints are matched by name. No MuJoCo import.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import math
import os
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import robot_controller_table, short_repr
from .cop_realisation import model_gains
from .errors import ConfigError
from .gait import Side
from .lipm import GRAVITY
from .resources import data_dir, find_robot_toml, list_robots  # (list_robots: re-exported)

KINDS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
FRAME_KEYS = ("trunk", "left_foot", "right_foot")
ACTUATOR_KEYS = ("kp", "kv", "force_limit", "armature", "damping")
_TOP_KEYS = {"name", "urdf", "mesh_dir", "com_height", "sole_size", "legs", "frames", "locked", "free", "standing",
             "actuators", "controller", "mujoco"}
CONES = ("pyramidal", "elliptic")
FRAME_TABLE_KEYS = ("parent", "xyz", "rpy")
# Ranges of the position servos' settings (robot.toml [actuators]): gains that make a physical servo
# on MuJoCo's 1 ms implicit step. kp > 0 (kp = -3000 pushed the joints away from their targets and
# fell at 0.51 s); 1e5 N m/rad is 33x the shipped 3000; kv, damping up to 1e4 N m s/rad (100x);
# force_limit up to 1e5 N m (250x Talos's 400); armature up to 10 kg m^2 (200x the shipped 0.05).
ACTUATOR_RANGES = {  # key: (lo, hi, lo excluded)
    "kp": (0.0, 1e5, True),
    "kv": (0.0, 1e4, False),
    "force_limit": (0.0, 1e5, True),
    "armature": (0.0, 10.0, False),
    "damping": (0.0, 1e4, False),
}
# A URDF link's mass (kg): finite and within [0, 1000] (1000 kg is 6x Talos's whole body, a link
# beyond it is a unit error); the whole body must weigh more than nothing.
MAX_LINK_MASS = 1000.0


@dataclass(frozen=True)
class FrameSpec:
    """Frame ``name`` fixed to URDF link ``parent`` at ``xyz`` (m), ``rpy`` (rad); ``added`` if new."""

    name: str
    parent: str
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    added: bool = False


@dataclass(frozen=True)
class ActuatorSpec:
    """Position servo of one joint: kp (N m/rad), kv (N m s/rad), force_limit (N m), armature
    (kg m^2), passive damping (N m s/rad)."""

    kp: float
    kv: float
    force_limit: float
    armature: float
    damping: float


@dataclass(frozen=True)
class JointLimits:
    """URDF limits of one joint: lower/upper (rad), velocity (rad/s), effort (N m)."""

    lower: float
    upper: float
    velocity: float
    effort: float


@dataclass(frozen=True)
class RobotSpec:
    """Everything the controller and the plant need to know about one robot, validated."""

    name: str
    toml_path: Path
    urdf_path: Path
    mesh_dir: Path  # directory that ``package://`` URIs (and placo's model_directory) resolve in
    leg_joints: tuple[str, ...]  # 12 names: left 6 then right 6, hip_yaw .. ankle_roll
    frames: dict[str, FrameSpec]  # "trunk", "left_foot", "right_foot", then any further frames
    sole_size: tuple[float, float]  # (length_x, width_y), m
    com_height: float  # nominal CoM height above the soles, m (robot.toml's, or the standing posture's)
    locked: dict[str, float] = field(default_factory=dict)  # joint -> angle (rad)
    standing: dict[str, float] = field(default_factory=dict)  # leg joint -> angle (rad), all 12
    actuators: dict[str, ActuatorSpec] = field(default_factory=dict)  # actuated (leg and free) joint -> servo
    limits: dict[str, JointLimits] = field(default_factory=dict)  # actuated joint -> URDF limits
    # this robot's controller settings (a scenario's [controller] keys), under the scenario's own:
    # see wbc_dcm.config.robot_controller_table
    controller: dict = field(default_factory=dict)
    # MuJoCo contact options of the plant (robot.toml [mujoco]): friction cone and impratio
    cone: str = "pyramidal"
    impratio: float = 1.0
    free: dict[str, float] = field(default_factory=dict)  # non-leg joint left free -> initial angle (rad)

    @property
    def joints(self) -> tuple[str, ...]:
        """The actuated joints: the 12 leg joints, then the free ones (``[free]`` order)."""
        return self.leg_joints + tuple(self.free)

    def kind(self, joint: str) -> str:
        """``"hip_yaw"`` ... ``"ankle_roll"`` for a leg joint."""
        return KINDS[self.leg_joints.index(joint) % 6]


# ---- loading ----------------------------------------------------------------------------------


def _fail(toml: Path, key: str, why: str) -> ConfigError:
    return ConfigError(f"{toml}: [{key}] {why}")


def _num(toml, key, value) -> float:
    try:
        ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    except OverflowError:  # an integer beyond any float
        ok = False
    if not ok:
        raise _fail(toml, key, f"must be a finite number, got {short_repr(value)}")
    return float(value)


def _vec(toml, key, value, n) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise _fail(toml, key, f"must be a list of {n} numbers, got {short_repr(value)}")
    return tuple(_num(toml, key, v) for v in value)


def _table(toml, key, value) -> dict:
    if not isinstance(value, dict):
        raise _fail(toml, key, f"must be a table, got {type(value).__name__}")
    return value


def _only(toml, key, tab: dict, allowed) -> None:
    """ConfigError naming the first key of ``tab`` not in ``allowed``."""
    unknown = sorted(set(tab) - set(allowed))
    if unknown:
        raise _fail(toml, f"{key}.{unknown[0]}", f"unknown key (allowed: {', '.join(allowed)})")


def _read_toml(toml: Path) -> dict:
    """A robot.toml's table (:func:`wbc_dcm.config.read_toml`: the message names the file)."""
    from .config import read_toml

    return read_toml(toml, str(toml))


def package_data_dir(package: str) -> Path:
    """``<prefix>/share/<package>`` of an installed (cmeel-style) distribution, from its file list."""
    try:
        dist = importlib.metadata.distribution(package)
    except importlib.metadata.PackageNotFoundError:
        raise ConfigError(f"package {package!r} is not installed") from None
    for f in dist.files or ():
        parts = f.parts
        for i in range(len(parts) - 1):
            if parts[i] == "share" and parts[i + 1] == package:
                return Path(dist.locate_file(Path(*parts[: i + 2])))
    raise ConfigError(f"package {package!r} has no share/{package} data folder")


def _parse_urdf(toml: Path, path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise _fail(toml, "urdf", f"cannot read URDF {path}: {e}") from None


def _urdf_number(toml: Path, urdf: Path, where: str, text) -> float:
    """A finite number of a URDF attribute; ConfigError naming the file and element otherwise."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        v = math.nan
    if not math.isfinite(v):
        raise _fail(toml, "urdf", f"{urdf.name}: {where} must be a finite number, got {text!r}")
    return v


def _urdf_limits(toml: Path, urdf: Path, j: ET.Element) -> JointLimits:
    lim = j.find("limit")
    name = j.get("name")

    def get(k, d):
        return _urdf_number(toml, urdf, f"joint {name!r} limit {k}", lim.get(k, d)) if lim is not None else float(d)

    out = JointLimits(get("lower", -math.pi), get("upper", math.pi), get("velocity", 10.0), get("effort", 0.0))
    if out.lower > out.upper:
        raise _fail(toml, "urdf", f"{urdf.name}: joint {name!r} has lower limit {out.lower} > upper {out.upper}")
    return out


def _check_masses(toml: Path, urdf: Path, root: ET.Element) -> None:
    """Every link mass of the URDF finite and in [0, MAX_LINK_MASS] kg, their sum positive."""
    total = 0.0
    for link in root.findall("link"):
        m = link.find("inertial/mass")
        if m is None:
            continue
        v = _urdf_number(toml, urdf, f"link {link.get('name')!r} mass", m.get("value"))
        if not 0.0 <= v <= MAX_LINK_MASS:
            raise _fail(toml, "urdf", f"{urdf.name}: link {link.get('name')!r} mass {v} kg outside [0, {MAX_LINK_MASS}]")
        total += v
    if not total > 0:
        raise _fail(toml, "urdf", f"{urdf.name}: the links weigh nothing (no positive <inertial><mass>)")


def load_robot(name_or_path: str | Path) -> RobotSpec:
    """Load and validate a robot: a shipped name (``"biped12"``), a folder, or a ``robot.toml``.

    Raises :class:`ConfigError` with one line naming the file and the key at fault.
    """
    toml = find_robot_toml(name_or_path)
    raw = _read_toml(toml)
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise _fail(toml, sorted(unknown)[0], f"unknown key (allowed: {', '.join(sorted(_TOP_KEYS))})")
    name = raw.get("name", toml.parent.name)
    if not isinstance(name, str) or not name:
        raise _fail(toml, "name", f"must be a non-empty string, got {short_repr(name)}")

    # URDF and mesh folder
    u = raw.get("urdf")
    if isinstance(u, str):
        urdf_path, default_mesh = (toml.parent / u).resolve(), None
    elif isinstance(u, dict) and isinstance(u.get("package"), str) and isinstance(u.get("path"), str):
        try:
            share = package_data_dir(u["package"])
        except ConfigError as e:
            raise _fail(toml, "urdf.package", str(e)) from None
        urdf_path, default_mesh = share / u["path"], share.parent
    else:
        raise _fail(toml, "urdf", f'must be a path or {{package = "...", path = "..."}}, got {short_repr(u)}')
    if not urdf_path.is_file():
        raise _fail(toml, "urdf", f"URDF {urdf_path} not found")
    md = raw.get("mesh_dir")
    if md is not None and not isinstance(md, str):
        raise _fail(toml, "mesh_dir", f"must be a path string, got {short_repr(md)}")
    mesh_dir = (toml.parent / md).resolve() if md is not None else (default_mesh or urdf_path.parent)
    if not mesh_dir.is_dir():
        raise _fail(toml, "mesh_dir", f"folder {mesh_dir} not found")

    root = _parse_urdf(toml, urdf_path)
    _check_masses(toml, urdf_path, root)
    links = {e.get("name") for e in root.findall("link")}
    joints = {e.get("name"): e for e in root.findall("joint")}
    movable = {n for n, e in joints.items() if e.get("type") not in ("fixed", "floating", "planar")}

    # legs
    legs = _table(toml, "legs", raw.get("legs"))
    _only(toml, "legs", legs, ("left", "right"))
    leg_joints: list[str] = []
    for side in ("left", "right"):
        names = legs.get(side)
        if not isinstance(names, list) or len(names) != 6 or not all(isinstance(n, str) for n in names):
            raise _fail(toml, f"legs.{side}", f"must list 6 joint names ({', '.join(KINDS)}), got {short_repr(names)}")
        for n in names:
            if n not in movable:
                raise _fail(toml, f"legs.{side}", f"joint {n!r} is not a movable joint of {urdf_path.name}")
        leg_joints += names
    if len(set(leg_joints)) != 12:
        raise _fail(toml, "legs", "the 12 leg joints must be distinct")

    # locked and free joints: between them, exactly the movable joints that are not leg joints
    locked, free = {}, {}
    for table, out in (("locked", locked), ("free", free)):
        for n, a in _table(toml, table, raw.get(table, {})).items():
            if n not in movable or n in leg_joints or n in locked:
                raise _fail(toml, f"{table}.{n}", f"is not a non-leg movable joint of {urdf_path.name}"
                            + (" (it is locked)" if n in locked else ""))
            out[n] = _num(toml, f"{table}.{n}", a)
    rest = movable - set(leg_joints) - set(locked) - set(free)
    if rest:
        raise _fail(toml, "locked", f"joint {sorted(rest)[0]!r} is neither a leg joint, locked nor free ({len(rest)} such)")

    # frames
    ftab = _table(toml, "frames", raw.get("frames"))
    frames = {}
    for key in (*FRAME_KEYS, *(k for k in ftab if k not in FRAME_KEYS)):
        f = ftab.get(key)
        where = f"frames.{key}"
        if f is None:
            raise _fail(toml, where, "missing (an existing link, or {parent = link, xyz = [...], rpy = [...]})")
        if isinstance(f, str):
            parent, xyz, rpy = f, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        elif isinstance(f, dict) and isinstance(f.get("parent"), str):
            _only(toml, where, f, FRAME_TABLE_KEYS)
            parent = f["parent"]
            xyz = _vec(toml, where + ".xyz", f.get("xyz", [0, 0, 0]), 3)
            rpy = _vec(toml, where + ".rpy", f.get("rpy", [0, 0, 0]), 3)
        else:
            raise _fail(toml, where, f"must be a link name or a table with 'parent', got {short_repr(f)}")
        if parent not in links:
            raise _fail(toml, where, f"link {parent!r} not found in {urdf_path.name}")
        added = parent != key or xyz != (0.0, 0.0, 0.0) or rpy != (0.0, 0.0, 0.0)
        if added and key in links:
            raise _fail(toml, where, f"{urdf_path.name} already has a link {key!r}; name it directly")
        frames[key] = FrameSpec(key, parent, xyz, rpy, added)

    sole = _vec(toml, "sole_size", raw.get("sole_size"), 2)
    com_height = None if raw.get("com_height") is None else _num(toml, "com_height", raw.get("com_height"))
    if not (sole[0] > 0 and sole[1] > 0):
        raise _fail(toml, "sole_size", f"must be positive, got {list(sole)}")
    if com_height is not None and not com_height > 0:
        raise _fail(toml, "com_height", f"must be positive, got {com_height}")

    limits = {n: _urdf_limits(toml, urdf_path, joints[n]) for n in (*leg_joints, *free)}
    for n, a in free.items():
        if not limits[n].lower <= a <= limits[n].upper:
            raise _fail(toml, f"free.{n}", f"{a} outside the URDF limits [{limits[n].lower}, {limits[n].upper}]")
    standing = {n: 0.0 for n in leg_joints}
    for n, a in _table(toml, "standing", raw.get("standing", {})).items():
        if n not in standing:
            raise _fail(toml, f"standing.{n}", "is not a leg joint")
        standing[n] = _num(toml, f"standing.{n}", a)
        if not limits[n].lower <= standing[n] <= limits[n].upper:
            raise _fail(toml, f"standing.{n}", f"{standing[n]} outside the URDF limits [{limits[n].lower}, {limits[n].upper}]")

    actuators = _actuators(toml, _table(toml, "actuators", raw.get("actuators", {})), leg_joints, list(free), limits)
    spec = RobotSpec(name, toml, urdf_path, mesh_dir, tuple(leg_joints), frames, (sole[0], sole[1]), 0.0,
                     locked, standing, actuators, limits, robot_controller_table(toml, raw), *_mujoco_options(toml, raw),
                     free=free)
    return dataclasses.replace(spec, com_height=_checked_com_height(spec, com_height))


# largest disagreement (m) accepted between a robot.toml's com_height and its standing posture's CoM
COM_HEIGHT_TOLERANCE = 0.01


def _checked_com_height(spec: RobotSpec, given: float | None) -> float:
    """The standing posture's CoM height (:func:`standing_com_height`) when ``com_height`` is left
    out; the given value if it is within :data:`COM_HEIGHT_TOLERANCE` of it, else a ConfigError
    naming both numbers."""
    try:
        model = pin_model(spec)
        standing = standing_com_height(spec, model)
    except Exception as e:  # noqa: BLE001 - a URDF Pinocchio cannot build is the file's fault
        raise _fail(spec.toml_path, "urdf", f"Pinocchio cannot build {spec.urdf_path.name}: {e}") from None
    if given is None:
        return standing
    if abs(given - standing) > COM_HEIGHT_TOLERANCE:
        raise _fail(spec.toml_path, "com_height", f"{given} m disagrees with the standing posture's CoM height "
                    f"{standing:.4f} m by more than {COM_HEIGHT_TOLERANCE} m (leave it out to use the model's)")
    return given


def _mujoco_options(toml: Path, raw: dict) -> tuple[str, float]:
    """``[mujoco]``: ``cone`` (pyramidal | elliptic) and ``impratio`` (>= 1) of the plant's contacts."""
    tab = _table(toml, "mujoco", raw.get("mujoco", {}))
    for k in tab:
        if k not in ("cone", "impratio"):
            raise _fail(toml, f"mujoco.{k}", "unknown key (allowed: cone, impratio)")
    cone = tab.get("cone", "pyramidal")
    if cone not in CONES:
        raise _fail(toml, "mujoco.cone", f"must be one of {', '.join(CONES)}, got {short_repr(cone)}")
    imp = _num(toml, "mujoco.impratio", tab.get("impratio", 1.0))
    if not imp >= 1.0:
        raise _fail(toml, "mujoco.impratio", f"must be >= 1, got {imp}")
    return cone, imp


def _gain(toml, where: str, key: str, value) -> float:
    """A servo setting checked against :data:`ACTUATOR_RANGES`."""
    v = _num(toml, where, value)
    lo, hi, lo_open = ACTUATOR_RANGES[key]
    if v < lo or (lo_open and v == lo) or v > hi:
        raise _fail(toml, where, f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {v:g}")
    return v


def _actuators(toml, tab, leg_joints, free_joints, limits) -> dict[str, ActuatorSpec]:
    """Resolve a servo per actuated joint. Leg joints: defaults <- ``[actuators]`` <-
    ``[actuators.kind.<kind>]`` <- ``[actuators.joint.<name>]``; free joints: defaults <-
    ``[actuators.free]`` <- ``[actuators.joint.<name>]``. Without a ``force_limit``, the URDF effort."""
    defaults = {"kp": 3000.0, "kv": 100.0, "armature": 0.0, "damping": 0.0}
    base = dict(defaults)
    for k, v in tab.items():
        if k in ACTUATOR_KEYS:
            base[k] = _gain(toml, f"actuators.{k}", k, v)
        elif k not in ("kind", "joint", "free"):
            raise _fail(toml, f"actuators.{k}", f"unknown key (allowed: {', '.join(ACTUATOR_KEYS)}, kind, free, joint)")
    kinds = _table(toml, "actuators.kind", tab.get("kind", {}))
    per_joint = _table(toml, "actuators.joint", tab.get("joint", {}))
    for k in kinds:
        if k not in KINDS:
            raise _fail(toml, f"actuators.kind.{k}", f"unknown kind (allowed: {', '.join(KINDS)})")
    for n in per_joint:
        if n not in leg_joints and n not in free_joints:
            raise _fail(toml, f"actuators.joint.{n}", "is not a leg or free joint")
    groups = [(f"actuators.kind.{KINDS[i % 6]}", kinds.get(KINDS[i % 6], {})) for i in range(len(leg_joints))]
    groups += [("actuators.free", tab.get("free", {}))] * len(free_joints)
    out = {}
    for n, group in zip([*leg_joints, *free_joints], groups):
        vals = dict(base if n in leg_joints else defaults)
        for where, t in (group, (f"actuators.joint.{n}", per_joint.get(n, {}))):
            for k, v in _table(toml, where, t).items():
                if k not in ACTUATOR_KEYS:
                    raise _fail(toml, f"{where}.{k}", f"unknown key (allowed: {', '.join(ACTUATOR_KEYS)})")
                vals[k] = _gain(toml, f"{where}.{k}", k, v)
        if "force_limit" not in vals:
            if not limits[n].effort > 0:
                raise _fail(toml, f"actuators.joint.{n}.force_limit", "must be positive (the URDF has no effort limit)")
            vals["force_limit"] = _gain(toml, f"actuators.joint.{n}.force_limit (the URDF effort)", "force_limit",
                                        limits[n].effort)
        out[n] = ActuatorSpec(**vals)
    return out


# ---- URDF text ----------------------------------------------------------------------------------


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def urdf_text(spec: RobotSpec, resolve_meshes: bool = False) -> str:
    """The URDF as both models load it: locked joints fixed at their angle, missing frames added.

    A locked revolute joint becomes a fixed joint whose origin includes the rotation by its angle;
    a locked prismatic joint, the translation. A URDF root "floating" joint (and its empty parent
    link) is dropped: both models add their own free joint. Added frames are massless links on fixed joints named
    ``<frame>_fixed``. With ``resolve_meshes``, ``package://`` and relative mesh file names become
    absolute paths (for loaders without a package path, e.g. MuJoCo).
    """
    import pinocchio as pin

    root = _parse_urdf(spec.toml_path, spec.urdf_path)
    for j in root.findall("joint"):  # a URDF "world --floating--> pelvis" root: both models add their own
        if j.get("type") == "floating":
            parent = j.find("parent").get("link")
            root.remove(j)
            for link in root.findall("link"):
                if link.get("name") == parent and link.find("inertial") is None:
                    root.remove(link)
    for j in root.findall("joint"):
        name = j.get("name")
        if name not in spec.locked:
            continue
        o = j.find("origin")
        if o is None:
            o = ET.SubElement(j, "origin")
        xyz = np.array([float(x) for x in o.get("xyz", "0 0 0").split()])
        R = pin.rpy.rpyToMatrix(*[float(x) for x in o.get("rpy", "0 0 0").split()])
        ax = j.find("axis")
        axis = [float(x) for x in ax.get("xyz", "1 0 0").split()] if ax is not None else [1.0, 0.0, 0.0]
        if j.get("type") == "prismatic":
            xyz = xyz + R @ (np.asarray(axis) / np.linalg.norm(axis) * spec.locked[name])
        else:
            R = R @ pin.AngleAxis(spec.locked[name], np.asarray(axis, float) / np.linalg.norm(axis)).toRotationMatrix()
        o.set("xyz", _fmt(xyz))
        o.set("rpy", _fmt(pin.rpy.matrixToRpy(R)))
        j.set("type", "fixed")
        for tag in ("axis", "limit", "mimic", "dynamics", "safety_controller", "calibration"):
            for e in j.findall(tag):
                j.remove(e)
    for f in spec.frames.values():
        if f.added:
            ET.SubElement(root, "link", name=f.name)
            j = ET.SubElement(root, "joint", name=f"{f.name}_fixed", type="fixed")
            ET.SubElement(j, "parent", link=f.parent)
            ET.SubElement(j, "child", link=f.name)
            ET.SubElement(j, "origin", xyz=_fmt(f.xyz), rpy=_fmt(f.rpy))
    if resolve_meshes:
        for m in root.iter("mesh"):
            fn = m.get("filename", "")
            if fn.startswith("package://"):
                m.set("filename", str(spec.mesh_dir / fn[len("package://"):]))
            elif not fn.startswith("/"):
                m.set("filename", str(spec.urdf_path.parent / fn))
    return ET.tostring(root, encoding="unicode")


# ---- PlaCo / Pinocchio --------------------------------------------------------------------------


# PlaCo's HumanoidRobot warns on stderr when a robot lacks its head frames (for camera_look_at) or
# "trunk" + "left_hip_yaw" frames (for dist_y_trunk_foot, which nothing in PlaCo reads): neither is
# used here, and a newcomer's first run should not start with a WARNING.
_HARMLESS = ("Can't find head frames in the model", "Can't find trunk frames in the model")


@contextlib.contextmanager
def _quiet_placo_warnings():
    """Run a block with the process's stderr (fd 2, where PlaCo's C++ writes) captured, then pass
    on every line except PlaCo's harmless missing-frame warnings (:data:`_HARMLESS`)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            rest = [line for line in tmp.read().decode(errors="replace").splitlines(keepends=True)
                    if not any(h in line for h in _HARMLESS)]
            if rest:
                sys.stderr.write("".join(rest))


def build_placo(spec: RobotSpec, collisions: bool = False):
    """``placo.HumanoidRobot`` of ``spec`` in its standing posture, soles flat on z = 0.

    The floating base is placed so that the left sole is level (world-aligned) at z = 0 and the
    midpoint of the two sole centres is at x = y = 0. Raises ConfigError if the standing posture
    does not put both soles level on the ground (within 2 mm / 0.02 rad).
    """
    import placo

    flags = 0 if collisions else placo.Flags.ignore_collisions
    with _quiet_placo_warnings():
        robot = placo.HumanoidRobot(str(spec.mesh_dir), flags, urdf_text(spec))
    for n, a in (*spec.standing.items(), *spec.free.items()):
        robot.set_joint(n, a)
    robot.update_kinematics()
    T_lr = np.linalg.inv(robot.get_T_world_frame("left_foot")) @ robot.get_T_world_frame("right_foot")
    T = np.eye(4)
    T[:2, 3] = -0.5 * T_lr[:2, 3]
    robot.set_T_world_frame("left_foot", T)
    robot.update_kinematics()
    Tr = robot.get_T_world_frame("right_foot")
    if abs(Tr[2, 3]) > 2e-3 or Tr[2, 2] < math.cos(0.02):
        raise _fail(spec.toml_path, "standing", f"the right sole is not level with the left one (z {Tr[2, 3]:.4f} m)")
    return robot


def pin_model(spec: RobotSpec):
    """Plain ``pinocchio.Model`` with a free-flyer root, from :func:`urdf_text` (no meshes)."""
    import pinocchio as pin

    return pin.buildModelFromXML(urdf_text(spec), pin.JointModelFreeFlyer())


def standing_q(spec: RobotSpec, model) -> np.ndarray:
    """The standing posture of ``spec`` as a configuration of its Pinocchio ``model`` (base at the origin)."""
    import pinocchio as pin

    q = pin.neutral(model)
    for n, a in (*spec.standing.items(), *spec.free.items()):
        q[model.joints[model.getJointId(n)].idx_q] = a
    return q


def leg_lengths(spec: RobotSpec, model=None) -> tuple[float, float]:
    """(thigh, shank) in m: distance hip-pitch -> knee and knee -> ankle-pitch joint origins."""
    import pinocchio as pin

    model = model if model is not None else pin_model(spec)
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    p = [data.oMi[model.getJointId(spec.leg_joints[i])].translation for i in (2, 3, 4)]
    return float(np.linalg.norm(p[1] - p[0])), float(np.linalg.norm(p[2] - p[1]))


def standing_com_height(spec: RobotSpec, model=None) -> float:
    """CoM height above the mean sole height at the standing posture (m)."""
    import pinocchio as pin

    model = model if model is not None else pin_model(spec)
    data = model.createData()
    q = standing_q(spec, model)
    c = pin.centerOfMass(model, data, q)
    pin.updateFramePlacements(model, data)
    z = np.mean([data.oMf[model.getFrameId(f)].translation[2] for f in ("left_foot", "right_foot")])
    return float(c[2] - z)


# ---- what the model derives: the CoP realisation's gains (formulas in wbc_dcm.cop_realisation) ----------


def ankle_axes(spec, model) -> dict:
    """Side -> ``J`` (2, 2): the CoP shift (sole frame x, y) per unit ankle (pitch, roll) torque over
    the sole's load, from the ankle joint axes of the Pinocchio ``model`` in its sole frame at the
    standing posture (``Delta p_x = a_y tau / f_z``, ``Delta p_y = -a_x tau / f_z`` for an axis ``a``)."""
    import pinocchio as pin

    data = model.createData()
    q = standing_q(spec, model)
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    out = {}
    for side in Side:
        R_sole = data.oMf[model.getFrameId(side.frame)].rotation
        cols = []
        for kind in ("ankle_pitch", "ankle_roll"):
            name = spec.leg_joints[6 * side.index + KINDS.index(kind)]
            jid = model.getJointId(name)
            axis = R_sole.T @ data.oMi[jid].rotation @ _joint_axis(model.joints[jid])
            cols.append((axis[1], -axis[0]))
        out[side] = np.array(cols).T
    return out


def _joint_axis(joint) -> np.ndarray:
    """The rotation axis (3,) of a revolute Pinocchio joint model, in its own frame."""
    kind = joint.shortname()
    axes = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}
    if kind in axes:
        return np.array(axes[kind])
    if kind == "JointModelRevoluteUnaligned":
        return np.asarray(joint.extract().axis, dtype=float)
    raise ValueError(f"ankle joint of kind {kind} is not a revolute joint")


def robot_gains(spec, cfg=None) -> dict:
    """Every gain of the CoP realisation for a robot, from its model (the module docstring's
    formulas): ``omega`` (1/s), ``cop_gain`` (kappa), ``compliance_ff``, the CoP loop's
    ``bandwidth`` (rad/s) and ``limit`` (its authority on each ankle offset, rad) and the legs'
    vertical ``leg_stiffness`` (N/m); ``cfg``: a
    :class:`~wbc_dcm.config.ControllerConfig` whose numbers replace the ``"auto"`` ones (default:
    the robot's own ``[controller]`` table over the defaults)."""
    import pinocchio as pin

    from .config import ControllerConfig, build

    if cfg is None:
        cfg = build(ControllerConfig, spec.controller, "controller.")
    model = pin_model(spec)
    kp = spec.actuators[spec.leg_joints[KINDS.index("ankle_pitch")]].kp
    gains = model_gains(cfg, float(pin.computeTotalMass(model)), spec.com_height, kp, spec.sole_size[0])
    return {"omega": float(np.sqrt(GRAVITY / spec.com_height)), **gains, "leg_stiffness": leg_stiffness(spec, model)}


def leg_stiffness(spec, model) -> float:
    """Vertical stiffness (N/m) of one leg on its servos at the standing posture: the sole's
    vertical compliance ``e_z^T J K^-1 J^T e_z`` inverted (``J``: the sole position's Jacobian in
    the leg joints, ``K``: their servo stiffnesses)."""
    import pinocchio as pin

    data = model.createData()
    q = standing_q(spec, model)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    J = pin.getFrameJacobian(model, data, model.getFrameId(Side.LEFT.frame), pin.LOCAL_WORLD_ALIGNED)[:3]
    legs = spec.leg_joints[:6]
    cols = [model.joints[model.getJointId(n)].idx_v for n in legs]
    kp = np.array([spec.actuators[n].kp for n in legs])
    compliance = J[:, cols] @ np.diag(1.0 / kp) @ J[:, cols].T
    return float(1.0 / compliance[2, 2])


def robots_report(robots: list | None = None) -> str:
    """Table of the shipped robots (or of ``robots``: names or paths): name, DoF, mass, thigh and
    shank, the nominal and standing CoM heights, the CoP realisation's gains as the robot runs them
    (each derived from the model unless its ``[controller]`` table sets it: see
    :func:`robot_gains`) and the plant's friction cone / impratio.

    Loads and validates every ``robot.toml`` (raises ConfigError on a bad one).
    """
    import pinocchio as pin

    rows = [("robot", "DoF", "mass kg", "thigh m", "shank m", "com_height m", "standing CoM m", "cop_gain",
             "compliance_ff", "CoP loop rad/s", "CoP loop limit mrad", "leg kN/m", "contact")]
    for which in robots or list_robots():
        spec = load_robot(which)
        model = pin_model(spec)
        thigh, shank = leg_lengths(spec, model)
        g = robot_gains(spec)
        rows.append((spec.name, str(model.nv - 6), f"{pin.computeTotalMass(model):.2f}", f"{thigh:.3f}",
                     f"{shank:.3f}", f"{spec.com_height:.3f}", f"{standing_com_height(spec, model):.4f}",
                     f"{g['cop_gain']:.2f}", f"{g['compliance_ff']:.3f}", f"{g['bandwidth']:.1f}",
                     f"{g['limit'] * 1e3:.1f}", f"{g['leg_stiffness'] / 1e3:.0f}", f"{spec.cone} {spec.impratio:g}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


# ---- MuJoCo <-> Pinocchio state conventions (the one place) --------------------------------------


def wxyz_to_xyzw(q) -> np.ndarray:
    """MuJoCo quaternion ``[w x y z]`` -> Pinocchio/Eigen ``[x y z w]``."""
    q = np.asarray(q, float)
    return np.array([q[1], q[2], q[3], q[0]])


def xyzw_to_wxyz(q) -> np.ndarray:
    """Pinocchio/Eigen quaternion ``[x y z w]`` -> MuJoCo ``[w x y z]``."""
    q = np.asarray(q, float)
    return np.array([q[3], q[0], q[1], q[2]])


@dataclass(frozen=True)
class JointMap:
    """Maps a MuJoCo state (free joint first) to a Pinocchio one and back, joints by name.

    Free joint: MuJoCo ``qpos[:7] = [p, qw qx qy qz]``, ``qvel[:6] = [v (world), w (body)]``;
    Pinocchio ``q[:7] = [p, qx qy qz qw]``, ``v[:6] = [v (body), w (body)]``.
    """

    names: tuple[str, ...]
    mj_q: np.ndarray  # qpos address of each named joint
    mj_v: np.ndarray  # qvel (dof) address
    pin_q: np.ndarray  # Pinocchio idx_q
    pin_v: np.ndarray  # Pinocchio idx_v
    mj_nq: int
    mj_nv: int
    pin_nq: int
    pin_nv: int

    @classmethod
    def build(cls, names, mj_qpos_adr: dict, mj_dof_adr: dict, mj_nq: int, mj_nv: int, model) -> "JointMap":
        """``mj_*_adr``: joint name -> address in MuJoCo; ``model``: ``pinocchio.Model``."""
        ids = [model.getJointId(n) for n in names]
        if any(i >= model.njoints for i in ids):
            raise ConfigError(f"joint {names[ids.index(max(ids))]!r} missing from the Pinocchio model")
        return cls(tuple(names), np.array([mj_qpos_adr[n] for n in names]), np.array([mj_dof_adr[n] for n in names]),
                   np.array([model.joints[i].idx_q for i in ids]), np.array([model.joints[i].idx_v for i in ids]),
                   mj_nq, mj_nv, model.nq, model.nv)

    def mj_qpos_to_pin_q(self, qpos) -> np.ndarray:
        qpos = np.asarray(qpos, float)
        q = np.zeros(self.pin_nq)
        q[:3], q[3:7] = qpos[:3], wxyz_to_xyzw(qpos[3:7])
        q[self.pin_q] = qpos[self.mj_q]
        return q

    def pin_q_to_mj_qpos(self, q) -> np.ndarray:
        q = np.asarray(q, float)
        qpos = np.zeros(self.mj_nq)
        qpos[:3], qpos[3:7] = q[:3], xyzw_to_wxyz(q[3:7])
        qpos[self.mj_q] = q[self.pin_q]
        return qpos

    def mj_qvel_to_pin_v(self, qpos, qvel) -> np.ndarray:
        import pinocchio as pin

        qvel = np.asarray(qvel, float)
        R = pin.Quaternion(wxyz_to_xyzw(np.asarray(qpos, float)[3:7])).normalized().toRotationMatrix()
        v = np.zeros(self.pin_nv)
        v[:3], v[3:6] = R.T @ qvel[:3], qvel[3:6]
        v[self.pin_v] = qvel[self.mj_v]
        return v

    def pin_v_to_mj_qvel(self, q, v) -> np.ndarray:
        import pinocchio as pin

        v = np.asarray(v, float)
        R = pin.Quaternion(np.asarray(q, float)[3:7]).normalized().toRotationMatrix()
        qvel = np.zeros(self.mj_nv)
        qvel[:3], qvel[3:6] = R @ v[:3], v[3:6]
        qvel[self.mj_v] = v[self.pin_v]
        return qvel
