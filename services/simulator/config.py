"""Settings of the plant simulator process (flags or DMPC_* environment variables).

    dmpc simulator --agents 3 --duration-s 10 --timing sync --connect tcp/127.0.0.1:7447
    dmpc simulator --agents 2 --plant ros2 --ros-world-offset "1.5,-2,0.7" --connect tcp/127.0.0.1:7447

The `ros_*` settings are those of the ros2 plant (services/simulator/ros2_plant.py, docs/ROS2.md); `ros_distro` and
`ros_domain` read the same DMPC_ROS_DISTRO and DMPC_ROS_DOMAIN as the ROS 2 bridge.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode

from schemas import ros2
from services.common.settings import ConnectionSettings

Offset = tuple[float, float, float]


class SimulatorConfig(ConnectionSettings):
    """The plant: waits for the agents, publishes the scenario and the poses, applies their inputs."""

    agents: int = Field(..., ge=2, le=64, description="number of robots N")
    horizon: int = Field(20, ge=1, le=128, description="prediction horizon H (announced to the agents)")
    iterations: int = Field(3, ge=1, le=999, description="iterations per time step p_bar")
    duration_s: float = Field(200.0, gt=0, description="simulated time T_end in seconds")
    seed: int = Field(0, ge=0, description="scenario seed (dmpc.scenarios.make_scenario)")
    family: Literal["random", "parking"] = Field("random", description="scenario family: random (the paper's test "
                                                 "tasks) or parking (its parallel-parking tasks)")
    plant: Literal["kinematic", "dynamic", "ros2"] = Field("kinematic", description="plant model (dmpc.plant), or ros2: "
                                                           "robots over ROS 2 topics on rmw_zenoh (docs/ROS2.md)")
    codec: str = Field("none", description="codec the agents must run (checked by them)")
    timing: Literal["sync", "realtime"] = Field("sync", description="barrier steps, or a tick every dt")
    run_id: str | None = Field(None, description="run name (default: time-based)")
    start_timeout_s: float = Field(120.0, gt=0, description="longest wait for all agents to be alive")
    wait_for_metrics: bool = Field(False, description="also wait for the metrics service before starting")
    sync_timeout_s: float = Field(30.0, gt=0, description="sync mode: longest wait for the inputs of a step")
    runs: int = Field(1, ge=0, description="exit after this many runs (0: run again forever)")
    metrics_port: int = Field(0, ge=0, le=65535, description="Prometheus HTTP port (0: none)")
    # the ros2 plant
    ros_distro: Literal["humble", "jazzy", "kilted", "rolling"] = Field(
        "jazzy", description="ros2 plant: ROS 2 distribution of the robots (decides the type hash of keys and tokens)")
    ros_domain: int = Field(0, ge=0, le=ros2.MAX_ROS_DOMAIN, description="ros2 plant: ROS_DOMAIN_ID of the robots")
    ros_pose_source: Literal["odometry", "pose_stamped"] = Field(
        "odometry", description="ros2 plant: poses from nav_msgs/Odometry (the robot) or geometry_msgs/PoseStamped "
                                "(motion capture)")
    ros_pose_topic: str = Field("", description="ros2 plant: topic of robot {i}'s pose ({i}: robot number, {swarm}: "
                                "the swarm's ROS name); empty: /robot_{i}/odom, or /robot_{i}/pose for pose_stamped")
    ros_command: Literal["twist", "twist_stamped"] = Field(
        "twist", description="ros2 plant: commands as geometry_msgs/Twist or TwistStamped")
    ros_command_topic: str = Field("/robot_{i}/cmd_vel", description="ros2 plant: topic of robot {i}'s commands")
    ros_command_frame_id: str = Field("base_link", max_length=64,
                                      description="ros2 plant: header.frame_id of TwistStamped commands")
    ros_world_offset: Annotated[tuple[Offset, ...], NoDecode] = Field(
        ((0.0, 0.0, 0.0),), description="ros2 plant: where the pose frame (odom, motion capture) sits in the swarm's "
                                        "world: 'x,y,yaw' (m, m, rad) for every robot, or one per robot joined by ';'")
    ros_max_pose_age_s: float = Field(0.5, gt=0, le=60, description="ros2 plant: a robot whose pose is this old gets "
                                      "zero commands and the run stops (sync: no answer this long after a command)")
    ros_first_pose_timeout_s: float = Field(10.0, gt=0, description="ros2 plant: longest wait for a robot's first pose")
    ros_predict: bool = Field(True, description="ros2 plant, realtime: the agents get each pose advanced over dt by the "
                              "command the robot is driving, i.e. where it is when this step's inputs reach it")

    @field_validator("ros_world_offset", mode="before")
    @classmethod
    def _offsets(cls, value):
        if isinstance(value, str):
            try:
                value = [tuple(float(v) for v in part.split(",")) for part in value.split(";") if part.strip()]
            except ValueError:
                raise ValueError(f"not 'x,y,yaw[;x,y,yaw...]' numbers: {value!r}") from None
        return value

    @field_validator("ros_world_offset")
    @classmethod
    def _finite(cls, value: tuple[Offset, ...]) -> tuple[Offset, ...]:
        if not value or not all(math.isfinite(v) for offset in value for v in offset):
            raise ValueError("world offsets must be finite numbers, at least one 'x,y,yaw'")
        return value

    @model_validator(mode="after")
    def _ros_topics(self) -> SimulatorConfig:
        if self.plant != "ros2":
            return self
        if len(self.ros_world_offset) not in (1, self.agents):
            raise ValueError(f"ros_world_offset: one 'x,y,yaw' for all robots or {self.agents}, "
                             f"got {len(self.ros_world_offset)}")
        bridge = {ros2.robot_topic(self.swarm, i, leaf) for i in range(self.agents) for leaf in ("pose", "cmd_vel")}
        for name in ("ros_pose_topic", "ros_command_topic"):
            try:
                topics = [self.ros_topic(name, i) for i in range(self.agents)]
            except (KeyError, IndexError) as err:
                raise ValueError(f"{name}: placeholder {err} unknown (there are {{i}} and {{swarm}})") from None
            except ValueError as err:  # Ros2WireError: not a valid ROS 2 name
                raise ValueError(f"{name}: {err}") from None
            if len(set(topics)) != self.agents:
                raise ValueError(f"{name}: every robot needs a topic of its own ({{i}} in it)")
            if bridge & set(topics):  # the bridge mirrors state and inputs there: a loop, or a second commander
                raise ValueError(f"{name}: {sorted(bridge & set(topics))[0]} is the ROS 2 bridge's mirror topic")
        return self

    def ros_topic(self, name: str, robot: int) -> str:
        """Returns robot's pose (name 'ros_pose_topic') or command topic; raises ValueError (Ros2WireError) if invalid."""
        template = getattr(self, name) or ("/robot_{i}/odom" if self.ros_pose_source == "odometry" else "/robot_{i}/pose")
        return ros2.check_topic_name(template.format(i=robot, swarm=ros2.ros_name_token(self.swarm)))

