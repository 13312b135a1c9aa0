"""Live 3-D view of a walk in the browser (Meshcat), and the scene recorded for an HTML replay.

>>> from wbc_dcm.robot import load_robot
>>> from wbc_dcm.viz.viewer import Viewer
>>> with Viewer(load_robot("biped12")) as v:          # server on 127.0.0.1, first free port >= 7000
...     print(v.url)                                   # http://127.0.0.1:7000/static/
...     v.display(q)                                   # a Pinocchio configuration (free flyer first)
...     v.markers(dcm_ref=[0.1, 0.0], com=[0.0, 0.0, 0.78])
...     v.point("my target", [0.3, 0.1, 0.05], color=0x00ff00)

What is drawn (Meshcat path ``/meshcat/...``; the name of each marker carries its legend):

=====================================  =================================================================
``robot/<geometry>``                   the robot's visual geometry (Pinocchio, primitives or meshes),
                                       translucent, left links blue-grey, right links sand
``markers/DCM reference (orange)``     sphere 3.2 cm, translucent, on the ground
``markers/DCM estimated (purple)``     sphere 2 cm
``markers/DCM true (red)``             sphere 2.6 cm
``markers/CoP reference (cyan disc)``  disc 3.5 cm radius
``markers/CoP measured (blue disc)``   disc 2.2 cm radius (hidden while airborne: NaN)
``markers/CoM (yellow)``               sphere 3 cm at the CoM
``markers/CoM ground projection (yellow disc)``
``markers/DCM trail 1 s (red dots)``   12 dots, the last second of the true DCM
``markers/CoM trail 1 s (yellow dots)``
``markers/footsteps planned (white)``  sole-size outlines (wireframe) (``footsteps_planned``)
``markers/footsteps executed (green)`` sole-size plates at the touchdowns (``footsteps_executed``)
``markers/support polygon (black)``    edges of the current support polygon
``markers/push force (pink arrow)``    while a push acts and 0.5 s after, tip at the push point
``terrain (heightfield)`` / ``floor``  the height map as a triangle mesh, or a floor plate
=====================================  =================================================================

Units SI, world z up. Frames (``update``) are plain dicts; every key is optional, a missing key
leaves its marker as it was: ``t`` (s), ``qpos`` (MuJoCo order ``[x y z qw qx qy qz, joints]``) with
``joint_names`` (the joints of ``qpos[7:]``), ``com`` (3,), ``dcm``/``dcm_est``/``dcm_ref``/``cop``/
``cop_ref``, ``com_ref`` (2,), ``com_cmd`` (3,), ``support`` (V, 2), ``footsteps_planned`` (F, 7: side, x, y, z,
yaw, t_start, t_end), ``footsteps_executed`` (n, 5: side, t, x, y, z), ``push_active``,
``push_force`` (3,), ``push_point`` (3,), ``sole_size`` (2,).

In a notebook a ``Viewer`` as a cell's value shows itself (:meth:`Viewer.iframe_html`): the live
server's page in an iframe, or, for a recording viewer without a server (e.g.
:func:`wbc_dcm.viz.replay.build_replay` of a finished run's log), the self-contained replay page.

Cost (the view must cost the loop little): only what changed is sent, every frame in ONE batched
ZMQ message (see :mod:`wbc_dcm.viz.server`), and the reply is read at the next frame, so the loop
pays the packing, not the round trip. ``update`` drops frames closer than ``min_period`` (1/60 s)
of simulated time to the previous one. With ``record=True`` the same states go into a Meshcat
animation for :meth:`Viewer.static_html` / :meth:`Viewer.save_html` (see :mod:`wbc_dcm.viz.replay`).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections import deque

import numpy as np

from .live import decode_reply

# ---- legend: one place -------------------------------------------------------------------------

COLORS = {
    "dcm_ref": 0xFF8C00,
    "dcm_est": 0x9B30FF,
    "dcm": 0xE41A1C,
    "cop_ref": 0x00E5FF,
    "cop": 0x1E40FF,
    "com": 0xFFD700,
    "com_ground": 0xFFD700,
    "dcm_trail": 0xE41A1C,
    "com_trail": 0xFFC400,
    "planned": 0xFFFFFF,
    "executed": 0x2ECC40,
    "support": 0x111111,
    "push": 0xFF1493,
}
NAMES = {
    "dcm_ref": "DCM reference (orange)",
    "dcm_est": "DCM estimated (purple)",
    "dcm": "DCM true (red)",
    "cop_ref": "CoP reference (cyan disc)",
    "cop": "CoP measured (blue disc)",
    "com": "CoM (yellow)",
    "com_ground": "CoM ground projection (yellow disc)",
    "dcm_trail": "DCM trail 1 s (red dots)",
    "com_trail": "CoM trail 1 s (yellow dots)",
    "planned": "footsteps planned (white)",
    "executed": "footsteps executed (green)",
    "support": "support polygon (black)",
    "push": "push force (pink arrow)",
}
ROOT = "/meshcat"
TRAIL_DOTS = 12
TRAIL_SPAN = 1.0  # s
PUSH_HOLD = 0.5  # s the arrow stays after a push
ARROW_LENGTH = 0.45  # m
FOLLOW_TAU = 0.5  # s, smoothing of the view following the CoM
VIEW_HEIGHT = 0.4  # m, height above the ground of the point the camera looks at
_EXT_F32 = 0x17  # meshcat's msgpack extension code for Float32Array
IFRAME_HEIGHT = 480  # px, a notebook cell's view (Viewer.iframe_html): the scene and its controls fit


def marker_path(key: str) -> str:
    """Meshcat path of a marker, e.g. ``marker_path("dcm_ref") == "/meshcat/markers/DCM reference (orange)"``."""
    return f"{ROOT}/markers/{NAMES[key]}"


# ---- transforms and packing -----------------------------------------------------------------------


def _T(p, R=None, scale=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if scale is not None:
        T[:3, :3] = T[:3, :3] * np.asarray(scale, float)[None, :]
    T[:3, 3] = p
    return T


def _Rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_RX90 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # maps meshcat's cylinder axis (y) to z


def _R_y_to(d) -> np.ndarray:
    """A rotation taking +y to the unit vector ``d``."""
    d = np.asarray(d, float)
    d = d / np.linalg.norm(d)
    y = np.array([0.0, 1.0, 0.0])
    v, c = np.cross(y, d), float(y @ d)
    if c < -1 + 1e-9:
        return np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _mp_str(s: str) -> bytes:
    b = s.encode("utf-8")
    n = len(b)
    if n < 32:
        return bytes([0xA0 | n]) + b
    if n < 256:
        return bytes([0xD9, n]) + b
    return bytes([0xDA]) + n.to_bytes(2, "big") + b


_K_TYPE, _K_PATH, _K_MATRIX = _mp_str("type"), _mp_str("path"), _mp_str("matrix")
_V_SET_TRANSFORM = _mp_str("set_transform")
_F64 = np.dtype([("tag", "u1"), ("v", ">f8")])


def pack_set_transform(path: str, T: np.ndarray) -> bytes:
    """Meshcat's ``set_transform`` message, msgpack-encoded by hand (byte-identical to
    ``umsgpack.packb(SetTransform(T, path).lower())`` for a float matrix; ~10x faster)."""
    a = np.empty(16, _F64)
    a["tag"] = 0xCB
    a["v"] = np.asarray(T, float).T.ravel()
    return (b"\x83" + _K_TYPE + _V_SET_TRANSFORM + _K_PATH + _mp_str(path) + _K_MATRIX + b"\xdc\x00\x10"
            + a.tobytes())


def _pack(d: dict) -> bytes:
    import umsgpack

    return umsgpack.packb(d)


def _cmd(kind: str, path: str, data: bytes) -> tuple[bytes, bytes, bytes]:
    return kind.encode(), path.encode("utf-8"), data


def encode_batch(cmds: list[tuple]) -> bytes:
    """Many ``(kind, path, data)`` commands in one buffer: per command three big-endian uint32
    lengths, then the three byte strings (decoded by :mod:`wbc_dcm.viz.server`)."""
    parts = []
    for kind, path, data in cmds:
        parts.append(struct.pack(">III", len(kind), len(path), len(data)))
        parts += (kind, path, data)
    return b"".join(parts)


def _set_object(path: str, geometry, material=None) -> tuple:
    from meshcat.commands import SetObject
    from meshcat.path import Path

    parts = tuple(x for x in path.split("/") if x)
    return _cmd("set_object", path, _pack(SetObject(geometry, material, Path(parts)).lower()))


def _set_property(path: str, key: str, value) -> tuple:
    return _cmd("set_property", path, _pack({"type": "set_property", "path": path, "property": key, "value": value}))


# ---- windows: where commands go ----------------------------------------------------------------


class _ServerWindow:
    """ZMQ client of :class:`~wbc_dcm.viz.server.MeshcatServer`: one batched, pipelined message per frame."""

    def __init__(self, zmq_url: str, timeout_ms: int = 5000):
        import zmq

        self._zmq = zmq
        self.ctx = zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
        self.sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
        self.sock.connect(zmq_url)
        self.pending = False
        self.inbox: list[dict] = []  # the page's controls, from the replies (see wbc_dcm.viz.live)

    def _drain(self) -> bytes | None:
        if not self.pending:
            return None
        try:
            r = self.sock.recv()
        except self._zmq.error.Again:
            from wbc_dcm.errors import WbcError

            raise WbcError("meshcat server does not answer (closed or stuck)") from None
        self.pending = False
        self.inbox += decode_reply(r)
        return r

    def take(self) -> list[dict]:
        """The page's controls received so far (each once)."""
        out, self.inbox = self.inbox, []
        return out

    def send(self, cmds: list[tuple]) -> None:
        if not cmds:
            return
        self._drain()
        self.sock.send_multipart([b"batch", encode_batch(cmds)])
        self.pending = True

    def request(self, what: bytes) -> bytes:
        self._drain()
        self.sock.send(what)
        self.pending = True
        return self._drain()

    def flush(self) -> None:
        self._drain()

    def close(self) -> None:
        try:
            if self.pending:
                self.sock.setsockopt(self._zmq.RCVTIMEO, 500)
                try:
                    self.sock.recv()
                except Exception:  # noqa: BLE001
                    pass
            self.sock.close(linger=0)
        except Exception:  # noqa: BLE001
            pass


class _LocalWindow:
    """In-process scene tree (what the server keeps for late browsers); makes the static HTML page."""

    def __init__(self):
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()

    def send(self, cmds: list[tuple]) -> None:
        from meshcat.servers.tree import find_node

        for kind, path_b, data in cmds:
            kind = kind.decode()
            path = [x for x in path_b.decode("utf-8").split("/") if x]
            node = find_node(self.tree, path)
            if kind == "set_transform":
                node.transform = data
            elif kind == "set_object":
                node.object, node.properties = data, []
            elif kind == "set_property":
                node.properties.append(data)
            elif kind == "set_animation":
                node.animation = data

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def html(self, title: str = "wbc-dcm", legend_html: str = "") -> str:
        """The scene as one self-contained page: Meshcat's JS inlined, commands as data: URLs."""
        import meshcat
        from meshcat.servers.tree import walk
        from meshcat.servers.zmqserver import create_command

        cmds = []
        for node in walk(self.tree):
            if node.object is not None:
                cmds.append(create_command(node.object))
            cmds.extend(create_command(p) for p in node.properties)
            if node.transform is not None:
                cmds.append(create_command(node.transform))
        for node in walk(self.tree):  # animations last: their targets must exist
            if node.animation is not None:
                cmds.append(create_command(node.animation))
        js = open(os.path.join(os.path.dirname(meshcat.__file__), "viewer", "dist", "main.min.js")).read()
        return (
            "<!DOCTYPE html>\n<html>\n<head><meta charset=utf-8><title>" + title + "</title></head>\n<body>\n"
            '<div id="meshcat-pane"></div>\n<script>\n' + js + "\n</script>\n<script>\n"
            'var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));\n'
            + "".join(cmds)
            + "\n</script>\n<style>body {margin: 0;} #meshcat-pane {width: 100vw; height: 100vh; overflow: hidden;}"
            "#wbc-legend {position: absolute; left: 8px; top: 8px; font: 12px sans-serif; color: #fff;"
            " background: rgba(0,0,0,0.45); padding: 6px 8px; border-radius: 4px; pointer-events: none;}</style>\n"
            + legend_html + '\n<script id="embedded-json"></script>\n</body>\n</html>\n'
        )


def legend_html() -> str:
    """A small HTML legend box (colour swatches and names) for the replay page."""
    rows = "".join(
        f'<div><span style="display:inline-block;width:10px;height:10px;margin-right:5px;'
        f'background:#{COLORS[k]:06x};border:1px solid #888"></span>{NAMES[k]}</div>'
        for k in NAMES
    )
    return f'<div id="wbc-legend">{rows}<div style="margin-top:4px;opacity:.8">Open Controls &gt; Animations to play / seek</div></div>'


# ---- the robot ----------------------------------------------------------------------------------


class RobotGeometry:
    """The robot's visual geometry (Pinocchio, GeometryType.VISUAL) and the placement of each piece."""

    def __init__(self, spec, opacity: float = 0.45):
        import pinocchio as pin

        from wbc_dcm.robot import urdf_text

        self.pin = pin
        text = urdf_text(spec, resolve_meshes=True)
        self.model = pin.buildModelFromXML(text, pin.JointModelFreeFlyer())
        self.gmodel = pin.buildGeomFromUrdfString(self.model, text, pin.GeometryType.VISUAL,
                                                  package_dirs=[str(spec.mesh_dir)])
        self.data = self.model.createData()
        self.gdata = pin.GeometryData(self.gmodel)
        self.opacity = opacity
        self.paths: list[str] = []
        self.intrinsic: list[np.ndarray] = []
        self._objects: list[tuple] = []
        self._idx: dict[tuple, np.ndarray] = {}
        self.keep: list[int] = []
        for i, go in enumerate(self.gmodel.geometryObjects):
            made = self._meshcat_geometry(go)
            if made is None:
                continue
            geom, intrinsic = made
            path = f"{ROOT}/robot/{go.name}"
            self.keep.append(i)
            self.paths.append(path)
            self.intrinsic.append(intrinsic)
            self._objects.append((path, geom, self._material(go)))

    def _material(self, go):
        from meshcat.geometry import MeshLambertMaterial

        c = np.asarray(go.meshColor, float)
        if np.allclose(c[:3], 0.9):  # Pinocchio's default grey: colour by side
            n = go.name.lower()
            rgb = (0x8FA8C8 if ("left" in n or n.startswith("l_") or "_l_" in n) else
                   0xC8A88F if ("right" in n or n.startswith("r_") or "_r_" in n) else 0xA8A8A8)
        else:
            rgb = (int(c[0] * 255) << 16) | (int(c[1] * 255) << 8) | int(c[2] * 255)
        return MeshLambertMaterial(color=rgb, opacity=self.opacity, transparent=self.opacity < 1.0)

    def _meshcat_geometry(self, go):
        import meshcat.geometry as g

        shape = go.geometry
        kind = type(shape).__name__
        scale = np.asarray(go.meshScale, float)
        if kind == "Box":
            return g.Box(list(2 * np.asarray(shape.halfSide) * scale)), np.eye(4)
        if kind in ("Cylinder", "Capsule"):
            T = _T(np.zeros(3), _RX90)
            return g.Cylinder(2 * shape.halfLength + (2 * shape.radius if kind == "Capsule" else 0), shape.radius), T
        if kind == "Sphere":
            return g.Sphere(shape.radius), np.eye(4)
        path = go.meshPath
        ext = os.path.splitext(path)[1].lower()
        loader = {".stl": g.StlMeshGeometry, ".obj": g.ObjMeshGeometry, ".dae": g.DaeMeshGeometry}.get(ext)
        if loader is None or not os.path.exists(path):
            return None
        return loader.from_file(path), _T(np.zeros(3), scale=scale)

    def objects(self) -> list[tuple]:
        return [_set_object(p, geom, mat) for p, geom, mat in self._objects]

    def q_from_qpos(self, qpos, joint_names) -> np.ndarray:
        """Pinocchio ``q`` from a MuJoCo-order ``qpos`` whose ``qpos[7:]`` are ``joint_names`` (by name)."""
        from wbc_dcm.robot import wxyz_to_xyzw

        key = tuple(str(n) for n in joint_names)
        idx = self._idx.get(key)
        if idx is None:
            ids = [self.model.getJointId(n) for n in key]
            idx = np.array([self.model.joints[i].idx_q if i < self.model.njoints else -1 for i in ids], int)
            self._idx[key] = idx
        qpos = np.asarray(qpos, float)
        q = self.pin.neutral(self.model)
        q[:3], q[3:7] = qpos[:3], wxyz_to_xyzw(qpos[3:7])
        ok = idx >= 0
        q[idx[ok]] = qpos[7:7 + len(idx)][ok]
        return q

    def placements(self, q) -> list[np.ndarray]:
        self.pin.forwardKinematics(self.model, self.data, np.asarray(q, float))
        self.pin.updateGeometryPlacements(self.model, self.data, self.gmodel, self.gdata)
        return [self.gdata.oMg[i].homogeneous @ T for i, T in zip(self.keep, self.intrinsic)]

    def standing_q(self, spec) -> np.ndarray:
        """Standing posture with both soles on z = 0 (x = y = 0 between the feet)."""
        pin = self.pin
        q = pin.neutral(self.model)
        for n, a in spec.standing.items():
            if self.model.existJointName(n):
                q[self.model.joints[self.model.getJointId(n)].idx_q] = a
        pin.framesForwardKinematics(self.model, self.data, q)
        p = np.mean([self.data.oMf[self.model.getFrameId(f)].translation for f in ("left_foot", "right_foot")], axis=0)
        q[:3] -= p
        return q


# ---- the viewer ---------------------------------------------------------------------------------


def _finite(x, n) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, float).ravel()
    if a.size < n or not np.all(np.isfinite(a[:n])):
        return None
    return a[:n]


class Viewer:
    """A Meshcat scene of one robot, its terrain and the walking markers (see the module docstring).

    ``Viewer(robot_spec, host="127.0.0.1", port=None, open_server=True, terrain=None, record=False)``:
    ``open_server`` starts :class:`~wbc_dcm.viz.server.MeshcatServer` (``port=None``: first free
    port from 7000; a given port in use is a WbcError); ``open_server=False`` keeps the scene in
    this process only (headless: :meth:`static_html` still works). ``controls=True``: the page has
    the live controls (pause, resume, speed, push) if the server is on loopback (:attr:`controls`;
    see :mod:`wbc_dcm.viz.live`, read them with :meth:`exchange`). ``terrain`` is a
    :class:`wbc_dcm.terrain.Terrain` (None: a floor at z = 0). ``record=True`` also records every
    update into a Meshcat animation (``fps`` frames per simulated second) for :meth:`save_html`.
    """

    def __init__(self, robot_spec, host: str = "127.0.0.1", port: int | None = None, open_server: bool = True,
                 terrain=None, record: bool = False, fps: float = 30.0, min_period: float = 1 / 60,
                 sole_size=None, follow: bool = True, controls: bool = False):
        self.spec = robot_spec
        self.server = None
        self.windows: list = []
        self.local: _LocalWindow | None = None
        self.min_period = min_period
        self.follow = follow
        self.sole_size = np.asarray(sole_size if sole_size is not None else robot_spec.sole_size, float)
        self.terrain = terrain
        self._sent: dict[str, np.ndarray | None] = {}
        self._prefix: dict[str, tuple] = {}
        self._cache: dict[str, tuple] = {}
        self._last_t = -math.inf
        self._trail = {"dcm": deque(), "com": deque()}
        self._trail_paths: dict[str, list] = {}
        self._follow_xy, self._follow_t = None, None
        self._push_until = -math.inf
        self._push_pose = None
        self._pool = {"planned": 0, "executed": 0, "support": 0}
        self._record = record
        self._fps = float(fps)
        self._anim_frames: dict[str, list] = {}
        self._anim_last: dict[str, tuple] = {}
        self._frame_i = -1
        self._closed = False
        self._status = None  # the live controls' status, sent with the next batch (exchange)
        self.robot = RobotGeometry(robot_spec)
        self._window: _ServerWindow | None = None
        if open_server:
            from .server import MeshcatServer

            self.server = MeshcatServer(host=host, port=port, controls=controls)
            self._window = _ServerWindow(self.server.zmq_url)
            self.windows.append(self._window)
        if record or not open_server:
            self.local = _LocalWindow()
            self.windows.append(self.local)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # -- public API --------------------------------------------------------------------------------

    @property
    def url(self) -> str | None:
        """``http://127.0.0.1:PORT/static/`` (None without a server)."""
        return self.server.web_url if self.server is not None else None

    @property
    def controls(self) -> bool:
        """The page has live controls (asked for, and the server is on loopback)."""
        return self.server is not None and self.server.controls

    def exchange(self, status: dict, wait: bool = False) -> list[dict]:
        """Send the run's ``status`` (a JSON-able dict) to the page's controls and return the
        controls the page sent since the last call (dicts of :func:`wbc_dcm.viz.live.parse_control`,
        in order). The status goes with the next frame's batch and the controls come with the
        replies, so the loop pays no round trip; ``wait``: both now, one round trip (while paused).
        [] without controls."""
        if not self.controls or self._closed:
            return []
        from .server import STATUS

        self._status = _cmd(STATUS, "", json.dumps(status).encode("utf-8"))
        if wait:
            self._send([])
            self._window.flush()
        return self._window.take()

    def display(self, q=None, qpos=None, joint_names=None) -> None:
        """Show a configuration: Pinocchio ``q`` (``[x y z qx qy qz qw, joints]``, model order), or a
        MuJoCo-order ``qpos`` with the ``joint_names`` of ``qpos[7:]`` (default: the spec's leg joints)."""
        if q is None:
            if qpos is None:
                raise ValueError("display() needs q or qpos")
            q = self.robot.q_from_qpos(qpos, joint_names if joint_names is not None else self.spec.leg_joints)
        cmds: list = []
        states = dict(zip(self.robot.paths, self.robot.placements(q)))
        self._emit(states, cmds)
        self._send(cmds)

    def markers(self, **values) -> None:
        """Draw some markers now, by frame key: ``v.markers(dcm_ref=[x, y], com=[x, y, z], cop=[x, y])``
        (any key of :meth:`update`'s frame; others are left as they are)."""
        self.update(values, force=True)

    def point(self, name: str, xyz, color: int = 0x00AA00, radius: float = 0.025) -> None:
        """A user sphere ``markers/<name>`` at ``xyz`` (created on first use)."""
        import meshcat.geometry as g

        path = f"{ROOT}/markers/{name}"
        cmds = []
        if path not in self._sent:
            cmds.append(_set_object(path, g.Sphere(radius), g.MeshLambertMaterial(color=color)))
            self._sent[path] = None
            cmds.append(_set_property(path, "visible", True))
        self._emit({path: _T(np.asarray(xyz, float)[:3])}, cmds)
        self._send(cmds)

    def update(self, frame: dict, force: bool = False) -> bool:
        """Draw one frame (dict, see the module docstring). Returns False if dropped by the throttle."""
        t = frame.get("t")
        if t is not None and t < self._last_t - 1e-9:  # time went back (a replay loops): start afresh
            self._last_t = -math.inf
            self._trail = {"dcm": deque(), "com": deque()}
            self._push_until, self._push_pose = -math.inf, None
            self._follow_xy, self._follow_t = None, None
        if t is not None and not force:
            if t - self._last_t < self.min_period - 1e-9:
                return False
            self._last_t = float(t)
        cmds: list = []
        states = self._frame_states(frame, cmds)
        self._emit(states, cmds)
        self._send(cmds)
        if self._record and t is not None:
            self._record_frame(float(t), states)
        return True

    def static_html(self, title: str = "wbc-dcm replay") -> str:
        """The scene (and the recorded animation, if any) as one self-contained HTML page."""
        if self.local is None:
            from wbc_dcm.errors import WbcError

            raise WbcError("static_html needs Viewer(..., record=True) or open_server=False")
        if self._record and self._anim_frames:
            self.local.send([self._animation_command()])
        return self.local.html(title=title, legend_html=legend_html())

    def save_html(self, path, title: str = "wbc-dcm replay") -> str:
        """Write :meth:`static_html` to ``path``; returns the path."""
        path = os.fspath(path)
        d = os.path.dirname(path)
        if d:
            os.makedirs(d, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(self.static_html(title=title))
        return path

    def iframe_html(self, height: int = IFRAME_HEIGHT) -> str:
        """The view as an ``<iframe>`` for a notebook cell (or any HTML page): the live server's
        page while a server runs (the browser showing the notebook must reach ``url``: the same
        machine, or a tunnel), else the self-contained page of :meth:`static_html` inline
        (``srcdoc``: the scene and, if recorded, its animation; no server, works offline)."""
        import html

        if self.server is not None and not self._closed and self.server.alive:
            src = f'src="{html.escape(self.url)}"'
        elif self.local is not None:
            src = f'srcdoc="{html.escape(self.static_html())}"'
        else:
            return "<p>wbc-dcm viewer: closed (no server, nothing recorded)</p>"
        return (f'<iframe {src} style="width: 100%; height: {int(height)}px; border: 0" '
                'title="wbc-dcm viewer" allowfullscreen></iframe>')

    def _repr_html_(self) -> str:
        """A ``Viewer`` as a notebook cell's value shows itself: :meth:`iframe_html`."""
        return self.iframe_html()

    def flush(self) -> None:
        """Wait until the server has taken every command sent so far."""
        for w in self.windows:
            w.flush()

    def close(self) -> None:
        """Stop the server and its process. Idempotent; also called on ``with`` exit and by ``__del__``."""
        if self._closed:
            return
        self._closed = True
        for w in self.windows:
            w.close()
        if self.server is not None:
            self.server.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    # -- building -------------------------------------------------------------------------------------

    def _send(self, cmds: list) -> None:
        status, self._status = self._status, None
        for w in self.windows:
            if status is not None and w is self._window:  # the live controls' status rides along
                w.send(cmds + [status])
            elif cmds:
                w.send(cmds)

    def _build(self) -> None:
        import meshcat.geometry as g

        L = g.MeshLambertMaterial
        cmds = self.robot.objects()
        mk = marker_path
        cmds += [
            _set_object(mk("dcm_ref"), g.Sphere(0.032), L(color=COLORS["dcm_ref"], opacity=0.6, transparent=True)),
            _set_object(mk("dcm_est"), g.Sphere(0.020), L(color=COLORS["dcm_est"])),
            _set_object(mk("dcm"), g.Sphere(0.026), L(color=COLORS["dcm"])),
            _set_object(mk("cop_ref"), g.Cylinder(0.006, 0.035), L(color=COLORS["cop_ref"])),
            _set_object(mk("cop"), g.Cylinder(0.012, 0.022), L(color=COLORS["cop"])),
            _set_object(mk("com"), g.Sphere(0.030), L(color=COLORS["com"])),
            _set_object(mk("com_ground"), g.Cylinder(0.004, 0.03), L(color=COLORS["com_ground"], opacity=0.8,
                                                                      transparent=True)),
        ]
        for key in ("dcm_trail", "com_trail"):
            for i in range(TRAIL_DOTS):
                p = f"{mk(key)}/{key}_{i}"
                cmds.append(_set_object(p, g.Sphere(0.011 - 0.0005 * i), L(color=COLORS[key])))
        head = g.Cylinder(0.10, radiusTop=0.0, radiusBottom=0.045)
        shaft = g.Cylinder(ARROW_LENGTH - 0.10, 0.018)
        cmds.append(_set_object(f"{mk('push')}/head", head, L(color=COLORS["push"])))
        cmds.append(_set_object(f"{mk('push')}/shaft", shaft, L(color=COLORS["push"])))
        cmds.append(pack_cmd_transform(f"{mk('push')}/head", _T([0, -0.05, 0])))
        cmds.append(pack_cmd_transform(f"{mk('push')}/shaft", _T([0, -0.10 - (ARROW_LENGTH - 0.10) / 2, 0])))
        cmds.append(_set_property(mk("push"), "visible", False))
        self._sent[mk("push")] = None
        cmds += self._ground_objects()
        # camera: from the robot's right, a little behind, 1.9 m away, looking at Meshcat's orbit target (the
        # origin, which cannot be moved: to follow the robot, update() slides ROOT by -(CoM x, CoM y,
        # VIEW_HEIGHT) instead). Meshcat's rotated camera frame is y up: world (x, y, z) -> (x, z, -y).
        cmds.append(_set_property("/Cameras/default/rotated/<object>", "position", [-0.5, 0.55, 1.75]))
        cmds.append(pack_cmd_transform(ROOT, _T([0.0, 0.0, -VIEW_HEIGHT])))
        cmds.append(_set_property("/Axes", "visible", False))
        cmds.append(_set_property("/Grid", "visible", False))  # it would not slide with ROOT: ours does
        self._send(cmds)
        cmds = []
        self._emit(dict(zip(self.robot.paths, self.robot.placements(self.robot.standing_q(self.spec)))), cmds)
        self._send(cmds)

    def _ground_objects(self) -> list:
        import meshcat.geometry as g

        T = self.terrain
        if T is None:
            ticks = np.arange(-10.0, 20.0 + 1e-9, 0.5)
            seg = []
            for v in ticks:
                seg += [[v, -10.0, 0.001], [v, 10.0, 0.001]]
            for v in ticks[(ticks >= -10) & (ticks <= 10)]:
                seg += [[-10.0, v, 0.001], [20.0, v, 0.001]]
            grid = g.LineSegments(g.PointsGeometry(np.array(seg, np.float32).T), g.LineBasicMaterial(color=0x9A9A9A))
            return [
                _set_object(f"{ROOT}/floor", g.Box([30.0, 20.0, 0.01]), g.MeshBasicMaterial(color=0xE6E6E0)),
                pack_cmd_transform(f"{ROOT}/floor", _T([5.0, 0, -0.0055])),
                _cmd("set_object", f"{ROOT}/floor/grid 0.5 m", _pack({"type": "set_object", "path": f"{ROOT}/floor/grid 0.5 m",
                                                                      "object": grid.lower()})),
                pack_cmd_transform(f"{ROOT}/floor/grid 0.5 m", _T([-5.0, 0, 0.0055])),
            ]
        h = np.asarray(T.heights, float)
        ny, nx = h.shape
        x0, y0 = T.origin
        X, Y = np.meshgrid(x0 + np.arange(nx) * T.cell, y0 + np.arange(ny) * T.cell)
        V = np.column_stack([X.ravel(), Y.ravel(), h.ravel()])
        i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
        a, b, c, d = (i * nx + j).ravel(), (i * nx + j + 1).ravel(), ((i + 1) * nx + j + 1).ravel(), ((i + 1) * nx + j).ravel()
        F = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])  # split along (i,j)-(i+1,j+1)
        span = max(float(np.ptp(h)), 1e-6)
        s = ((h.ravel() - h.min()) / span)[:, None]
        col = (1 - s) * np.array([0.45, 0.62, 0.40]) + s * np.array([0.85, 0.78, 0.60])
        return [
            _set_object(f"{ROOT}/terrain (heightfield)", g.TriangularMeshGeometry(V, F, color=col),
                        g.MeshLambertMaterial(vertexColors=True, side=2)),
        ]

    def _ground(self, x, y) -> float:
        if self.terrain is None:
            return 0.0
        return float(self.terrain.height_at(x, y))

    def _ensure_pool(self, key: str, n: int, cmds: list) -> None:
        import meshcat.geometry as g

        have = self._pool[key]
        if n <= have:
            return
        L = g.MeshLambertMaterial
        for i in range(have, n):
            p = f"{marker_path(key)}/{key}_{i}"
            if key == "planned":
                obj = g.Box([self.sole_size[0], self.sole_size[1], 0.004])  # an outline: plans overlap
                mat = g.MeshBasicMaterial(color=COLORS[key], wireframe=True)
            elif key == "executed":
                obj = g.Box([self.sole_size[0] * 0.9, self.sole_size[1] * 0.9, 0.006])
                mat = L(color=COLORS[key], opacity=0.85, transparent=True)
            else:  # support edge: a unit-length bar along x, scaled
                obj = g.Box([1.0, 0.008, 0.008])
                mat = L(color=COLORS[key])
            cmds.append(_set_object(p, obj, mat))
            cmds.append(_set_property(p, "visible", False))
            self._sent[p] = None
        self._pool[key] = n

    # -- one frame -> {path: 4x4 (with scale) or None (hidden)} -----------------------------------

    def _frame_states(self, f: dict, cmds: list) -> dict:
        S: dict = {}
        t = f.get("t")
        if f.get("qpos") is not None:
            q = self.robot.q_from_qpos(f["qpos"], f.get("joint_names", self.spec.leg_joints))
            S.update(zip(self.robot.paths, self.robot.placements(q)))
        elif f.get("q") is not None:
            S.update(zip(self.robot.paths, self.robot.placements(f["q"])))
        eps = 0.003
        for key, r in (("dcm_ref", 0.032), ("dcm_est", 0.020), ("dcm", 0.026)):
            if key in f:
                v = _finite(f[key], 2)
                S[marker_path(key)] = None if v is None else _T([v[0], v[1], self._ground(*v) + r])
        for key, hh in (("cop_ref", 0.006), ("cop", 0.012)):
            if key in f:
                v = _finite(f[key], 2)
                S[marker_path(key)] = None if v is None else _T([v[0], v[1], self._ground(*v) + hh / 2 + eps], _RX90)
        if "com" in f:
            c = _finite(f["com"], 3)
            S[marker_path("com")] = None if c is None else _T(c)
            S[marker_path("com_ground")] = None if c is None else _T([c[0], c[1], self._ground(c[0], c[1]) + 0.004], _RX90)
            if self.follow and c is not None:  # keep the robot in view: the world slides under the camera
                if self._follow_xy is None or t is None or self._follow_t is None:
                    self._follow_xy = c[:2].copy()
                else:
                    a = 1.0 - math.exp(-max(t - self._follow_t, 0.0) / FOLLOW_TAU)
                    self._follow_xy = self._follow_xy + a * (c[:2] - self._follow_xy)
                self._follow_t = t
                S[ROOT] = _T([-self._follow_xy[0], -self._follow_xy[1], -VIEW_HEIGHT])
        if t is not None:
            for key, src in (("dcm", "dcm"), ("com", "com")):
                v = _finite(f.get(src), 2 if key == "dcm" else 3)
                tr = self._trail[key]
                if v is not None:
                    if len(v) == 2:  # ground markers: the height once, when the sample comes in
                        v = np.array([v[0], v[1], self._ground(v[0], v[1]) + 0.011])
                    tr.append((float(t), v))
                while tr and tr[0][0] < t - TRAIL_SPAN - 0.1:
                    tr.popleft()
                if src in f:
                    S.update(self._trail_states(key, float(t)))
        for key in ("footsteps_planned", "footsteps_executed", "support"):
            if key in f:
                arr = np.asarray(f[key], float)
                sig = (arr.shape, arr.tobytes(), np.asarray(f.get("footsteps_planned", ())).tobytes()
                       if key == "footsteps_executed" else b"")
                hit = self._cache.get(key)
                if hit is None or hit[0] != sig:
                    hit = self._cache[key] = (sig, getattr(self, "_" + key)(arr, f, cmds))
                S.update(hit[1])
        if "push_active" in f or "push_force" in f:
            F = _finite(f.get("push_force"), 3)
            P = _finite(f.get("push_point"), 3)
            if bool(f.get("push_active", False)) and F is not None and P is not None and np.linalg.norm(F) > 0:
                self._push_until = (t if t is not None else 0.0) + PUSH_HOLD
                self._push_pose = _T(P, _R_y_to(F))
            show = self._push_pose is not None and (t is None or t <= self._push_until)
            S[marker_path("push")] = self._push_pose if show else None
        return S

    def _footsteps_planned(self, arr, f, cmds) -> dict:
        fp = arr.reshape(-1, 7)
        self._ensure_pool("planned", len(fp), cmds)
        S = {}
        for i in range(self._pool["planned"]):
            p = f"{marker_path('planned')}/planned_{i}"
            S[p] = _T([fp[i, 1], fp[i, 2], fp[i, 3] + 0.002], _Rz(fp[i, 4])) if i < len(fp) else None
        return S

    def _footsteps_executed(self, arr, f, cmds) -> dict:
        fe = arr.reshape(-1, 5)
        fp = np.asarray(f.get("footsteps_planned", np.zeros((0, 7))), float).reshape(-1, 7)
        self._ensure_pool("executed", len(fe), cmds)
        S = {}
        for i in range(self._pool["executed"]):
            p = f"{marker_path('executed')}/executed_{i}"
            S[p] = None
            if i < len(fe):
                S[p] = _T([fe[i, 2], fe[i, 3], fe[i, 4] + 0.004], _Rz(_nearest_yaw(fp, fe[i])))
        return S

    def _support(self, arr, f, cmds) -> dict:
        P = arr.reshape(-1, 2)
        P = P[np.all(np.isfinite(P), axis=1)]
        self._ensure_pool("support", max(len(P), 1), cmds)
        S = {}
        for i in range(self._pool["support"]):
            p = f"{marker_path('support')}/support_{i}"
            S[p] = None
            if len(P) >= 2 and i < len(P):
                a, b = P[i], P[(i + 1) % len(P)]
                d = b - a
                L = float(np.hypot(*d))
                if L > 1e-6:
                    m = 0.5 * (a + b)
                    S[p] = _T([m[0], m[1], self._ground(*m) + 0.008], _Rz(math.atan2(d[1], d[0])), [L, 1, 1])
        return S

    def _trail_states(self, key: str, t: float) -> dict:
        tr = self._trail[key]
        names = self._trail_paths.get(key)
        if names is None:
            names = self._trail_paths[key] = [f"{marker_path(key + '_trail')}/{key}_trail_{i}" for i in range(TRAIL_DOTS)]
        if not tr:
            return dict.fromkeys(names)
        times = np.fromiter((x[0] for x in tr), float, len(tr))
        want = t - (np.arange(TRAIL_DOTS) + 1) * (TRAIL_SPAN / TRAIL_DOTS)
        j = np.clip(np.searchsorted(times, want), 0, len(tr) - 1)
        P = np.array([tr[int(k)][1][:3] if len(tr[int(k)][1]) > 2 else (*tr[int(k)][1], np.nan) for k in j])
        if np.isnan(P[:, 2]).any():
            P[:, 2] = [self._ground(x, y) + 0.011 for x, y in P[:, :2]]
        M = np.broadcast_to(np.eye(4), (TRAIL_DOTS, 4, 4)).copy()
        M[:, :3, 3] = P
        ok = times[0] <= want + 0.02
        return {n: (M[i] if ok[i] else None) for i, n in enumerate(names)}

    def _emit(self, states: dict, cmds: list) -> None:
        """Append the commands for what changed since the last send (one vectorised diff and pack)."""
        paths, mats = [], []
        for path, T in states.items():
            last = self._sent.get(path, "unset")
            if T is None:
                if last is not None:
                    cmds.append(_set_property(path, "visible", False))
                    self._sent[path] = None
                continue
            if last is None:
                cmds.append(_set_property(path, "visible", True))
            paths.append(path)
            mats.append(T)
        if not paths:
            return
        M = np.asarray(mats, float)
        L = np.array([self._sent[p] if isinstance(self._sent.get(p), np.ndarray) else np.full((4, 4), np.inf)
                      for p in paths])
        changed = np.max(np.abs(L - M), axis=(1, 2)) > 1e-5
        if not changed.any():
            return
        idx = np.flatnonzero(changed)
        a = np.empty((len(idx), 16), _F64)
        a["tag"] = 0xCB
        a["v"] = M[idx].transpose(0, 2, 1).reshape(len(idx), 16)
        rows = a.tobytes()
        n = 16 * 9
        for k, i in enumerate(idx):
            p = paths[i]
            pre = self._prefix.get(p)
            if pre is None:
                pre = self._prefix[p] = (p.encode("utf-8"), b"\x83" + _K_TYPE + _V_SET_TRANSFORM + _K_PATH + _mp_str(p)
                                         + _K_MATRIX + b"\xdc\x00\x10")
            cmds.append((b"set_transform", pre[0], pre[1] + rows[k * n:(k + 1) * n]))
            self._sent[p] = M[i]

    # -- recording -------------------------------------------------------------------------------

    def _record_frame(self, t: float, states: dict) -> None:
        i = int(round(t * self._fps))
        if i <= self._frame_i:
            return
        self._frame_i = i
        for path, T in states.items():
            if path == ROOT:
                val = (tuple(np.round(T[:3, 3], 4)), None, None, True)
            elif T is None:
                prev = self._anim_last.get(path)
                val = (prev[0], prev[1], prev[2], False) if prev else None
                if val is None:
                    continue
            else:
                s = np.linalg.norm(T[:3, :3], axis=0)
                R = T[:3, :3] / s[None, :]
                val = (tuple(np.round(T[:3, 3], 5)), tuple(np.round(_quat_xyzw(R), 6)), tuple(np.round(s, 5)), True)
            self._key(path, i, val)

    def _key(self, path: str, i: int, val: tuple) -> None:
        keys = self._anim_frames.setdefault(path, [])
        last = self._anim_last.get(path)
        if last == val:
            return
        if last is None and i > 0:
            hidden = (val[0], val[1], val[2], False)
            keys.append((0, hidden))
            last = hidden
        if keys and keys[-1][0] < i - 1:
            keys.append((i - 1, last))  # hold the old value up to the change
        keys.append((i, val))
        self._anim_last[path] = val

    def _animation_command(self) -> tuple:
        from meshcat.animation import AnimationClip

        n = self._frame_i
        anim = []
        for path, keys in self._anim_frames.items():
            if keys and keys[-1][0] < n:
                keys = keys + [(n, keys[-1][1])]
            clip = AnimationClip(fps=self._fps)
            cam = path == ROOT
            scaled = any(k[1][2] is not None and not np.allclose(k[1][2], 1.0) for k in keys)
            for i, (p, q, s, vis) in keys:
                clip.set_property(i, "position", "vector3", list(p))
                if cam:
                    continue
                clip.set_property(i, "quaternion", "quaternion", list(q))
                if scaled:
                    clip.set_property(i, "scale", "vector3", list(s))
                clip.set_property(i, "visible", "boolean", bool(vis))
            anim.append({"path": path, "clip": clip.lower()})
        data = {"type": "set_animation", "animations": anim, "options": {"play": True, "repetitions": 1}, "path": ""}
        return _cmd("set_animation", "", _pack(data))


def pack_cmd_transform(path: str, T) -> tuple:
    return (b"set_transform", path.encode("utf-8"), pack_set_transform(path, T))


def _quat_xyzw(R) -> np.ndarray:
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return np.array([x, y, z, w])


def _nearest_yaw(fp: np.ndarray, fe_row) -> float:
    """Yaw of the planned step of the same side nearest to an executed one (executed rows carry none)."""
    if len(fp) == 0:
        return 0.0
    same = fp[fp[:, 0] == fe_row[0]]
    cand = same if len(same) else fp
    i = int(np.argmin(np.hypot(cand[:, 1] - fe_row[2], cand[:, 2] - fe_row[3])))
    return float(cand[i, 4])
