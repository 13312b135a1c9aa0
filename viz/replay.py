"""HTML replays: one self-contained file (Meshcat's static page + animation) built from ``log.npz`` alone.

:func:`write_replay` reads a run's log, turns each sample (subsampled to ``fps``) into a viewer frame
(:func:`frames_from_log`), records them with :class:`~wbc_dcm.viz.viewer.Viewer` (``open_server=False,
record=True``: no server, no socket) and writes the page. The page inlines Meshcat's JavaScript and
carries every scene command as a ``data:`` URL: it opens offline from ``file://`` with no network.
Play / pause / the time slider are under *Open Controls > Animations > default*.

Log keys used (see :mod:`wbc_dcm.sim`); each is optional, a missing one drops its marker:
``t``, ``qpos``, ``joint_names``, ``robot``, ``com``, ``dcm``, ``dcm_est``, ``dcm_ref``, ``cop``,
``cop_ref``, ``support`` (K, V, 2, NaN-padded), ``footsteps_nominal`` (drawn as the plan; else
``footsteps_planned``), ``footsteps_executed``, ``push_active`` (K,) (else from ``push_time``/
``push_duration``), ``push_force``, ``push_point_world`` (K, 3) (else the arrow points at the CoM), ``terrain_heights``/
``terrain_cell``/``terrain_origin`` (absent: a floor), ``sole_size``. :func:`load_log` checks each
present key's dtype and shape (:data:`LOG_SCHEMA`), ``t`` non-empty, finite, non-decreasing and at
most a run long, ``qpos`` finite with one row per ``t``: a bad log is refused with one line naming
the key, never drawn half.

Also here: :func:`fake_frame` / :func:`fake_log`, synthetic data (a robot swaying forward, not a
walk) for tests and demos that must not depend on the controller.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


def _scalar(log, key, default=None):
    if key not in log:
        return default
    v = np.asarray(log[key])
    return v.item() if v.ndim == 0 or v.size == 1 else v


def terrain_from_log(log):
    """A :class:`wbc_dcm.terrain.Terrain` from the log's ``terrain_*`` keys, or None (flat)."""
    if "terrain_heights" not in log:
        return None
    from wbc_dcm.terrain import Terrain

    o = np.asarray(log["terrain_origin"], float).ravel()
    return Terrain(np.asarray(log["terrain_heights"], float), float(_scalar(log, "terrain_cell")), (float(o[0]), float(o[1])))


def robot_from_log(log, robot=None):
    from wbc_dcm.robot import load_robot

    if robot is not None:
        return load_robot(robot) if isinstance(robot, (str, Path)) else robot
    name = _scalar(log, "robot")
    return load_robot(str(name) if name is not None else "biped12")


def frames_from_log(log, fps: float = 30.0, geometry=None):
    """Yield viewer frames (dicts, see :mod:`wbc_dcm.viz.viewer`) at ``fps`` from a log.

    A push counts as active in a frame if it acted at any log sample since the previous frame (a
    10 ms push falls between 30 Hz frames). Without ``push_point_world``, the push point is
    ``push_point`` (in the frame of link ``push_body``) placed by the robot's kinematics when
    ``geometry`` (a :class:`~wbc_dcm.viz.viewer.RobotGeometry`) is given, else the CoM."""
    t = np.asarray(log["t"], float)
    if len(t) == 0:
        return
    names = [str(n) for n in np.asarray(log["joint_names"])] if "joint_names" in log else None
    key = "footsteps_nominal" if "footsteps_nominal" in log else "footsteps_planned"  # the plan before adaptation
    planned = np.asarray(log[key], float).reshape(-1, 7) if key in log else None
    exe = np.asarray(log["footsteps_executed"], float).reshape(-1, 5) if "footsteps_executed" in log else None
    p_t, p_d = _scalar(log, "push_time"), _scalar(log, "push_duration")
    p_f = np.asarray(log["push_force"], float).ravel() if "push_force" in log else None
    p_pt = np.asarray(log["push_point_world"], float) if "push_point_world" in log else None
    p_on = np.asarray(log["push_active"], bool).ravel() if "push_active" in log else None
    sole = np.asarray(log["sole_size"], float) if "sole_size" in log else None
    times = np.arange(t[0], t[-1] + 1e-9, 1.0 / fps)
    idx = np.clip(np.searchsorted(t, times), 0, len(t) - 1)
    body = str(_scalar(log, "push_body")) if "push_body" in log else None
    local = np.asarray(log["push_point"], float).ravel() if "push_point" in log else np.zeros(3)
    fid = None
    if geometry is not None and body is not None and geometry.model.existFrame(body):
        fid = geometry.model.getFrameId(body)
    prev = -1
    for k in idx:
        f = {"t": float(t[k])}
        for key in ("qpos", "com", "dcm", "dcm_est", "dcm_ref", "cop", "cop_ref", "com_ref", "com_cmd", "support"):
            if key in log:
                f[key] = log[key][k]
        if names is not None:
            f["joint_names"] = names
        if planned is not None:
            f["footsteps_planned"] = planned
        if exe is not None:
            f["footsteps_executed"] = exe[exe[:, 1] <= t[k] + 1e-9]
        if p_t is not None and p_f is not None:
            if p_on is not None and len(p_on) == len(t):
                active = bool(p_on[prev + 1:k + 1].any())
            else:
                active = bool(p_t < t[k] + 1e-9 and (prev < 0 or t[prev] < p_t + (p_d or 0.0)))
            f["push_active"] = active
            f["push_force"] = p_f
            if p_pt is not None and p_pt.ndim == 2:
                f["push_point"] = p_pt[k]
            elif fid is not None and active and "qpos" in log and names is not None:
                pin = geometry.pin
                q = geometry.q_from_qpos(log["qpos"][k], names)
                pin.framesForwardKinematics(geometry.model, geometry.data, q)
                f["push_point"] = geometry.data.oMf[fid].act(local)
            elif "com" in log:  # no world push point in the log: the arrow points at the CoM
                f["push_point"] = np.asarray(log["com"][k], float)
        if sole is not None:
            f["sole_size"] = sole
        prev = int(k)
        yield f


def build_replay(log, robot=None, fps: float = 30.0):
    """A recording :class:`Viewer` (no server) holding the whole log's animation."""
    from .viewer import Viewer

    spec = robot_from_log(log, robot)
    sole = np.asarray(log["sole_size"], float) if "sole_size" in log else None
    v = Viewer(spec, open_server=False, record=True, terrain=terrain_from_log(log), fps=fps, sole_size=sole)
    for f in frames_from_log(log, fps, geometry=v.robot):
        v.update(f)
    return v


# Keys a replay reads: (shape, dtype kinds). In a shape, "K" is len(t), None any length, an int
# that length exactly; "*7" means any array of a multiple of 7 numbers (reshaped to rows of 7).
_NUM = "biuf"
LOG_SCHEMA = {
    "t": (("K",), "iuf"),
    "qpos": (("K", None), "iuf"),
    "joint_names": ((None,), "US"),
    "robot": ((), "US"),
    "com": (("K", 3), "iuf"),
    "com_cmd": (("K", 3), "iuf"),
    **{k: (("K", 2), "iuf") for k in ("dcm", "dcm_est", "dcm_ref", "cop", "cop_ref", "com_ref")},
    "support": (("K", None, 2), "iuf"),
    "footsteps_nominal": ("*7", "iuf"),
    "footsteps_planned": ("*7", "iuf"),
    "footsteps_executed": ("*5", "iuf"),
    "push_time": ((), "iuf"),
    "push_duration": ((), "iuf"),
    "push_force": ((3,), "iuf"),
    "push_point_world": (("K", 3), "iuf"),
    "push_active": (("K",), _NUM),
    "push_body": ((), "US"),
    "push_point": ((3,), "iuf"),
    "sole_size": ((2,), "iuf"),
    "terrain_heights": ((None, None), "iuf"),
    "terrain_cell": ((), "iuf"),
    "terrain_origin": ((2,), "iuf"),
}


def _check_log(p: Path, log: dict) -> None:
    """WbcError (one line naming ``p`` and the key) unless ``log`` fits :data:`LOG_SCHEMA` and the
    module docstring's rules."""
    from wbc_dcm.config import MAX_RUN_DURATION
    from wbc_dcm.errors import WbcError
    from wbc_dcm.terrain import MAX_POINTS

    def bad(key, why):
        return WbcError(f"{p}: log key {key!r} {why}")

    missing = [k for k in ("t", "qpos") if k not in log]
    if missing:
        raise WbcError(f"{p}: log has no {', '.join(missing)}")
    t = log["t"]
    if t.ndim != 1 or len(t) == 0:
        raise bad("t", f"must be a non-empty 1-D array of times, got shape {t.shape}")
    K = len(t)
    for key, (shape, kinds) in LOG_SCHEMA.items():
        if key not in log:
            continue
        a = log[key]
        if a.dtype.kind not in kinds:
            raise bad(key, f"has dtype {a.dtype}")
        if isinstance(shape, str):  # "*n": any array of a multiple of n numbers
            if a.size % int(shape[1:]):
                raise bad(key, f"must hold rows of {shape[1:]} numbers, got shape {a.shape}")
            continue
        want = tuple(K if d == "K" else d for d in shape)
        if a.ndim != len(want) or any(w is not None and w != n for w, n in zip(want, a.shape)):
            raise bad(key, f"has shape {a.shape}, expected {tuple('any' if w is None else w for w in want)}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise bad("t", "must be finite and non-decreasing")
    if t[-1] - t[0] > MAX_RUN_DURATION:
        raise bad("t", f"spans {t[-1] - t[0]:.3g} s, more than a run's {MAX_RUN_DURATION:.0f} s")
    q = log["qpos"]
    names = log.get("joint_names")
    if q.shape[1] < 7 or (names is not None and q.shape[1] != 7 + len(names)):
        n = "7 + len(joint_names)" if names is not None else "at least 7"
        raise bad("qpos", f"has {q.shape[1]} columns, expected {n} (free joint, then the joints)")
    rows = ~np.all(np.isfinite(q), axis=1)
    if rows.any():
        raise bad("qpos", f"has {int(rows.sum())} of {K} rows not finite (the first at t = {float(t[np.argmax(rows)]):.3f} s)")
    for key in ("push_time", "push_duration", "push_force", "push_point", "sole_size", "terrain_cell",
                "terrain_origin", "terrain_heights"):
        if key in log and not np.all(np.isfinite(log[key])):
            raise bad(key, "must be finite")
    if "sole_size" in log and not np.all(log["sole_size"] > 0):
        raise bad("sole_size", "must be positive")
    terrain = [k for k in ("terrain_heights", "terrain_cell", "terrain_origin") if k in log]
    if terrain and len(terrain) != 3:
        raise WbcError(f"{p}: log has {', '.join(terrain)} but not all of terrain_heights, terrain_cell, terrain_origin")
    if terrain:
        h = log["terrain_heights"]
        if min(h.shape) < 2 or h.size > MAX_POINTS or not float(log["terrain_cell"]) > 0:
            raise bad("terrain_heights", f"must be a grid of 2 x 2 to {MAX_POINTS} points with a positive cell, "
                                         f"got shape {h.shape}")


def load_log(path) -> dict:
    """``RUN_DIR`` or ``RUN_DIR/log.npz`` -> dict of arrays. Raises WbcError (one line) if missing,
    unreadable or not a log a replay can draw (:func:`_check_log`)."""
    from wbc_dcm.errors import WbcError

    p = Path(path)
    if p.is_dir():
        p = p / "log.npz"
    if not p.is_file():
        raise WbcError(f"{p}: no such log (expected RUN_DIR/log.npz from `wbc-dcm run`)")
    try:
        with np.load(p, allow_pickle=False) as z:
            log = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        why = " ".join(str(e).split())[:120]
        raise WbcError(f"{p}: cannot read the log ({type(e).__name__}: {why})") from None
    _check_log(p, log)
    return log


def write_replay(log_or_path, out, robot=None, fps: float = 30.0, title: str | None = None) -> str:
    """Write the self-contained HTML replay of a log (dict) or ``RUN_DIR``; returns the output path."""
    import html

    from wbc_dcm.outputs import atomic_file

    log = load_log(log_or_path) if isinstance(log_or_path, (str, os.PathLike)) else log_or_path
    v = build_replay(log, robot, fps)
    try:
        with atomic_file(out) as tmp:  # whole or not at all
            v.save_html(tmp, title=html.escape(title or f"wbc-dcm replay: {Path(str(out)).stem}"))
        return str(out)
    finally:
        v.close()


# ---- synthetic data (tests, demos) --------------------------------------------------------------


def fake_frame(spec, t: float, q0=None, joint_names=None) -> dict:
    """A synthetic frame at time ``t``: the standing robot moving forward at 0.25 m/s with a 0.6 Hz
    lateral sway and bending knees; markers that move with it; a push from t = 0.5 to 0.7 s."""
    from .viewer import RobotGeometry

    if q0 is None:
        geo = RobotGeometry(spec)
        q0 = geo.standing_q(spec)
        joint_names = [n for n in geo.model.names[2:]]
    names = list(joint_names) if joint_names is not None else list(spec.leg_joints)
    from wbc_dcm.robot import xyzw_to_wxyz

    x, y = 0.25 * t, 0.05 * math.sin(2 * math.pi * 0.6 * t)
    qpos = np.zeros(7 + len(names))
    qpos[:3] = q0[:3] + [x, y, -0.01 * (1 - math.cos(2 * math.pi * t))]
    yaw = 0.1 * math.sin(2 * math.pi * 0.3 * t)
    qpos[3:7] = xyzw_to_wxyz([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
    qpos[7:] = q0[7:7 + len(names)]
    for i, n in enumerate(names):
        if "knee" in n:
            qpos[7 + i] += 0.3 * math.sin(2 * math.pi * 0.6 * t + (0 if "left" in n else math.pi)) ** 2
    com = np.array([x, y, 0.78])
    dcm = com[:2] + np.array([0.08, 0.04 * math.cos(2 * math.pi * 0.6 * t)])
    sx, sy = spec.sole_size
    side = 1 if math.sin(2 * math.pi * 0.6 * t) > 0 else 0
    fy = 0.1 if side == 0 else -0.1
    fx = round(x / 0.15) * 0.15
    support = np.array([[fx - sx / 2, fy - sy / 2], [fx + sx / 2, fy - sy / 2], [fx + sx / 2, fy + sy / 2], [fx - sx / 2, fy + sy / 2]])
    planned = np.array([[i % 2, 0.15 * i, 0.1 if i % 2 == 0 else -0.1, 0.0, 0.0, 0.8 * i, 0.8 * i + 0.7] for i in range(12)])
    n_exe = int(t / 0.4)
    exe = np.array([[i % 2, 0.4 * i, 0.15 * i + 0.02, (0.1 if i % 2 == 0 else -0.1) + 0.01, 0.0] for i in range(n_exe)]).reshape(-1, 5)
    push = 0.5 <= t < 0.7
    return {
        "t": float(t), "qpos": qpos, "joint_names": names, "com": com, "dcm": dcm,
        "dcm_est": dcm + [0.01, -0.01], "dcm_ref": dcm + [-0.03, 0.02], "cop": np.array([fx, fy]),
        "cop_ref": np.array([fx + 0.02, fy]), "com_ref": com[:2] + [0.01, 0], "com_cmd": com + [0.01, 0, 0], "support": support,
        "footsteps_planned": planned, "footsteps_executed": exe, "push_active": push,
        "push_force": np.array([0.0, 300.0, 0.0]), "push_point": com + [0, -0.12, 0.25],
        "sole_size": np.array(spec.sole_size),
    }


def fake_log(spec, duration: float = 2.0, rate: float = 200.0, terrain: bool = False) -> dict:
    """A synthetic ``log.npz``-like dict (200 Hz) from :func:`fake_frame`, with the log's keys."""
    from .viewer import RobotGeometry

    geo = RobotGeometry(spec)
    q0 = geo.standing_q(spec)
    names = [n for n in geo.model.names[2:]]
    ts = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    fr = [fake_frame(spec, t, q0, names) for t in ts]
    log = {k: np.array([f[k] for f in fr]) for k in ("t", "qpos", "com", "dcm", "dcm_est", "dcm_ref", "cop", "cop_ref", "com_ref", "com_cmd")}
    log["cop_cmd"] = log["cop_meas"] = log["cop"]
    sup = np.full((len(ts), 8, 2), np.nan)
    for i, f in enumerate(fr):
        sup[i, :4] = f["support"]
    log["support"] = sup
    log["joint_names"] = np.array(names)
    log["footsteps_planned"] = fr[-1]["footsteps_planned"]
    log["footsteps_executed"] = fr[-1]["footsteps_executed"]
    log["touchdowns"] = fr[-1]["footsteps_executed"][:, 1:]
    log["push_time"], log["push_duration"] = np.float64(0.5), np.float64(0.2)
    log["push_force"] = np.array([0.0, 300.0, 0.0])
    log["push_point_world"] = np.array([f["push_point"] for f in fr])
    log["sole_size"] = np.array(spec.sole_size)
    log["robot"] = np.array(spec.name)
    log["omega"] = np.float64(3.5)
    if terrain:
        ny, nx = 41, 81
        X, Y = np.meshgrid(np.arange(nx) * 0.05 - 1.0, np.arange(ny) * 0.05 - 1.0)
        log["terrain_heights"] = 0.02 * np.sin(3 * X) * np.cos(2 * Y) * (np.hypot(X, Y) > 0.4)
        log["terrain_cell"] = np.float64(0.05)
        log["terrain_origin"] = np.array([-1.0, -1.0])
    return log
