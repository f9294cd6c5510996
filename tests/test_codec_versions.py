"""Codec versions: the store checks and keeps uploads; the server answers name@version and announces new ones.

    .venv/bin/pytest tests/test_codec_versions.py
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dmpc.baselines import DctCodec
from schemas import keys, wire
from schemas.codec import BundleError, CodecVersion, pack_bundle, sign_manifest, unpack_bundle
from services.codec_server.config import CodecServerConfig
from services.codec_server.main import UPLOADS
from services.codec_server.main import main as serve_main
from services.codec_server.store import CodecStore
from tests.test_codec_server import _client, _free_port, _served


@pytest.fixture(scope="module")
def shipped(tmp_path_factory) -> Path:
    """Returns a models folder with an untrained shred bundle (version 1: no "version" in its manifest)."""
    torch = pytest.importorskip("torch")
    from training.export import export
    from training.models import Arch, Codec

    root = tmp_path_factory.mktemp("shipped")
    smooth = DctCodec().decode(np.random.default_rng(0).normal(0, 0.3, (64, 10)), 20).astype(np.float32)
    torch.manual_seed(0)
    export(Codec(Arch("shred")), root / "shred", {"data_fingerprint": "test"}, {20: smooth[:8]})
    return root


def _version(shipped: Path, tmp: Path, version: int, poison: bool = False, key: bytes | None = None) -> bytes:
    """Returns the wire bundle of a copy of shred with manifest version `version` (NaN weights if poison)."""
    folder = Path(tempfile.mkdtemp(dir=tmp)) / "shred"
    shutil.copytree(shipped / "shred", folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    if poison:
        import onnx
        from onnx import numpy_helper

        model = onnx.load(folder / "decoder.onnx")
        init = next(i for i in model.graph.initializer if numpy_helper.to_array(i).dtype == np.float32)
        init.CopyFrom(numpy_helper.from_array(np.full_like(numpy_helper.to_array(init), np.nan), init.name))
        onnx.save(model, folder / "decoder.onnx")
        data = (folder / "decoder.onnx").read_bytes()
        manifest["files"]["decoder.onnx"] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    manifest["version"] = version
    text = json.dumps(manifest)
    (folder / "manifest.json").write_text(text)
    if key is not None:
        (folder / "manifest.sig").write_bytes(sign_manifest(text, key))
    return pack_bundle(folder)


def test_the_store_keeps_the_next_version_only_and_refuses_broken_networks(shipped, tmp_path):
    store = CodecStore(shipped, tmp_path / "versions")
    assert store.versions("shred") == [1]
    with pytest.raises(BundleError, match="not the next one"):
        store.add(_version(shipped, tmp_path, 3))
    with pytest.raises(BundleError, match="not finite|non-finite"):
        store.add(_version(shipped, tmp_path, 2, poison=True))
    assert store.versions("shred") == [1] and not list((tmp_path / "versions").rglob("manifest.json"))
    announced = store.add(_version(shipped, tmp_path, 2))
    assert (announced.name, announced.version) == ("shred", 2) and store.versions("shred") == [1, 2]
    stored = (store.folder("shred") / "manifest.json").read_text()
    assert store.announcement("shred").sha256 == announced.sha256 == hashlib.sha256(stored.encode()).hexdigest()
    out = tmp_path / "fetched"
    assert unpack_bundle(store.packed("shred"), out / "latest")["version"] == 2
    assert "version" not in unpack_bundle(store.packed("shred", 1), out / "first")
    with pytest.raises(BundleError, match="not the next one"):
        store.add(_version(shipped, tmp_path, 2))
    assert CodecStore(shipped, tmp_path / "versions").versions("shred") == [1, 2], "a new store reads what is on disk"


def test_a_store_with_the_swarms_key_refuses_an_unsigned_upload(shipped, tmp_path):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat, PublicFormat

    private = Ed25519PrivateKey.generate()
    pem = private.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
    public = private.public_key().public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo)
    store = CodecStore(shipped, tmp_path / "versions")
    with pytest.raises(BundleError, match="not signed"):
        store.add(_version(shipped, tmp_path, 2), public)
    assert store.add(_version(shipped, tmp_path, 2, key=pem), public).version == 2


def test_the_server_stores_an_upload_announces_it_and_serves_every_version(shipped, tmp_path, monkeypatch):
    port = _free_port()
    config = CodecServerConfig(swarm="versions", mode="peer", listen=[f"tcp/127.0.0.1:{port}"],
                               no_multicast_scouting=True, models=shipped, versions=tmp_path / "versions")
    stop = threading.Event()
    server = threading.Thread(target=serve_main, args=(config, stop), daemon=True)
    server.start()
    announced: list[CodecVersion] = []
    newer = threading.Event()  # a version after the shipped one was announced

    def on_version(sample) -> None:
        announced.append(wire.decode(sample.payload.to_bytes(), CodecVersion))
        if announced[-1].version > 1:
            newer.set()

    refused_before = UPLOADS.labels("versions", "shred", "refused")._value.get()
    try:
        with zenoh.open(_client(port)) as session:
            sub = session.declare_subscriber(keys.codec_version_key("versions", "*"), on_version)
            assert _served(session, keys.codec_key("versions", "shred")), "the server never answered"
            (first,) = [wire.decode(r.ok.payload.to_bytes(), CodecVersion)  # asked until the queryable is declared
                        for r in _served(session, keys.codec_version_key("versions", "shred"))]
            assert first.version == 1
            session.put(keys.codec_upload_key("versions", "shred"), _version(shipped, tmp_path, 2, poison=True))
            session.put(keys.codec_upload_key("versions", "shred"), _version(shipped, tmp_path, 2))
            assert newer.wait(20), "version 2 was never announced"
            # new versions announced (the server also announces its latest, version 1, as it starts)
            assert [(a.name, a.version) for a in announced if a.version > 1] == [("shred", 2)]
            assert UPLOADS.labels("versions", "shred", "refused")._value.get() == refused_before + 1
            latest = [r.ok for r in session.get(keys.codec_key("versions", "shred"), timeout=5) if r.ok]
            pinned = [r.ok for r in session.get(keys.codec_key("versions", "shred", 1), timeout=5) if r.ok]
            assert unpack_bundle(latest[0].payload.to_bytes(), tmp_path / "a" / "shred")["version"] == 2
            assert "version" not in unpack_bundle(pinned[0].payload.to_bytes(), tmp_path / "b" / "shred")
            assert str(pinned[0].key_expr).endswith("codec/shred@1")
            every = [r.ok for r in session.get(keys.codec_key("versions", "*"), timeout=5) if r.ok]
            assert [str(r.key_expr).rsplit("/", 1)[1] for r in every] == ["shred"], "codec/* is one reply per codec"
            # an agent's fetch of version 2 leaves nothing in the temporary folder (found by the soak: one folder per
            # version fetched)
            from services.agent.codec import codec_version, fetch_codec

            temporary = tmp_path / "tmp"
            temporary.mkdir()
            monkeypatch.setattr(tempfile, "tempdir", str(temporary))
            fetched = fetch_codec(session, "versions", "shred", 2, 5.0, None)
            assert codec_version(fetched) == 2 and np.isfinite(fetched.decode(fetched.encode(np.zeros((1, 20, 2))), 20)).all()
            assert not list(temporary.iterdir())
            sub.undeclare()
    finally:
        stop.set()
        server.join(timeout=10)
