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
from services.codec_trainer.config import ServeConfig
from services.codec_trainer.serve import main as serve_main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """Returns a models folder with a pca10 bundle (fitted on DCT-smooth plans) and an untrained shred."""
    torch = pytest.importorskip("torch")
    from services.codec_trainer.export import export, export_pca
    from services.codec_trainer.models import Arch, Codec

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


def test_bundle_round_trip_and_validation(models, tmp_path):
    data = pack_bundle(models / "shred")
    manifest = unpack_bundle(data, tmp_path / "shred")
    assert manifest["name"] == "shred"
    assert (tmp_path / "shred" / "decoder.onnx").read_bytes() == (models / "shred" / "decoder.onnx").read_bytes()
    kind, name, text, files = msgpack.unpackb(data, raw=False)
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
    config = ServeConfig(swarm="codectest", mode="peer", listen=[f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True,
                         models=models, log_level="error")
    stop = threading.Event()
    server = threading.Thread(target=serve_main, args=(config, stop), daemon=True)
    server.start()
    try:
        with zenoh.open(_client(port)) as session:
            replies: list = []
            deadline = time.monotonic() + 10
            while not replies and time.monotonic() < deadline:  # the server needs a moment to declare
                replies = [r for r in session.get(keys.codec_key("codectest", "pca10"), timeout=2.0) if r.ok is not None]
                time.sleep(0.1)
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
