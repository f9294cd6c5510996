"""The ROS 2 bridge: the swarm's poses, applied inputs, formation goal and TF as ROS 2 topics over rmw_zenoh.

    dmpc ros2-bridge --swarm lab --ros-distro jazzy --ros-domain 0 --connect tcp/127.0.0.1:7447
    python -m services.ros2_bridge --help

Subscribes to `state`, `input/*` and `run` of the swarm and puts, on the same Zenoh session, what rmw_zenoh
would put for a ROS 2 node `/<swarm>/dmpc_bridge` (schemas/ros2.py builds every byte):

    /<swarm>/robot_<i>/pose      geometry_msgs/PoseStamped   each robot's pose at the start of a step (`state`)
    /<swarm>/robot_<i>/cmd_vel   geometry_msgs/Twist         the input agent i applies (`input/<i>`): v, omega
    /<swarm>/formation_goal      geometry_msgs/PoseArray     each robot's goal pose (`run` start; queried at start)
    /tf                          tf2_msgs/TFMessage          <frame> -> <swarm>/robot_<i>, from each `state`

A publisher (a Zenoh publisher and its liveliness token) is declared the first time its topic has something
to say, so `ros2 topic list` shows the robots of the running swarm. Every sample carries rmw_zenoh's 33-byte
attachment with a sequence number per publisher from 1. Malformed swarm messages are counted
(`dmpc_ros2_invalid_messages_total`) and dropped. Zenoh callbacks only queue (services.common.node);
decoding and the puts happen on the main thread, in `serve`. The mapping (`mirror`) is pure.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from prometheus_client import Counter

from dmpc.formation import desired_poses
from schemas import keys, ros2, wire
from schemas.messages import Input, RunControl, State
from schemas.ros2 import (
    Header,
    PoseArray,
    PoseStamped,
    RosDistro,
    TFMessage,
    Transform,
    TransformStamped,
    Twist,
    Vector3,
    pose_of,
    stamp_of,
    twist_of,
)
from services.common.node import MAX_QUEUED, Event, Node, Received
from services.common.settings import log_dropped, run_cli, service_session
from services.ros2_bridge.config import Ros2BridgeConfig

NODE_NAME = "dmpc_bridge"
NODE_ID = 0  # publishers get the entity ids after it, as rmw_zenoh counts them per context
STOP_POLL_S = 0.1  # serve looks at the stop flag at least this often
RUN_QUERY_TIMEOUT_S = 2.0
TF_TOPIC = "/tf"

# Labels as every service's: swarm, and the current run's codec ("none" before the first run). `key` of MIRRORED is
# the last segment of the ROS topic (pose, cmd_vel, formation_goal, tf): a few series, not one per robot; `key` of
# INVALID is the swarm key (state, input, run) or `overflow`.
IDS = ["swarm", "codec"]
MIRRORED = Counter("dmpc_ros2_messages_mirrored_total", "ROS 2 samples put by the bridge", [*IDS, "key"])
INVALID = Counter("dmpc_ros2_invalid_messages_total", "Malformed swarm messages the bridge dropped", [*IDS, "key"])


# --- the mapping: swarm messages -> ROS messages, pure ---


def robot_frame(swarm: str, robot: int) -> str:
    """Returns the TF frame of a robot, '<swarm token>/robot_<i>'."""
    return f"{ros2.ros_name_token(swarm)}/robot_{int(robot)}"


def goal_topic(swarm: str) -> str:
    return ros2.check_topic_name(f"{ros2.swarm_namespace(swarm)}/formation_goal")


Mirrored = tuple[str, type, Any]  # (ROS topic, message class, message)


def mirror(msg: State | Input | RunControl, swarm: str, frame_id: str) -> list[Mirrored]:
    """Returns the ROS samples of one valid swarm message: a pose per robot and the TF of a State, the cmd_vel of
    an Input, the formation goal of a run start (nothing for a run stop)."""
    match msg:
        case State():
            header = Header(stamp=stamp_of(msg.sent_s), frame_id=frame_id)
            out: list[Mirrored] = [(ros2.robot_topic(swarm, i, "pose"), PoseStamped,
                                    PoseStamped(header=header, pose=pose_of(p))) for i, p in enumerate(msg.poses)]
            transforms = []
            for i, p in enumerate(msg.poses):
                pose = pose_of(p)
                translation = Vector3(x=pose.position.x, y=pose.position.y, z=0.0)
                transforms.append(TransformStamped(header=header, child_frame_id=robot_frame(swarm, i),
                                                   transform=Transform(translation=translation,
                                                                       rotation=pose.orientation)))
            return out + [(TF_TOPIC, TFMessage, TFMessage(transforms=transforms))]
        case Input():
            return [(ros2.robot_topic(swarm, msg.agent, "cmd_vel"), Twist, twist_of(msg.u))]
        case RunControl(command="start"):
            sc = msg.scenario
            goals = desired_poses(np.array(sc.goal, dtype=float), np.array(sc.formation, dtype=float))
            header = Header(stamp=stamp_of(msg.started_s), frame_id=frame_id)
            return [(goal_topic(swarm), PoseArray, PoseArray(header=header, poses=[pose_of(g) for g in goals]))]
    return []


def decode(topic: str, key: str, payload: bytes) -> State | Input | RunControl:
    """Returns the message of a `state`, `input/<i>` or `run` sample; raises WireError if it is malformed."""
    if topic == "state":
        return wire.decode(payload, State)
    if topic == "run":
        return wire.decode(payload, RunControl)
    msg = wire.decode(payload, Input)
    if keys.agent_of(key) != msg.agent:
        raise wire.WireError(f"agent id {msg.agent} does not match key {key}")
    return msg


# --- the ROS side: one publisher per topic ---


@dataclass
class RosPublisher:
    """What one ROS publisher of the bridge puts under: its data key, its liveliness token and its GID."""

    topic: str
    key: str
    token: str
    gid: bytes
    sequence_number: int = 0  # of the last sample put

    def next_attachment(self, now_ns: int) -> bytes:
        """Returns the attachment of the next sample (sequence number + 1)."""
        self.sequence_number += 1
        return ros2.encode_attachment(ros2.Attachment(self.sequence_number, now_ns, self.gid))


class RosGraph:
    """The bridge's node and publishers in ROS terms (names, keys, tokens); pure, the Zenoh side is Ros2Bridge's."""

    def __init__(self, swarm: str, domain_id: int, distro: RosDistro, session_id: str):
        self.swarm, self.domain_id, self.distro, self.session_id = swarm, domain_id, RosDistro(distro), session_id
        self.namespace = ros2.swarm_namespace(swarm)
        self.node_token = ros2.node_token(domain_id, session_id, NODE_ID, self.namespace, NODE_NAME)
        self.publishers: dict[str, RosPublisher] = {}

    def publisher(self, topic: str, cls: type) -> tuple[RosPublisher, bool]:
        """Returns (the publisher of topic, whether it is new); a new one gets the next entity id."""
        pub = self.publishers.get(topic)
        if pub is not None:
            return pub, False
        entity_id = NODE_ID + 1 + len(self.publishers)
        token = ros2.publisher_token(self.domain_id, self.session_id, NODE_ID, entity_id, self.namespace, NODE_NAME,
                                     topic, cls, self.distro)
        pub = RosPublisher(topic, ros2.topic_key_expr(self.domain_id, topic, cls, self.distro), token,
                           ros2.gid_from_token(token))
        self.publishers[topic] = pub
        return pub, True


class Ros2Bridge(Node):
    """Mirrors one swarm onto ROS 2 topics on its Zenoh session; `serve()` runs until stopped."""

    def __init__(self, config: Ros2BridgeConfig, session: zenoh.Session, log, max_queued: int = MAX_QUEUED):
        super().__init__(session, max_queued)
        self.config, self.log = config, log
        self.stopping = threading.Event()
        self.ids = (config.swarm, "none")  # IDS of the metrics: the current run's codec
        self.graph = RosGraph(config.swarm, config.ros_domain, RosDistro(config.ros_distro), str(session.info.zid()))
        self.tokens = [session.liveliness().declare_token(self.graph.node_token)]
        self.zenoh_publishers: dict[str, zenoh.Publisher] = {}
        swarm = config.swarm
        self.subscribe("state", keys.state_key(swarm))
        self.subscribe("input", keys.input_key(swarm))
        self.subscribe("run", keys.run_key(swarm))
        self.ask_run()

    def ask_run(self) -> None:
        """Queries `run` (the simulator answers with the current run), so that a bridge started in the middle of a run
        publishes its formation goal too; the answer is queued like a sample."""
        key = keys.run_key(self.config.swarm)

        def callback(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._put(Received("run", key, reply.ok.payload.to_bytes()), "run")

        self.session.get(key, callback, timeout=RUN_QUERY_TIMEOUT_S)

    def overflow(self, topic: str) -> None:
        INVALID.labels(*self.ids, "overflow").inc()

    def handle(self, event: Event) -> None:
        if not isinstance(event, Received):
            return
        try:
            msg = decode(event.topic, event.key, event.payload)
            samples = mirror(msg, self.config.swarm, self.config.frame_id)
            payloads = [(topic, cls, ros2.encode_cdr(ros_msg)) for topic, cls, ros_msg in samples]
        except (wire.WireError, ros2.Ros2WireError) as err:  # a robot id no ROS name can hold is malformed too
            INVALID.labels(*self.ids, event.topic).inc()
            log_dropped(self.log, event.topic, err)
            return
        if isinstance(msg, RunControl) and msg.command == "start":
            self.ids = (self.config.swarm, msg.codec)
        for topic, cls, payload in payloads:
            self.put(topic, cls, payload)

    def put(self, topic: str, cls: type, payload: bytes) -> None:
        """Puts one CDR sample on topic's key with its attachment, declaring the publisher and its token first."""
        pub, new = self.graph.publisher(topic, cls)
        if new:
            self.zenoh_publishers[topic] = self.session.declare_publisher(pub.key)
            self.tokens.append(self.session.liveliness().declare_token(pub.token))
            self.log.info("publishing %s (%s) on %s", topic, cls.ros_type, pub.key)
        self.zenoh_publishers[topic].put(payload, attachment=pub.next_attachment(time.time_ns()))
        MIRRORED.labels(*self.ids, topic.rsplit("/", 1)[-1]).inc()

    def serve(self) -> int:
        """Mirrors until the process is stopped; returns the exit code."""
        while not self.stopping.is_set():
            self.wait(time.monotonic() + STOP_POLL_S, self.stopping.is_set)
        return 0

    def close(self) -> None:
        """Undeclares the tokens (ROS tools see the node go) and the publishers."""
        for token in self.tokens:
            token.undeclare()
        for publisher in self.zenoh_publishers.values():
            publisher.undeclare()
        self.tokens, self.zenoh_publishers = [], {}


def main(config: Ros2BridgeConfig) -> int:
    """Runs the ROS 2 bridge; returns the exit code."""
    with service_session(config, "ros2-bridge") as (session, log):
        bridge = Ros2Bridge(config, session, log)
        signal.signal(signal.SIGTERM, lambda *_: bridge.stopping.set())
        log.info("ROS 2 node %s%s on domain %d (%s)", bridge.graph.namespace + "/", NODE_NAME, config.ros_domain,
                 config.ros_distro)
        try:
            return bridge.serve()
        except KeyboardInterrupt:
            return 130
        finally:
            bridge.close()


def cli(argv: list[str] | None = None) -> int:
    """`dmpc ros2-bridge ...`: returns the exit code."""
    return run_cli(Ros2BridgeConfig, main, argv, "dmpc ros2-bridge")


if __name__ == "__main__":
    sys.exit(cli())
