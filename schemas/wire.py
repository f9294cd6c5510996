"""The compact binary encoding: msgpack, a message is the array [version, kind, field1, field2, ...] in field order.

    python -c "from schemas.wire import plan_message_size; print(plan_message_size('none', 40, '<f8'))"

Arrays travel as msgpack ext type 1: ndim (uint8), shape (uint16 LE each), then float64 LE data.
`decode` raises `WireError` and nothing else for every bad input: garbage bytes, a message of
another kind, missing or extra fields, NaN or Inf, out-of-range values, oversized data. No pickle.
`version` is SCHEMA_VERSION; a message of another version (or of a dmpc from before versions, whose
array starts with its kind) raises `VersionError`, a WireError that names both versions, so that a
receiver counts and drops it instead of decoding it as garbage. Raise SCHEMA_VERSION with any change
of a message's fields.
"""

from __future__ import annotations

import struct
from typing import TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from schemas.messages import MAX_AGENTS, MAX_HORIZON, Plan

SCHEMA_VERSION = 2
MAX_MESSAGE_BYTES = 64 * 1024
ARRAY_EXT = 1
_F64 = np.dtype("<f8")

M = TypeVar("M", bound=BaseModel)


class WireError(ValueError):
    """A message could not be decoded or failed validation; receivers count it `invalid` and drop it."""


class VersionError(WireError):
    """A message of another schema version: `theirs` is its version (None: from before versions)."""

    def __init__(self, theirs: int | None):
        self.theirs = theirs
        said = f"schema version {theirs}" if theirs is not None else "no schema version (a dmpc from before versions)"
        super().__init__(f"message of {said}; this side speaks schema version {SCHEMA_VERSION}")


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj, dtype=_F64)
        header = struct.pack(f"<B{arr.ndim}H", arr.ndim, *arr.shape)
        return msgpack.ExtType(ARRAY_EXT, header + arr.tobytes())
    if isinstance(obj, BaseModel):
        return [getattr(obj, name) for name in type(obj).model_fields]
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
    fields = [getattr(message, name) for name in type(message).model_fields]
    return msgpack.packb([SCHEMA_VERSION, *fields], default=_default, use_bin_type=True)


def decode(data: bytes, model: type[M]) -> M:
    """Returns the validated message of type `model`; raises WireError for anything else."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        items = msgpack.unpackb(bytes(data), raw=False, ext_hook=_ext_hook, strict_map_key=True,
                                max_array_len=4 * MAX_AGENTS * MAX_HORIZON, max_map_len=64)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several types for garbage; all mean the same here
        raise WireError(f"not msgpack: {type(err).__name__}: {err}") from None
    names = list(model.model_fields)
    if isinstance(items, list) and items and items[0] != SCHEMA_VERSION:
        first = items[0]
        raise VersionError(first if isinstance(first, int) and not isinstance(first, bool) else None)
    items = items[1:] if isinstance(items, list) else items
    if not isinstance(items, list) or len(items) != len(names):
        raise WireError(f"expected an array of {len(names)} fields for {model.__name__}")
    kind = model.model_fields["kind"].default
    if items[0] != kind:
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
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel) and isinstance(values.get(name), list):
            items = values[name]
            sub_names = list(sub.model_fields)
            if len(items) != len(sub_names):
                raise WireError(f"{model.__name__}.{name}: expected {len(sub_names)} fields")
            values[name] = _nested(sub, dict(zip(sub_names, items, strict=True)))
    return values


def plan_message_size(codec_name: str, latent_size: int, latent_dtype) -> int:
    """Returns the wire size in bytes of one plan message (agent 1, t = 799, p = 2, current time)."""
    payload = np.zeros(latent_size, dtype=np.dtype(latent_dtype).newbyteorder("<")).tobytes()
    plan = Plan(agent=1, t=799, p=2, codec=codec_name, payload=payload, republish=False, sent_s=1.7e9)
    return len(encode(plan))
