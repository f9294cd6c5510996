"""The codec bundle on the wire: what `dmpc/<swarm>/codec/<name>` answers (DESIGN sections 5 and 6).

    python -c "from schemas.codec import pack_bundle; print(len(pack_bundle('models/shred')))"

A bundle is the manifest (JSON text) and the files it lists (encoder.onnx, decoder.onnx, or the
.npy arrays of pca10) as raw bytes, packed with msgpack as [kind, name, manifest, {file: bytes}].
No pickle. `unpack_bundle` validates everything before writing a byte: the message shape, file
names (one safe path segment each), sizes, and every file's sha256 against the manifest.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

MAX_BUNDLE_BYTES = 16 * 1024 * 1024
MAX_FILES = 8
FileName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$")]


class BundleError(ValueError):
    """A bundle reply is malformed or does not match its manifest; the receiver keeps its local models."""


class CodecBundle(BaseModel):
    """Codec server -> agent on `codec/<name>`: a manifest and the files it lists, checked by sha256."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["codec_bundle"] = "codec_bundle"
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    manifest: Annotated[str, Field(max_length=1024 * 1024)]  # manifest.json as text
    files: Annotated[dict[FileName, bytes], Field(max_length=MAX_FILES)]

    @model_validator(mode="after")
    def _matches_manifest(self) -> CodecBundle:
        try:
            listed = json.loads(self.manifest)["files"]
        except (ValueError, KeyError, TypeError):
            raise ValueError("manifest is not JSON with a 'files' table") from None
        if not isinstance(listed, dict) or set(listed) != set(self.files):
            raise ValueError(f"files {sorted(self.files)} differ from the manifest's {sorted(listed)}")
        for name, data in self.files.items():
            if not isinstance(listed[name], dict) or hashlib.sha256(data).hexdigest() != listed[name].get("sha256"):
                raise ValueError(f"{name} does not match its sha256 in the manifest")
        return self


MODELS = (CodecBundle,)


def pack_bundle(folder: Path | str) -> bytes:
    """Returns the wire bytes of the bundle in `folder` (manifest.json and the files it lists)."""
    folder = Path(folder)
    manifest = (folder / "manifest.json").read_text()
    listed = json.loads(manifest).get("files", {})
    bundle = CodecBundle(name=folder.name, manifest=manifest, files={f: (folder / f).read_bytes() for f in listed})
    return msgpack.packb([bundle.kind, bundle.name, bundle.manifest, bundle.files], use_bin_type=True)


def decode_bundle(data: bytes) -> CodecBundle:
    """Returns the validated bundle; raises BundleError for anything else."""
    if not isinstance(data, bytes | bytearray | memoryview) or len(data) > MAX_BUNDLE_BYTES:
        raise BundleError("bundle reply is not bytes or exceeds the size limit")
    try:
        items = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_map_len=MAX_FILES,
                                max_array_len=8, max_bin_len=MAX_BUNDLE_BYTES, max_str_len=1024 * 1024)
    except Exception as err:  # msgpack raises several types for garbage
        raise BundleError(f"bundle reply is not msgpack ({type(err).__name__})") from None
    if not isinstance(items, list) or len(items) != 4 or items[0] != "codec_bundle":
        raise BundleError("bundle reply is not a codec_bundle message")
    try:
        return CodecBundle(kind=items[0], name=items[1], manifest=items[2], files=items[3])
    except ValidationError as err:
        first = err.errors()[0]
        raise BundleError(f"invalid codec bundle: {first['msg']}") from None


def unpack_bundle(data: bytes, folder: Path | str) -> dict:
    """Returns the manifest after validating the bundle and writing its files into `folder`."""
    bundle = decode_bundle(data)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in bundle.files.items():
        (folder / name).write_bytes(content)
    (folder / "manifest.json").write_text(bundle.manifest)
    return json.loads(bundle.manifest)
