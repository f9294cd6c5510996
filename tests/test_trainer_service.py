"""The live codec trainer over real Zenoh sessions: it records plans, trains on a trigger and publishes checked versions.

    .venv/bin/pytest tests/test_trainer_service.py

The service runs its `main` in a thread (peer mode, listening on a free loopback port, multicast scouting
off); a second session plays the swarm: agents' samples and plans, the simulator's run messages, a codec
server's bundle and announcements. Metrics are read from the process's Prometheus registry, one swarm
name per test so that their series start at zero.
"""

from __future__ import annotations

import hashlib
import json
import math
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from prometheus_client import REGISTRY

torch = pytest.importorskip("torch")

from dmpc.codec import make_codec  # noqa: E402
from dmpc.onnx_codec import default_models_dir  # noqa: E402
from schemas import keys, wire  # noqa: E402
from schemas.codec import CodecVersion, PlanSample, TrainRequest, unpack_bundle  # noqa: E402
from schemas.messages import Plan, RunControl, ScenarioModel  # noqa: E402
from services.codec_trainer import main as trainer  # noqa: E402
from services.codec_trainer.config import CodecTrainerConfig  # noqa: E402
from training import live  # noqa: E402
from training.bundle import Rejected, check_trained  # noqa: E402
from training.live import Trained  # noqa: E402
from training.record import record_scenario  # noqa: E402

# torch's first optimizer step sets TORCHINDUCTOR_CACHE_DIR in os.environ; do it at import, before
# the fixture that checks tests leave the environment unchanged.
_w = torch.zeros(1, requires_grad=True)
torch.optim.Adam([_w]).step()

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture(scope="module")
def recorded() -> list[np.ndarray]:
    """Returns agent 0's candidate plans (T (p_bar + 1), 20, 2) of three closed-loop training scenarios (15 s each)."""
    return [record_scenario((seed, 20, 15.0, 3))[2].astype(np.float64) for seed in range(3)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def metric(name: str, swarm: str, **labels) -> float:
    """Returns the value of one series of the trainer's metrics (0 if absent)."""
    value = REGISTRY.get_sample_value(name, {"swarm": swarm, "codec": "shred", **labels})
    return 0.0 if value is None else value


def wait_for(condition, timeout_s: float = 30.0) -> bool:
    """Returns condition() once it holds, or its value after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return bool(condition())


@contextmanager
def running_trainer(tmp_path: Path, swarm: str, **settings):
    """Yields (config, the swarm's session) while the trainer's main runs in a thread; stops it on exit."""
    port = _free_port()
    values = {"codec": "shred", "data": tmp_path / "data", "epochs": 3, "train_seconds": 20.0, "min_sequences": 100,
              "codec_query_timeout_s": 0.5, **settings}
    config = CodecTrainerConfig(swarm=swarm, mode="peer", listen=[f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True,
                                metrics_port=0, log_level="warning", **values)
    stop = threading.Event()
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(trainer.main(config, stop)), daemon=True)
    thread.start()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        with zenoh.open(conf) as session:
            token = keys.alive_key(swarm, "codec-trainer", 0)
            assert wait_for(lambda: any(r.ok for r in session.liveliness().get(token, timeout=0.5)), 30.0), "no token"
            yield config, session
    finally:
        stop.set()
        thread.join(timeout=30)
    assert not thread.is_alive() and result == [0]


def sample(plan: np.ndarray, run_id: str, t: int, p: int, agent: int = 0, plant: str = "kinematic") -> bytes:
    return wire.encode(PlanSample(run_id=run_id, agent=agent, agents=2, t=t, p=p, codec="none", plant=plant,
                                  plan=np.asarray(plan, "<f8").tobytes(), sent_s=time.time()))


def send_samples(session, swarm: str, plans: list[np.ndarray], agent: int = 0) -> int:
    """Returns how many PlanSamples it put: every plan of every run (run r<k>, t = index // 4, p = index % 4)."""
    pub = session.declare_publisher(keys.sample_key(swarm, agent), congestion_control=BLOCK)
    count = 0
    for k, run in enumerate(plans):
        for i, plan in enumerate(run):
            pub.put(sample(plan, f"r{k}", i // 4, i % 4, agent))
            count += 1
    pub.undeclare()
    return count


def collect_uploads(session, swarm: str) -> list[bytes]:
    """Returns the list that every bundle put on codec-upload/shred is appended to."""
    got: list[bytes] = []
    session.declare_subscriber(keys.codec_upload_key(swarm, "shred"), lambda s: got.append(s.payload.to_bytes()))
    return got


def run_message(run_id: str, command: str, codec: str = "none") -> bytes:
    scenario = ScenarioModel(initial=[[-5.0, 0.0, 0.0], [-5.0, 1.0, 0.0]], goal=[0.0, 0.0, 0.0],
                             formation=[[0.0, -0.5], [0.0, 0.5]])
    return wire.encode(RunControl(run_id=run_id, command=command, mode="sync", scenario=scenario, horizon=20,
                                  iterations=3, steps=60, codec=codec, dt_s=0.25, started_s=time.time()))


def signing_keys(tmp_path: Path) -> tuple[Path, bytes]:
    """Returns (path of a PEM Ed25519 private key, its PEM public key)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    path = tmp_path / "codec-signing.key"
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    return path, key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


@pytest.fixture(scope="module")
def published(recorded, tmp_path_factory) -> dict:
    """Returns what a trainer published after a TrainRequest from scratch on the samples of two runs (signed, with
    the shipped shred as its parent), with its metrics."""
    tmp = tmp_path_factory.mktemp("published")
    swarm = "trainer-publish"
    key_file, public_key = signing_keys(tmp)
    with running_trainer(tmp, swarm, codec_signing_key=key_file) as (config, session):
        uploads = collect_uploads(session, swarm)
        sent = send_samples(session, swarm, recorded[:2])
        assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="sample") == sent)
        session.put(keys.train_key(swarm), wire.encode(TrainRequest(codec="shred", from_scratch=True)))
        assert wait_for(lambda: uploads, 60.0), "no bundle on codec-upload/shred"
        names = ("dmpc_trainer_validation_loss", "dmpc_trainer_training_loss", "dmpc_trainer_versions_published_total",
                 "dmpc_trainer_training_seconds_count", "dmpc_trainer_published_version")
        metrics = {name: metric(name, swarm) for name in names}
    folder = tmp / "fetched" / "shred"
    manifest = unpack_bundle(uploads[0], folder, public_key)  # raises unless signed by the swarm's key
    return {"bundle": uploads[0], "manifest": manifest, "folder": folder, "metrics": metrics, "sent": sent,
            "uploads": len(uploads)}


def test_a_train_request_publishes_version_2_that_decodes_finite_plans(published, recorded):
    m = published["manifest"]
    shipped = (default_models_dir() / "shred" / "manifest.json").read_text()
    assert m["version"] == 2 and published["uploads"] == 1
    assert m["parent"] == {"version": 1, "sha256": hashlib.sha256(shipped.encode()).hexdigest()}
    assert m["constructor"] == json.loads(shipped)["constructor"]  # the parent's architecture, trained from scratch
    assert m["training"]["warm_start"] is False and m["training"]["from_scratch_requested"] is True
    assert m["training"]["live"] is True and m["training"]["parent_source"] == "local"
    split = m["training"]["validation_split"]  # whole runs: one of the two runs validates
    assert split["by"] == "run" and split["runs"] == 2 and split["validation_runs"] in (["r0"], ["r1"])
    assert m["training"]["val_sequences"] == {"20": split["validation_plans"]}
    assert (m["training"]["trigger"], m["training"]["run_stops"]) == ("request", 0)
    prov = m["provenance"]
    assert prov["sequences"] == published["sent"] == sum(len(r) for r in recorded[:2])
    assert prov["runs"] == 2 and prov["run_ids"] == ["r0", "r1"]
    assert prov["agents"] == {"2": prov["sequences"]} and prov["horizons"] == {"20": prov["sequences"]}
    assert prov["plants"] == {"kinematic": prov["sequences"]} and prov["codecs"] == {"none": prov["sequences"]}
    assert set(m["files"]) == {"encoder.onnx", "decoder.onnx", "weights.npz"}
    assert m["parity"]["scaled"] <= m["parity"]["tolerance"]
    assert (published["folder"] / "manifest.sig").exists()

    codec = make_codec("shred", models_dir=published["folder"].parent)
    plans = recorded[2][:16]  # a run it never saw
    rebuilt = codec.decode(codec.encode(plans), 20)
    assert rebuilt.shape == plans.shape and np.isfinite(rebuilt).all()
    # the zero anchor: the zero plan comes back as zero (float32 rounding), the shipped version 1's does not
    anchor = m["training"]["zero_anchor"]
    assert anchor["applied"] is True and anchor["zero_plan_rms_before"] > 1e-4
    zero = np.zeros((1, 20, 2))
    assert np.abs(codec.decode(codec.encode(zero), 20)).max() < 1e-5
    shipped_codec = make_codec("shred")
    assert np.abs(shipped_codec.decode(shipped_codec.encode(zero), 20)).max() > 1e-3

    got = published["metrics"]
    assert math.isfinite(m["validation_loss"]) and got["dmpc_trainer_validation_loss"] == pytest.approx(m["validation_loss"])
    assert got["dmpc_trainer_training_loss"] > 0 and got["dmpc_trainer_training_seconds_count"] == 1
    assert got["dmpc_trainer_versions_published_total"] == 1 and got["dmpc_trainer_published_version"] == 2


def test_runs_trigger_a_warm_start_from_the_served_version_numbered_after_the_announced_one(published, recorded,
                                                                                            tmp_path):
    swarm = "trainer-warm"
    with running_trainer(tmp_path, swarm, train_every=2) as (config, session):
        uploads = collect_uploads(session, swarm)
        # A codec server: it serves version 2 (the bundle above, with weights.npz) and has announced version 6.
        served = published["bundle"]
        session.declare_queryable(keys.codec_key(swarm, "shred"), lambda q: q.reply(keys.codec_key(swarm, "shred"), served))
        session.put(keys.codec_version_key(swarm, "shred"),
                    wire.encode(CodecVersion(name="shred", version=6, sha256="0" * 64, published_s=time.time())))
        assert wait_for(lambda: metric("dmpc_trainer_announced_version", swarm) == 6)
        # A run with codec none: the trainer records the plans themselves, a republished one once.
        runs = session.declare_publisher(keys.run_key(swarm), congestion_control=BLOCK)
        runs.put(run_message("raw", "start"))
        assert wait_for(lambda: metric("dmpc_trainer_run_messages_total", swarm, command="start") == 1)
        pubs = [session.declare_publisher(keys.plan_key(swarm, i), congestion_control=BLOCK) for i in range(2)]
        for agent, run in enumerate(recorded[:2]):
            for i, plan in enumerate(run):
                msg = Plan(agent=agent, t=i // 4, p=i % 4, codec="none", payload=plan.astype("<f8").tobytes(),
                           sent_s=time.time())
                pubs[agent].put(wire.encode(msg))
        pubs[0].put(wire.encode(Plan(agent=0, t=0, p=0, codec="none", payload=recorded[0][0].tobytes(), republish=True,
                                     sent_s=time.time())))
        count = sum(len(r) for r in recorded[:2])
        assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="plan") == count)
        runs.put(run_message("raw", "stop"))
        runs.put(run_message("raw", "stop"))  # the same run's stop again: counted once
        # A run of a learned codec: its plans are latents, not recorded.
        runs.put(run_message("learned", "start", codec="shred"))
        assert wait_for(lambda: metric("dmpc_trainer_run_messages_total", swarm, command="start") == 2)
        pubs[0].put(wire.encode(Plan(agent=0, t=0, p=0, codec="shred", payload=bytes(40), sent_s=time.time())))
        assert metric("dmpc_trainer_run_messages_total", swarm, command="stop") == 1
        runs.put(run_message("learned", "stop", codec="shred"))
        assert wait_for(lambda: uploads, 60.0), "no bundle after the second run stopped"
        assert metric("dmpc_trainer_sequences_recorded_total", swarm, source="plan") == count
        assert metric("dmpc_trainer_invalid_messages_total", swarm, key="plan") == 0
    folder = tmp_path / "fetched" / "shred"
    m = unpack_bundle(uploads[0], folder)
    assert m["version"] == 7  # the announced 6, plus one
    assert m["parent"]["version"] == 2 == published["manifest"]["version"]  # the served version
    assert m["parent"]["sha256"] == hashlib.sha256((published["folder"] / "manifest.json").read_bytes()).hexdigest()
    t = m["training"]
    assert t["warm_start"] is True and t["parent_source"] == "codec-server"
    assert t["validation_split"]["by"] == "plan"  # one run recorded: nothing to hold out whole
    assert (t["trigger"], t["run_stops"]) == ("runs", 2)  # not after the first stop (nor its repetition)
    # warm: it starts where its parent ended, on the parent's own measure of these plans
    assert t["initial_validation_loss"] == pytest.approx(t["parent_validation_loss"], rel=1e-3)
    assert m["provenance"]["codecs"] == {"none": count}
    assert m["provenance"]["plants"] == {"kinematic": count}  # from the run message
    assert m["provenance"]["runs"] == 1 and m["provenance"]["agents"] == {"2": count}
    rebuilt = make_codec("shred", models_dir=folder.parent).decode(np.zeros((2, 10), np.float32), 20)
    assert np.isfinite(rebuilt).all()


def test_malformed_messages_are_counted_and_the_ring_buffer_and_disk_cap_hold(recorded, tmp_path):
    swarm = "trainer-bounds"
    cap = 3 * 4096
    settings = {"max_sequences": 100, "shard_bytes": 4096, "max_data_bytes": cap}
    good = recorded[0][0]
    with running_trainer(tmp_path, swarm, **settings) as (config, session):
        bad_samples = [
            b"\xc1 not msgpack",
            sample(good, "r0", 0, 0, agent=1),  # agent 1's sample on agent 0's key
            wire.encode(PlanSample(run_id="r0", agent=0, agents=2, t=0, p=0, codec="none", plant="kinematic",
                                   plan=np.full((20, 2), np.nan).tobytes(), sent_s=0.0)),
            sample(np.full((20, 2), 5.0), "r0", 0, 0),  # beyond twice the input box
            wire.encode(PlanSample(run_id="r0", agent=0, agents=2, t=0, p=0, codec="none", plant="kinematic",
                                   plan=b"\x00" * 17, sent_s=0.0)),
        ]
        for payload in bad_samples:
            session.put(keys.sample_key(swarm, 0), payload)
        session.put(keys.train_key(swarm), wire.encode(TrainRequest(codec="lstmp")))  # not this trainer's codec
        session.put(keys.run_key(swarm), b"\x93\x01\x02\x03")
        sent = send_samples(session, swarm, recorded)  # 720 plans, more than max_sequences
        assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="sample") == sent)
        assert wait_for(lambda: metric("dmpc_trainer_invalid_messages_total", swarm, key="sample") == len(bad_samples))
        assert wait_for(lambda: metric("dmpc_trainer_invalid_messages_total", swarm, key="train") == 1)
        assert wait_for(lambda: metric("dmpc_trainer_invalid_messages_total", swarm, key="run") == 1)
        assert metric("dmpc_trainer_sequences_held", swarm) == 100
        assert 0 < metric("dmpc_trainer_dataset_bytes", swarm) <= cap
        assert metric("dmpc_trainer_trainings_total", swarm, outcome="skipped") == 0  # the bad request trained nothing
    data = config.data
    stems = sorted({p.name.split(".")[0] for p in data.glob("shard-*")})
    assert sum(p.stat().st_size for p in data.glob("shard-*")) <= cap
    assert "shard-00000001" not in stems and len(stems) >= 2  # the oldest went
    rows = []
    for stem in stems:
        lines = [json.loads(x) for x in (data / f"{stem}.jsonl").read_text().splitlines()]
        with np.load(data / f"{stem}.npz", allow_pickle=False) as f:
            assert f.files == ["h20"] and len(f["h20"]) == len(lines)
            rows += [(line, plan) for line, plan in zip(lines, f["h20"], strict=True)]
    last_line, last_plan = rows[-1]  # the newest shard ends with the last plan sent (flushed at the stop)
    assert (last_line["run"], last_line["t"], last_line["p"]) == ("r2", (len(recorded[2]) - 1) // 4, (len(recorded[2]) - 1) % 4)
    assert last_line["swarm"] == swarm and last_line["agents"] == 2 and last_line["plant"] == "kinematic"
    assert np.array_equal(last_plan, recorded[2][-1].astype(np.float32))

    (data / "shard-99999999.npz").write_bytes(b"not a zip")  # a broken shard is skipped at start
    (data / "shard-99999999.jsonl").write_text("{}\n")
    with running_trainer(tmp_path, swarm, **settings):
        assert metric("dmpc_trainer_sequences_held", swarm) == min(100, len(rows))  # the newest, back from disk


def _nan_weights(model, data, config, stop, log=None) -> dict:
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    return {"validation_loss": 0.01, "training_loss": 0.01, "epochs": 1, "stopped": "max_epochs"}


def _nan_loss(model, data, config, stop, log=None) -> dict:
    return {"validation_loss": float("nan"), "training_loss": 0.01, "epochs": 1, "stopped": "max_epochs"}


def test_a_bad_model_is_not_published_and_is_counted(recorded, tmp_path, monkeypatch):
    swarm = "trainer-reject"
    with running_trainer(tmp_path, swarm) as (config, session):
        uploads = collect_uploads(session, swarm)
        sent = send_samples(session, swarm, recorded[:1])
        assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="sample") == sent)
        for k, (fit, reason) in enumerate(((_nan_weights, "nonfinite_weights"), (_nan_loss, "nonfinite_loss")), 1):
            monkeypatch.setattr(live, "fit_codec", fit)
            session.put(keys.train_key(swarm), wire.encode(TrainRequest(codec="shred")))
            assert wait_for(lambda k=k: metric("dmpc_trainer_trainings_total", swarm, outcome="rejected") == k, 30.0)
            assert metric("dmpc_trainer_bundles_rejected_total", swarm, reason=reason) == 1
        time.sleep(0.3)
        assert uploads == [] and metric("dmpc_trainer_versions_published_total", swarm) == 0
    assert not any((config.data / "bundles").glob("*/shred/manifest.json"))  # nothing kept either


def test_a_version_worse_than_its_parent_is_refused_only_when_asked():
    model = torch.nn.Linear(2, 2)
    losses = {"validation_loss": 0.05, "training_loss": 0.04}
    trained = Trained(model, None, losses, {}, [1.0, 1.0], {}, "", {"parent_validation_loss": 0.01})
    check_trained(trained)  # no ratio: published whatever its parent did
    check_trained(trained, max_loss_ratio=10.0)
    with pytest.raises(Rejected, match="worse_than_parent"):
        check_trained(trained, max_loss_ratio=2.0)
    with torch.no_grad():
        model.weight[0, 0] = float("inf")
    with pytest.raises(Rejected) as err:
        check_trained(trained)
    assert err.value.reason == "nonfinite_weights"


@pytest.mark.parametrize("args,needle", [
    (["--codec", "pca10"], "learned codecs"),
    (["--shard-bytes", "4096", "--max-data-bytes", "5000"], "two shards"),
    (["--codec-signing-key", "/nonexistent/codec-signing.key"], "no such file"),
    (["--codec-signing-key", "GARBAGE"], "--codec-signing-key"),
])
def test_bad_settings_are_one_line_and_exit_code_2(args, needle, tmp_path, capsys):
    if "GARBAGE" in args:
        (tmp_path / "garbage.key").write_text("not a PEM key")
        args = [str(tmp_path / "garbage.key") if a == "GARBAGE" else a for a in args]
    assert trainer.cli([*args, "--metrics-port", "0", "--data", str(tmp_path / "data")]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in lines[0]
    assert [f for f, info in CodecTrainerConfig.model_fields.items() if not info.description] == []


def test_the_command_serves_prometheus_and_stops_cleanly_on_sigterm(recorded, tmp_path):
    import signal
    import subprocess
    import sys
    import urllib.request

    port, metrics_port, swarm = _free_port(), _free_port(), "trainer-proc"
    proc = subprocess.Popen([sys.executable, "-m", "commands.cli", "codec-trainer", "--swarm", swarm, "--mode", "peer",
                             "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--metrics-port",
                             str(metrics_port), "--metrics-host", "127.0.0.1", "--data", str(tmp_path / "data"),
                             "--log-level", "warning"], stderr=subprocess.PIPE, text=True)
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as session:
            token = keys.alive_key(swarm, "codec-trainer", 0)
            assert wait_for(lambda: any(r.ok for r in session.liveliness().get(token, timeout=0.5)), 30.0)
            sent = send_samples(session, swarm, [recorded[0][:5]])

            def held() -> str:
                return urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()

            line = f'dmpc_trainer_sequences_held{{codec="shred",swarm="{swarm}"}} {float(sent)}'
            assert wait_for(lambda: line in held(), 20.0), held()[-2000:]
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0, proc.stderr.read()[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    lines = (tmp_path / "data" / "shard-00000001.jsonl").read_text().splitlines()  # the pending plans, written at the stop
    assert len(lines) == sent


def test_the_codec_server_stores_each_version_and_the_next_one_grows_from_it(recorded, tmp_path):
    from services.codec_server.config import CodecServerConfig
    from services.codec_server.main import main as serve_main

    swarm = "trainer-server"
    with running_trainer(tmp_path, swarm, epochs=2) as (config, session):
        server_config = CodecServerConfig(swarm=swarm, mode="peer", connect=config.listen, no_multicast_scouting=True,
                                          versions=tmp_path / "versions", log_level="warning")
        stop = threading.Event()
        server = threading.Thread(target=serve_main, args=(server_config, stop), daemon=True)
        server.start()
        try:
            announced: list[CodecVersion] = []
            session.declare_subscriber(keys.codec_version_key(swarm, "shred"),
                                       lambda s: announced.append(wire.decode(s.payload.to_bytes(), CodecVersion)))
            version_key = keys.codec_version_key(swarm, "shred")  # answered once the server is set up
            assert wait_for(lambda: any(r.ok for r in session.get(version_key, timeout=0.5)), 30.0)
            sent = send_samples(session, swarm, recorded[:1])
            assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="sample") == sent)
            for k in (1, 2):
                session.put(keys.train_key(swarm), wire.encode(TrainRequest(codec="shred")))
                assert wait_for(lambda k=k: len([a for a in announced if a.version > 1]) == k, 60.0), \
                    f"version {k + 1} not announced"
        finally:
            stop.set()
            server.join(timeout=20)
    announced = [a for a in announced if a.version > 1]  # the server announces its latest (1) as it starts, too
    assert [a.version for a in announced] == [2, 3]
    stored = {v: json.loads((tmp_path / "versions" / "shred" / str(v) / "manifest.json").read_text()) for v in (2, 3)}
    assert stored[3]["parent"] == {"version": 2, "sha256": announced[0].sha256}  # grown from the stored version 2
    assert stored[2]["parent"]["version"] == 1  # the shipped SHRED, whose weights.npz is recovered from its ONNX
    assert stored[2]["training"]["warm_start"] is True and stored[3]["training"]["warm_start"] is True


@pytest.mark.parametrize("first_resend_s", [0.5, 3600.0])
def test_a_version_published_while_the_codec_server_is_down_is_put_again_until_it_is_stored(recorded, tmp_path,
                                                                                             monkeypatch, first_resend_s):
    """Issue 28 (the soak's codec-server fault): a put on codec-upload/<name> while no codec server listens reaches no
    one. The trainer puts the version again, backing off (0.5 s), and at once when a codec server that starts announces
    an older version (3600 s: no timed put comes within the test)."""
    from services.codec_server.config import CodecServerConfig
    from services.codec_server.main import main as serve_main

    monkeypatch.setattr(trainer, "RESEND_FIRST_S", first_resend_s)
    swarm = f"trainer-resend-{int(first_resend_s)}"
    with running_trainer(tmp_path, swarm, epochs=1) as (config, session):
        uploads = collect_uploads(session, swarm)
        sent = send_samples(session, swarm, recorded[:1])
        assert wait_for(lambda: metric("dmpc_trainer_sequences_recorded_total", swarm, source="sample") == sent)
        session.put(keys.train_key(swarm), wire.encode(TrainRequest(codec="shred")))
        if first_resend_s < 1:
            assert wait_for(lambda: len(uploads) >= 2, 60.0), "the unannounced version was not put again"
            assert metric("dmpc_trainer_uploads_resent_total", swarm) >= 1
        else:
            assert wait_for(lambda: uploads, 60.0), "nothing published"
        assert metric("dmpc_trainer_unconfirmed_version", swarm) == 2
        announced: list[CodecVersion] = []
        session.declare_subscriber(keys.codec_version_key(swarm, "shred"),
                                   lambda s: announced.append(wire.decode(s.payload.to_bytes(), CodecVersion)))
        server_config = CodecServerConfig(swarm=swarm, mode="peer", connect=config.listen, no_multicast_scouting=True,
                                          versions=tmp_path / "versions", log_level="warning")
        stop = threading.Event()
        server = threading.Thread(target=serve_main, args=(server_config, stop), daemon=True)
        server.start()  # the codec server comes back
        try:
            assert wait_for(lambda: any(a.version == 2 for a in announced), 60.0), "the version was never stored"
            assert wait_for(lambda: metric("dmpc_trainer_unconfirmed_version", swarm) == 0, 30.0)
        finally:
            stop.set()
            server.join(timeout=20)
    assert json.loads((tmp_path / "versions" / "shred" / "2" / "manifest.json").read_text())["version"] == 2
