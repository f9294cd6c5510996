"""Wire messages: round trips, every kind of bad input rejected with WireError, JSON Schemas up to date.

    .venv/bin/python -m pytest tests/test_schemas.py
"""

import math

import msgpack
import numpy as np
import pytest

from schemas import export, keys, wire
from schemas.messages import (
    MAX_PAYLOAD_BYTES,
    AgentStats,
    Input,
    Plan,
    RunControl,
    ScenarioModel,
    State,
    StepRecord,
)


def _plan(**over) -> Plan:
    fields = dict(agent=1, t=7, p=2, codec="none", payload=np.arange(40.0).tobytes(), republish=False, sent_s=1.7e9)
    return Plan(**{**fields, **over})


def _examples():
    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
    return [
        _plan(),
        State(run_id="r-1", t=3, time_s=0.75, poses=poses, sent_s=1.0),
        Input(agent=0, t=3, u=[0.5, -0.25], value_function=12.5, sent_s=2.0),
        AgentStats(agent=1, t=3, value_function=1.0, expected=6, in_time=5, late=1, stale=0, invalid=2, sent=9,
                   republished=1, iteration_s=0.01, solve_s=0.02, encode_s=1e-5, decode_s=2e-5, plan_bytes=347,
                   sent_s=3.0),
        StepRecord(run_id="r-1", t=3, time_s=0.75, poses=poses, inputs=np.zeros((2, 2)), values=[1.0, 2.0],
                   missing=[1], sent_s=4.0),
        scenario,
        RunControl(run_id="r-1", command="stop", mode="realtime", scenario=scenario, horizon=20, iterations=3,
                   steps=40, codec="shred", dt_s=0.25, started_s=5.0, steps_done=40, lost=[1], final_poses=poses),
    ]


@pytest.mark.parametrize("message", _examples(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(message):
    back = wire.decode(wire.encode(message), type(message))
    for name in type(message).model_fields:
        a, b = getattr(message, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        elif isinstance(a, ScenarioModel):
            assert np.array_equal(a.initial, b.initial) and np.array_equal(a.goal, b.goal)
        else:
            assert a == b, name


def test_arrays_travel_as_raw_little_endian_bytes():
    poses = np.array([[1.0, 2.0, 3.0]])
    data = wire.encode(State(run_id="r", t=0, time_s=0.0, poses=poses, sent_s=0.0))
    items = msgpack.unpackb(data, ext_hook=lambda code, body: (code, body))
    assert items[0] == wire.SCHEMA_VERSION and items[1] == "state"
    code, body = items[5]
    assert code == wire.ARRAY_EXT and body.endswith(poses.astype("<f8").tobytes())


def _raw(items, version=wire.SCHEMA_VERSION) -> bytes:
    """Returns hand-made wire bytes: a list gets the schema version in front, as encode() does."""
    return msgpack.packb([version, *items] if isinstance(items, list) else items, use_bin_type=True)


BAD = {
    "garbage": b"\xc1\xff\x00garbage",
    "empty": b"",
    "truncated": wire.encode(_plan())[:-5],
    "not an array": _raw({"kind": "plan"}),
    "wrong kind": wire.encode(Input(agent=0, t=0, u=[0, 0], value_function=0.0, sent_s=0.0)),
    "missing field": _raw(["plan", 1, 7, 2, "none", b"", False]),
    "wrong type": _raw(["plan", "one", 7, 2, "none", b"", False, 1.0]),
    "NaN send time": _raw(["plan", 1, 7, 2, "none", b"", False, math.nan]),
    "Inf send time": _raw(["plan", 1, 7, 2, "none", b"", False, math.inf]),
    "negative agent": _raw(["plan", -1, 7, 2, "none", b"", False, 1.0]),
    "agent out of range": _raw(["plan", 10_000, 7, 2, "none", b"", False, 1.0]),
    "bad codec name": _raw(["plan", 1, 7, 2, "../etc", b"", False, 1.0]),
    "oversized payload": _raw(["plan", 1, 7, 2, "none", b"\x00" * (MAX_PAYLOAD_BYTES + 1), False, 1.0]),
    "oversized message": _raw(["plan", 1, 7, 2, "none", b"\x00" * (wire.MAX_MESSAGE_BYTES + 1), False, 1.0]),
    "unknown ext": _raw(["plan", 1, 7, 2, "none", msgpack.ExtType(9, b"x"), False, 1.0]),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_plans_raise_wire_error_only(name):
    with pytest.raises(wire.WireError):
        wire.decode(BAD[name], Plan)


def test_a_message_of_another_schema_version_is_refused_naming_both_versions():
    good = ["plan", 1, 7, 2, "none", b"", False, 1.0]
    assert wire.decode(_raw(good), Plan).agent == 1
    other = wire.SCHEMA_VERSION + 1
    with pytest.raises(wire.VersionError, match=f"schema version {other}; this side speaks schema version {wire.SCHEMA_VERSION}"):
        wire.decode(_raw(good, version=other), Plan)
    with pytest.raises(wire.VersionError, match="before versions") as err:  # a dmpc from before versions
        wire.decode(msgpack.packb(good, use_bin_type=True), Plan)
    assert err.value.theirs is None and isinstance(err.value, wire.WireError)


def _state_with(array_ext: bytes) -> bytes:
    return _raw(["state", "r", 0, 0.0, msgpack.ExtType(wire.ARRAY_EXT, array_ext), 0.0])


@pytest.mark.parametrize("poses", [np.array([[np.nan, 0, 0]]), np.array([[np.inf, 0, 0]]), np.zeros((2, 4)),
                                   np.zeros((65, 3)), np.zeros(3)], ids=["nan", "inf", "columns", "rows", "1d"])
def test_bad_arrays_raise_wire_error(poses):
    header = np.array([poses.ndim, *poses.shape], dtype="<u2")
    ext = bytes([poses.ndim]) + header[1:].tobytes() + poses.astype("<f8").tobytes()
    with pytest.raises(wire.WireError):
        wire.decode(_state_with(ext), State)


def test_array_header_that_lies_about_its_size_is_rejected():
    ext = bytes([2]) + np.array([1000, 3], dtype="<u2").tobytes() + np.zeros(3).tobytes()
    with pytest.raises(wire.WireError):
        wire.decode(_state_with(ext), State)


def test_models_reject_non_finite_values_when_built():
    with pytest.raises(ValueError):
        Input(agent=0, t=0, u=[math.nan, 0.0], value_function=0.0, sent_s=0.0)
    with pytest.raises(ValueError):
        _plan(sent_s=math.inf)


def test_plan_message_size_matches_an_encoded_plan():
    assert wire.plan_message_size("none", 40, "<f8") == len(wire.encode(_plan(t=799, p=2)))
    assert wire.plan_message_size("shred", 10, "<f4") < 80  # the headline: 40 payload bytes + a small header


def test_keys():
    assert keys.plan_key("demo", 2) == "dmpc/demo/plan/2"
    assert keys.plan_key("demo") == "dmpc/demo/plan/*"
    assert keys.alive_key("demo", "agent", 3) == "dmpc/demo/alive/agent/3"
    assert keys.agent_of("dmpc/demo/plan/12") == 12 and keys.agent_of("dmpc/demo/plan/x") is None
    assert keys.alive_of("dmpc/demo/alive/metrics/0") == ("metrics", "0")
    for bad in ("a/b", "", "*", "x" * 65):
        with pytest.raises(ValueError):
            keys.state_key(bad)


def test_json_schemas_are_up_to_date():
    for name, text in export.schemas().items():
        path = export.OUT_DIR / name
        assert path.exists() and path.read_text() == text, f"{name} is stale: run python -m schemas.export"
