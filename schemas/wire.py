"""The compact binary encoding: msgpack, a message is the array [version, kind, field1, field2, ...] in field order.

    python -c "from schemas.wire import plan_message_size; print(plan_message_size('none', 40, '<f8'))"

Arrays travel as msgpack ext type 1: ndim (uint8), shape (uint16 LE each), then float64 LE data.
`decode` (and `decode_plan`, the receivers' fast path for plans) raises `WireError` and nothing else
for every bad input: garbage bytes, a message of another kind, missing or extra fields, NaN or Inf,
out-of-range values, oversized data. No pickle.
`version` is SCHEMA_VERSION; a message of another version (or of a dmpc from before versions, whose
array starts with its kind) raises `VersionError`, a WireError that names both versions, so that a
receiver counts and drops it instead of decoding it as garbage. Raise SCHEMA_VERSION with any change
of a message's fields.
"""

from __future__ import annotations

import math
import re
import struct
from functools import cache
from typing import NamedTuple, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from schemas.messages import MAX_AGENTS, MAX_HORIZON, MAX_ITERATIONS, MAX_PAYLOAD_BYTES, MAX_STEPS, NAME_PATTERN, Plan

SCHEMA_VERSION = 3
MAX_MESSAGE_BYTES = 64 * 1024
ARRAY_EXT = 1
_F64 = np.dtype("<f8")
_BYTES = (bytes, bytearray, memoryview)

M = TypeVar("M", bound=BaseModel)


class WireError(ValueError):
    """A message could not be decoded or failed validation; receivers count it `invalid` and drop it."""


class VersionError(WireError):
    """A message of another schema version: `theirs` is its version (None: from before versions)."""

    def __init__(self, theirs: int | None):
        self.theirs = theirs
        said = f"schema version {theirs}" if theirs is not None else "no schema version (a dmpc from before versions)"
        super().__init__(f"message of {said}; this side speaks schema version {SCHEMA_VERSION}")


@cache
def _layout(model: type[BaseModel]) -> tuple[tuple[str, ...], object, tuple[tuple[str, type[BaseModel]], ...]]:
    """Returns (field names in wire order, the `kind` default, (name, model) of the nested message fields).

    Looked up once per model: `model_fields` is a pydantic descriptor (about 0.6 us a look-up) that decoding
    one message used to consult several times."""
    fields = model.model_fields
    kind = fields["kind"].default if "kind" in fields else None
    nested = tuple((name, f.annotation) for name, f in fields.items()
                   if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel))
    return tuple(fields), kind, nested


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj, dtype=_F64)
        header = struct.pack(f"<B{arr.ndim}H", arr.ndim, *arr.shape)
        return msgpack.ExtType(ARRAY_EXT, header + arr.tobytes())
    if isinstance(obj, BaseModel):
        return [getattr(obj, name) for name in _layout(type(obj))[0]]
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    if code != ARRAY_EXT or len(data) < 1:
        raise WireError(f"unknown msgpack ext type {code}")
    ndim = data[0]
    if not 1 <= ndim <= 2 or len(data) < 1 + 2 * ndim:
        raise WireError(f"bad array header (ndim {ndim})")
    shape = struct.unpack_from(f"<{ndim}H", data, 1)
    body = data[1 + 2 * ndim:]
    if int(np.prod(shape)) * 8 != len(body):
        raise WireError(f"array of shape {shape} needs {int(np.prod(shape)) * 8} bytes, got {len(body)}")
    return np.frombuffer(body, dtype=_F64).reshape(shape)


def encode(message: BaseModel) -> bytes:
    """Returns the wire bytes of a message (validated when it was built)."""
    fields = [getattr(message, name) for name in _layout(type(message))[0]]
    return msgpack.packb([SCHEMA_VERSION, *fields], default=_default, use_bin_type=True)


def decode(data: bytes, model: type[M]) -> M:
    """Returns the validated message of type `model`; raises WireError for anything else."""
    return _validate(_unpack(data), model)


class PlanFields(NamedTuple):
    """The fields of a valid Plan message (`decode_plan`), without its `kind`, in wire order."""

    agent: int
    t: int
    p: int
    codec: str
    payload: bytes
    republish: bool
    sent_s: float


def encode_plan(plan: PlanFields) -> bytes:
    """Returns the wire bytes of a plan: those of `encode(Plan(...))`, without building (and validating) the model,
    for a sender whose fields are its own."""
    return msgpack.packb([SCHEMA_VERSION, "plan", *plan], use_bin_type=True)


_NAME = re.compile(NAME_PATTERN.removeprefix("^").removesuffix("$"))  # for fullmatch: `$` would allow a final newline


def decode_plan(data: bytes) -> PlanFields:
    """Returns the fields of the Plan message `data`, validated as `decode(data, Plan)` validates them;
    raises WireError for anything else.

    Every plan received goes through here, and pydantic costs more than the rest of its handling: a plan
    as `encode` writes it (each field of its exact type) is checked against the model's bounds here; any
    other shape goes through the model, which accepts or refuses it as `decode` does."""
    items = _unpack(data)
    if type(items) is list and len(items) == 9 and type(items[0]) is int and items[0] == SCHEMA_VERSION:
        _, kind, agent, t, p, codec, payload, republish, sent_s = items
        if (type(kind) is str and kind == "plan"  # an array's == compares per element: no truth value
                and type(agent) is int and 0 <= agent < MAX_AGENTS and type(t) is int and 0 <= t <= MAX_STEPS
                and type(p) is int and 0 <= p < MAX_ITERATIONS and type(codec) is str and _NAME.fullmatch(codec)
                and type(payload) is bytes and len(payload) <= MAX_PAYLOAD_BYTES and type(republish) is bool
                and type(sent_s) is float and math.isfinite(sent_s)):
            return PlanFields(agent, t, p, codec, payload, republish, sent_s)
    plan = _validate(items, Plan)
    return PlanFields(*(getattr(plan, name) for name in PlanFields._fields))


def _unpack(data: bytes):
    """Returns the msgpack object of a message's bytes; raises WireError for garbage or oversized data."""
    if not isinstance(data, _BYTES):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        return msgpack.unpackb(bytes(data), raw=False, ext_hook=_ext_hook, strict_map_key=True,
                               max_array_len=4 * MAX_AGENTS * MAX_HORIZON, max_map_len=64)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several types for garbage; all mean the same here
        raise WireError(f"not msgpack: {type(err).__name__}: {err}") from None


def _validate(items, model: type[M]) -> M:
    """Returns the message of type `model` an unpacked [version, kind, ...] array holds; raises WireError."""
    names, kind, _ = _layout(model)
    # An array compares element-wise (its truth value raises ValueError): it is neither a version nor a kind.
    if isinstance(items, list) and items and (isinstance(items[0], np.ndarray) or items[0] != SCHEMA_VERSION):
        first = items[0]
        raise VersionError(first if isinstance(first, int) and not isinstance(first, bool) else None)
    items = items[1:] if isinstance(items, list) else items
    if not isinstance(items, list) or len(items) != len(names):
        raise WireError(f"expected an array of {len(names)} fields for {model.__name__}")
    if not isinstance(items[0], str) or items[0] != kind:
        raise WireError(f"expected a {kind!r} message, got kind {str(items[0])[:40]!r}")
    try:
        return model.model_validate(_nested(model, dict(zip(names, items, strict=True))))
    except ValidationError as err:
        first = err.errors()[0]
        raise WireError(f"{model.__name__}: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    except (TypeError, ValueError) as err:
        raise WireError(f"{model.__name__}: {err}") from None


def _nested(model: type[BaseModel], values: dict) -> dict:
    # Nested messages travel as arrays too: turn them back into dicts by their field order.
    for name, sub in _layout(model)[2]:
        if isinstance(values.get(name), list):
            items = values[name]
            sub_names = _layout(sub)[0]
            if len(items) != len(sub_names):
                raise WireError(f"{model.__name__}.{name}: expected {len(sub_names)} fields")
            values[name] = _nested(sub, dict(zip(sub_names, items, strict=True)))
    return values


if PlanFields._fields != _layout(Plan)[0][1:]:  # decode_plan reads the fields by position
    raise RuntimeError(f"PlanFields {PlanFields._fields} must follow the Plan model's fields {_layout(Plan)[0][1:]}")


def plan_message_size(codec_name: str, latent_size: int, latent_dtype) -> int:
    """Returns the wire size in bytes of one plan message (agent 1, t = 799, p = 2, current time)."""
    payload = np.zeros(latent_size, dtype=np.dtype(latent_dtype).newbyteorder("<")).tobytes()
    plan = Plan(agent=1, t=799, p=2, codec=codec_name, payload=payload, republish=False, sent_s=1.7e9)
    return len(encode(plan))
