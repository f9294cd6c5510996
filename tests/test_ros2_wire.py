"""The ROS 2 / rmw_zenoh wire layer (schemas/ros2.py) held to independent sources, byte for byte.

    .venv/bin/python -m pytest -q tests/test_ros2_wire.py
    DMPC_RCLPY_PYTHON=/tmp/rclpyvenv/bin/python .venv/bin/python -m pytest -q tests/test_ros2_wire.py   # + rclpy

The references, none of them this repository's output:
- keys and tokens: the examples of ros2/rmw_zenoh docs/design.md at commit 2feea92b2e423b74ae2a4c0171c56ac851db45af,
  quoted below as they stand there;
- CDR bytes and RIHS01 hashes: rosbags (its typestores of Humble to Lyrical, `serialize_cdr`, `hash_rihs01`);
- with rclpy (the ros-rclpy wheels, Kilted, Fast CDR underneath; not a dependency of `make test`, see
  docs/ROS2.md): `rclpy.serialization.serialize_message` and the type hashes that rosidl wrote into the wheels'
  share/<pkg>/msg/<Type>.json. Set DMPC_RCLPY_PYTHON to an interpreter that has them (or install them here);
  the test is skipped otherwise;
- the attachment: bytes built by hand from the layout in design.md's "Publishers" section.
Hypothesis properties follow tests/test_properties.py: derandomized, DMPC_HYPOTHESIS_EXAMPLES examples (default 50).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import re
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from schemas import ros2

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("DMPC_HYPOTHESIS_EXAMPLES", "50"))
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

DESIGN_COMMIT = "2feea92b2e423b74ae2a4c0171c56ac851db45af"  # ros2/rmw_zenoh docs/design.md
CHATTER_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
STORES = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED,
          "lyrical": Stores.ROS2_LYRICAL, "latest": Stores.LATEST}
TYPESTORES = {name: get_typestore(store) for name, store in STORES.items()}
KILTED = TYPESTORES["kilted"]


# --- design.md, section "Topic and Service name mapping to Zenoh key expressions" ------------------------------

def test_data_keys_reproduce_the_design_document():
    # "`chatter` topic (with `ROS_DOMAIN_ID=0` by default)"
    assert ros2.data_key_expr(0, "/chatter", ros2.dds_type_name("std_msgs/msg/String"), CHATTER_HASH) == \
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    # "`chatter` topic, using `/robot1` as a namespace"
    assert ros2.data_key_expr(0, "/robot1/chatter", "std_msgs::msg::dds_::String_", CHATTER_HASH) == \
        "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    # "`add_two_ints` service with `DOMAIN_ID=2`"
    assert ros2.data_key_expr(2, "/add_two_ints", ros2.dds_type_name("example_interfaces/srv/AddTwoInts"),
                              ADD_TWO_INTS_HASH) == \
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


# --- design.md, section "Graph Cache": the examples using the demo_nodes_cpp package ---------------------------

def test_node_token_reproduces_the_design_document():
    # "`listener` node (with `ROS_DOMAIN_ID=0` by default)": the example itself says domain 2
    assert ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == \
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


@pytest.mark.parametrize("kind, zid, node, name, depth, expected", [
    (ros2.EntityKind.SUBSCRIPTION, "aac3178e146ba6f1fc6e6a4085e77f21", "listener", "/chatter", 10,
     "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"),
    (ros2.EntityKind.PUBLISHER, "8b20917502ee955ac4476e0266340d5c", "talker", "/chatter", 7,
     "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"),
    (ros2.EntityKind.SERVICE, "f9980ee0495eaafb3e38f0d19e2eae12", "add_two_ints_server", "/add_two_ints", 10,
     "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
    (ros2.EntityKind.CLIENT, "e1dc8d1b45ae8717fce78689cc655685", "add_two_ints_client", "/add_two_ints", 10,
     "@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
])
def test_entity_tokens_reproduce_the_design_document(kind, zid, node, name, depth, expected):
    ros_type = "std_msgs/msg/String" if name == "/chatter" else "example_interfaces/srv/AddTwoInts"
    type_hash = CHATTER_HASH if name == "/chatter" else ADD_TWO_INTS_HASH
    token = ros2.entity_token(kind, 2, zid, 0, 10, "/", node, name, ros2.dds_type_name(ros_type), type_hash,
                              ros2.QosProfile(depth=depth))
    assert token == expected


def test_token_fields_follow_liveliness_utils():
    """Namespaces and topics are mangled ('/' -> '%'), rmw_zenoh's defaults leave empty QoS fields, the others are
    the rmw enum numbers (liveliness_utils.cpp qos_to_keyexpr, rmw/types.h)."""
    token = ros2.publisher_token(0, "ab12", 3, 7, "/lab/robot_0", "bridge", "/lab/robot_0/pose", ros2.PoseStamped,
                                 ros2.RosDistro.JAZZY,
                                 ros2.QosProfile(reliability=ros2.Reliability.BEST_EFFORT,
                                                 durability=ros2.Durability.TRANSIENT_LOCAL,
                                                 history=ros2.History.KEEP_ALL, depth=42, deadline=(5, 0),
                                                 lifespan=(60, 3000), liveliness=ros2.Liveliness.MANUAL_BY_TOPIC,
                                                 liveliness_lease_duration=(9223372036, 854775807)))
    fields = token.split("/")
    assert fields[:9] == ["@ros2_lv", "0", "ab12", "3", "7", "MP", "%", "%lab%robot_0", "bridge"]
    assert fields[9:12] == ["%lab%robot_0%pose", "geometry_msgs::msg::dds_::PoseStamped_",
                            KILTED.hash_rihs01("geometry_msgs/msg/PoseStamped")]
    assert fields[12] == "2:1:2,:5,0:60,3000:3,,"  # depth 42 and an infinite lease are rmw_zenoh's defaults
    assert ros2.liveliness_selector(0) == "@ros2_lv/0/**"
    humble = ros2.publisher_token(0, "ab12", 3, 7, "/", "bridge", "/pose", ros2.PoseStamped, ros2.RosDistro.HUMBLE)
    assert humble.split("/")[11] == "TypeHashNotSupported"


@pytest.mark.parametrize("bad", [
    dict(session_id="AB12"), dict(session_id=""), dict(session_id="0" * 33), dict(node_id=-1), dict(domain_id=True),
    dict(namespace="lab"), dict(namespace="/lab/"), dict(node_name="bad-name"), dict(node_name="1node"),
    dict(topic="pose"), dict(topic="/a//b"), dict(topic="/a/__b"), dict(topic="/a/1b"), dict(topic="/a/b*"),
])
def test_tokens_refuse_what_rmw_zenoh_cannot_parse(bad):
    args = dict(domain_id=0, session_id="ab12", node_id=0, entity_id=1, namespace="/", node_name="n", topic="/t")
    args.update(bad)
    with pytest.raises(ros2.Ros2WireError):
        ros2.publisher_token(args["domain_id"], args["session_id"], args["node_id"], args["entity_id"],
                             args["namespace"], args["node_name"], args["topic"], ros2.Twist, ros2.RosDistro.KILTED)


def test_data_key_per_distro():
    jazzy = ros2.topic_key_expr(0, "/lab/robot_0/pose", ros2.PoseStamped, ros2.RosDistro.JAZZY)
    assert jazzy == "0/lab/robot_0/pose/geometry_msgs::msg::dds_::PoseStamped_/" + \
        KILTED.hash_rihs01("geometry_msgs/msg/PoseStamped")
    for distro in (ros2.RosDistro.KILTED, ros2.RosDistro.ROLLING):
        assert ros2.topic_key_expr(0, "/lab/robot_0/pose", ros2.PoseStamped, distro) == jazzy
    assert ros2.topic_key_expr(7, "/cmd_vel", ros2.Twist, ros2.RosDistro.HUMBLE) == \
        "7/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"


# --- ROS names ---------------------------------------------------------------------------------------------------

def _valid_ros_token(token: str) -> bool:
    """The rules of design.ros2.org/articles/topic_and_service_names.html for one token, written out again."""
    return (bool(token) and all(c.isascii() and (c.isalnum() or c == "_") for c in token) and not token[0].isdigit()
            and "__" not in token)


@PROPERTY
@given(text=st.text(max_size=100), other=st.text(max_size=100))
def test_any_swarm_name_maps_to_a_valid_distinct_ros_name(text, other):
    token = ros2.ros_name_token(text)
    assert _valid_ros_token(token) and not token.startswith("_") and len(token) <= ros2.TOKEN_MAX_LENGTH
    assert ros2.ros_name_token(text) == token
    if other != text:
        assert ros2.ros_name_token(other) != token
    assert ros2.check_topic_name(f"/{token}/robot_3/pose")


@pytest.mark.parametrize("name", ["lab", "demo_1", "Lab2", "robot_0", "a" * 64])
def test_valid_names_map_to_themselves(name):
    assert ros2.ros_name_token(name) == name


def test_mapped_names_stay_apart_and_readable():
    assert ros2.ros_name_token("demo-1") != ros2.ros_name_token("demo_1") == "demo_1"
    assert re.fullmatch(r"demo_1_h[0-9a-f]{8}", ros2.ros_name_token("demo-1"))
    assert re.fullmatch(r"n1lab_h[0-9a-f]{8}", ros2.ros_name_token("1lab"))
    assert ros2.ros_name_token("Ünïcode swarm").startswith("Unicode_swarm_h")
    assert ros2.robot_topic("lab", 0, "pose") == "/lab/robot_0/pose"
    assert ros2.swarm_namespace("lab a") == "/" + ros2.ros_name_token("lab a")


# --- CDR against rosbags -----------------------------------------------------------------------------------------

def to_rosbags(typestore, value):
    """Returns our message as the equal rosbags message object."""
    if dataclasses.is_dataclass(value):
        cls = typestore.types[type(value).ros_type]
        return cls(**{f.name: to_rosbags(typestore, getattr(value, f.name)) for f in dataclasses.fields(value)})
    if isinstance(value, tuple):
        if all(dataclasses.is_dataclass(v) for v in value):
            return [to_rosbags(typestore, v) for v in value]
        return np.array(value, dtype=np.float64)
    return value


def stamp(sec=0, nanosec=0, frame_id=""):
    return ros2.Header(ros2.Time(sec, nanosec), frame_id)


def pose(i: float) -> ros2.Pose:
    return ros2.Pose(ros2.Point(i, -2.5 * i, 1e-300 * i), ros2.Quaternion(0.0, 0.0, math.sin(i), math.cos(i)))


TWIST = ros2.Twist(ros2.Vector3(0.5, 0.0, -0.0), ros2.Vector3(0.0, 0.0, -1.25))
TRANSFORM = ros2.TransformStamped(stamp(5, 6, "world"), "robot_0",
                                  ros2.Transform(ros2.Vector3(1.0, 2.0, 0.0), ros2.Quaternion(0.0, 0.0, 0.6, 0.8)))
COVARIANCE = tuple(float(i) * 0.01 - 0.1 for i in range(36))
CASES = [
    ros2.Time(), ros2.Time(-2**31, 2**32 - 1), ros2.Time(2**31 - 1, 0),
    stamp(), stamp(1, 2, "map"), stamp(frame_id="x" * 10_000), stamp(frame_id="Weltkoordinaten-ä-中文-🤖"),
    stamp(frame_id="abc"), stamp(frame_id="abcd"),
    ros2.Pose(), pose(1.0), ros2.Pose(ros2.Point(math.inf, -math.inf, 1.7976931348623157e308)),
    ros2.PoseStamped(), ros2.PoseStamped(stamp(12, 345, "odom"), pose(0.3)),
    ros2.PoseStamped(stamp(frame_id="a"), pose(2.0)),
    ros2.PoseArray(), ros2.PoseArray(stamp(frame_id="map"), ()), ros2.PoseArray(stamp(1, 1, "ab"), (pose(1.0),)),
    ros2.PoseArray(stamp(3, 4, "formation"), tuple(pose(i / 7) for i in range(5000))),
    ros2.Twist(), TWIST, ros2.TwistStamped(stamp(9, 9, "base_link"), TWIST),
    ros2.TransformStamped(), TRANSFORM, ros2.TransformStamped(stamp(frame_id="ab"), "", ros2.Transform()),
    ros2.TFMessage(), ros2.TFMessage((TRANSFORM,)), ros2.TFMessage(tuple(dataclasses.replace(
        TRANSFORM, child_frame_id=f"robot_{i}" + "_" * (i % 5)) for i in range(50))),
    ros2.Odometry(), ros2.Odometry(stamp(100, 5, "odom"), "base_link",
                                   ros2.PoseWithCovariance(pose(0.7), COVARIANCE),
                                   ros2.TwistWithCovariance(TWIST, tuple(reversed(COVARIANCE)))),
    ros2.Odometry(stamp(frame_id="o"), "bä", ros2.PoseWithCovariance(covariance=[1.0] * 36)),
]


def test_every_message_type_has_cases():
    assert {type(c) for c in CASES} >= set(ros2.MESSAGE_TYPES) - {ros2.Point, ros2.Vector3, ros2.Quaternion,
                                                                  ros2.Transform, ros2.PoseWithCovariance,
                                                                  ros2.TwistWithCovariance}


@pytest.mark.parametrize("store", sorted(STORES))
@pytest.mark.parametrize("message", CASES, ids=lambda m: type(m).__name__)
def test_cdr_bytes_equal_rosbags(store, message):
    typestore = TYPESTORES[store]
    theirs = bytes(typestore.serialize_cdr(to_rosbags(typestore, message), type(message).ros_type,
                                           little_endian=True))
    assert ros2.encode_cdr(message) == theirs
    assert ros2.decode_cdr(theirs, type(message)) == message


floats = st.floats(allow_nan=False)
texts = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=30)
times = st.builds(ros2.Time, st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))
headers = st.builds(ros2.Header, times, texts)
vectors = st.builds(ros2.Vector3, floats, floats, floats)
quaternions = st.builds(ros2.Quaternion, floats, floats, floats, floats)
poses = st.builds(ros2.Pose, st.builds(ros2.Point, floats, floats, floats), quaternions)
twists = st.builds(ros2.Twist, vectors, vectors)
covariances = st.lists(floats, min_size=36, max_size=36).map(tuple)
transforms = st.builds(ros2.TransformStamped, headers, texts, st.builds(ros2.Transform, vectors, quaternions))
MESSAGES = st.one_of(
    times, headers, poses, twists, transforms,
    st.builds(ros2.PoseStamped, headers, poses),
    st.builds(ros2.PoseArray, headers, st.lists(poses, max_size=12).map(tuple)),
    st.builds(ros2.TwistStamped, headers, twists),
    st.builds(ros2.TFMessage, st.lists(transforms, max_size=6).map(tuple)),
    st.builds(ros2.Odometry, headers, texts, st.builds(ros2.PoseWithCovariance, poses, covariances),
              st.builds(ros2.TwistWithCovariance, twists, covariances)),
)


@PROPERTY
@given(message=MESSAGES)
def test_random_messages_equal_rosbags(message):
    theirs = bytes(KILTED.serialize_cdr(to_rosbags(KILTED, message), type(message).ros_type, little_endian=True))
    assert ros2.encode_cdr(message) == theirs
    assert ros2.decode_cdr(theirs, type(message)) == message


# --- RIHS01 ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("distro, store", [(ros2.RosDistro.JAZZY, "jazzy"), (ros2.RosDistro.KILTED, "kilted"),
                                           (ros2.RosDistro.ROLLING, "latest"), (ros2.RosDistro.ROLLING, "lyrical")])
@pytest.mark.parametrize("cls", ros2.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_type_hashes_equal_rosbags(distro, store, cls):
    assert ros2.type_hash(cls, distro) == TYPESTORES[store].hash_rihs01(cls.ros_type)


def test_the_hash_table_of_the_docs_is_the_code():
    table = dict(re.findall(r"^\| (\w+/msg/\w+) \| `[\w:]+` \| `(RIHS01_[0-9a-f]{64})` \|$",
                            (ROOT / "docs" / "ROS2.md").read_text(), re.M))
    assert table == {cls.ros_type: ros2.type_hash(cls, ros2.RosDistro.JAZZY) for cls in ros2.MESSAGE_TYPES}


def test_humble_has_no_type_hash():
    assert {ros2.type_hash(cls, ros2.RosDistro.HUMBLE) for cls in ros2.MESSAGE_TYPES} == {"TypeHashNotSupported"}


def test_type_descriptions_list_the_fields_of_rosbags():
    """Our schema is the .msg definitions: same field names and order as rosbags' typestores hold."""
    for cls in ros2.MESSAGE_TYPES:
        for typestore in TYPESTORES.values():
            assert [name for name, _ in typestore.fielddefs[cls.ros_type][1]] == \
                [f.name for f in dataclasses.fields(cls)], cls


# --- attachment (design.md, "Publishers": 8 bytes seq LE, 8 bytes ns LE, 1 byte GID length 16, 16 bytes GID) --

def test_attachment_bytes_are_the_documented_layout():
    gid = bytes(range(0xA0, 0xB0))
    expected = (b"\x2a\x00\x00\x00\x00\x00\x00\x00"      # sequence number 42, int64 little-endian
                + b"\x00\xca\x9a\x3b\x00\x00\x00\x00"   # 1_000_000_000 ns, int64 little-endian
                + b"\x10"                               # GID length 16
                + gid)
    attachment = ros2.Attachment(42, 1_000_000_000, gid)
    assert ros2.encode_attachment(attachment) == expected and len(expected) == 33
    assert ros2.decode_attachment(expected) == attachment
    extremes = ros2.Attachment(-2**63, 2**63 - 1, b"\xff" * 16)
    assert ros2.encode_attachment(extremes) == b"\x00" * 7 + b"\x80" + b"\xff" * 7 + b"\x7f" + b"\x10" + b"\xff" * 16


@pytest.mark.parametrize("bad", [
    ros2.Attachment(1, 2, b"\x00" * 15), ros2.Attachment(1, 2, b"\x00" * 24), ros2.Attachment(2**63, 2, b"\x00" * 16),
    ros2.Attachment(1.0, 2, b"\x00" * 16), ros2.Attachment(True, 2, b"\x00" * 16), ros2.Attachment(1, 2, "x" * 16),
])
def test_attachment_refuses_what_rmw_zenoh_would_misread(bad):
    with pytest.raises(ros2.Ros2WireError):
        ros2.encode_attachment(bad)


def test_old_key_value_attachment_is_refused_by_name():
    # rmw_zenoh before PR 601: ze_serializer strings (LEB128 length + bytes) as keys, int64 and a byte slice as values
    old = (b"\x0fsequence_number" + struct.pack("<q", 1) + b"\x10source_timestamp" + struct.pack("<q", 2)
           + b"\x0asource_gid" + b"\x10" + bytes(16))
    with pytest.raises(ros2.Ros2WireError, match="key/value attachment"):
        ros2.decode_attachment(old)
    for bad in (b"", bytes(32), bytes(34), bytes(16) + b"\x18" + bytes(16)):
        with pytest.raises(ros2.Ros2WireError):
            ros2.decode_attachment(bad)


def test_gid_from_token_is_16_bytes_and_per_token():
    a = ros2.gid_from_token("@ros2_lv/0/ab/0/1/MP/%/%/n/%t/x_/RIHS01_" + "0" * 64 + "/::,10:,:,:,,")
    assert len(a) == 16 and a != ros2.gid_from_token("@ros2_lv/0/ab/0/2/MP/%/%/n/%t/x_/RIHS01_" + "0" * 64)


# --- hostile input -----------------------------------------------------------------------------------------------

GOOD = ros2.encode_cdr(ros2.PoseStamped(stamp(1, 2, "map"), pose(1.0)))  # "map" at bytes 16-19, the pose from 20
BAD_CDR = {
    "truncated": GOOD[:-1], "header only": GOOD[:4], "empty": b"", "big-endian": b"\x00\x00\x00\x00" + GOOD[4:],
    "not CDR": b"\x07\x01\x00\x00" + GOOD[4:], "trailing": GOOD + b"\x00" * 4, "no NUL": GOOD[:16] + b"map!" + GOOD[20:],
    "string too long": GOOD[:12] + b"\xff\xff\xff\x7f" + GOOD[16:], "NUL inside": GOOD[:16] + b"m\x00p\x00" + GOOD[20:],
    "not UTF-8": GOOD[:16] + b"\xff\xfe\xfd\x00" + GOOD[20:], "oversize": ros2.CDR_LE_HEADER + bytes(ros2.MAX_CDR_BYTES),
    "not bytes": "0001", "a list": [0, 1, 0, 0],
}


@pytest.mark.parametrize("what", sorted(BAD_CDR))
def test_decode_refuses_bad_input(what):
    with pytest.raises(ros2.Ros2WireError):
        ros2.decode_cdr(BAD_CDR[what], ros2.PoseStamped)


def test_decode_refuses_types_without_a_layout():
    with pytest.raises(ros2.Ros2WireError):
        ros2.decode_cdr(GOOD, dict)


def test_declared_lengths_allocate_nothing():
    """A sequence count of 2**32 - 1 in a 20-byte message is refused before anything is built for it."""
    bomb = b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00\x00\x00\x00\x00" + b"\xff\xff\xff\xff"
    tracemalloc.start()
    try:
        with pytest.raises(ros2.Ros2WireError, match="cannot fit"):
            ros2.decode_cdr(bomb, ros2.PoseArray)
        assert tracemalloc.get_traced_memory()[1] < 1_000_000
    finally:
        tracemalloc.stop()


def test_encode_refuses_values_the_type_cannot_hold():
    for bad in (ros2.Time(2**31, 0), ros2.Time(0, -1), ros2.Time(1.5, 0), ros2.Time(True, 0),
                stamp(frame_id="a\x00b"), stamp(frame_id="\ud800"), ros2.Point("1", 0, 0), ros2.Point(10**400, 0, 0),
                ros2.PoseWithCovariance(covariance=(0.0,) * 35), ros2.PoseStamped(header=ros2.Time())):
        with pytest.raises(ros2.Ros2WireError):
            ros2.encode_cdr(bad)
    with pytest.raises(ros2.Ros2WireError):
        ros2.encode_cdr(object())


@st.composite
def mutated_messages(draw) -> bytes:
    """Returns the CDR bytes of a random message, truncated, with a byte flipped, bytes spliced in or a uint32
    overwritten (a length or a count, where it lands on one)."""
    data = ros2.encode_cdr(draw(MESSAGES))
    how = draw(st.sampled_from(["truncate", "flip", "splice", "count"]))
    if how == "truncate":
        return data[:draw(st.integers(0, len(data) - 1))]
    if how == "flip":
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:]
    if how == "splice":
        i = draw(st.integers(4, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=16)) + data[i:]
    i = 4 + 4 * draw(st.integers(0, (len(data) - 8) // 4))
    return data[:i] + struct.pack("<I", draw(st.integers(0, 2**32 - 1))) + data[i + 4:]


@PROPERTY
@given(st.data())
def test_decode_raises_only_ros2_wire_error(data):
    cls = data.draw(st.sampled_from(ros2.MESSAGE_TYPES))
    raw = data.draw(st.one_of(
        st.binary(max_size=256),
        st.binary(max_size=256).map(lambda b: ros2.CDR_LE_HEADER + b),
        mutated_messages(),
    ))
    try:
        message = ros2.decode_cdr(raw, cls)
    except ros2.Ros2WireError:
        return
    assert isinstance(message, cls)
    again = ros2.encode_cdr(message)  # bytes, not values: a flipped bit may have made a NaN
    assert ros2.encode_cdr(ros2.decode_cdr(again, cls)) == again


@PROPERTY
@given(raw=st.binary(max_size=64))
def test_decode_attachment_raises_only_ros2_wire_error(raw):
    try:
        attachment = ros2.decode_attachment(raw)
    except ros2.Ros2WireError:
        return
    assert ros2.encode_attachment(attachment) == raw


# --- rclpy, a second independent source ---------------------------------------------------------------------------

def _rclpy_python() -> str | None:
    configured = os.environ.get("DMPC_RCLPY_PYTHON")
    if configured:
        return configured if os.path.exists(configured) else None
    return sys.executable if importlib.util.find_spec("rclpy") else None


RCLPY_PYTHON = _rclpy_python()
RCLPY_SCRIPT = r"""
import importlib, json, sys
from rclpy.serialization import serialize_message

def full(name):
    package, base = name.split("/")
    return f"{package}/msg/{base}"

def build(ros_type, value):
    package, _, base = ros_type.split("/")
    message = getattr(importlib.import_module(f"{package}.msg"), base)()
    types = message.get_fields_and_field_types()
    for name, v in value.items():
        if isinstance(v, dict):
            v = build(full(types[name]), v)
        elif types[name].startswith("sequence<"):
            v = [build(full(types[name][9:-1]), e) for e in v]
        setattr(message, name, v)
    return message

def type_hash(ros_type):
    package, _, base = ros_type.split("/")
    with open(f"{sys.prefix}/share/{package}/msg/{base}.json") as f:  # where the wheels put rosidl's output
        return json.load(f)["type_hashes"][0]["hash_string"]

out = []
for ros_type, value in json.load(sys.stdin):
    try:
        out.append([serialize_message(build(ros_type, value)).hex(), type_hash(ros_type)])
    except ModuleNotFoundError as exc:
        out.append([None, str(exc)])
print(json.dumps(out))
"""


@pytest.mark.skipif(RCLPY_PYTHON is None, reason="rclpy absent: set DMPC_RCLPY_PYTHON (docs/ROS2.md)")
def test_cdr_bytes_and_type_hashes_equal_rclpy():
    """rclpy serialises each case; we decode its bytes to the same values, its bytes with the padding zeroed are
    ours, and its wheels' type hashes (rosidl's own JSON) are ours. The wheels are Kilted and have no tf2_msgs."""
    cases = [c for c in CASES if not isinstance(c, ros2.PoseArray) or len(c.poses) < 100]
    request = json.dumps([[type(c).ros_type, dataclasses.asdict(c)] for c in cases])
    done = subprocess.run([RCLPY_PYTHON, "-c", RCLPY_SCRIPT], input=request, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    answers = json.loads(done.stdout)
    checked = set()
    for message, (hex_bytes, hash_or_error) in zip(cases, answers, strict=True):
        if hex_bytes is None:
            assert type(message).ros_type.startswith("tf2_msgs/"), hash_or_error  # no tf2_msgs wheel on the index
            continue
        theirs = bytes.fromhex(hex_bytes)
        assert ros2.decode_cdr(theirs, type(message)) == message
        # Fast CDR leaves padding bytes uninitialised: compare with rclpy's bytes after rosbags zeroed them
        name = type(message).ros_type
        assert ros2.encode_cdr(message) == bytes(KILTED.serialize_cdr(KILTED.deserialize_cdr(theirs, name), name,
                                                                      little_endian=True))
        assert hash_or_error == ros2.type_hash(type(message), ros2.RosDistro.KILTED)
        checked.add(type(message))
    assert len(checked) >= 8
