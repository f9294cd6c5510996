"""The codec server's versions: the shipped bundles are version 1 (or their manifest's "version"), uploads add more.

    python -c "from services.codec_server.store import CodecStore; print(CodecStore('models').table())"

Layout: `models/<name>/` (read-only, the shipped bundles) and `<versions>/<name>/<v>/` (written here,
one folder per uploaded version, renamed into place whole). An upload is stored only if it is the
next version of a codec the server knows, its files match their sha256, its signature verifies
(when the swarm's public key is given), and its networks encode and decode probe plans to finite
numbers of the right shape (NaN weights fail here). Anything else raises BundleError and stores nothing.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from schemas.codec import BundleError, CodecVersion, decode_bundle, manifest_version, pack_bundle, unpack_bundle

PROBE_PLANS = 16  # plans encoded and decoded to check an upload


def probe(folder: Path, name: str) -> None:
    """Returns nothing when the bundle in folder/<name> encodes and decodes probe plans to finite numbers of the
    right shape; raises BundleError otherwise."""
    from dmpc.codec import CodecError, make_codec

    try:
        codec = make_codec(name, models_dir=folder)
    except (CodecError, ValueError, OSError, RuntimeError) as err:
        raise BundleError(f"{name}: the bundle does not load ({err})") from None
    horizon = next((h for h in (20, *range(1, 129)) if codec.supports(h)), None)
    if horizon is None:
        raise BundleError(f"{name}: the bundle supports no horizon")
    rng = np.random.default_rng(0)
    plans = rng.uniform(-1.0, 1.0, (PROBE_PLANS, horizon, 2)) * np.linspace(1.0, 0.1, horizon)[None, :, None]
    try:
        latents = codec.encode(plans)
        rebuilt = codec.decode(latents, horizon)
    except Exception as err:  # onnxruntime raises its own types (Fail, ...) for a graph that loads but cannot run
        raise BundleError(f"{name}: the networks fail on probe plans ({err})") from None
    if rebuilt.shape != plans.shape or not (np.all(np.isfinite(latents)) and np.all(np.isfinite(rebuilt))):
        raise BundleError(f"{name}: the networks give non-finite or misshapen output on probe plans")


class CodecStore:
    """Every version of every codec this server answers for; `packed(name, version)` is the wire bundle."""

    def __init__(self, models: Path | str, versions: Path | str | None = None):
        self.models = Path(models)
        self.versions_dir = Path(versions) if versions else None
        self._packed: dict[tuple[str, int], bytes] = {}
        self._folders: dict[str, dict[int, Path]] = {}
        self.rescan()

    def rescan(self) -> None:
        """Returns nothing; reads which versions exist on disk."""
        folders: dict[str, dict[int, Path]] = {}
        for manifest in sorted(self.models.glob("*/manifest.json")):
            version = manifest_version(json.loads(manifest.read_text()))
            folders.setdefault(manifest.parent.name, {})[version] = manifest.parent
        if self.versions_dir and self.versions_dir.is_dir():
            for manifest in sorted(self.versions_dir.glob("*/*/manifest.json")):
                folder = manifest.parent
                if folder.name.isdigit() and folder.parent.name in folders:
                    folders[folder.parent.name][int(folder.name)] = folder
        self._folders = folders

    def names(self) -> list[str]:
        return sorted(self._folders)

    def versions(self, name: str) -> list[int]:
        return sorted(self._folders.get(name, {}))

    def latest(self, name: str) -> int | None:
        versions = self.versions(name)
        return versions[-1] if versions else None

    def folder(self, name: str, version: int | None = None) -> Path:
        version = self.latest(name) if version is None else version
        try:
            return self._folders[name][version]
        except KeyError:
            raise KeyError(f"no codec {name}@{version}") from None

    def packed(self, name: str, version: int | None = None) -> bytes:
        """Returns the wire bundle of name@version (the latest by default); raises KeyError."""
        version = self.latest(name) if version is None else version
        if (name, version) not in self._packed:
            self._packed[(name, version)] = pack_bundle(self.folder(name, version))
        return self._packed[(name, version)]

    def announcement(self, name: str, version: int | None = None) -> CodecVersion:
        """Returns the CodecVersion message of name@version (the latest by default)."""
        folder = self.folder(name, version)
        path = folder / "manifest.json"
        text = path.read_text()
        return CodecVersion(name=name, version=manifest_version(json.loads(text)) if version is None else version,
                            sha256=hashlib.sha256(text.encode()).hexdigest(), published_s=path.stat().st_mtime)

    def table(self) -> list[dict]:
        """Returns one row per codec: name, versions, latest."""
        return [{"name": n, "versions": self.versions(n), "latest": self.latest(n)} for n in self.names()]

    def add(self, data: bytes, public_key_pem: bytes | None = None) -> CodecVersion:
        """Returns the announcement of an uploaded bundle after checking and storing it; raises BundleError."""
        if self.versions_dir is None:
            raise BundleError("this codec server stores no uploads (no --versions folder)")
        bundle = decode_bundle(data)
        name = bundle.name
        if name not in self._folders:
            raise BundleError(f"unknown codec {name!r}: a new version must follow a served one")
        version = manifest_version(json.loads(bundle.manifest))
        latest = self.latest(name)
        if version != latest + 1:
            raise BundleError(f"{name}: version {version} is not the next one (latest {latest})")
        target = self.versions_dir / name / str(version)
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{version}-", dir=target.parent))
        try:
            unpack_bundle(data, staging / name, public_key_pem)
            probe(staging, name)
            if target.exists():
                raise BundleError(f"{name}@{version} exists already")
            (staging / name).rename(target)  # whole or not at all
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        self._folders[name][version] = target
        text = (target / "manifest.json").read_text()
        return CodecVersion(name=name, version=version, sha256=hashlib.sha256(text.encode()).hexdigest(),
                            published_s=time.time())
