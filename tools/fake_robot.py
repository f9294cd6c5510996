"""Fake robots for the ros2 plant: each moves as a unicycle under its Twist commands and answers with Odometry.

    python -m tools.fake_robot --robots 2 --seed 0 --world-offset "1.5,-2,0.7" --connect tcp/127.0.0.1:7447
    dmpc simulator --agents 2 --seed 0 --plant ros2 --ros-world-offset "1.5,-2,0.7" --connect tcp/127.0.0.1:7447

Robot i is the ROS 2 node `/robot_<i>/fake_base`, put on the bus as rmw_zenoh would (keys, liveliness tokens,
attachments and CDR from schemas/ros2.py): it subscribes to `/robot_<i>/cmd_vel` (geometry_msgs/Twist, or
TwistStamped) and publishes `/robot_<i>/odom` (nav_msgs/Odometry, frame `odom`, child `base_link`).

It steps in lockstep, as a simulator paused between the swarm's steps would: each command moves the robot by dt
with dmpc's own model (dmpc.formation.unicycle_step, the exact zero-order hold) and is answered by one Odometry.
It also publishes its pose when a subscriber starts to match its odometry publisher (a plant that comes later
gets the current pose at once). With --rate-hz it acts as a real base instead: odometry at that rate, the last
command held for the time that really passed (for realtime timing).

A robot knows only its odometry frame. It starts at the scenario's initial pose (--seed, --family) expressed in an
odom frame that sits at --world-offset in the world: the plant, given the same offset, sees the scenario's poses.
Zenoh callbacks only queue; one worker thread moves the robots and publishes.
"""

from __future__ import annotations

import argparse
import math
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from dmpc.formation import DT_S, unicycle_step
from schemas import ros2
from schemas.ros2 import Header, Odometry, PoseWithCovariance, RosDistro, Twist, TwistStamped, TwistWithCovariance
from services.common.settings import client_config

NODE_NAME = "fake_base"
QOS = ros2.QosProfile()
STOP_POLL_S = 0.2


def odom_pose(world: np.ndarray, offset) -> np.ndarray:
    """Returns a world pose (x, y, theta) in the frame that sits at offset = (x, y, yaw) in the world."""
    ox, oy, oyaw = offset
    dx, dy = world[0] - ox, world[1] - oy
    c, s = math.cos(oyaw), math.sin(oyaw)
    return np.array([c * dx + s * dy, -s * dx + c * dy, world[2] - oyaw])


def parse_offsets(text: str) -> list[tuple[float, float, float]]:
    """Returns the offsets of 'x,y,yaw[;x,y,yaw...]' (the plant's --ros-world-offset)."""
    offsets = [tuple(float(v) for v in part.split(",")) for part in text.split(";") if part.strip()]
    if not offsets or any(len(o) != 3 for o in offsets):
        raise ValueError(f"not 'x,y,yaw[;x,y,yaw...]': {text!r}")
    return offsets


@dataclass
class _Robot:
    pose: np.ndarray  # (x, y, theta) in its odom frame, theta unwrapped
    odom: zenoh.Publisher
    gid: bytes
    answers_left: float  # commands still answered (math.inf: all)
    command: tuple[float, float] = (0.0, 0.0)  # the last one (v, omega)
    sequence_number: int = 0


class FakeRobots:
    """N fake robots on one Zenoh session; `commands[i]` lists the (v, omega) robot i received, in order.

    answers: robot -> how many commands it answers before it falls silent (it still records what it gets)."""

    def __init__(self, session: zenoh.Session, initial: np.ndarray, offsets, domain_id: int = 0,
                 distro: str = "jazzy", command: str = "twist", dt: float = DT_S, answers: dict[int, int] | None = None):
        self.session, self.domain_id, self.dt = session, domain_id, dt
        distro = RosDistro(distro)
        self.command_cls = TwistStamped if command == "twist_stamped" else Twist
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.commands: list[list[tuple[float, float]]] = [[] for _ in initial]
        self.changed = threading.Condition()  # notified after each command handled
        self.stopping = threading.Event()
        self._moving = threading.Lock()  # the worker and run_at both move robots and publish
        self.robots: list[_Robot] = []
        self.declared: list = []  # subscribers, listeners, tokens: undeclared on close
        zid = str(session.info.zid())
        answers = answers or {}
        for i, world in enumerate(np.asarray(initial, dtype=float)):
            namespace, node_id = f"/robot_{i}", 3 * i  # ids of one context: node, subscription, publisher
            cmd_topic, odom_topic = f"{namespace}/cmd_vel", f"{namespace}/odom"
            pub_token = ros2.publisher_token(domain_id, zid, node_id, node_id + 2, namespace, NODE_NAME, odom_topic,
                                             Odometry, distro, QOS)
            odom = session.declare_publisher(ros2.topic_key_expr(domain_id, odom_topic, Odometry, distro))
            offset = offsets[i if len(offsets) > 1 else 0]
            self.robots.append(_Robot(odom_pose(world, offset), odom, ros2.gid_from_token(pub_token),
                                      answers.get(i, math.inf)))
            self.declared += [
                session.declare_subscriber(ros2.topic_key_expr(domain_id, cmd_topic, self.command_cls, distro),
                                           lambda s, i=i: self.events.put(("command", i, s.payload.to_bytes()))),
                odom.declare_matching_listener(
                    lambda status, i=i: status.matching and self.events.put(("matched", i, b""))),
                *(session.liveliness().declare_token(t) for t in (
                    ros2.node_token(domain_id, zid, node_id, namespace, NODE_NAME),
                    ros2.subscription_token(domain_id, zid, node_id, node_id + 1, namespace, NODE_NAME, cmd_topic,
                                            self.command_cls, distro, QOS),
                    pub_token))]
        self.worker = threading.Thread(target=self._serve, name="fake-robots", daemon=True)
        self.worker.start()

    def _serve(self) -> None:
        while not self.stopping.is_set():
            try:
                kind, i, payload = self.events.get(timeout=STOP_POLL_S)
            except queue.Empty:
                continue
            robot = self.robots[i]
            if kind == "matched":
                with self._moving:
                    self._publish(robot)
                continue
            try:
                msg = ros2.decode_cdr(payload, self.command_cls)
            except ros2.Ros2WireError:
                continue
            twist = msg.twist if isinstance(msg, TwistStamped) else msg
            with self._moving:
                robot.command = (twist.linear.x, twist.angular.z)
                if robot.answers_left > 0:  # lockstep: move by dt, answer
                    robot.pose = unicycle_step(robot.pose, *robot.command, self.dt)
                    robot.answers_left -= 1
                    self._publish(robot)
            with self.changed:
                self.commands[i].append(robot.command)
                self.changed.notify_all()

    def _publish(self, robot: _Robot) -> None:
        v, omega = robot.command
        msg = Odometry(header=Header(stamp=ros2.stamp_of(time.time()), frame_id="odom"), child_frame_id="base_link",
                       pose=PoseWithCovariance(pose=ros2.pose_of(robot.pose)),
                       twist=TwistWithCovariance(twist=ros2.twist_of((v, omega))))
        robot.sequence_number += 1
        robot.odom.put(ros2.encode_cdr(msg), attachment=ros2.encode_attachment(
            ros2.Attachment(robot.sequence_number, time.time_ns(), robot.gid)))

    def wait_for(self, done, timeout_s: float) -> bool:
        """Returns done(commands) once it holds after a command, or its value after timeout_s."""
        with self.changed:
            return self.changed.wait_for(lambda: done(self.commands), timeout=timeout_s)

    def run_at(self, rate_hz: float, stop: threading.Event) -> None:
        """Acts as real bases until `stop`: odometry at rate_hz, the last command held for the time that passed."""
        with self._moving:
            for robot in self.robots:
                robot.answers_left = 0  # commands only set the velocity
        last = time.monotonic()
        while not stop.wait(1.0 / rate_hz):
            now = time.monotonic()
            with self._moving:
                for robot in self.robots:
                    robot.pose = unicycle_step(robot.pose, *robot.command, now - last)
                    self._publish(robot)
            last = now

    def close(self) -> None:
        self.stopping.set()
        self.worker.join(timeout=5)
        for entity in self.declared:
            entity.undeclare()
        for robot in self.robots:
            robot.odom.undeclare()


def main(argv: list[str] | None = None) -> int:
    """`python -m tools.fake_robot ...`: runs fake robots until SIGTERM or Ctrl-C; returns the exit code."""
    from dmpc.scenarios import make_scenario

    p = argparse.ArgumentParser(prog="python -m tools.fake_robot", description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--robots", type=int, default=2, help="number of robots (the swarm's --agents)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed: the robots start at its initial poses")
    p.add_argument("--family", default="random", choices=["random", "parking"], help="scenario family")
    p.add_argument("--world-offset", default="0,0,0", help="where the odom frame sits in the world: 'x,y,yaw[;...]'")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the swarm's Zenoh router")
    p.add_argument("--ros-domain", type=int, default=0)
    p.add_argument("--ros-distro", default="jazzy", choices=[d.value for d in RosDistro])
    p.add_argument("--command", default="twist", choices=["twist", "twist_stamped"])
    p.add_argument("--rate-hz", type=float, default=0.0, help="0: lockstep (sync timing); else odometry at this rate")
    args = p.parse_args(argv)
    initial = make_scenario(args.family, args.robots, args.seed).initial
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(client_config(args.connect)) as session:
        robots = FakeRobots(session, initial, parse_offsets(args.world_offset), args.ros_domain, args.ros_distro,
                            args.command)
        try:
            if args.rate_hz > 0:
                robots.run_at(args.rate_hz, stop)
            while not stop.wait(STOP_POLL_S):
                pass
        except KeyboardInterrupt:
            return 130
        finally:
            robots.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
