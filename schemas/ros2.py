"""ROS 2 over rmw_zenoh on the wire: names, data key expressions, liveliness tokens, attachments and CDR messages.

    python -c "from schemas import ros2; print(ros2.topic_key_expr(0, '/lab/robot_0/pose', ros2.PoseStamped, ros2.RosDistro.JAZZY))"

Pure: no Zenoh session and no I/O. A bridge puts `encode_cdr(msg)` on `topic_key_expr(...)` with
`encode_attachment(...)` as the attachment, and declares `node_token(...)` and `publisher_token(...)` as
liveliness tokens; `ros2 topic list`, `ros2 topic echo` and RViz find topics by those tokens. Every decoder
here raises `Ros2WireError` (a ValueError) and nothing else on bad input, and allocates at most what the
input's own length allows.

Why one module of about 830 lines: one table of message definitions (`_message`) drives both the CDR layout and
the RIHS01 hash, and the hash is a field of every key and token, so the parts of one ROS sample stay together.
It reads in the order a sample is built: names, messages (with the helpers that turn the swarm's planar poses and
inputs into them), CDR, type hashes, keys and tokens, attachment. If it grows (more message types), messages and CDR
are the part to move out first.

Formats, checked against (facts only, no code taken; docs/ROS2.md has the details and what stays unverified):
- ros2/rmw_zenoh docs/design.md at 2feea92b2e423b74ae2a4c0171c56ac851db45af, "Topic and Service name mapping to
  Zenoh key expressions" (`<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`), "Graph Cache" (the
  tokens) and "Publishers" (the attachment); tests/test_ros2_wire.py reproduces its examples.
- rmw_zenoh_cpp/src/detail/liveliness_utils.cpp at 3411fdec149fe0c932f24d4d79ef908eb81d7482: `TopicInfo`
  strips one leading and one trailing '/' from the topic for the data key; `Entity` joins AdminSpace, DomainId,
  Zid, Nid, Id, EntityStr, Enclave, Namespace, NodeName[, TopicName, TopicType, TopicTypeHash, TopicQoS] with '/',
  each name `mangle_name`d ('/' -> '%'); `qos_to_keyexpr` writes a field only where it differs from rmw_zenoh's
  default (qos.cpp at 1322545421bb9f937c9e91bb0d1edceb2d52186f: reliable, volatile, keep-last 42, infinite
  durations, automatic liveliness). Zid, node id and entity id come from the caller (a real Zenoh session id).
- attachment_helpers.cpp at 534747dca92adf15e1b1b975123037ca278db5ba: int64 sequence number, int64 source
  timestamp, then the GID as a zenoh-ext sequence (LEB128 length 16, 16 bytes): 33 bytes. This positional layout
  came with rmw_zenoh PR 601 (Rolling 0.6.0), its backports 605 (Jazzy 0.2.4) and 606 (Humble 0.1.2); Jazzy
  up to 0.2.3 and Humble 0.1.0-0.1.1 sent key/value pairs ("sequence_number", ...), which `decode_attachment`
  recognises and refuses: this module does not speak it. Humble's rmw_zenoh hard-codes a 16-byte GID although
  Humble's RMW_GID_STORAGE_SIZE is 24 (rmw_zenoh PR 388).
- Humble has no type hashes: rmw_zenoh's Humble port (PR 388) puts a constant string in the hash field, which
  ros-z, nano-ros and swift-ros2 all write as "TypeHashNotSupported" (`HUMBLE_TYPE_HASH`; not read from the
  Humble branch's source here).
- RIHS01 (REP-2016): sha256 of the JSON type description (fields' name, type_id, capacity, string_capacity,
  nested_type_name; referenced types sorted by name; no default values). The hashes of the types below are the
  same on Jazzy, Kilted and Rolling (rosbags agrees; tests/test_ros2_wire.py compares per distro).
- CDR: the 4-byte encapsulation header 00 01 00 00 (little-endian CDR), then XCDR1 as Fast CDR writes it for
  ROS 2: each primitive aligned to its size (float64 to 8) counted from the end of the header, strings as
  uint32 length (bytes + NUL) then UTF-8 and NUL, sequences as uint32 count then elements, fixed arrays bare.
- Names: https://design.ros2.org/articles/topic_and_service_names.html and rmw's validate_full_topic_name.h
  (tokens of [A-Za-z0-9_] that do not start with a digit, no '//', no '__', no trailing '/', at most 247
  characters for a topic).
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import operator
import re
import struct
import unicodedata
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from functools import cached_property
from typing import Any, ClassVar, TypeVar, dataclass_transform

M = TypeVar("M")


class Ros2WireError(ValueError):
    """A ROS 2 name, key, token, attachment or CDR message could not be built or decoded."""


class RosDistro(StrEnum):
    """The ROS 2 distribution of the other side: it decides the type hash field of keys and tokens."""

    HUMBLE = "humble"
    JAZZY = "jazzy"
    KILTED = "kilted"
    ROLLING = "rolling"

    @property
    def has_type_hash(self) -> bool:
        return self is not RosDistro.HUMBLE


HUMBLE_TYPE_HASH = "TypeHashNotSupported"

# --- names ------------------------------------------------------------------------------------------------------

MAX_ROS_DOMAIN = 232  # ROS 2's own limit of ROS_DOMAIN_ID (rmw_zenoh takes any number; DDS-based peers need 0..232)
TOPIC_MAX_LENGTH = 255 - 8  # rmw: RMW_TOPIC_MAX_NAME_LENGTH
NODE_NAME_MAX_LENGTH = 255  # rmw: RMW_NODE_NAME_MAX_NAME_LENGTH
TOKEN_MAX_LENGTH = 64  # ours: a mapped swarm name stays short enough for namespaces below it
_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_FULL_NAME = re.compile(rf"(/{_TOKEN})+")
_NODE_NAME = re.compile(_TOKEN)
_NOT_TOKEN_CHAR = re.compile(r"[^A-Za-z0-9_]+")


def ros_name_token(text: str) -> str:
    """Returns `text` as one valid ROS 2 name token: itself if it already is one, else a mapped form with a hash.

    Accents are dropped (NFKD: 'é' -> 'e'), other characters outside [A-Za-z0-9_] become '_', runs of '_'
    shrink to one, '_' at either end goes (a leading '_' would hide the topic from `ros2 topic list`), a leading
    digit gets an 'n' before it, and the result is cut to fit TOKEN_MAX_LENGTH. Case is kept. What is lost:
    non-ASCII letters, punctuation and the difference between '-', '.', ' ' and '_'. So that texts that map
    alike stay apart, a changed text ends in '_h' and 8 hex digits of its SHA-256: a collision needs a 32-bit
    hash collision, or a valid token that spells another text's mapped form."""
    if not isinstance(text, str):
        raise Ros2WireError(f"a ROS name token is made from a string, got {type(text).__name__}")
    if _NODE_NAME.fullmatch(text) and "__" not in text and not text.startswith("_") and not text.endswith("_") \
            and len(text) <= TOKEN_MAX_LENGTH:
        return text
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    base = re.sub("_+", "_", _NOT_TOKEN_CHAR.sub("_", ascii_text)).strip("_") or "x"
    if base[0].isdigit():
        base = "n" + base
    return f"{base[:TOKEN_MAX_LENGTH - 10].rstrip('_')}_h{digest}"


def swarm_namespace(swarm: str) -> str:
    """Returns the ROS 2 namespace of a swarm, '/<token>' (`ros_name_token`)."""
    return "/" + ros_name_token(swarm)


def robot_topic(swarm: str, robot: int, leaf: str) -> str:
    """Returns '/<swarm token>/robot_<i>/<leaf>', e.g. robot_topic('lab', 0, 'pose') == '/lab/robot_0/pose'."""
    return check_topic_name(f"{swarm_namespace(swarm)}/robot_{_natural(robot, 'robot')}/{leaf}")


def check_topic_name(name: str) -> str:
    """Returns `name` if it is a valid fully qualified ROS 2 topic or service name; raises Ros2WireError."""
    if not (isinstance(name, str) and _FULL_NAME.fullmatch(name) and "__" not in name and len(name) <= TOPIC_MAX_LENGTH):
        raise Ros2WireError(f"not a fully qualified ROS 2 name ('/' then tokens of [A-Za-z0-9_], no digit first, "
                            f"no '__', at most {TOPIC_MAX_LENGTH} characters): {name!r}")
    return name


def check_namespace(namespace: str) -> str:
    """Returns `namespace` if it is '/' or a valid fully qualified name; raises Ros2WireError."""
    if namespace == "/":
        return namespace
    try:
        return check_topic_name(namespace)
    except Ros2WireError:
        raise Ros2WireError(f"not a ROS 2 namespace ('/' or '/a/b'): {namespace!r}") from None


def check_node_name(name: str) -> str:
    """Returns `name` if it is a valid ROS 2 node name (one token); raises Ros2WireError."""
    if not (isinstance(name, str) and _NODE_NAME.fullmatch(name) and "__" not in name and len(name) <= NODE_NAME_MAX_LENGTH):
        raise Ros2WireError(f"not a ROS 2 node name (one token of [A-Za-z0-9_], no digit first): {name!r}")
    return name


def mangle_name(name: str) -> str:
    """Returns `name` with each '/' replaced by '%', as rmw_zenoh writes names into a liveliness token."""
    return name.replace("/", "%")


def _natural(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
        raise Ros2WireError(f"{what} must be an integer >= 0, got {value!r}")
    return int(value)


# --- messages ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Primitive:
    name: str  # the IDL name
    fmt: struct.Struct
    type_id: int  # type_description_interfaces/msg/FieldType
    low: float
    high: float


INT32 = _Primitive("int32", struct.Struct("<i"), 6, -2**31, 2**31 - 1)
UINT32 = _Primitive("uint32", struct.Struct("<I"), 7, 0, 2**32 - 1)
FLOAT64 = _Primitive("float64", struct.Struct("<d"), 11, -math.inf, math.inf)
STRING = "string"  # type_id 17


@dataclass(frozen=True)
class _Sequence:
    element: type  # a message class: sequence<T>, type_id 144 + 1


@dataclass(frozen=True)
class _Array:
    element: _Primitive
    length: int  # T[n], type_id 48 + T's

    @cached_property
    def fmt(self) -> struct.Struct:
        return struct.Struct(f"<{self.length}{self.element.fmt.format[1:]}")


_FIELDS: dict[type, tuple[tuple[str, Any], ...]] = {}  # message class -> ((field, kind), ...) in wire order


@dataclass_transform(frozen_default=True)
def _message(ros_type: str, **kinds: Any):
    """Makes a frozen dataclass of a ROS message whose fields, in wire order, have the given kinds; sequences
    and arrays given as lists or numpy arrays are kept as tuples."""

    def wrap(cls):
        names = tuple(name for name in cls.__annotations__ if name != "ros_type")
        if names != tuple(kinds):
            raise TypeError(f"{cls.__name__}: fields {names} != kinds {tuple(kinds)}")
        cls.ros_type = ros_type
        tupled = [name for name, kind in kinds.items() if isinstance(kind, _Sequence | _Array)]
        if tupled:
            def __post_init__(self):
                for name in tupled:
                    value = getattr(self, name)
                    if not isinstance(value, tuple):
                        object.__setattr__(self, name, tuple(value))
            cls.__post_init__ = __post_init__
        cls = dataclass(frozen=True)(cls)
        _FIELDS[cls] = tuple(kinds.items())
        return cls

    return wrap


def _zeros(n: int):
    return field(default=(0.0,) * n)


@_message("builtin_interfaces/msg/Time", sec=INT32, nanosec=UINT32)
class Time:
    ros_type: ClassVar[str]
    sec: int = 0
    nanosec: int = 0


@_message("std_msgs/msg/Header", stamp=Time, frame_id=STRING)
class Header:
    ros_type: ClassVar[str]
    stamp: Time = Time()
    frame_id: str = ""


@_message("geometry_msgs/msg/Point", x=FLOAT64, y=FLOAT64, z=FLOAT64)
class Point:
    ros_type: ClassVar[str]
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@_message("geometry_msgs/msg/Vector3", x=FLOAT64, y=FLOAT64, z=FLOAT64)
class Vector3:
    ros_type: ClassVar[str]
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@_message("geometry_msgs/msg/Quaternion", x=FLOAT64, y=FLOAT64, z=FLOAT64, w=FLOAT64)
class Quaternion:
    ros_type: ClassVar[str]
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0  # the .msg default: the identity rotation


@_message("geometry_msgs/msg/Pose", position=Point, orientation=Quaternion)
class Pose:
    ros_type: ClassVar[str]
    position: Point = Point()
    orientation: Quaternion = Quaternion()


@_message("geometry_msgs/msg/PoseStamped", header=Header, pose=Pose)
class PoseStamped:
    ros_type: ClassVar[str]
    header: Header = Header()
    pose: Pose = Pose()


@_message("geometry_msgs/msg/PoseArray", header=Header, poses=_Sequence(Pose))
class PoseArray:
    ros_type: ClassVar[str]
    header: Header = Header()
    poses: tuple[Pose, ...] = ()


@_message("geometry_msgs/msg/Twist", linear=Vector3, angular=Vector3)
class Twist:
    ros_type: ClassVar[str]
    linear: Vector3 = Vector3()
    angular: Vector3 = Vector3()


@_message("geometry_msgs/msg/TwistStamped", header=Header, twist=Twist)
class TwistStamped:
    ros_type: ClassVar[str]
    header: Header = Header()
    twist: Twist = Twist()


@_message("geometry_msgs/msg/Transform", translation=Vector3, rotation=Quaternion)
class Transform:
    ros_type: ClassVar[str]
    translation: Vector3 = Vector3()
    rotation: Quaternion = Quaternion()


@_message("geometry_msgs/msg/TransformStamped", header=Header, child_frame_id=STRING, transform=Transform)
class TransformStamped:
    ros_type: ClassVar[str]
    header: Header = Header()
    child_frame_id: str = ""
    transform: Transform = Transform()


@_message("tf2_msgs/msg/TFMessage", transforms=_Sequence(TransformStamped))
class TFMessage:
    ros_type: ClassVar[str]
    transforms: tuple[TransformStamped, ...] = ()


@_message("geometry_msgs/msg/PoseWithCovariance", pose=Pose, covariance=_Array(FLOAT64, 36))
class PoseWithCovariance:
    ros_type: ClassVar[str]
    pose: Pose = Pose()
    covariance: tuple[float, ...] = _zeros(36)  # row-major 6x6: x, y, z, rotation about x, y, z


@_message("geometry_msgs/msg/TwistWithCovariance", twist=Twist, covariance=_Array(FLOAT64, 36))
class TwistWithCovariance:
    ros_type: ClassVar[str]
    twist: Twist = Twist()
    covariance: tuple[float, ...] = _zeros(36)


@_message("nav_msgs/msg/Odometry", header=Header, child_frame_id=STRING, pose=PoseWithCovariance,
          twist=TwistWithCovariance)
class Odometry:
    ros_type: ClassVar[str]
    header: Header = Header()
    child_frame_id: str = ""
    pose: PoseWithCovariance = PoseWithCovariance()
    twist: TwistWithCovariance = TwistWithCovariance()


MESSAGE_TYPES: tuple[type, ...] = tuple(_FIELDS)


# --- planar poses: the swarm's (x, y, theta) and inputs (v, omega) as ROS messages --------------------------------


def stamp_of(seconds: float) -> Time:
    """Returns the ROS time of `seconds` since the UNIX epoch (nanoseconds rounded; never nanosec = 10^9)."""
    sec = math.floor(seconds)
    nanosec = round((seconds - sec) * 1e9)  # the fraction is exact; seconds * 1e9 would lose the last digits
    if nanosec == 1_000_000_000:
        sec, nanosec = sec + 1, 0
    return Time(sec=int(sec), nanosec=int(nanosec))


def quaternion_of(theta: float) -> Quaternion:
    """Returns the rotation by `theta` (rad) about z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def yaw_of(q: Quaternion) -> float:
    """Returns the heading (rad, in [-pi, pi]) of a rotation: its angle about z once tilt is ignored (the z-y-x
    Euler yaw), also for a quaternion that is not of unit length."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), q.w * q.w + q.x * q.x - q.y * q.y - q.z * q.z)


def pose_of(pose: Any) -> Pose:
    """Returns the ROS pose of a swarm pose (x, y, theta): z = 0, the heading as a rotation about z."""
    x, y, theta = (float(v) for v in pose)
    return Pose(position=Point(x=x, y=y, z=0.0), orientation=quaternion_of(theta))


def twist_of(u: Any) -> Twist:
    """Returns the Twist of an input u = (v, omega): forward speed on x (m/s), turn rate about z (rad/s)."""
    v, omega = (float(x) for x in u)
    return Twist(linear=Vector3(x=v), angular=Vector3(z=omega))

# --- CDR --------------------------------------------------------------------------------------------------------

CDR_LE_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0
MAX_CDR_BYTES = 16 * 1024 * 1024
_U32 = struct.Struct("<I")


def encode_cdr(message: Any) -> bytes:
    """Returns the CDR bytes of a message of MESSAGE_TYPES, header included; raises Ros2WireError for a value
    that the type cannot hold (an int out of range, a string with NUL, a covariance that is not 36 numbers)."""
    if type(message) not in _FIELDS:
        raise Ros2WireError(f"no CDR layout for {type(message).__name__}")
    body = bytearray()
    _write(body, type(message), message, type(message).__name__)
    if 4 + len(body) > MAX_CDR_BYTES:
        raise Ros2WireError(f"message of {4 + len(body)} bytes exceeds {MAX_CDR_BYTES}")
    return CDR_LE_HEADER + bytes(body)


def _pad(body: bytearray, size: int) -> None:
    body.extend(b"\x00" * (-len(body) % size))


def _write(body: bytearray, cls: type, message: Any, path: str) -> None:
    if not isinstance(message, cls):
        raise Ros2WireError(f"{path}: expected {cls.__name__}, got {type(message).__name__}")
    for name, kind in _FIELDS[cls]:
        _write_field(body, kind, getattr(message, name), f"{path}.{name}")


def _write_field(body: bytearray, kind: Any, value: Any, path: str) -> None:
    if isinstance(kind, _Primitive):
        _pad(body, kind.fmt.size)
        body += kind.fmt.pack(_number(kind, value, path))
    elif kind is STRING:
        if not isinstance(value, str) or "\x00" in value:
            raise Ros2WireError(f"{path}: expected a string without NUL, got {value!r:.60}")
        raw = _utf8(value, path)
        _pad(body, 4)
        body += _U32.pack(len(raw) + 1) + raw + b"\x00"
    elif isinstance(kind, _Sequence):
        if not isinstance(value, tuple | list) or len(value) > 2**32 - 1:
            raise Ros2WireError(f"{path}: expected a sequence of {kind.element.__name__}, got {type(value).__name__}")
        _pad(body, 4)
        body += _U32.pack(len(value))
        for i, element in enumerate(value):
            _write(body, kind.element, element, f"{path}[{i}]")
    elif isinstance(kind, _Array):
        if not isinstance(value, tuple | list) or len(value) != kind.length:
            raise Ros2WireError(f"{path}: expected {kind.length} numbers, got {value!r:.60}")
        _pad(body, kind.element.fmt.size)
        body += kind.fmt.pack(*(_number(kind.element, v, f"{path}[{i}]") for i, v in enumerate(value)))
    else:
        _write(body, kind, value, path)


def _utf8(value: str, path: str) -> bytes:
    try:
        return value.encode("utf-8", "strict")
    except UnicodeEncodeError as exc:  # a lone surrogate
        raise Ros2WireError(f"{path}: not encodable as UTF-8: {exc}") from None


def _number(kind: _Primitive, value: Any, path: str) -> float | int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise Ros2WireError(f"{path}: expected a {kind.name}, got {value!r:.60}")
    if kind is FLOAT64:
        try:
            return float(value)
        except OverflowError:
            raise Ros2WireError(f"{path}: {value!r:.60} does not fit a float64") from None
    try:
        number = operator.index(value)
    except TypeError:
        raise Ros2WireError(f"{path}: expected an integer for {kind.name}, got {value!r:.60}") from None
    if not kind.low <= number <= kind.high:
        raise Ros2WireError(f"{path}: {number} is out of range for {kind.name}")
    return number


def decode_cdr(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Returns the message of type `cls` in the CDR bytes `data`; raises Ros2WireError for anything else.

    Refused: a header other than little-endian CDR, truncated data, more than 3 trailing bytes (or trailing
    bytes that do not end the payload on a 4-byte boundary), a sequence longer than the bytes left could
    hold, a string without its NUL or not UTF-8, input over MAX_CDR_BYTES. Padding bytes are not checked:
    Fast CDR leaves them uninitialised."""
    if cls not in _FIELDS:
        raise Ros2WireError(f"no CDR layout for {getattr(cls, '__name__', cls)!r}")
    view = _byte_view(data, "CDR data")
    if len(view) > MAX_CDR_BYTES:
        raise Ros2WireError(f"CDR message of {len(view)} bytes exceeds {MAX_CDR_BYTES}")
    if len(view) < 4 or bytes(view[:2]) != CDR_LE_HEADER[:2]:
        said = "big-endian CDR (00 00) is not supported" if bytes(view[:2]) == b"\x00\x00" else "not a CDR_LE header"
        raise Ros2WireError(f"{said}: {bytes(view[:4]).hex(' ')}")
    reader = _Reader(view[4:])
    message = reader.message(cls, cls.__name__)
    trailing = len(reader.data) - reader.pos
    if trailing > 3 or (trailing and len(reader.data) % 4):
        raise Ros2WireError(f"{trailing} bytes after the end of a {cls.__name__}")
    return message


def _byte_view(data: Any, what: str) -> memoryview:
    """Returns `data` as a flat memoryview of bytes; raises Ros2WireError if it is no contiguous bytes-like object."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise Ros2WireError(f"{what} must be bytes, got {type(data).__name__}")
    try:
        return memoryview(data).cast("B")
    except (TypeError, ValueError) as exc:
        raise Ros2WireError(f"{what} is not a contiguous byte buffer: {exc}") from None


class _Reader:
    """Reads CDR fields from the payload (the bytes after the encapsulation header), bounds-checked."""

    def __init__(self, data: memoryview):
        self.data = data
        self.pos = 0

    def take(self, fmt: struct.Struct, align: int, path: str) -> tuple:
        start = self.pos + (-self.pos % align)
        if start + fmt.size > len(self.data):
            raise Ros2WireError(f"{path}: truncated at byte {4 + len(self.data)}, {fmt.size} bytes needed at {4 + start}")
        self.pos = start + fmt.size
        return fmt.unpack_from(self.data, start)

    def message(self, cls: type, path: str) -> Any:
        return cls(*(self.field(kind, f"{path}.{name}") for name, kind in _FIELDS[cls]))

    def field(self, kind: Any, path: str) -> Any:
        if isinstance(kind, _Primitive):
            return self.take(kind.fmt, kind.fmt.size, path)[0]
        if kind is STRING:
            return self.string(path)
        if isinstance(kind, _Sequence):
            (count,) = self.take(_U32, 4, path)
            if count * _min_size(kind.element) > len(self.data) - self.pos:
                raise Ros2WireError(f"{path}: a sequence of {count} elements cannot fit in {len(self.data) - self.pos} bytes")
            return tuple(self.message(kind.element, f"{path}[{i}]") for i in range(count))
        if isinstance(kind, _Array):
            return self.take(kind.fmt, kind.element.fmt.size, path)
        return self.message(kind, path)

    def string(self, path: str) -> str:
        (length,) = self.take(_U32, 4, path)
        if length > len(self.data) - self.pos:
            raise Ros2WireError(f"{path}: a string of {length} bytes cannot fit in {len(self.data) - self.pos} bytes")
        raw = bytes(self.data[self.pos:self.pos + length])
        self.pos += length
        if length == 0:  # not written by Fast CDR (an empty string is its NUL), read as empty by it
            return ""
        if raw[-1] != 0 or 0 in raw[:-1]:
            raise Ros2WireError(f"{path}: a string must end in its only NUL byte")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise Ros2WireError(f"{path}: not UTF-8: {exc}") from None


def _min_size(cls: type) -> int:
    """Returns the fewest payload bytes a message of `cls` takes (padding aside): a bound for sequence counts."""
    size = 0
    for _, kind in _FIELDS[cls]:
        if isinstance(kind, _Primitive):
            size += kind.fmt.size
        elif isinstance(kind, _Array):
            size += kind.fmt.size
        elif kind is STRING or isinstance(kind, _Sequence):
            size += 4
        else:
            size += _min_size(kind)
    return size


# --- type names and hashes --------------------------------------------------------------------------------------


def dds_type_name(ros_type: str) -> str:
    """Returns the DDS name of a ROS type, e.g. 'std_msgs/msg/String' -> 'std_msgs::msg::dds_::String_'."""
    parts = ros_type.split("/") if isinstance(ros_type, str) else []
    if len(parts) != 3 or not all(_NODE_NAME.fullmatch(p) for p in parts):
        raise Ros2WireError(f"not a ROS type name 'package/msg/Name': {ros_type!r}")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def _type_id(kind: Any) -> tuple[int, int, str]:
    """Returns (type_id, capacity, nested_type_name) of a field kind, as type_description_interfaces numbers them."""
    if isinstance(kind, _Primitive):
        return kind.type_id, 0, ""
    if kind is STRING:
        return 17, 0, ""
    if isinstance(kind, _Array):
        return 48 + kind.element.type_id, kind.length, ""
    if isinstance(kind, _Sequence):
        return 144 + 1, 0, kind.element.ros_type
    return 1, 0, kind.ros_type


def _nested(cls: type) -> set[type]:
    found: set[type] = set()
    for _, kind in _FIELDS[cls]:
        inner = kind.element if isinstance(kind, _Sequence) else kind
        if inner in _FIELDS:
            found |= {inner} | _nested(inner)
    return found


def type_description(cls: type) -> dict:
    """Returns the REP-2016 hashable type description of a message class (what RIHS01 hashes)."""

    def describe(c: type) -> dict:
        described = []
        for name, kind in _FIELDS[c]:
            type_id, capacity, nested = _type_id(kind)
            described.append({"name": name, "type": {"type_id": type_id, "capacity": capacity, "string_capacity": 0,
                                                     "nested_type_name": nested}})
        return {"type_name": c.ros_type, "fields": described}

    referenced = sorted(_nested(cls), key=lambda c: c.ros_type)
    return {"type_description": describe(cls), "referenced_type_descriptions": [describe(c) for c in referenced]}


def _rihs01(cls: type) -> str:
    return "RIHS01_" + hashlib.sha256(json.dumps(type_description(cls)).encode()).hexdigest()


_RIHS01 = {cls: _rihs01(cls) for cls in MESSAGE_TYPES}


def type_hash(cls: type, distro: RosDistro) -> str:
    """Returns the type hash field of keys and tokens: 'RIHS01_<sha256>', or HUMBLE_TYPE_HASH on Humble."""
    if cls not in _RIHS01:
        raise Ros2WireError(f"no type description for {getattr(cls, '__name__', cls)!r}")
    return _RIHS01[cls] if RosDistro(distro).has_type_hash else HUMBLE_TYPE_HASH


# --- key expressions and liveliness tokens ----------------------------------------------------------------------

LIVELINESS_PREFIX = "@ros2_lv"
_SESSION_ID = re.compile(r"[0-9a-f]{1,32}")  # a Zenoh id as zenoh::Id::to_string writes it
_DDS_TYPE = re.compile(r"[A-Za-z0-9_]+(::[A-Za-z0-9_]+)*_")
_TYPE_HASH = re.compile(rf"RIHS01_[0-9a-f]{{64}}|{HUMBLE_TYPE_HASH}")


class EntityKind(StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(IntEnum):  # rmw/types.h rmw_qos_reliability_policy_e
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):  # rmw_qos_durability_policy_e
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):  # rmw_qos_history_policy_e
    KEEP_LAST = 1
    KEEP_ALL = 2


class Liveliness(IntEnum):  # rmw_qos_liveliness_policy_e
    AUTOMATIC = 1
    MANUAL_BY_TOPIC = 3


Duration = tuple[int, int]  # (sec, nsec); None in QosProfile: infinite (RMW_DURATION_INFINITE)


@dataclass(frozen=True)
class QosProfile:
    """The QoS a token announces. The defaults are rmw_zenoh's, except depth: 10, what `create_publisher(..., 10)`
    asks for (rmw_zenoh's own default depth, 42, is written as an empty field)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10
    deadline: Duration | None = None
    lifespan: Duration | None = None
    liveliness: Liveliness = Liveliness.AUTOMATIC
    liveliness_lease_duration: Duration | None = None


_RMW_ZENOH_DEFAULT_DEPTH = 42
_INFINITE = (9223372036, 854775807)  # rmw/time.h RMW_DURATION_INFINITE


def qos_to_keyexpr(qos: QosProfile) -> str:
    """Returns the QoS field of a token, 'reliability:durability:history,depth:deadline s,ns:lifespan s,ns:
    liveliness,lease s,ns', each value empty where it is rmw_zenoh's default."""

    def value(v: Any, default: Any) -> str:
        return "" if v == default else str(int(v))

    def duration(d: Duration | None) -> str:
        if d is None or tuple(d) == _INFINITE:
            return ","
        sec, nsec = (_natural(x, "a QoS duration") for x in d)
        return f"{sec},{nsec}"

    return (f"{value(qos.reliability, Reliability.RELIABLE)}:{value(qos.durability, Durability.VOLATILE)}:"
            f"{value(qos.history, History.KEEP_LAST)},{value(_natural(qos.depth, 'depth'), _RMW_ZENOH_DEFAULT_DEPTH)}:"
            f"{duration(qos.deadline)}:{duration(qos.lifespan)}:"
            f"{value(qos.liveliness, Liveliness.AUTOMATIC)},{duration(qos.liveliness_lease_duration)}")


def data_key_expr(domain_id: int, topic: str, dds_type: str, type_hash_field: str) -> str:
    """Returns rmw_zenoh's key of a topic's (or service's) data: '<domain>/<topic without '/'>/<type>/<hash>'."""
    return f"{_natural(domain_id, 'domain id')}/{check_topic_name(topic)[1:]}/{_dds(dds_type)}/{_hash(type_hash_field)}"


def topic_key_expr(domain_id: int, topic: str, cls: type, distro: RosDistro) -> str:
    """Returns the data key of `topic` carrying messages of `cls` for a peer running `distro`."""
    return data_key_expr(domain_id, topic, dds_type_name(cls.ros_type), type_hash(cls, distro))


def liveliness_selector(domain_id: int) -> str:
    """Returns the key expression that matches every ROS 2 liveliness token of a domain."""
    return f"{LIVELINESS_PREFIX}/{_natural(domain_id, 'domain id')}/**"


def node_token(domain_id: int, session_id: str, node_id: int, namespace: str, node_name: str,
               enclave: str = "/") -> str:
    """Returns the liveliness token of a node: '@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<name>'."""
    nid = str(_natural(node_id, "node id"))
    return "/".join([LIVELINESS_PREFIX, str(_natural(domain_id, "domain id")), _session(session_id), nid, nid,
                     EntityKind.NODE.value, *_node_fields(enclave, namespace, node_name)])


def entity_token(kind: EntityKind, domain_id: int, session_id: str, node_id: int, entity_id: int, namespace: str,
                 node_name: str, name: str, dds_type: str, type_hash_field: str, qos: QosProfile,
                 enclave: str = "/") -> str:
    """Returns the liveliness token of a publisher, subscription, service or client: the node's fields, its own id
    and kind, then its mangled fully qualified name, DDS type, type hash and QoS field."""
    kind = EntityKind(kind)
    if kind is EntityKind.NODE:
        raise Ros2WireError("a node's token has no topic: use node_token")
    return "/".join([LIVELINESS_PREFIX, str(_natural(domain_id, "domain id")), _session(session_id),
                     str(_natural(node_id, "node id")), str(_natural(entity_id, "entity id")), kind.value,
                     *_node_fields(enclave, namespace, node_name), mangle_name(check_topic_name(name)),
                     _dds(dds_type), _hash(type_hash_field), qos_to_keyexpr(qos)])


def publisher_token(domain_id: int, session_id: str, node_id: int, entity_id: int, namespace: str, node_name: str,
                    topic: str, cls: type, distro: RosDistro, qos: QosProfile = QosProfile(),
                    enclave: str = "/") -> str:
    """Returns the liveliness token of a publisher of `cls` on `topic` for peers running `distro`."""
    return entity_token(EntityKind.PUBLISHER, domain_id, session_id, node_id, entity_id, namespace, node_name,
                        topic, dds_type_name(cls.ros_type), type_hash(cls, distro), qos, enclave)


def subscription_token(domain_id: int, session_id: str, node_id: int, entity_id: int, namespace: str,
                       node_name: str, topic: str, cls: type, distro: RosDistro, qos: QosProfile = QosProfile(),
                       enclave: str = "/") -> str:
    """Returns the liveliness token of a subscription to `cls` on `topic` for peers running `distro`."""
    return entity_token(EntityKind.SUBSCRIPTION, domain_id, session_id, node_id, entity_id, namespace, node_name,
                        topic, dds_type_name(cls.ros_type), type_hash(cls, distro), qos, enclave)


def _node_fields(enclave: str, namespace: str, node_name: str) -> list[str]:
    return [mangle_name(check_namespace(enclave)), mangle_name(check_namespace(namespace)),
            mangle_name(check_node_name(node_name))]


def _session(session_id: str) -> str:
    if not (isinstance(session_id, str) and _SESSION_ID.fullmatch(session_id)):
        raise Ros2WireError(f"a Zenoh session id is 1 to 32 lowercase hex digits, got {session_id!r}")
    return session_id


def _dds(dds_type: str) -> str:
    if not (isinstance(dds_type, str) and _DDS_TYPE.fullmatch(dds_type)):
        raise Ros2WireError(f"not a DDS type name like 'std_msgs::msg::dds_::String_': {dds_type!r}")
    return dds_type


def _hash(type_hash_field: str) -> str:
    if not (isinstance(type_hash_field, str) and _TYPE_HASH.fullmatch(type_hash_field)):
        raise Ros2WireError(f"not 'RIHS01_<64 hex>' nor {HUMBLE_TYPE_HASH!r}: {type_hash_field!r}")
    return type_hash_field


# --- attachment -------------------------------------------------------------------------------------------------

GID_BYTES = 16
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES
_ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")
_KEY_VALUE_ATTACHMENT = b"\x0fsequence_number"  # LEB128 15, then the first key of the old layout


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample; a subscriber drops a sample without it."""

    sequence_number: int  # per publisher, from 1
    source_timestamp_ns: int  # ns since the UNIX epoch
    source_gid: bytes  # the publisher's GID, GID_BYTES


def encode_attachment(attachment: Attachment) -> bytes:
    """Returns the 33 attachment bytes: int64 LE sequence number, int64 LE timestamp, 0x10, the 16-byte GID."""
    gid = attachment.source_gid
    if not isinstance(gid, bytes) or len(gid) != GID_BYTES:
        raise Ros2WireError(f"a GID is {GID_BYTES} bytes, got {gid!r:.60}")
    for name in ("sequence_number", "source_timestamp_ns"):
        value = getattr(attachment, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not -2**63 <= value < 2**63:
            raise Ros2WireError(f"{name} must be an int64, got {value!r}")
    return _ATTACHMENT.pack(attachment.sequence_number, attachment.source_timestamp_ns, GID_BYTES, gid)


def decode_attachment(data: bytes | bytearray | memoryview) -> Attachment:
    """Returns the attachment in `data`; raises Ros2WireError for anything but the 33-byte layout."""
    view = _byte_view(data, "an attachment")
    if len(view) != ATTACHMENT_BYTES:
        if view[:len(_KEY_VALUE_ATTACHMENT)] == _KEY_VALUE_ATTACHMENT:
            raise Ros2WireError("key/value attachment of rmw_zenoh before PR 601 (Humble <= 0.1.1, Jazzy <= 0.2.3): "
                                "not supported, upgrade rmw_zenoh on that side")
        raise Ros2WireError(f"an attachment is {ATTACHMENT_BYTES} bytes, got {len(view)}")
    sequence_number, timestamp_ns, gid_length, gid = _ATTACHMENT.unpack(view)
    if gid_length != GID_BYTES:
        raise Ros2WireError(f"GID length byte {gid_length}, expected {GID_BYTES}")
    return Attachment(sequence_number, timestamp_ns, gid)


def gid_from_token(token: str) -> bytes:
    """Returns a 16-byte publisher GID derived from its liveliness token: the first bytes of its SHA-256.

    rmw_zenoh derives its own GIDs with XXH3-128 of the token; a receiver only copies the attachment's GID into
    the message info, so any GID unique per publisher serves. This one differs from what rmw_zenoh would compute."""
    return hashlib.sha256(token.encode()).digest()[:GID_BYTES]
