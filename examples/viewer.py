"""Show a robot configuration and a few markers in the browser (Meshcat), in a few lines.

    python examples/viewer.py                 # prints a URL; open it, Ctrl-C to stop
    python examples/viewer.py --robot talos
    python examples/viewer.py --no-server --record /tmp/pose.html   # headless: writes a page, no server

The configuration comes from a task stack (as when composing one in a script or a notebook):
CoM 4 cm to the left and the left foot lifted 3 cm, solved by ``wbc_dcm.task_stack.TaskStack``.
"""

import argparse
import time

import numpy as np

from wbc_dcm.robot import build_placo, load_robot
from wbc_dcm.task_stack import TaskStack
from wbc_dcm.viz.viewer import Viewer

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--robot", default="biped12")
ap.add_argument("--no-server", action="store_true", help="start no server (headless; use with --record)")
ap.add_argument("--record", metavar="FILE.html", help="write the scene as a self-contained HTML page")
ap.add_argument("--port", type=int, default=None)
ap.add_argument("--seconds", type=float, default=None, help="keep the server this long (default: until Ctrl-C)")
a = ap.parse_args()

spec = load_robot(a.robot)
robot = build_placo(spec)  # placo.HumanoidRobot, standing, soles on z = 0
stack = TaskStack(robot, dt=0.005)  # a small task stack: CoM 4 cm to the left, left foot lifted 3 cm
stack.add_foot("left_foot")
stack.add_foot("right_foot")
stack.add_com(weight=100.0)
stack.add_trunk_orientation(weight=10.0)
stack.add_posture(weight=1e-3)
left = robot.get_T_world_frame("left_foot").copy()
left[2, 3] += 0.03
stack.set_targets(com=robot.com_world() + [0.0, 0.04, 0.0], left_foot=left)
for tick in range(100):
    q = stack.solve(tick)
# q: Pinocchio order, [x y z qx qy qz qw, joints]
c = robot.com_world()

with Viewer(spec, open_server=not a.no_server, port=a.port, record=bool(a.record)) as v:
    v.display(q)
    v.markers(com=c, dcm_ref=c[:2] + [0.03, 0.0], cop_ref=c[:2],
              footsteps_planned=np.array([[0, 0.15, 0.1, 0.0, 0.0, 0.0, 0.8], [1, 0.30, -0.1, 0.0, 0.0, 0.8, 1.6]]))
    v.point("left sole target (green)", robot.get_T_world_frame("left_foot")[:3, 3], color=0x00CC00)
    if a.record:
        print(f"page -> {v.save_html(a.record)}")
    if v.url:
        print(f"viewer: {v.url}", flush=True)
        try:
            time.sleep(a.seconds if a.seconds is not None else 1e9)
        except KeyboardInterrupt:
            pass
