"""The codec bundle on the wire: what `dmpc/<swarm>/codec/<name>` answers (DESIGN sections 5 and 6).

    python -c "from schemas.codec import pack_bundle; print(len(pack_bundle('models/shred')))"

A bundle is the manifest (JSON text) and the files it lists (encoder.onnx, decoder.onnx, or the
.npy arrays of pca10) as raw bytes, packed with msgpack as [kind, name, manifest, {file: bytes},
signature]. No pickle. `unpack_bundle` validates everything before writing a byte: the message shape,
file names (one safe path segment each), sizes, and every file's sha256 against the manifest.

The sha256 table proves integrity, not origin: anyone who can answer the query can send a bundle with
matching hashes. The signature is the swarm's Ed25519 signature of the manifest text (manifest.sig
beside manifest.json, written by `dmpc secure sign-codecs` or the trainer); since the manifest lists
every file's sha256, it covers the files too. `verify_manifest` checks it against the swarm's public
key (codec-signing.pub of `dmpc secure init`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal

import msgpack
import numpy as np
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
    signature: Annotated[bytes, Field(max_length=128)] = b""  # Ed25519 over the manifest text; b"": unsigned

    @model_validator(mode="after")
    def _matches_manifest(self) -> CodecBundle:
        try:
            listed = json.loads(self.manifest)["files"]
        except (ValueError, KeyError, TypeError, RecursionError):  # RecursionError: JSON nested too deep
            raise ValueError("manifest is not JSON with a 'files' table") from None
        if not isinstance(listed, dict) or set(listed) != set(self.files):
            raise ValueError(f"files {sorted(self.files)} differ from the manifest's {sorted(listed)}")
        for name, data in self.files.items():
            if not isinstance(listed[name], dict) or hashlib.sha256(data).hexdigest() != listed[name].get("sha256"):
                raise ValueError(f"{name} does not match its sha256 in the manifest")
        return self


class CodecVersion(BaseModel):
    """Codec server -> all on `codec-version/<name>`: version `version` of codec `name` is stored and served.

    Agents fetch it at their next run boundary (never mid-run); `sha256` is that of its manifest text."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["codec_version"] = "codec_version"
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
    version: Annotated[int, Field(ge=1, lt=10**9)]
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    published_s: float


class PlanSample(BaseModel):
    """Agent -> trainer on `sample/<agent>`: one raw candidate plan (H, 2) and where it came from.

    Agents with a learned codec send latents, so the trainer learns from these samples (one plan in
    `sample_every`); with codec `none` it can also read the plans themselves."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, arbitrary_types_allowed=True)

    kind: Literal["plan_sample"] = "plan_sample"
    run_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    agent: Annotated[int, Field(ge=0, lt=64)]
    agents: Annotated[int, Field(ge=2, le=64)]
    t: Annotated[int, Field(ge=0)]
    p: Annotated[int, Field(ge=0)]
    codec: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}(@[0-9]{1,9})?$")]  # name@version in use
    plant: Annotated[str, Field(pattern=r"^[a-z]{1,32}$")]
    plan: Annotated[bytes, Field(max_length=128 * 2 * 8)]  # (H, 2) float64 little-endian, row-major
    sent_s: float

    def array(self) -> np.ndarray:
        """Returns the plan as a (H, 2) float64 array; raises ValueError if it is not finite or not (H, 2)."""
        if len(self.plan) % 16:
            raise ValueError(f"plan of {len(self.plan)} bytes is not (H, 2) float64")
        u = np.frombuffer(self.plan, dtype="<f8").reshape(-1, 2)
        if not len(u) or not np.all(np.isfinite(u)):
            raise ValueError("plan is empty or not finite")
        return u


class TrainRequest(BaseModel):
    """Anyone allowed -> trainer on `train`: train codec `codec` now (warm start from its latest version,
    or from scratch)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["train_request"] = "train_request"
    codec: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
    from_scratch: bool = False
    sent_s: float = 0.0


MODELS = (CodecBundle, CodecVersion, PlanSample, TrainRequest)


SIGNATURE_FILE = "manifest.sig"
WEIGHTS_FILE = "weights.npz"  # a bundle's torch state dict as arrays (no pickle): the warm start of its next version


def manifest_version(manifest: dict) -> int:
    """Returns a bundle manifest's version (bundles from before versions are version 1); raises BundleError."""
    version = manifest.get("version", 1)
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise BundleError(f"manifest version must be a positive integer, got {version!r}")
    return version


def pack_bundle(folder: Path | str) -> bytes:
    """Returns the wire bytes of the bundle in `folder` (manifest.json, the files it lists, manifest.sig if any)."""
    folder = Path(folder)
    manifest = (folder / "manifest.json").read_text()
    listed = json.loads(manifest).get("files", {})
    sig = folder / SIGNATURE_FILE
    bundle = CodecBundle(name=folder.name, manifest=manifest, files={f: (folder / f).read_bytes() for f in listed},
                         signature=sig.read_bytes() if sig.exists() else b"")
    return msgpack.packb([bundle.kind, bundle.name, bundle.manifest, bundle.files, bundle.signature], use_bin_type=True)


def sign_manifest(manifest: str, private_key_pem: bytes) -> bytes:
    """Returns the Ed25519 signature (64 bytes) of a manifest's text."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    key = load_pem_private_key(private_key_pem, password=None)
    if not isinstance(key, Ed25519PrivateKey):
        raise BundleError("the signing key is not an Ed25519 private key")
    return key.sign(manifest.encode())


def verify_manifest(manifest: str, signature: bytes, public_key_pem: bytes) -> None:
    """Returns nothing when `signature` is the swarm's signature of `manifest`; raises BundleError otherwise."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    if not signature:
        raise BundleError("the bundle is not signed")
    key = load_pem_public_key(public_key_pem)
    if not isinstance(key, Ed25519PublicKey):
        raise BundleError("the codec public key is not an Ed25519 public key")
    try:
        key.verify(signature, manifest.encode())
    except InvalidSignature:
        raise BundleError("the bundle's signature does not verify against the swarm's key") from None


def sign_bundles(models: Path | str, private_key_pem: bytes) -> list[str]:
    """Returns the names of the bundles under `models` after writing each one's manifest.sig."""
    signed = []
    for manifest in sorted(Path(models).glob("*/manifest.json")):
        (manifest.parent / SIGNATURE_FILE).write_bytes(sign_manifest(manifest.read_text(), private_key_pem))
        signed.append(manifest.parent.name)
    return signed


def decode_bundle(data: bytes) -> CodecBundle:
    """Returns the validated bundle; raises BundleError for anything else."""
    if not isinstance(data, bytes | bytearray | memoryview) or len(data) > MAX_BUNDLE_BYTES:
        raise BundleError("bundle reply is not bytes or exceeds the size limit")
    try:
        items = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_map_len=MAX_FILES,
                                max_array_len=8, max_bin_len=MAX_BUNDLE_BYTES, max_str_len=1024 * 1024)
    except Exception as err:  # msgpack raises several types for garbage
        raise BundleError(f"bundle reply is not msgpack ({type(err).__name__})") from None
    if not isinstance(items, list) or len(items) not in (4, 5) or items[0] != "codec_bundle":
        raise BundleError("bundle reply is not a codec_bundle message")
    try:  # 4 items: a codec server from before signatures (unsigned)
        return CodecBundle(kind=items[0], name=items[1], manifest=items[2], files=items[3],
                           signature=items[4] if len(items) == 5 else b"")
    except ValidationError as err:
        first = err.errors()[0]
        raise BundleError(f"invalid codec bundle: {first['msg']}") from None


def unpack_bundle(data: bytes, folder: Path | str, public_key_pem: bytes | None = None) -> dict:
    """Returns the manifest after validating the bundle (and, given the swarm's public key, its signature)
    and writing its files into `folder`."""
    bundle = decode_bundle(data)
    if public_key_pem is not None:
        verify_manifest(bundle.manifest, bundle.signature, public_key_pem)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in bundle.files.items():
        (folder / name).write_bytes(content)
    (folder / "manifest.json").write_text(bundle.manifest)
    if bundle.signature:
        (folder / SIGNATURE_FILE).write_bytes(bundle.signature)
    return json.loads(bundle.manifest)
