"""The ros2 plant: the robots are real (or Gazebo), read and driven over ROS 2 topics on rmw_zenoh.

    dmpc simulator --agents 2 --plant ros2 --ros-pose-source odometry --connect tcp/127.0.0.1:7447
    python -m tools.fake_robot --robots 2 --connect tcp/127.0.0.1:7447   # robots to drive, when there are none

The simulator's loop stays as it is: `plant.poses` at the start of a step, `plant.step(inputs)` at its end. Here
`poses` are the robots' latest poses from ROS 2 (nav_msgs/Odometry or geometry_msgs/PoseStamped), moved into the
swarm's world frame by the configured offset, and `step` sends each input as geometry_msgs/Twist or TwistStamped
(linear.x = v, angular.z = omega). On the bus the plant is the ROS 2 node `/<swarm>/dmpc_plant` with rmw_zenoh's
keys, attachments and liveliness tokens (schemas/ros2.py): a subscription per pose topic, a publisher per command
topic, reliable, volatile, keep last 10.

When a pose is fresh, and when stale (`PoseBook`, pure: the caller gives the times):
- sync timing is lockstep, for a simulator that steps with the swarm (Gazebo paused between steps,
  tools/fake_robot.py): a read waits for each robot's first pose after the last command. A robot is stale when
  ros_max_pose_age_s has passed since the command it has not answered.
- realtime timing reads the latest poses without waiting; a robot with nothing new since the last read counts as
  missing. It is stale when its latest pose arrived ros_max_pose_age_s ago (the local clock at reception: header
  stamps come from the robot's clock, or from simulated time).
- a robot's first pose may take ros_first_pose_timeout_s.
A stale robot gets zero commands, and so does every other one (the formation stops together); the read raises
PoseStale, and the simulator ends the run with its message as the reason. Every run ends with zero commands.

In realtime a step's inputs leave at its end, a dt after the poses the agents planned from were read; meanwhile the
robots drive the previous step's commands. With ros_predict (the default) the simulator gives the agents each pose
advanced over dt by that command (`predicted`): where the robot will be when the new inputs reach it. The records
keep the poses as read.

Headings are unwrapped: each one is the angle nearest to the robot's previous heading (the first: nearest to the
scenario's initial heading), so they run on as the kinematic plant's do; the cost does not wrap angles.

Counted in Prometheus, labels swarm, codec (the run's) and robot: dmpc_ros2_plant_poses_missing_total,
dmpc_ros2_plant_stale_poses_total, and dmpc_ros2_plant_pose_age_seconds at each read; malformed pose samples (no
rmw_zenoh attachment, bad CDR, not finite) in dmpc_ros2_plant_invalid_messages_total{swarm,codec}.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from prometheus_client import Counter, Gauge

from dmpc.formation import DT_S, unicycle_step
from schemas import ros2
from schemas.ros2 import Header, Odometry, PoseStamped, RosDistro, Twist, TwistStamped
from services.common.node import MAX_QUEUED, Node
from services.common.settings import log_dropped
from services.simulator.config import Offset, SimulatorConfig

NODE_NAME = "dmpc_plant"
NODE_ID = 0  # its subscriptions and publishers get the entity ids after it, as rmw_zenoh counts them per context
QOS = ros2.QosProfile()  # reliable, volatile, keep last 10: what create_publisher(topic, 10) asks for
MAX_POSE_BYTES = 64 * 1024  # an Odometry is about 700 bytes; a bigger sample is refused without being copied
TAU = 2.0 * math.pi

IDS = ["swarm", "codec", "robot"]
POSES_MISSING = Counter("dmpc_ros2_plant_poses_missing_total", "Reads of the robots' poses with nothing new from one", IDS)
POSES_STALE = Counter("dmpc_ros2_plant_stale_poses_total", "Robots whose pose was over the max age (the run stopped)", IDS)
POSE_AGE = Gauge("dmpc_ros2_plant_pose_age_seconds", "Age of a robot's pose at the last read (sync: since the command "
                 "it has not answered, else 0)", IDS)
INVALID = Counter("dmpc_ros2_plant_invalid_messages_total", "Pose samples dropped: malformed, or a flood",
                  ["swarm", "codec"])


class PoseStale(RuntimeError):
    """A robot's pose is too old: every robot has been sent zero commands. The message is the run's stop reason."""


# --- pure: poses in the world frame, headings, commands, freshness ---


def world_pose(pose: ros2.Pose, offset: Offset) -> tuple[float, float, float]:
    """Returns (x, y, heading) in the swarm's world of a pose in a frame that sits at offset = (x, y, yaw) in it."""
    ox, oy, oyaw = offset
    x, y, yaw = pose.position.x, pose.position.y, ros2.yaw_of(pose.orientation)
    c, s = math.cos(oyaw), math.sin(oyaw)
    return ox + c * x - s * y, oy + s * x + c * y, oyaw + yaw


def unwrap(theta: float, reference: float) -> float:
    """Returns theta + 2 pi k, the angle nearest to `reference` (theta itself, unrounded, when k = 0)."""
    turns = round((reference - theta) / TAU)
    return theta + turns * TAU if turns else theta


def pose_in(msg: Odometry | PoseStamped) -> ros2.Pose:
    """Returns the pose a pose message carries (an Odometry's pose.pose, a PoseStamped's pose)."""
    return msg.pose.pose if isinstance(msg, Odometry) else msg.pose


def command_message(u, stamped: bool, stamp_s: float, frame_id: str) -> Twist | TwistStamped:
    """Returns the command of an input u = (v, omega): a Twist, or a TwistStamped stamped stamp_s (UNIX s)."""
    twist = ros2.twist_of(u)
    return TwistStamped(header=Header(stamp=ros2.stamp_of(stamp_s), frame_id=frame_id), twist=twist) if stamped else twist


@dataclass
class PoseBook:
    """Each robot's latest pose, when it came, and whether a read must wait for it or stop the run."""

    poses: np.ndarray  # (N, 3) latest poses in the world; until a robot's first, its heading is the unwrap reference
    max_age_s: float
    first_pose_timeout_s: float
    lockstep: bool  # sync timing: a read waits for the answers to the last command
    received_s: list[float | None] = field(init=False)  # monotonic time of each robot's latest pose
    since_command: list[bool] = field(init=False)
    since_read: list[bool] = field(init=False)
    commanded_s: float | None = None  # when the last commands went out
    begun_s: float = 0.0  # when the wait for the first poses began

    def __post_init__(self):
        self.poses = np.array(self.poses, dtype=float)
        n = len(self.poses)
        self.received_s, self.since_command, self.since_read = [None] * n, [False] * n, [False] * n

    def begin(self, initial: np.ndarray, now: float) -> None:
        """Starts a run: robots not heard from yet unwrap against the initial headings; first poses wait from now."""
        for i, heard in enumerate(self.received_s):
            if heard is None:
                self.poses[i] = initial[i]
        self.begun_s = now

    def offer(self, robot: int, x: float, y: float, heading: float, now: float) -> None:
        """Takes a robot's pose (world frame, heading unwrapped here) that arrived at `now`."""
        self.poses[robot] = (x, y, unwrap(heading, self.poses[robot, 2]))
        self.received_s[robot] = now
        self.since_command[robot] = self.since_read[robot] = True

    def commanded(self, now: float) -> None:
        """Notes that commands went out at `now`: in lockstep, the poses now wait for the answers."""
        self.commanded_s = now
        self.since_command = [False] * len(self.poses)

    def waiting_for(self) -> list[int]:
        """Returns the robots a read waits for: those never heard from and, in lockstep, those yet to answer."""
        return [i for i, heard in enumerate(self.received_s) if heard is None
                or (self.lockstep and self.commanded_s is not None and not self.since_command[i])]

    def age_s(self, robot: int, now: float) -> float:
        """Returns how old the robot's pose is at `now` (never heard from: how long it has been waited for)."""
        if self.received_s[robot] is None:
            return now - self.begun_s
        if self.lockstep:
            return 0.0 if self.commanded_s is None or self.since_command[robot] else now - self.commanded_s
        return now - self.received_s[robot]

    def limit_s(self, robot: int) -> float:
        return self.first_pose_timeout_s if self.received_s[robot] is None else self.max_age_s

    def deadline(self, now: float) -> float:
        """Returns the monotonic time a read may wait until: when the first robot it waits for turns stale."""
        waiting = self.waiting_for()
        return min((now + self.limit_s(i) - self.age_s(i, now) for i in waiting), default=now)

    def stale(self, now: float) -> list[int]:
        """Returns the robots whose pose is, at `now`, as old as its limit or older."""
        return [i for i in range(len(self.poses)) if self.age_s(i, now) >= self.limit_s(i)]

    def read(self) -> list[int]:
        """Returns the robots with no new pose since the previous read, and starts counting anew."""
        missing = [i for i, new in enumerate(self.since_read) if not new]
        self.since_read = [False] * len(self.poses)
        return missing


def predicted(poses: np.ndarray, driving: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    """Returns the poses (N, 3) after dt_s of the commands (N, 2) the robots drive now: in realtime the inputs of a step
    leave at its end, so the robots drive the last step's commands meanwhile and this step's from there on."""
    return unicycle_step(np.asarray(poses, dtype=float), driving[:, 0], driving[:, 1], dt_s)


def stale_reason(robots: list[int], book: PoseBook) -> str:
    """Returns the stop reason for stale robots: a few robot numbers and the configured limit, so few distinct texts."""
    shown = ", ".join(map(str, robots[:8])) + (f" and {len(robots) - 8} more" if len(robots) > 8 else "")
    if any(book.received_s[i] is None for i in robots):
        why = f"no first pose within {book.first_pose_timeout_s:g} s"
    elif book.lockstep:
        why = f"no pose within {book.max_age_s:g} s of the command"
    else:
        why = f"no pose for {book.max_age_s:g} s"
    return f"stale pose: robot{'s' if len(robots) > 1 else ''} {shown}: {why}; every robot sent zero commands"


# --- on the bus ---


@dataclass(frozen=True, slots=True)
class PoseSample:
    """A sample on robot `robot`'s pose topic, queued by its Zenoh callback."""

    robot: int
    payload: bytes
    attachment: bytes | None
    received_s: float  # monotonic, in the callback


@dataclass
class _Publisher:
    publisher: zenoh.Publisher
    gid: bytes
    sequence_number: int = 0


class Ros2Plant(Node):
    """The robots of one swarm over ROS 2 on the simulator's session; `begin` each run, `close` at the end."""

    def __init__(self, config: SimulatorConfig, session: zenoh.Session, log, max_queued: int = MAX_QUEUED):
        super().__init__(session, max_queued)
        self.config, self.log = config, log
        n, distro, domain = config.agents, RosDistro(config.ros_distro), config.ros_domain
        self.pose_cls = Odometry if config.ros_pose_source == "odometry" else PoseStamped
        self.command_cls = TwistStamped if config.ros_command == "twist_stamped" else Twist
        offsets = config.ros_world_offset
        self.offsets = [offsets[i if len(offsets) > 1 else 0] for i in range(n)]
        self.book = PoseBook(np.zeros((n, 3)), config.ros_max_pose_age_s, config.ros_first_pose_timeout_s,
                             lockstep=config.timing == "sync")
        self.codec, self.halted, self.invalid = "none", False, 0
        self._invalid_lock = threading.Lock()  # overflow counts on Zenoh threads
        zid, namespace = str(session.info.zid()), ros2.swarm_namespace(config.swarm)
        self.tokens = [ros2.node_token(domain, zid, NODE_ID, namespace, NODE_NAME)]
        self.publishers: list[_Publisher] = []
        entity = NODE_ID
        for i in range(n):
            pose_topic, command_topic = config.ros_topic("ros_pose_topic", i), config.ros_topic("ros_command_topic", i)
            entity += 1
            self.subscribers.append(session.declare_subscriber(
                ros2.topic_key_expr(domain, pose_topic, self.pose_cls, distro), self._callback(i)))
            self.tokens.append(ros2.subscription_token(domain, zid, NODE_ID, entity, namespace, NODE_NAME, pose_topic,
                                                       self.pose_cls, distro, QOS))
            entity += 1
            token = ros2.publisher_token(domain, zid, NODE_ID, entity, namespace, NODE_NAME, command_topic,
                                         self.command_cls, distro, QOS)
            self.publishers.append(_Publisher(session.declare_publisher(
                ros2.topic_key_expr(domain, command_topic, self.command_cls, distro)), ros2.gid_from_token(token)))
            self.tokens.append(token)
        # declared after the subscriptions: who sees a token finds its subscriber already routed
        self.liveliness = [session.liveliness().declare_token(token) for token in self.tokens]
        log.info("ros2 plant: node %s/%s on domain %d (%s): poses %s (%s) -> commands %s (%s)", namespace, NODE_NAME,
                 domain, distro, config.ros_topic("ros_pose_topic", 0), self.pose_cls.ros_type,
                 config.ros_topic("ros_command_topic", 0), self.command_cls.ros_type)

    def _callback(self, robot: int):
        def callback(sample: zenoh.Sample) -> None:  # on a Zenoh thread: copy and queue, nothing else
            now = time.monotonic()
            small = len(sample.payload) <= MAX_POSE_BYTES
            payload = sample.payload.to_bytes() if small else b""
            attachment = sample.attachment.to_bytes() if sample.attachment is not None and small else None
            self._put(PoseSample(robot, payload, attachment, now), "pose")
        return callback

    def overflow(self, topic: str) -> None:
        self._count_invalid()

    def _count_invalid(self) -> None:
        with self._invalid_lock:
            self.invalid += 1
        INVALID.labels(self.config.swarm, self.codec).inc()

    def handle(self, event: PoseSample) -> None:
        try:
            ros2.decode_attachment(event.attachment)  # rmw_zenoh drops a sample without one; so do we
            msg = ros2.decode_cdr(event.payload, self.pose_cls)
            x, y, heading = world_pose(pose_in(msg), self.offsets[event.robot])
            if not all(map(math.isfinite, (x, y, heading))):
                raise ros2.Ros2WireError(f"a pose that is not finite: {(x, y, heading)}")
        except ros2.Ros2WireError as err:
            self._count_invalid()
            log_dropped(self.log, f"robot {event.robot} pose", err)
            return
        self.book.offer(event.robot, x, y, heading, event.received_s)

    # --- the plant: what the simulator calls ---

    def begin(self, initial: np.ndarray, codec: str) -> Ros2Plant:
        """Starts a run (initial: the scenario's poses, for the first headings' unwrap); returns self."""
        self.codec, self.halted = codec, False
        self.book.begin(np.asarray(initial, dtype=float), time.monotonic())
        return self

    @property
    def poses(self) -> np.ndarray:
        """Returns the robots' poses (N, 3) in the world, fresh as the module docstring says; raises PoseStale (after
        sending every robot zero) if one is too old. After `halt`: the last poses known, at once."""
        if self.halted:
            return self.book.poses.copy()
        self.drain()
        self.wait(self.book.deadline(time.monotonic()), lambda: not self.book.waiting_for())
        now = time.monotonic()
        ids = (self.config.swarm, self.codec)
        for robot in self.book.read():
            POSES_MISSING.labels(*ids, str(robot)).inc()
        for robot in range(len(self.offsets)):
            POSE_AGE.labels(*ids, str(robot)).set(self.book.age_s(robot, now))
        stale = self.book.stale(now)
        if stale:
            for robot in stale:
                POSES_STALE.labels(*ids, str(robot)).inc()
            reason = stale_reason(stale, self.book)
            self.halt(final_poses=False)
            self.log.error("ros2 plant: %s", reason)
            raise PoseStale(reason)
        return self.book.poses.copy()

    def step(self, inputs: np.ndarray) -> np.ndarray:
        """Sends each robot its input (N, 2) as a command (zero once halted, and in realtime to a stale robot);
        returns the poses known now (the new ones come with the next read)."""
        self.drain()  # poses here already came before these commands
        u = np.array(inputs, dtype=float).reshape(len(self.offsets), 2)
        if self.halted:
            u[:] = 0.0
        elif not self.book.lockstep:
            u[self.book.stale(time.monotonic())] = 0.0
        self._send(u)
        return self.book.poses.copy()

    def halt(self, final_poses: bool = True) -> None:
        """Sends every robot zero commands; later reads give the last poses at once. With final_poses, in lockstep,
        first takes the answers to the last commands (the run's final poses), waiting at most for them to turn stale."""
        if self.halted:
            return
        if final_poses and self.book.lockstep:
            self.drain()
            self.wait(self.book.deadline(time.monotonic()), lambda: not self.book.waiting_for())
        self._send(np.zeros((len(self.offsets), 2)))
        self.halted = True
        self.log.info("ros2 plant: every robot sent zero commands; %d malformed pose samples so far", self.invalid)

    def _send(self, u: np.ndarray) -> None:
        stamp_s, now_ns = time.time(), time.time_ns()
        stamped = self.command_cls is TwistStamped
        for pub, command in zip(self.publishers, u, strict=True):
            payload = ros2.encode_cdr(command_message(command, stamped, stamp_s, self.config.ros_command_frame_id))
            pub.sequence_number += 1
            pub.publisher.put(payload, attachment=ros2.encode_attachment(
                ros2.Attachment(pub.sequence_number, now_ns, pub.gid)))
        self.book.commanded(time.monotonic())

    def close(self) -> None:
        """Sends every robot zero once more (halted or not), then undeclares the tokens (ROS tools see the node go),
        publishers and subscriptions."""
        try:
            self._send(np.zeros((len(self.offsets), 2)))
            self.halted = True
        finally:
            for token in self.liveliness:
                token.undeclare()
            for pub in self.publishers:
                pub.publisher.undeclare()
            for sub in self.subscribers:
                sub.undeclare()
            self.liveliness, self.publishers, self.subscribers = [], [], []
