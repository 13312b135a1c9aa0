"""``wbc-dcm plan``: the gait plan of a scenario sampled on a uniform grid, as arrays for ``.npz``.

Keys (world frame, SI): ``t`` (K,); ``dcm``, ``dcm_vel``, ``cop``, ``com``, ``com_vel`` (K, 2);
``omega``; ``com_height``; ``step_cop`` (M, 2): the CoP reference ``r_i`` of each step of eq. 9 (first
the initial stance between both feet, then one per swing's stance foot, last the final standing
CoP); ``step_t0``, ``step_t1`` (M,): start and end of each step in the instant-transfer model
(``inf`` for the last); ``xi_eos`` (M, 2) end-of-step DCMs (eq. 9); ``blend`` (B, 2): the DSP
windows shaped by the Hermite segments of eqs. 12-14; ``footsteps`` (F, 7): side (0 left, 1 right),
x, y, z, yaw, t_start, t_end of every contact; ``swings`` (n, 5): side, from-footstep, to-footstep,
t_lift, t_land.
"""

from __future__ import annotations

import numpy as np

import math

from .config import Scenario, check_number, run_duration, validate
from .dcm_planner import DcmPlan, plan_from_gait
from .errors import ConfigError
from .footsteps import GaitPlan, plan_footsteps
from .lipm import omega as lipm_omega

# Sampling period of the export (s): from a tenth of the physics step to a second (coarser than any
# step's double support says nothing of the plan).
DT_RANGE = (1e-4, 1.0)
# Samples of one export: 1e6 (a 5000 s plan at the default 5 ms) peaked at 0.5 GB and took 4.5 s
# (measured), so more is refused before any work.
MAX_SAMPLES = 1_000_000


def com_height(sc: Scenario, robot) -> float:
    """LIPM height: the scenario's ``gait.com_height`` or, if 0, the robot's nominal one."""
    return sc.gait.com_height if sc.gait.com_height > 0 else robot.com_height


def make_plan(sc: Scenario, robot) -> tuple[GaitPlan, DcmPlan]:
    """Footsteps and DCM reference of a scenario for a robot (``RobotSpec``)."""
    validate(sc, sole_size=robot.sole_size, com_height=robot.com_height)
    gait = plan_footsteps(sc.gait, sole_size=robot.sole_size)
    return gait, plan_from_gait(gait, lipm_omega(com_height(sc, robot)))


def footstep_array(gait: GaitPlan) -> np.ndarray:
    return np.array(
        [[0.0 if f.side == "left" else 1.0, *f.position, f.yaw, f.t_start, f.t_end] for f in gait.footsteps]
    )


def export(sc: Scenario, robot, dt: float = 0.005) -> dict:
    """Arrays of the plan on a uniform grid of period ``dt`` from 0 to the end of the settle."""
    check_number("--dt", dt, *DT_RANGE)
    gait, plan = make_plan(sc, robot)
    t_end = plan.t_end + sc.gait.final_settle
    n = math.floor(t_end / dt + 0.5) + 1
    if n > MAX_SAMPLES:
        raise ConfigError(f"--dt: {dt} s samples the {t_end:.0f} s plan {n} times, more than {MAX_SAMPLES} "
                          "(a longer --dt, or fewer steps)")
    t = np.arange(0.0, t_end + 0.5 * dt, dt)
    xi, xid = plan.dcm(t)
    c, cv = plan.com(t)
    return {
        "t": t,
        "dcm": xi,
        "dcm_vel": xid,
        "cop": xi - xid / plan.omega,
        "com": c,
        "com_vel": cv,
        "omega": np.float64(plan.omega),
        "com_height": np.float64(com_height(sc, robot)),
        "step_cop": plan.cops,
        "step_t0": plan.step_t0,
        "step_t1": plan.step_t1,
        "xi_eos": plan.xi_eos,
        "blend": plan.blend,
        "footsteps": footstep_array(gait),
        "swings": np.array(
            [[0.0 if s.side == "left" else 1.0, s.src, s.dst, s.t_lift, s.t_land] for s in gait.swings]
        ),
        "sole_size": np.array(robot.sole_size),
    }


def preflight(sc: Scenario, robot, duration: float | None = None) -> tuple[GaitPlan, float]:
    """Every check of a closed-loop or kinematic run that needs no simulation, before any work:
    the scenario against the robot, the plan, the run's length and push (``config.run_duration``)
    and the terrain (loaded, bounded, covering the planned soles). Returns the plan's footsteps
    and the run's simulated seconds; raises ConfigError naming the key."""
    from .terrain import check_covers, make_terrain

    gait, plan = make_plan(sc, robot)
    T = run_duration(sc, plan.t_end, duration)
    terrain = make_terrain(sc.terrain, sc.seed)
    if terrain is not None:
        check_covers(terrain, footstep_array(gait), robot.sole_size)
    return gait, T
