"""python -m services.ros2_bridge --swarm lab --connect tcp/127.0.0.1:7447 --ros-distro jazzy --ros-domain 0"""

import sys

from services.ros2_bridge.main import cli

sys.exit(cli())
