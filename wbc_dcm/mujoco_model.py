"""The MuJoCo physics model of a robot, built from the same URDF + ``robot.toml`` as the controller.

:func:`build_model` loads :func:`wbc_dcm.robot.urdf_text` (locked joints already fixed, sole and
trunk frames added) through ``mujoco.MjSpec`` with ``fusestatic="false"`` (frame bodies survive) and
``discardvisual="false"``, then adds:

- a free joint on the root body (``qpos[:7] = [x y z qw qx qy qz]``, ``qvel[:6]`` = world linear,
  body angular velocity; convert with :class:`wbc_dcm.robot.JointMap`);
- a floor plane at z = 0, or a heightfield (``terrain``);
- a box collision geom on each sole frame body whose bottom face is exactly the ``sole_size``
  rectangle at the sole frame (z = 0 of ``left_foot`` / ``right_foot``); the feet's other collision
  geoms are disabled;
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

import mujoco
import numpy as np

from .errors import ConfigError
from .robot import JointMap, RobotSpec, urdf_text

TIMESTEP = 0.001
SOLE_THICKNESS = 0.01  # m; the sole box spans z in [0, SOLE_THICKNESS] of the foot frame
_FLOOR, _SOLE, _BODY = 1, 2, 4  # contype bits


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
    floor_geom_id: int
    site_ids: dict[str, int] = field(default_factory=dict)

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
                if other == self.floor_geom_id and b not in feet and b != 0:
                    out.append(b)
        return out


def _add_terrain(mjs: mujoco.MjSpec, terrain) -> None:
    """Heightfield: ``terrain.heights[i, j]`` (m) at ``(x0 + j cell, y0 + i cell)``, rows along y."""
    h = np.asarray(terrain.heights, float)
    ny, nx = h.shape
    x0, y0 = terrain.origin
    hmin, span = float(h.min()), max(float(h.max() - h.min()), 1e-6)
    rx, ry = 0.5 * (nx - 1) * terrain.cell, 0.5 * (ny - 1) * terrain.cell
    mjs.add_hfield(name="terrain", size=[rx, ry, span, 0.1], nrow=ny, ncol=nx,
                   userdata=((h - hmin) / span).ravel().tolist())
    mjs.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                           pos=[x0 + rx, y0 + ry, hmin], contype=_FLOOR, conaffinity=_SOLE | _BODY)


def build_spec(spec: RobotSpec, terrain=None) -> mujoco.MjSpec:
    """The editable ``mujoco.MjSpec`` (before compilation); see the module docstring."""
    text = urdf_text(spec, resolve_meshes=True)
    opts = '<mujoco><compiler fusestatic="false" discardvisual="false" strippath="false"/></mujoco>'
    i = text.index(">", text.index("<robot")) + 1
    mjs = mujoco.MjSpec.from_string(text[:i] + opts + text[i:])
    mjs.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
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
    L, W = spec.sole_size
    for side in ("left_foot", "right_foot"):
        b = mjs.body(side)
        b.add_geom(name=f"{side}_sole", type=mujoco.mjtGeom.mjGEOM_BOX, size=[L / 2, W / 2, SOLE_THICKNESS / 2],
                   pos=[0, 0, SOLE_THICKNESS / 2], contype=_SOLE, conaffinity=_SOLE | _FLOOR, condim=3,
                   friction=[1.0, 0.005, 0.0001], rgba=[0.2, 0.6, 0.2, 1])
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
    )


def _is_descendant(m: mujoco.MjModel, b: int, top: int) -> bool:
    while b > 0:
        if b == top:
            return True
        b = int(m.body_parentid[b])
    return False
