"""The ros2 plant: poses from ROS 2 and commands to it, freshness and the safe stop, and the closed loop through it.

    .venv/bin/python -m pytest -q tests/test_ros2_plant.py

The pure part (world frame, headings, the staleness decision) needs no network. The plant itself runs on real
Zenoh sessions on loopback (explicit endpoints, multicast scouting off) against tools/fake_robot.py, whose robots
integrate dmpc's own unicycle in their own odometry frame and speak rmw_zenoh's wire format. The closed loop runs
`dmpc swarm --plant ros2` (router, metrics, agents, simulator as processes) with the fake robots in this process,
and must give the trajectory of `dmpc simulate` with the kinematic plant.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from prometheus_client import REGISTRY
from pydantic import ValidationError
from rosbags.typesys import Stores, get_typestore

from commands.swarm import Swarm, SwarmOptions, free_port
from dmpc.closed_loop import simulate
from dmpc.plant import KinematicPlant
from dmpc.scenarios import make_scenario, test_scenario
from schemas import ros2
from services.common.runs import read_run
from services.common.settings import client_config
from services.simulator.config import SimulatorConfig
from services.simulator.ros2_plant import (
    NODE_NAME,
    PoseBook,
    PoseStale,
    Ros2Plant,
    command_message,
    pose_in,
    stale_reason,
    unwrap,
    world_pose,
)
from tools.fake_robot import FakeRobots, odom_pose, parse_offsets

JAZZY = get_typestore(Stores.ROS2_JAZZY)
OFFSET = (1.5, -2.0, 0.7)  # the robots' odom frame in the world: a real shift and turn
LOG = logging.getLogger("test_ros2_plant")


# --- pure: frames, headings, commands ---


def test_the_plant_undoes_the_odometry_frame_the_fake_robot_reports_in():
    rng = np.random.default_rng(3)
    for _ in range(200):
        world = rng.uniform([-20, -20, -3], [20, 20, 3])
        offset = tuple(rng.uniform([-5, -5, -4], [5, 5, 4]))
        x, y, heading = world_pose(ros2.pose_of(odom_pose(world, offset)), offset)
        assert (x, y) == pytest.approx(world[:2], abs=1e-12)
        assert unwrap(heading, world[2]) == pytest.approx(world[2], abs=1e-12)
    assert world_pose(ros2.pose_of([1.0, 2.0, 0.5]), (0.0, 0.0, 0.0)) == pytest.approx((1.0, 2.0, 0.5), abs=1e-15)
    x, y, heading = world_pose(ros2.pose_of([1.0, 0.0, 0.0]), (10.0, 0.0, math.pi / 2))  # x of odom is y of world
    assert (x, y, heading) == pytest.approx((10.0, 1.0, math.pi / 2), abs=1e-15)


def test_a_heading_is_the_angle_nearest_the_last_one():
    assert unwrap(0.5, 0.4) == 0.5  # no turn: the very same float
    assert unwrap(-3.1, 3.1) == pytest.approx(2 * math.pi - 3.1)
    assert unwrap(3.1, -3.1) == pytest.approx(3.1 - 2 * math.pi)
    assert unwrap(0.1, 4 * math.pi) == pytest.approx(0.1 + 4 * math.pi)
    for theta in (-3.0, -1.0, 0.0, 2.0, 3.14):  # yaw of a quaternion, also one not of unit length, and tilted
        q = ros2.quaternion_of(theta)
        assert ros2.yaw_of(q) == pytest.approx(theta, abs=1e-12)
        assert ros2.yaw_of(ros2.Quaternion(2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w)) == pytest.approx(theta, abs=1e-12)
    tilt = math.sin(0.05)  # a robot pitched by 0.1 rad on a ramp, heading 1.0: still heading 1.0
    q = ros2.Quaternion(-tilt * math.sin(0.5), tilt * math.cos(0.5), math.cos(0.05) * math.sin(0.5),
                        math.cos(0.05) * math.cos(0.5))
    assert ros2.yaw_of(q) == pytest.approx(1.0, abs=1e-12)


def _rosbags(message, typename: str) -> bytes:
    return bytes(JAZZY.serialize_cdr(message, typename, little_endian=True))


def test_the_plant_reads_poses_and_writes_commands_as_rosbags_does():
    """Byte level against an independent CDR implementation: what a robot's rclcpp would send, and read."""
    t = JAZZY.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=7, nanosec=9), frame_id="odom")
    q = ros2.quaternion_of(-2.5)
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=3.25, y=-1.5, z=0.01),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=q.x, y=q.y, z=q.z, w=q.w))
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    odometry = t["nav_msgs/msg/Odometry"](
        header=header, child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.arange(36, dtype=float)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                         covariance=np.zeros(36)))
    stamped = t["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)
    for cls, message in ((ros2.Odometry, odometry), (ros2.PoseStamped, stamped)):
        msg = ros2.decode_cdr(_rosbags(message, cls.ros_type), cls)
        assert world_pose(pose_in(msg), (0.0, 0.0, 0.0)) == pytest.approx((3.25, -1.5, -2.5), abs=1e-15)
    for stamped_command in (False, True):
        cls = ros2.TwistStamped if stamped_command else ros2.Twist
        ours = ros2.encode_cdr(command_message([0.4, -0.75], stamped_command, 1_766_000_000.5, "base_link"))
        back = JAZZY.deserialize_cdr(ours, cls.ros_type)
        twist = back.twist if stamped_command else back
        assert (twist.linear.x, twist.linear.y, twist.linear.z) == (0.4, 0.0, 0.0)
        assert (twist.angular.x, twist.angular.y, twist.angular.z) == (0.0, 0.0, -0.75)
        if stamped_command:
            assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (
                1_766_000_000, 500_000_000, "base_link")
        assert _rosbags(back, cls.ros_type) == ours


# --- pure: freshness and staleness, the times given ---


def _book(lockstep: bool) -> PoseBook:
    book = PoseBook(np.zeros((2, 3)), max_age_s=0.5, first_pose_timeout_s=10.0, lockstep=lockstep)
    book.begin(np.array([[0.0, 0.0, 3.0], [1.0, 0.0, -3.0]]), now=100.0)
    return book


def test_lockstep_waits_for_the_answers_to_each_command_and_stops_when_one_is_late():
    book = _book(lockstep=True)
    assert book.waiting_for() == [0, 1] and book.deadline(100.0) == 110.0 and book.stale(109.9) == []
    book.offer(0, 0.0, 0.0, -3.2, now=100.1)  # heading unwrapped against the scenario's 3.0
    book.offer(1, 1.0, 0.0, 3.2, now=100.2)
    assert book.poses[:, 2] == pytest.approx([2 * math.pi - 3.2, 3.2 - 2 * math.pi])
    assert book.waiting_for() == [] and book.read() == []
    book.commanded(now=200.0)  # the agents took 100 s: nobody's pose is stale in lockstep
    assert book.waiting_for() == [0, 1] and book.deadline(200.1) == pytest.approx(200.5)
    book.offer(1, 1.1, 0.0, 3.2, now=200.05)
    assert book.waiting_for() == [0] and book.stale(200.49) == [] and book.stale(200.5) == [0]
    assert book.age_s(0, 200.7) == pytest.approx(0.7) and book.age_s(1, 200.7) == 0.0
    assert book.read() == [0]
    assert stale_reason([0], book) == "stale pose: robot 0: no pose within 0.5 s of the command; every robot sent zero commands"


def test_realtime_reads_the_latest_poses_counts_the_missing_and_ages_them_by_arrival():
    book = _book(lockstep=False)
    book.offer(0, 0.0, 0.0, 3.0, now=100.1)
    assert book.waiting_for() == [1] and book.deadline(100.1) == pytest.approx(110.0)
    book.offer(1, 1.0, 0.0, -3.0, now=100.2)
    assert book.waiting_for() == [] and book.deadline(100.3) == 100.3  # no wait once every robot was heard from
    assert book.read() == []
    book.commanded(now=100.3)
    assert book.waiting_for() == []  # realtime never waits for an answer
    book.offer(0, 0.1, 0.0, 3.0, now=100.5)
    assert book.read() == [1]  # nothing new from robot 1 since the last read
    assert book.stale(100.69) == [] and book.stale(100.7) == [1] and book.stale(101.0) == [0, 1]
    assert "no pose for 0.5 s" in stale_reason([1], book)


def test_a_robot_never_heard_from_is_stale_after_the_first_pose_timeout():
    book = _book(lockstep=True)
    book.offer(0, 0.0, 0.0, 3.0, now=100.1)
    assert book.stale(109.9) == [] and book.stale(110.0) == [1] and book.deadline(101.0) == 110.0
    reason = stale_reason([1], book)
    assert reason.startswith("stale pose: robot 1: no first pose within 10 s") and len(reason) < 200
    assert stale_reason(list(range(10)), book).startswith("stale pose: robots 0, 1, 2, 3, 4, 5, 6, 7 and 2 more: ")


# --- configuration ---


def test_the_config_reads_offsets_and_refuses_topics_that_would_loop_through_the_bridge():
    cfg = SimulatorConfig(agents=2, plant="ros2", swarm="lab", ros_world_offset="1.5,-2,0.7;0,0,0")
    assert cfg.ros_world_offset == ((1.5, -2.0, 0.7), (0.0, 0.0, 0.0))
    assert cfg.ros_topic("ros_pose_topic", 1) == "/robot_1/odom" and cfg.ros_topic("ros_command_topic", 0) == "/robot_0/cmd_vel"
    mocap = SimulatorConfig(agents=2, plant="ros2", ros_pose_source="pose_stamped",
                            ros_pose_topic="/vrpn_mocap/{swarm}_{i}/pose", swarm="demo-1")
    assert mocap.ros_topic("ros_pose_topic", 1) == "/vrpn_mocap/demo_1_h6b01c344_1/pose"
    assert SimulatorConfig(agents=2, plant="ros2", ros_pose_source="pose_stamped").ros_topic("ros_pose_topic", 0) \
        == "/robot_0/pose"
    for bad in ({"ros_world_offset": "1,2"}, {"ros_world_offset": "0,0,0;0,0,0;0,0,0"}, {"ros_world_offset": "nan,0,0"},
                {"ros_command_topic": "/{swarm}/robot_{i}/cmd_vel"}, {"ros_pose_topic": "/{swarm}/robot_{i}/pose"},
                {"ros_pose_topic": "/robot/odom"}, {"ros_pose_topic": "/robot_{j}/odom"}, {"ros_command_topic": "/2/{i}"}):
        with pytest.raises(ValidationError):
            SimulatorConfig(agents=2, plant="ros2", swarm="lab", **bad)
    SimulatorConfig(agents=2, ros_world_offset="0,0,0;0,0,0;0,0,0")  # other plants do not look at it
    assert parse_offsets("1.5,-2,0.7") == [OFFSET]


# --- the plant on the bus, against fake robots ---


def _peer(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(_peer(listen=endpoint)) as simulator, zenoh.open(_peer(connect=endpoint)) as robots:
        yield simulator, robots


def _sample(name: str, **labels) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_the_plant_announces_its_ros_graph_and_drives_fake_robots_as_the_kinematic_plant(sessions):
    simulator, robot_session = sessions
    initial = make_scenario("random", 2, 4).initial
    cfg = SimulatorConfig(agents=2, plant="ros2", swarm="bus", ros_world_offset="1.5,-2,0.7", ros_domain=3)
    plant = Ros2Plant(cfg, simulator, LOG).begin(initial, "none")
    robots = FakeRobots(robot_session, initial, [OFFSET], domain_id=3)
    try:
        tokens = {str(r.ok.key_expr) for r in robot_session.liveliness().get("@ros2_lv/3/**", timeout=5) if r.ok}
        mine = [t.split("/") for t in tokens if t.split("/")[2] == str(simulator.info.zid())]
        assert [p[8] for p in mine if p[5] == "NN"] == [NODE_NAME] and all(p[7] == "%bus" for p in mine)
        assert sorted((p[5], p[9], p[10]) for p in mine if p[5] != "NN") == [
            ("MP", f"%robot_{i}%cmd_vel", "geometry_msgs::msg::dds_::Twist_") for i in range(2)] + [
            ("MS", f"%robot_{i}%odom", "nav_msgs::msg::dds_::Odometry_") for i in range(2)]
        reference = KinematicPlant(initial)
        inputs = np.random.default_rng(0).uniform(-1.0, 1.0, (30, 2, 2))
        for u in inputs:
            np.testing.assert_allclose(plant.poses, reference.poses, rtol=0, atol=1e-12)
            plant.step(u)
            reference.step(u)
        assert robots.wait_for(lambda c: all(len(x) == 30 for x in c), 10)
        assert all(robots.commands[i] == [tuple(u) for u in inputs[:, i]] for i in range(2))  # float64 both ways
        plant.halt()
        np.testing.assert_allclose(plant.poses, reference.poses, rtol=0, atol=1e-12)  # the answers to the last step
        assert robots.wait_for(lambda c: all(x[-1] == (0.0, 0.0) and len(x) == 31 for x in c), 10)
    finally:
        plant.close()
        robots.close()


def test_a_robot_that_stops_answering_stops_the_run_with_zero_commands_and_is_counted(sessions):
    simulator, robot_session = sessions
    initial = make_scenario("random", 3, 1).initial
    cfg = SimulatorConfig(agents=3, plant="ros2", swarm="stale", ros_max_pose_age_s=0.3)
    plant = Ros2Plant(cfg, simulator, LOG).begin(initial, "none")
    robots = FakeRobots(robot_session, initial, [(0.0, 0.0, 0.0)], answers={2: 4})  # robot 2 answers 4 commands
    stale_before = _sample("dmpc_ros2_plant_stale_poses_total", swarm="stale", codec="none", robot="2")
    try:
        with pytest.raises(PoseStale, match=r"^stale pose: robot 2: no pose within 0.3 s of the command"):
            for _ in range(20):
                plant.poses  # noqa: B018 (the read is what raises)
                plant.step(np.full((3, 2), 0.5))
        assert robots.wait_for(lambda c: all(len(x) == 6 for x in c), 10)  # 5 commands, then the stop
        assert all(x[:5] == [(0.5, 0.5)] * 5 and x[5] == (0.0, 0.0) for x in robots.commands)
        assert _sample("dmpc_ros2_plant_stale_poses_total", swarm="stale", codec="none", robot="2") == stale_before + 1
        assert _sample("dmpc_ros2_plant_stale_poses_total", swarm="stale", codec="none", robot="0") == 0
        plant.step(np.full((3, 2), 0.5))  # halted: whatever the simulator sends now goes out as zero
        assert robots.wait_for(lambda c: all(len(x) == 7 for x in c), 10)
        assert all(x[6] == (0.0, 0.0) for x in robots.commands)
    finally:
        plant.close()
        robots.close()


def test_malformed_pose_samples_are_counted_and_dropped(sessions):
    simulator, robot_session = sessions
    initial = make_scenario("random", 2, 2).initial
    cfg = SimulatorConfig(agents=2, plant="ros2", swarm="junk", ros_first_pose_timeout_s=0.5)
    plant = Ros2Plant(cfg, simulator, LOG).begin(initial, "none")
    key = ros2.topic_key_expr(0, "/robot_0/odom", ros2.Odometry, ros2.RosDistro.JAZZY)
    good = ros2.encode_cdr(ros2.Odometry(pose=ros2.PoseWithCovariance(pose=ros2.pose_of([1.0, 2.0, 0.3]))))
    attachment = ros2.encode_attachment(ros2.Attachment(1, 0, bytes(16)))
    before = _sample("dmpc_ros2_plant_invalid_messages_total", swarm="junk", codec="none")
    matched = threading.Event()
    try:
        publisher = robot_session.declare_publisher(key)
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        assert matched.wait(10)
        publisher.put(good)  # no attachment: rmw_zenoh drops it, so do we
        publisher.put(b"\x00\x01\x00\x00junk", attachment=attachment)
        nan = ros2.Odometry(pose=ros2.PoseWithCovariance(pose=ros2.pose_of([math.nan, 2.0, 0.3])))
        publisher.put(ros2.encode_cdr(nan), attachment=attachment)
        publisher.put(good, attachment=attachment)
        assert plant.wait(time.monotonic() + 10, lambda: plant.book.received_s[0] is not None)  # in order: the last
        assert plant.book.poses[0] == pytest.approx([1.0, 2.0, 0.3])  # the one good sample of robot 0 was taken
        assert _sample("dmpc_ros2_plant_invalid_messages_total", swarm="junk", codec="none") == before + 3
        plant.begin(initial, "none")  # robot 1 has 0.5 s from now
        with pytest.raises(PoseStale, match="robot 1: no first pose within 0.5 s"):
            plant.poses  # noqa: B018
        listener.undeclare()
        publisher.undeclare()
    finally:
        plant.close()


# --- the closed loop: `dmpc swarm --plant ros2` driving fake robots ---


def _swarm_with_fake_robots(tmp_path, monkeypatch, agents: int, duration_s: float, answers=None, max_age_s=2.0):
    """Returns (summary, commands per robot) of a sync swarm run on the ros2 plant, the robots in this process."""
    monkeypatch.setenv("DMPC_ROS_WORLD_OFFSET", ",".join(map(str, OFFSET)))
    monkeypatch.setenv("DMPC_ROS_MAX_POSE_AGE_S", str(max_age_s))
    opts = SwarmOptions(agents=agents, duration_s=duration_s, plant="ros2", mode="sync", out=tmp_path / "run",
                        metrics=False)
    initial = make_scenario(opts.family, agents, opts.seed).initial
    with Swarm(opts) as swarm, zenoh.open(client_config(swarm.endpoint)) as session:
        robots = FakeRobots(session, initial, [OFFSET], answers=answers)
        try:
            summary = swarm.wait(timeout_s=240)
            assert robots.wait_for(lambda c: all(x and x[-1] == (0.0, 0.0) for x in c), 10)  # the run ends in zero
            commands = [list(x) for x in robots.commands]
        finally:
            robots.close()
    return summary, commands


def test_the_swarm_drives_fake_robots_through_the_ros2_plant_to_the_kinematic_plants_convergence(tmp_path, monkeypatch):
    """The robots integrate the very model the kinematic plant does; only rounding differs. A pose goes into the
    odom frame (a turn by 0.7 rad) and back, and its heading through a quaternion (sin and cos of its half, then
    atan2): about 1e-16 relative per step. The closed loop does not keep that small: the solver's discrete choices
    (backtracking steps, the bold combination's fallback) flip, and the paths part by up to 0.27 m on the way (the
    same figure comes out of `dmpc simulate` with that round trip in its plant, in one process; with no offset, the
    quaternion alone gives 0.31 m). Both reach the goal formation: measured, final value functions 1.0e-18 and
    1.3e-18, last poses 5.5e-6 m apart. So: the value function below 1e-12 for both, last poses within 1e-4 m
    (18 times the measured gap), and every input reached its robot bit for bit, in order."""
    agents, duration_s = 2, 40.0
    summary, commands = _swarm_with_fake_robots(tmp_path, monkeypatch, agents, duration_s)
    reference = simulate(test_scenario(agents, 0), horizon=20, duration_s=duration_s)
    _, cols = read_run(tmp_path / "run")
    poses = np.stack([cols["x"], cols["y"], cols["theta"]], axis=1).reshape(-1, agents, 3)
    values = cols["value"].reshape(-1, agents)[:, 0]
    assert summary["steps"] == 160 and summary["reason"] == "finished" and poses.shape == reference.poses.shape
    np.testing.assert_allclose(poses[0], reference.poses[0], rtol=0, atol=1e-12)  # the fake robots' start, seen
    assert values[0] == pytest.approx(reference.values[0], rel=1e-9)
    assert reference.final_cost < 1e-12 and summary["final_cost"] < 1e-12 and values[-1] < 1e-12
    np.testing.assert_allclose(poses[-1], reference.poses[-1], rtol=0, atol=1e-4)
    inputs = np.stack([cols["v"], cols["omega"]], axis=1).reshape(-1, agents, 2)
    for i in range(agents):  # every input reached robot i as its command, in order, and zero at the end
        np.testing.assert_array_equal(np.array(commands[i][:160]), inputs[:, i])
        assert commands[i][160:] == [(0.0, 0.0)] * (len(commands[i]) - 160) and len(commands[i]) > 160
    print(json.dumps({"ros2_final_value": float(values[-1]), "kinematic_final_value": float(reference.values[-1]),
                      "largest_pose_gap_m": float(np.abs(poses - reference.poses).max()),
                      "last_pose_gap_m": float(np.abs(poses[-1] - reference.poses[-1]).max())}))


def test_a_fake_robot_falling_silent_stops_the_swarms_run_with_zero_commands(tmp_path, monkeypatch):
    summary, commands = _swarm_with_fake_robots(tmp_path, monkeypatch, 2, 20.0, answers={1: 8}, max_age_s=0.5)
    assert summary["reason"] == "stale pose: robot 1: no pose within 0.5 s of the command; every robot sent zero commands"
    assert summary["steps"] == 9  # reads 0..8 had their poses; read 9 waited for the answer to command 8
    for robot in commands:  # the 9 steps' inputs, then only zero
        assert len(robot) >= 10 and set(robot[9:]) == {(0.0, 0.0)}


def test_on_the_secured_bus_the_plant_and_a_ros2_client_drive_the_run_and_the_client_reaches_no_swarm_key(tmp_path):
    """`dmpc secure init`'s policy: the simulator may put commands and take poses on its ROS domain, and a ROS 2
    machine (identity ros2-client, rmw_zenoh as a client of the router) anything on that domain and nothing of the
    swarm's own keys: its put on the swarm's input key never reaches the simulator's key space."""
    from commands.secure import init
    from schemas import keys

    init("lab", 2, tmp_path / "secrets", ["tls/localhost:7447"], days=1)
    opts = SwarmOptions(agents=2, duration_s=5.0, plant="ros2", mode="sync", out=tmp_path / "run", metrics=False,
                        secure=tmp_path / "secrets")
    initial = make_scenario(opts.family, 2, opts.seed).initial
    with Swarm(opts) as swarm, zenoh.open(swarm.client_config("ros2-client")) as session, \
            zenoh.open(swarm.client_config("ros2-bridge")) as bridge:
        heard: list[bytes] = []  # the bridge may subscribe to the swarm's inputs: what the client puts there, it hears
        bridge.declare_subscriber(keys.input_key("lab"), lambda s: heard.append(s.payload.to_bytes()))
        robots = FakeRobots(session, initial, [(0.0, 0.0, 0.0)])
        try:
            session.put(keys.input_key("lab", 0), b"from a ROS machine")  # denied by the router (ingress)
            summary = swarm.wait(timeout_s=120)
            assert robots.wait_for(lambda c: all(x and x[-1] == (0.0, 0.0) for x in c), 10)
            commands = [list(x) for x in robots.commands]
        finally:
            robots.close()
    assert summary["reason"] == "finished" and summary["steps"] == 20
    assert all(len(c) > 20 for c in commands)  # every step's input reached both robots, then zero
    assert b"from a ROS machine" not in heard and heard  # the agents' inputs came; the client's put did not


def test_the_pose_the_agents_plan_from_in_realtime_is_where_the_last_command_takes_the_robot_in_a_step():
    from services.simulator.ros2_plant import predicted

    poses = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, math.pi / 2]])
    driving = np.array([[1.0, 0.0], [0.5, 0.4]])
    ahead = predicted(poses, driving)
    plant = KinematicPlant(poses)
    np.testing.assert_array_equal(ahead, plant.step(driving))  # the integrator's own step over dt
    assert ahead[0] == pytest.approx([0.25, 0.0, 0.0])
    np.testing.assert_array_equal(predicted(poses, np.zeros((2, 2))), poses)  # standing still: as read
