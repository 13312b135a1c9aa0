"""Walk while the right hand traces a circle in front of the trunk (Talos with free arms).

The walking task stack (tasks/walking.toml) plus two extra tasks: the left hand held where
tasks/walking_hands.toml holds it, the right hand on a vertical circle (the trunk's y-z plane,
0.35 m ahead of the trunk) given as a function of time. Walked kinematically (the planner's CoM and
feet through the task stack, no physics, as `wbc-dcm ik`); prints how closely each hand followed.

    python examples/hand_circle.py [--plot circle.png]
"""

import argparse

import numpy as np

from wbc_dcm.config import load_scenario
from wbc_dcm.kinematic_walk import run_ik
from wbc_dcm.robot import load_robot
from wbc_dcm.task_stack import TaskDef, read_tasks

CENTRE = np.array([0.35, -0.20, -0.12])  # m, in the trunk frame (x forward, y left, z up)
RADIUS = 0.08  # m
PERIOD = 2.0  # s a turn


def circle(t: float) -> np.ndarray:
    """The right hand's target at time t (s): trunk frame, m."""
    a = 2 * np.pi * t / PERIOD
    return CENTRE + RADIUS * np.array([0.0, np.cos(a), np.sin(a)])


parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--plot", help="draw the right hand's path in the trunk frame into this image (png)")
args = parser.parse_args()

left = next(d for d in read_tasks("walking_hands") if d.name == "left_hand")
right = TaskDef("relative_position", "right_hand",
                dict(frame="right_hand", relative_to="trunk", target=circle, weight=10.0))

spec = load_robot("talos_arms")
scenario = load_scenario("flat", ["gait.n_steps=10"])
out = run_ik(scenario, spec, tasks=[left, right])

t, ss = out["t"], out["single_support"]
print(f"{len(t)} ticks ({t[-1]:.1f} s), {len(out['footsteps'])} footsteps, {t[-1] / PERIOD:.1f} turns of the circle")
for name in out["task_names"]:
    e = out[f"task_error_{name}"]
    print(f"  {name}: max error {1e3 * e.max():.2f} mm (single support {1e3 * e[ss].max():.2f} mm), "
          f"mean {1e3 * e.mean():.2f} mm")
print(f"  feet max error {1e3 * max(out['left_foot_error'].max(), out['right_foot_error'].max()):.3f} mm, "
      f"CoM {1e3 * out['com_error'].max():.3f} mm")

if args.plot:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pinocchio as pin

    from wbc_dcm.robot import pin_model

    model = pin_model(spec)
    data = model.createData()
    trunk, hand = model.getFrameId("trunk"), model.getFrameId("right_hand")
    path = []
    for q in out["q"]:
        pin.framesForwardKinematics(model, data, q)
        path.append(data.oMf[trunk].actInv(data.oMf[hand]).translation.copy())
    path, ref = np.array(path), np.array([circle(x) for x in t])
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ref[:, 1], ref[:, 2], color="k", lw=3, alpha=0.3, label="target")
    ax.plot(path[:, 1], path[:, 2], color="tab:red", lw=0.8, label="right hand (model)")
    ax.set_xlabel("y in the trunk frame [m]")
    ax.set_ylabel("z in the trunk frame [m]")
    ax.set_aspect("equal")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=100)
    print(f"plot -> {args.plot}")
