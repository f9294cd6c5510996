"""The codec server over a real Zenoh session: an agent-side session fetches and loads a bundle.

    .venv/bin/pytest tests/test_codec_server.py
"""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from dmpc.baselines import DctCodec
from dmpc.codec import make_codec
from schemas import keys
from schemas.codec import BundleError, decode_bundle, pack_bundle, unpack_bundle
from services.codec_server.config import CodecServerConfig
from services.codec_server.main import main as serve_main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """Returns a models folder with a pca10 bundle (fitted on DCT-smooth plans) and an untrained shred."""
    torch = pytest.importorskip("torch")
    from training.export import export, export_pca
    from training.models import Arch, Codec

    root = tmp_path_factory.mktemp("models")
    rng = np.random.default_rng(0)
    smooth = DctCodec().decode(rng.normal(0, 0.3, (300, 10)), 20)
    export_pca(smooth, root / "pca10", {"data_fingerprint": "test"})
    torch.manual_seed(0)
    export(Codec(Arch("shred")), root / "shred", {"data_fingerprint": "test"}, {20: smooth[:8].astype(np.float32)})
    return root


def _client(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _served(session, key: str, timeout_s: float = 20.0) -> list:
    """Returns the ok replies to a query of key, asking again until there is one (the server needs a moment to
    pack its bundles and declare) or timeout_s."""
    replies: list = []
    deadline = time.monotonic() + timeout_s
    while not replies and time.monotonic() < deadline:
        replies = [r for r in session.get(key, timeout=2.0) if r.ok is not None]
        if not replies:
            time.sleep(0.1)
    return replies


def test_bundle_round_trip_and_validation(models, tmp_path):
    data = pack_bundle(models / "shred")
    manifest = unpack_bundle(data, tmp_path / "shred")
    assert manifest["name"] == "shred"
    assert (tmp_path / "shred" / "decoder.onnx").read_bytes() == (models / "shred" / "decoder.onnx").read_bytes()
    kind, name, text, files, _signature = msgpack.unpackb(data, raw=False)
    files["decoder.onnx"] = files["decoder.onnx"][:-1] + b"\x00"
    with pytest.raises(BundleError, match="sha256"):
        decode_bundle(msgpack.packb([kind, name, text, files], use_bin_type=True))
    with pytest.raises(BundleError, match="pattern|string"):
        decode_bundle(msgpack.packb([kind, name, text, {"../evil": b"x", **files}], use_bin_type=True))
    with pytest.raises(BundleError, match="not msgpack|codec_bundle"):
        decode_bundle(b"\xc1garbage")
    assert b"pickle" not in data[:64]


def test_queryable_serves_bundles_to_a_second_session(models, tmp_path):
    port = _free_port()
    config = CodecServerConfig(swarm="codectest", mode="peer", listen=[f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True,
                         models=models, log_level="error")
    stop = threading.Event()
    server = threading.Thread(target=serve_main, args=(config, stop), daemon=True)
    server.start()
    try:
        with zenoh.open(_client(port)) as session:
            replies = _served(session, keys.codec_key("codectest", "pca10"))
            assert len(replies) == 1
            assert str(replies[0].ok.key_expr) == keys.codec_key("codectest", "pca10")
            unpack_bundle(replies[0].ok.payload.to_bytes(), tmp_path / "pca10")
            fetched, local = make_codec("pca10", models_dir=tmp_path), make_codec("pca10", models_dir=models)
            plans = DctCodec().decode(np.full((2, 10), 0.1), 20)
            assert np.array_equal(fetched.encode(plans), local.encode(plans))

            every = [r for r in session.get(keys.codec_key("codectest", "*"), timeout=2.0) if r.ok is not None]
            assert sorted(str(r.ok.key_expr).rsplit("/", 1)[1] for r in every) == ["pca10", "shred"]

            errors = [r for r in session.get(keys.codec_key("codectest", "nope"), timeout=2.0) if r.err is not None]
            assert len(errors) == 1 and b"no codec" in errors[0].err.payload.to_bytes()
    finally:
        stop.set()
        server.join(timeout=10)
    assert not server.is_alive()


# --- signed bundles ---------------------------------------------------------------------------

def _keypair(tmp_path, name):
    from commands.secure import init

    init("codectest", 2, tmp_path / name, ["tls/localhost:7447"], days=1)
    return (tmp_path / name / "codec-signing.key").read_bytes(), (tmp_path / name / "codec-signing.pub").read_bytes()


def test_a_signed_bundle_verifies_and_a_forged_or_unsigned_one_does_not(models, tmp_path):
    import shutil

    from schemas.codec import sign_bundles, verify_manifest

    private, public = _keypair(tmp_path, "swarm")
    other_private, _ = _keypair(tmp_path, "attacker")
    signed = tmp_path / "signed"
    shutil.copytree(models, signed)
    assert sign_bundles(signed, private) == ["pca10", "shred"]
    unpack_bundle(pack_bundle(signed / "shred"), tmp_path / "ok", public)  # served with its signature
    assert (tmp_path / "ok" / "manifest.sig").exists()
    with pytest.raises(BundleError, match="not signed"):
        unpack_bundle(pack_bundle(models / "shred"), tmp_path / "unsigned", public)
    forged = tmp_path / "forged"
    shutil.copytree(models, forged)
    sign_bundles(forged, other_private)
    with pytest.raises(BundleError, match="does not verify"):
        unpack_bundle(pack_bundle(forged / "shred"), tmp_path / "x", public)
    text = (signed / "shred" / "manifest.json").read_text()
    with pytest.raises(BundleError, match="does not verify"):  # one changed byte of the manifest
        verify_manifest(text.replace('"shred"', '"shreD"', 1), (signed / "shred" / "manifest.sig").read_bytes(), public)
    assert not (tmp_path / "unsigned").exists() and not (tmp_path / "x").exists()  # nothing written when refused


def test_an_agent_refuses_a_forged_served_bundle_and_counts_it(models, tmp_path):
    import logging
    import shutil

    from schemas.codec import sign_bundles
    from services.agent import telemetry as tm
    from services.agent.codec import CodecRefused, load_codec
    from services.agent.config import AgentConfig

    private, public = _keypair(tmp_path, "swarm")
    other_private, _ = _keypair(tmp_path, "attacker")
    (tmp_path / "codec.pub").write_bytes(public)
    served, local = tmp_path / "served", tmp_path / "local"
    shutil.copytree(models, served)
    shutil.copytree(models, local)
    sign_bundles(served, other_private)  # the codec server answers with a bundle the swarm did not sign
    port = _free_port()
    stop = threading.Event()
    server = threading.Thread(target=serve_main, args=(CodecServerConfig(
        swarm="signtest", mode="peer", listen=[f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True, models=served,
        log_level="error"), stop), daemon=True)
    server.start()
    agent = AgentConfig(swarm="signtest", agent_id=0, agents=2, codec="shred", models=local,
                        codec_public_key=tmp_path / "codec.pub", codec_query_timeout_s=2.0)
    refused = tm.CODEC_BUNDLES_REFUSED.labels("signtest", "shred", "0", "served")
    try:
        with zenoh.open(_client(port)) as session:
            assert _served(session, keys.codec_key("signtest", "shred"))  # the server is up before we count
            before = refused._value.get()
            with pytest.raises(CodecRefused, match="local bundle"):  # and the local one is unsigned
                load_codec(agent, session, logging.getLogger("test"))
            assert refused._value.get() == before + 1
            sign_bundles(local, private)
            codec = load_codec(agent, session, logging.getLogger("test"))  # refused served, signed local
            assert codec.name == "shred" and refused._value.get() == before + 2
    finally:
        stop.set()
        server.join(timeout=10)
