"""Headless task-stack example: shift the CoM over the right foot, lift the left foot 5 cm.

    python examples/task_stack.py [robot]     # biped12 (default) or talos
"""

import sys

import numpy as np

from wbc_dcm.robot import build_placo, load_robot
from wbc_dcm.task_stack import TaskStack

spec = load_robot(sys.argv[1] if len(sys.argv) > 1 else "biped12")
robot = build_placo(spec)  # standing posture, soles flat on z = 0

stack = TaskStack(robot, dt=0.005, velocity_limits=True)
stack.add_foot("left_foot", priority="hard")
stack.add_foot("right_foot", priority="hard")
stack.add_com(weight=100.0)
stack.add_trunk_orientation(weight=10.0)
stack.add_posture(weight=1e-3)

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
