"""The MuJoCo physics model of a robot, built from the same URDF + ``robot.toml`` as the controller.

:func:`build_model` loads :func:`wbc_dcm.robot.urdf_text` (locked joints already fixed, sole and
trunk frames added) through ``mujoco.MjSpec`` with ``fusestatic="false"`` (frame bodies survive) and
``discardvisual="false"``, then adds:

- a free joint on the root body (``qpos[:7] = [x y z qw qx qy qz]``, ``qvel[:6]`` = world linear,
  body angular velocity; convert with :class:`wbc_dcm.robot.JointMap`);
- the ground: a floor plane at z = 0, a heightfield (a ``terrain`` grid), or one box per tread
  (a :class:`wbc_dcm.terrain.Steps`: exact vertical risers);
- a box geom on each sole frame body whose bottom face is exactly the ``sole_size`` rectangle at the
  sole frame (z = 0 of ``left_foot`` / ``right_foot``): the sole's collision geom on a plane and on
  treads. On a heightfield the sole collides through a grid of small spheres instead (bottoms on
  the same rectangle, corners included; the box stays as its visual): MuJoCo makes one contact per
  heightfield prism a geom penetrates, at most ``mjMAXCONPAIR`` = 50 per pair, taken in row order.
  A 0.22 x 0.12 m box on 2 cm cells covers about 130 prisms, so standing flat it kept the 50 of its
  -y strip only (contacts at y -0.052..-0.015 m of a +-0.06 m sole, measured; the soles sank
  unequally, one CoP 44 mm off centre), and walking it averaged 58 contacts and 234 constraint
  rows. The sphere grid touches the whole rectangle with about 2 contacts a sphere (14 contacts,
  58 rows walking; physics 3.5x faster a step) and stands like the box on a plane. The feet's other
  collision geoms are disabled;
- contact filtering: soles collide with the floor and with each other; every other collision geom
  collides with the floor only (so a fall is detectable as a non-foot contact, see
  :meth:`MjRobot.non_foot_floor_contacts`), never with the robot itself;
- one position servo per actuated joint, in ``spec.joints`` order (the 12 leg joints, then the
  ``[free]`` ones): torque = kp (ctrl - q) - kv qdot, clipped to +-force_limit (N m); joint
  armature and damping from ``robot.toml``;
- sensors: site ``imu`` on the trunk frame with ``imu_gyro`` (rad/s, site frame), ``imu_acc``
  (m/s^2, site frame, includes -gravity: reads +9.81 z at rest) and ``imu_quat`` (world, wxyz);
  sites ``left_foot_ft`` / ``right_foot_ft`` at the sole centres with ``<side>_foot_force`` (N) and
  ``<side>_foot_torque`` (N m) in the sole frame, about the sole centre. Sign (measured): standing
  still, ``force[2]`` ~ -m g / 2, i.e. the ground reaction wrench on the foot is minus the reading.
- ``implicitfast`` integrator, ``timestep`` 0.001 s; the friction cone and ``impratio`` of the
  robot's ``[mujoco]`` table (default pyramidal, 1: MuJoCo's own defaults). An elliptic cone with
  impratio > 1 makes friction stiffer than the normal force, so loaded soles creep less.

Locked joints (Talos upper body) are removed rather than held by stiff servos or equality
constraints: the controller's Pinocchio model is then exactly the plant's, the state is 18-DoF on
both sides (plus the free joints), and no stiff locking dynamics cost step time or compliance.

Every URDF link and every ``robot.toml`` frame is a body of the same name whose frame is the
link's: :meth:`MjRobot.frame_pose` reads the true pose of any of them (e.g. the ``left_hand`` frame
a task acts on), the same frame the task stack's Pinocchio model names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from .errors import ConfigError
from .robot import JointMap, RobotSpec, urdf_text

TIMESTEP = 0.001
SOLE_THICKNESS = 0.01  # m; the sole box spans z in [0, SOLE_THICKNESS] of the foot frame
SOLE_FRICTION = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling
# the sole on a heightfield: SOLE_GRID (along the sole's x, y) spheres of SOLE_SPHERE_RADIUS whose
# lowest points lie on the sole rectangle, evenly spaced from corner to corner (see the module docstring)
# 3 x 3: over random sole placements on seeds 1-16 the ground rises at most 3.1 mm (correlation
# 0.4 m; 6.7 mm at 0.2 m) above the surface the spheres span, against 8.7 (19) mm with the 4
# corners alone; terrain seeds 1-16 walked 14 of 16 with it, 13 with the corners (the box: 13)
SOLE_GRID = (3, 3)
SOLE_SPHERE_RADIUS = 0.005  # m: well under a 2 cm cell (2 prisms touched a sphere on flat cells)
TERRAIN_BASE = 0.1  # m, depth of the heightfield's base / the tread boxes below the lowest ground
_FLOOR, _SOLE, _BODY = 1, 2, 4  # contype bits
_MUJOCO_MESH_FILES = (".stl", ".obj", ".msh")  # mesh files MuJoCo decodes itself


@dataclass
class MjRobot:
    """A compiled MuJoCo model plus the name maps the plant and the tests need."""

    model: mujoco.MjModel
    spec: RobotSpec
    joint_names: tuple[str, ...]  # actuated joints = actuator order = spec.joints (legs, then free)
    qpos_adr: dict[str, int]  # joint name -> qpos address
    dof_adr: dict[str, int]  # joint name -> qvel address
    sensor_adr: dict[str, tuple[int, int]]  # sensor name -> (sensordata address, dimension)
    sole_geom_ids: dict[str, int]  # "left_foot" / "right_foot" -> sole box geom id
    foot_body_ids: dict[str, frozenset[int]]  # side -> bodies from the ankle-roll link down
    frame_body_ids: dict[str, int]  # robot.toml frame ("trunk", "left_foot", ...) -> body id
    floor_geom_id: int  # the plane, the heightfield, or the first tread
    site_ids: dict[str, int] = field(default_factory=dict)
    ground_geom_ids: frozenset[int] = frozenset()  # every ground geom (the treads of steps)
    sole_contact_geom_ids: dict[str, tuple[int, ...]] = field(default_factory=dict)  # side -> colliding sole geoms

    @property
    def all_foot_body_ids(self) -> frozenset[int]:
        return self.foot_body_ids["left_foot"] | self.foot_body_ids["right_foot"]

    def body_id(self, name: str) -> int:
        """Id of the body of a frame or URDF link (ConfigError if the model has none)."""
        b = self.frame_body_ids.get(name)
        if b is None:
            b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise ConfigError(f"{self.spec.name}: no body or frame {name!r} in the MuJoCo model")
        return b

    def frame_pose(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """True world pose ``T_world_frame`` (4, 4) of a frame or URDF link (after ``mj_forward`` or
        a step: ``xpos`` / ``xmat`` of its body)."""
        b = self.body_id(name)
        T = np.eye(4)
        T[:3, :3] = data.xmat[b].reshape(3, 3)
        T[:3, 3] = data.xpos[b]
        return T

    def sensor(self, data: mujoco.MjData, name: str) -> np.ndarray:
        adr, dim = self.sensor_adr[name]
        return data.sensordata[adr : adr + dim].copy()

    def joint_map(self, pin_model) -> JointMap:
        """Name-based map between this model's qpos/qvel and a Pinocchio model's q/v."""
        return JointMap.build(self.joint_names, self.qpos_adr, self.dof_adr, self.model.nq, self.model.nv, pin_model)

    def non_foot_floor_contacts(self, data: mujoco.MjData) -> list[int]:
        """Body ids (not feet) currently touching the floor: a fall."""
        feet = self.all_foot_body_ids
        out = []
        for c in data.contact[: data.ncon]:
            for g, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                b = int(self.model.geom_bodyid[g])
                if other in self.ground_geom_ids and b not in feet and b != 0:
                    out.append(b)
        return out


def _add_terrain(mjs: mujoco.MjSpec, terrain) -> None:
    """The ground of ``terrain``: one box per tread if it has ``treads()`` (steps), else a
    heightfield of ``terrain.heights[i, j]`` (m) at ``(x0 + j cell, y0 + i cell)``, rows along y."""
    h = np.asarray(terrain.heights, float)
    ny, nx = h.shape
    x0, y0 = terrain.origin
    rx, ry = 0.5 * (nx - 1) * terrain.cell, 0.5 * (ny - 1) * terrain.cell
    ground = dict(contype=_FLOOR, conaffinity=_SOLE | _BODY)
    if hasattr(terrain, "treads"):
        treads = np.asarray(terrain.treads(), float)
        bottom = float(treads[:, 2].min()) - TERRAIN_BASE
        for k, (xa, xb, z) in enumerate(treads):
            mjs.worldbody.add_geom(name="floor" if k == 0 else f"tread_{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                                   size=[0.5 * (xb - xa), ry, 0.5 * (z - bottom)],
                                   pos=[0.5 * (xa + xb), y0 + ry, 0.5 * (z + bottom)], **ground)
        return
    hmin, span = float(h.min()), max(float(h.max() - h.min()), 1e-6)
    mjs.add_hfield(name="terrain", size=[rx, ry, span, TERRAIN_BASE], nrow=ny, ncol=nx,
                   userdata=((h - hmin) / span).ravel().tolist())
    mjs.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                           pos=[x0 + rx, y0 + ry, hmin], **ground)


def _add_sole(body, side: str, size: tuple[float, float], spheres: bool) -> None:
    """The sole box of ``side`` (colliding unless ``spheres``) and, with ``spheres``, the
    ``SOLE_GRID`` of colliding spheres on its bottom rectangle (see the module docstring)."""
    L, W = size
    contact = dict(contype=_SOLE, conaffinity=_SOLE | _FLOOR, condim=3, friction=list(SOLE_FRICTION))
    box = contact if not spheres else dict(contype=0, conaffinity=0)
    body.add_geom(name=f"{side}_sole", type=mujoco.mjtGeom.mjGEOM_BOX, size=[L / 2, W / 2, SOLE_THICKNESS / 2],
                  pos=[0, 0, SOLE_THICKNESS / 2], rgba=[0.2, 0.6, 0.2, 1], **box)
    if spheres:
        r = SOLE_SPHERE_RADIUS
        for i, x in enumerate(np.linspace(-L / 2, L / 2, SOLE_GRID[0])):
            for j, y in enumerate(np.linspace(-W / 2, W / 2, SOLE_GRID[1])):
                body.add_geom(name=f"{side}_sole_{i}_{j}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0],
                              pos=[x, y, r], rgba=[0.2, 0.6, 0.2, 1], **contact)


def build_spec(spec: RobotSpec, terrain=None) -> mujoco.MjSpec:
    """The editable ``mujoco.MjSpec`` (before compilation); see the module docstring."""
    text = urdf_text(spec, resolve_meshes=True)
    opts = '<mujoco><compiler fusestatic="false" discardvisual="false" strippath="false"/></mujoco>'
    i = text.index(">", text.index("<robot")) + 1
    mjs = mujoco.MjSpec.from_string(text[:i] + opts + text[i:])
    for mesh in mjs.meshes:
        if Path(mesh.file).suffix.lower() not in _MUJOCO_MESH_FILES:
            mesh.uservert, mesh.file = _mesh_vertices(mesh.file), ""
    mjs.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    # a body whose URDF inertia breaks the triangle inequality (A + B >= C) gets the least diagonal
    # added that fixes it: Romeo's RShoulderYawLink (locked arm); biped12's and Talos's are unchanged
    mjs.compiler.balanceinertia = True
    mjs.option.timestep = TIMESTEP
    mjs.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    mjs.option.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if spec.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    mjs.option.impratio = spec.impratio

    root = mjs.worldbody.first_body()
    root.add_freejoint(name="root")
    # feet: every body from the ankle-roll joint's child down
    ankle_child = {side: mjs.joint(spec.leg_joints[i]).parent for side, i in (("left_foot", 5), ("right_foot", 11))}
    foot_bodies = {side: _subtree(b) for side, b in ankle_child.items()}
    foot_names = {b.name for bs in foot_bodies.values() for b in bs}
    for g in mjs.geoms:
        if g.contype == 0 and g.conaffinity == 0:
            continue  # visual geom
        if g.parent.name in foot_names:
            g.contype, g.conaffinity = 0, 0
        else:
            g.contype, g.conaffinity = _BODY, 0
    if terrain is None:  # after the loop above, which would re-filter it
        mjs.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                               contype=_FLOOR, conaffinity=_SOLE | _BODY)
    else:
        _add_terrain(mjs, terrain)
    on_hfield = terrain is not None and not hasattr(terrain, "treads")
    for side in ("left_foot", "right_foot"):
        b = mjs.body(side)
        _add_sole(b, side, spec.sole_size, spheres=on_hfield)
        b.add_site(name=f"{side}_ft", pos=[0, 0, 0])
    mjs.body("trunk").add_site(name="imu", pos=[0, 0, 0])

    for n in spec.joints:
        a, j = spec.actuators[n], mjs.joint(n)
        j.armature, j.frictionloss = a.armature, 0.0
        j.damping = [a.damping, 0.0, 0.0]  # MuJoCo 4: damping polynomial, linear term first
        j.actfrcrange = [-a.force_limit, a.force_limit]
        act = mjs.add_actuator(name=n, target=n, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = a.kp
        act.biasprm[:3] = [0.0, -a.kp, -a.kv]
        act.forcelimited, act.forcerange = mujoco.mjtLimited.mjLIMITED_TRUE, [-a.force_limit, a.force_limit]
        act.ctrllimited, act.ctrlrange = mujoco.mjtLimited.mjLIMITED_TRUE, list(j.range)

    S, O = mujoco.mjtSensor, mujoco.mjtObj.mjOBJ_SITE
    for name, kind, site in (("imu_gyro", S.mjSENS_GYRO, "imu"), ("imu_acc", S.mjSENS_ACCELEROMETER, "imu"),
                             ("imu_quat", S.mjSENS_FRAMEQUAT, "imu"),
                             ("left_foot_force", S.mjSENS_FORCE, "left_foot_ft"), ("left_foot_torque", S.mjSENS_TORQUE, "left_foot_ft"),
                             ("right_foot_force", S.mjSENS_FORCE, "right_foot_ft"), ("right_foot_torque", S.mjSENS_TORQUE, "right_foot_ft")):
        mjs.add_sensor(name=name, type=kind, objtype=O, objname=site)
    return mjs


def _mesh_vertices(path: str) -> list[float]:
    """Vertices (m, flat) of a mesh file MuJoCo cannot decode (COLLADA ``.dae``, as the iCub and
    Romeo URDFs of example-robot-data use), read with coal's mesh loader (assimp, which Pinocchio
    loads these meshes with too). MuJoCo collides with their convex hull either way."""
    import coal

    try:
        bvh = coal.MeshLoader().load(path, np.ones(3))
    except Exception as e:  # noqa: BLE001 - a mesh the URDF names but nothing can read
        raise ConfigError(f"mesh {path}: cannot read it: {e}") from None
    return np.asarray(bvh.vertices(), float).ravel().tolist()


def _subtree(body) -> list:
    out, stack = [], [body]
    while stack:
        b = stack.pop()
        out.append(b)
        stack.extend(b.bodies)
    return out


def build_model(spec: RobotSpec, terrain=None) -> MjRobot:
    """Compile the MuJoCo model of ``spec`` (floor plane, or ``terrain`` heightfield).

    ``terrain``: any object with ``heights`` (ny, nx) array (m), ``cell`` (m) and ``origin``
    ``(x0, y0)`` of sample ``[0, 0]``; sample ``[i, j]`` lies at ``(x0 + j cell, y0 + i cell)``.
    """
    mjs = build_spec(spec, terrain)
    m = mjs.compile()
    J = mujoco.mjtObj
    jid = {n: mujoco.mj_name2id(m, J.mjOBJ_JOINT, n) for n in spec.joints}
    sensors = {m.sensor(i).name: (int(m.sensor_adr[i]), int(m.sensor_dim[i])) for i in range(m.nsensor)}
    feet = {}
    for side, k in (("left_foot", 5), ("right_foot", 11)):
        top = int(m.jnt_bodyid[jid[spec.leg_joints[k]]])
        feet[side] = frozenset(b for b in range(m.nbody) if _is_descendant(m, b, top))
    feet_frame = {s: mujoco.mj_name2id(m, J.mjOBJ_BODY, s) for s in ("left_foot", "right_foot")}
    return MjRobot(
        model=m, spec=spec, joint_names=spec.joints,
        qpos_adr={n: int(m.jnt_qposadr[i]) for n, i in jid.items()},
        dof_adr={n: int(m.jnt_dofadr[i]) for n, i in jid.items()},
        sensor_adr=sensors,
        sole_geom_ids={s: mujoco.mj_name2id(m, J.mjOBJ_GEOM, f"{s}_sole") for s in ("left_foot", "right_foot")},
        foot_body_ids=feet,
        frame_body_ids={f: mujoco.mj_name2id(m, J.mjOBJ_BODY, f) for f in spec.frames},
        floor_geom_id=mujoco.mj_name2id(m, J.mjOBJ_GEOM, "floor"),
        site_ids={s: mujoco.mj_name2id(m, J.mjOBJ_SITE, s) for s in ("imu", "left_foot_ft", "right_foot_ft")},
        ground_geom_ids=frozenset(g for g in range(m.ngeom) if m.geom_bodyid[g] == 0 and m.geom_contype[g] & _FLOOR),
        sole_contact_geom_ids={s: tuple(g for g in range(m.ngeom) if m.geom_bodyid[g] == feet_frame[s]
                                        and m.geom_contype[g] & _SOLE) for s in feet_frame},
    )


def _is_descendant(m: mujoco.MjModel, b: int, top: int) -> bool:
    while b > 0:
        if b == top:
            return True
        b = int(m.body_parentid[b])
    return False
