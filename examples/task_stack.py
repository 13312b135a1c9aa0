"""Headless task-stack example: shift the CoM over the right foot, lift the left foot 5 cm, and
(on a robot with free arms) reach forward with the left hand and point the right hand down.

    python examples/task_stack.py [robot]     # talos_arms (default), talos or biped12

Tasks are added by kind (wbc_dcm.task_stack.KINDS: frame, position, orientation, relative_frame,
relative_position, relative_orientation, com, axis_align, distance, joints, centroidal_momentum,
regularization); every parameter is checked when added, and a target for a task that does not
exist raises ConfigError listing those there are.
"""

import sys

import numpy as np

from wbc_dcm.errors import ConfigError
from wbc_dcm.robot import build_placo, load_robot
from wbc_dcm.task_stack import TaskStack

spec = load_robot(sys.argv[1] if len(sys.argv) > 1 else "talos_arms")
robot = build_placo(spec)  # standing posture, soles flat on z = 0

stack = TaskStack(robot, name=spec.name, dt=0.005, velocity_limits=True)
stack.add("frame", "left_foot", frame="left_foot", priority="hard")  # target: where it is now
stack.add("frame", "right_foot", frame="right_foot", priority="hard")
stack.add("com", "com", weight=100.0)
stack.add("orientation", "trunk_orientation", frame="trunk", weight=10.0)
stack.add("joints", "posture", target={j: robot.get_joint(j) for j in robot.joint_names()}, weight=1e-3)
arms = "left_hand" in spec.frames
if arms:
    # the left hand 0.35 m ahead of the trunk (its position in the trunk frame, m); the right
    # gripper's z axis (fingers) towards the ground
    stack.add("relative_position", "left_hand", frame="left_hand", relative_to="trunk",
              target=[0.35, 0.20, -0.10], weight=10.0)
    stack.add("axis_align", "right_hand_down", frame="right_hand", axis=[0.0, 0.0, -1.0],
              target=[0.0, 0.0, -1.0], weight=1.0)

try:
    stack.set_target("left_hnd", [0.3, 0.2, 0.0])
except ConfigError as e:
    print(f"(a misspelt task name: {e})")

com0 = robot.com_world().copy()
left0 = robot.get_T_world_frame("left_foot").copy()
right_y = robot.get_T_world_frame("right_foot")[1, 3]
for tick in range(400):  # 2 s at 5 ms
    s = min(1.0, tick / 200)  # ramp the targets over 1 s, then hold
    left = left0.copy()
    left[2, 3] += 0.05 * max(0.0, (s - 0.5) * 2)  # lift once the CoM is half way over
    stack.set_targets(com=com0 + s * np.array([0.0, right_y - com0[1], 0.0]), left_foot=left)
    q = stack.solve(tick)
    if tick % 100 == 0 or tick == 399:
        errs = ", ".join(f"{k} {v * 1e3:.3f}" for k, v in stack.errors().items())
        print(f"t {tick * 0.005:4.2f} s  CoM {np.round(robot.com_world(), 4)}  errors (mm, mrad): {errs}")
