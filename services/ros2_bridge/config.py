"""Settings of the ROS 2 bridge (flags or DMPC_* environment variables).

    dmpc ros2-bridge --swarm lab --ros-distro jazzy --ros-domain 0 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from schemas.ros2 import MAX_ROS_DOMAIN
from services.common.settings import ConnectionSettings


class Ros2BridgeConfig(ConnectionSettings):
    """Mirrors one swarm's poses, applied inputs, formation goal and TF onto ROS 2 topics (rmw_zenoh wire format)."""

    ros_distro: Literal["humble", "jazzy", "kilted", "rolling"] = Field(
        "jazzy", description="ROS 2 distribution of the other side (decides the type hash field of keys and tokens)")
    ros_domain: int = Field(0, ge=0, le=MAX_ROS_DOMAIN, description="ROS_DOMAIN_ID of the other side")
    frame_id: str = Field("map", min_length=1, max_length=64, description="the fixed frame of poses, goal and TF")
