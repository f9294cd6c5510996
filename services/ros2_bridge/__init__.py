"""The ROS 2 bridge service: `dmpc ros2-bridge` or `python -m services.ros2_bridge` (see main.py)."""
