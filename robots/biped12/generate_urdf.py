"""Write ``biped12.urdf``: the paper's 12-DoF biped (thigh 0.40 m, shank 0.38 m, ~75 kg).

All numbers live in this file; run ``python generate_urdf.py`` to rewrite ``biped12.urdf`` beside it.

Frames (SI units, z up, x forward, y left, every joint frame aligned with the trunk at zero angles):

- ``trunk``: root link (pelvis + torso + arms + head as one 40 kg body), origin at the pelvis centre.
- per leg (prefix ``left_`` / ``right_``): hip yaw (z) at ``(0, +-HIP_Y, -HIP_YAW_Z)``, then hip roll
  (x) and hip pitch (y) intersecting ``HIP_ROLL_Z`` below it (the hip point), knee (y) ``THIGH`` below
  the hip point, ankle pitch (y) ``SHANK`` below the knee, ankle roll (x) at the same point.
- ``left_foot`` / ``right_foot``: massless frames at the sole centre, ``ANKLE_Z`` below the ankle
  and ``SOLE_X`` in front of it, z up, x forward. The sole is a ``SOLE_L x SOLE_W`` rectangle.

Sign conventions: positive hip pitch swings the leg backwards, positive knee bends it (the shank
goes backwards), so a bent-knee stance is ``hip_pitch = -a, knee = a + b, ankle_pitch = -b``.
"""

from __future__ import annotations

import math
from pathlib import Path

# ---- geometry (m) -------------------------------------------------------------------------------
HIP_Y = 0.07  # lateral hip offset: standing feet 0.14 m apart
HIP_YAW_Z = 0.05  # trunk origin -> hip yaw joint
HIP_ROLL_Z = 0.05  # hip yaw joint -> hip roll/pitch point
THIGH = 0.40  # hip pitch axis -> knee axis
SHANK = 0.38  # knee axis -> ankle pitch axis
ANKLE_Z = 0.08  # ankle axes -> sole plane
SOLE_X = 0.02  # sole centre ahead of the ankle axis
SOLE_L, SOLE_W, SOLE_T = 0.22, 0.12, 0.03  # sole rectangle (x, y) and foot plate thickness

# ---- masses (kg) and centres of mass (m, in the link frame) -------------------------------------
TRUNK_M, TRUNK_COM, TRUNK_BOX = 40.0, (0.0, 0.0, 0.145), (0.24, 0.30, 0.50)
HIP_YAW_M, HIP_ROLL_M = 0.4, 0.4
THIGH_M, THIGH_R = 8.0, 0.06
SHANK_M, SHANK_R = 7.6, 0.05
ANKLE_M = 0.2
FOOT_M = 0.8

# ---- joint limits: (lower rad, upper rad, velocity rad/s, effort N m) ---------------------------
LIMITS = {
    "hip_yaw": (-0.6, 0.6, 10.0, 150.0),
    "hip_roll": (-0.6, 0.6, 10.0, 300.0),
    "hip_pitch": (-2.2, 0.8, 12.0, 400.0),
    "knee": (0.0, 2.4, 14.0, 400.0),
    "ankle_pitch": (-1.0, 0.8, 12.0, 400.0),
    "ankle_roll": (-0.5, 0.5, 10.0, 200.0),
}


def box_inertia(m, sx, sy, sz):
    """Diagonal inertia (kg m^2) of a solid box of mass m and sizes sx, sy, sz about its centre."""
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def cylinder_inertia(m, r, h):
    """Diagonal inertia (kg m^2) of a solid cylinder along z about its centre."""
    side = m * (3 * r**2 + h**2) / 12
    return (side, side, m * r**2 / 2)


def _v(xyz):
    return " ".join(f"{x:.6g}" for x in xyz)


def link(name, mass, com, inertia, geoms):
    """A link with an inertial and one visual+collision per geometry ``(xyz, shape, dims)``."""
    ixx, iyy, izz = inertia
    out = [f'  <link name="{name}">']
    out.append(f'    <inertial><origin xyz="{_v(com)}" rpy="0 0 0"/><mass value="{mass:.6g}"/>')
    out.append(f'      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>')
    for xyz, shape, dims in geoms:
        if shape == "box":
            g = f'<box size="{_v(dims)}"/>'
        else:
            g = f'<cylinder radius="{dims[0]:.6g}" length="{dims[1]:.6g}"/>'

        for tag in ("visual", "collision"):
            out.append(f'    <{tag}><origin xyz="{_v(xyz)}" rpy="0 0 0"/><geometry>{g}</geometry></{tag}>')
    out.append("  </link>")
    return "\n".join(out)


def frame_link(name):
    return f'  <link name="{name}"/>'


def joint(name, kind, parent, child, xyz, axis=None):
    out = [f'  <joint name="{name}" type="{kind}">', f'    <parent link="{parent}"/><child link="{child}"/>']
    out.append(f'    <origin xyz="{_v(xyz)}" rpy="0 0 0"/>')
    if axis is not None:
        lo, hi, vel, eff = LIMITS[name.split("_", 1)[1]]
        out.append(f'    <axis xyz="{_v(axis)}"/><limit lower="{lo}" upper="{hi}" velocity="{vel}" effort="{eff}"/>')
    out.append("  </joint>")
    return "\n".join(out)


def leg(side):
    s = 1.0 if side == "left" else -1.0
    p = f"{side}_"
    parts = [
        link(p + "hip_yaw_link", HIP_YAW_M, (0, 0, -HIP_YAW_Z / 2), cylinder_inertia(HIP_YAW_M, 0.04, HIP_YAW_Z),
             [((0, 0, -HIP_YAW_Z / 2), "cylinder", (0.04, HIP_YAW_Z))]),
        joint(p + "hip_yaw", "revolute", "trunk", p + "hip_yaw_link", (0, s * HIP_Y, -HIP_YAW_Z), (0, 0, 1)),
        link(p + "hip_roll_link", HIP_ROLL_M, (0, 0, 0), cylinder_inertia(HIP_ROLL_M, 0.05, 0.08), [((0, 0, 0), "cylinder", (0.05, 0.08))]),
        joint(p + "hip_roll", "revolute", p + "hip_yaw_link", p + "hip_roll_link", (0, 0, -HIP_ROLL_Z), (1, 0, 0)),
        link(p + "thigh_link", THIGH_M, (0, 0, -THIGH / 2), cylinder_inertia(THIGH_M, THIGH_R, THIGH),
             [((0, 0, -THIGH / 2), "cylinder", (THIGH_R, THIGH))]),
        joint(p + "hip_pitch", "revolute", p + "hip_roll_link", p + "thigh_link", (0, 0, 0), (0, 1, 0)),
        link(p + "shank_link", SHANK_M, (0, 0, -SHANK / 2), cylinder_inertia(SHANK_M, SHANK_R, SHANK),
             [((0, 0, -SHANK / 2), "cylinder", (SHANK_R, SHANK))]),
        joint(p + "knee", "revolute", p + "thigh_link", p + "shank_link", (0, 0, -THIGH), (0, 1, 0)),
        link(p + "ankle_link", ANKLE_M, (0, 0, 0), cylinder_inertia(ANKLE_M, 0.035, 0.06), [((0, 0, 0), "cylinder", (0.035, 0.06))]),
        joint(p + "ankle_pitch", "revolute", p + "shank_link", p + "ankle_link", (0, 0, -SHANK), (0, 1, 0)),
        link(p + "foot_link", FOOT_M, (SOLE_X, 0, -ANKLE_Z + SOLE_T / 2), box_inertia(FOOT_M, SOLE_L, SOLE_W, SOLE_T),
             [((SOLE_X, 0, -ANKLE_Z + SOLE_T / 2), "box", (SOLE_L, SOLE_W, SOLE_T))]),
        joint(p + "ankle_roll", "revolute", p + "ankle_link", p + "foot_link", (0, 0, 0), (1, 0, 0)),
        frame_link(p + "foot"),
        joint(p + "sole_fixed", "fixed", p + "foot_link", p + "foot", (SOLE_X, 0, -ANKLE_Z)),
    ]
    return parts


def urdf() -> str:
    parts = ['<?xml version="1.0"?>', "<!-- generated by generate_urdf.py: edit the numbers there, not here -->", '<robot name="biped12">']
    parts.append(link("trunk", TRUNK_M, TRUNK_COM, box_inertia(TRUNK_M, *TRUNK_BOX), [(TRUNK_COM, "box", TRUNK_BOX)]))
    for side in ("left", "right"):
        parts += leg(side)
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def total_mass() -> float:
    return TRUNK_M + 2 * (HIP_YAW_M + HIP_ROLL_M + THIGH_M + SHANK_M + ANKLE_M + FOOT_M)


def standing_pitch(knee: float) -> tuple[float, float]:
    """(hip_pitch, ankle_pitch) that put the ankle straight below the hip with the sole flat."""
    # THIGH sin(a) = SHANK sin(knee - a): solve for the thigh angle a by bisection.
    lo, hi = 0.0, knee
    for _ in range(60):
        a = 0.5 * (lo + hi)
        if THIGH * math.sin(a) - SHANK * math.sin(knee - a) > 0:
            hi = a
        else:
            lo = a
    return -a, -(knee - a)


if __name__ == "__main__":
    out = Path(__file__).with_name("biped12.urdf")
    out.write_text(urdf())
    print(f"wrote {out} (total mass {total_mass():.2f} kg)")
    for knee in (0.5, 0.6, 0.7):
        hp, ap = standing_pitch(knee)
        print(f"knee {knee}: hip_pitch {hp:.5f} ankle_pitch {ap:.5f}")
