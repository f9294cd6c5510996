"""The multi-process swarm: same trajectory as `dmpc simulate` in sync mode, realtime mode, hostile traffic.

    .venv/bin/python -m pytest tests/test_swarm.py

Real processes (router, simulator, agents, metrics) on 127.0.0.1; every wait is bounded and every
process is stopped by `Swarm.__exit__`, also when a test fails.
"""

import json
import math
import time

import msgpack
import numpy as np
import pytest
import zenoh

from commands.swarm import Swarm, SwarmOptions
from dmpc.agent import SolverConfig
from dmpc.closed_loop import simulate
from dmpc.codec import CodecError, make_codec
from dmpc.scenarios import test_scenario
from schemas import keys, wire
from schemas.messages import Input, Plan, StepRecord
from services.agent.inbox import Inbox
from services.common.runs import read_run
from services.common.settings import client_config

# --- the inbox: pure bookkeeping of what arrived when ---


def _plan(value: float) -> np.ndarray:
    return np.full((4, 2), value)


def test_inbox_uses_this_iteration_and_counts_it_in_time():
    inbox = Inbox(0, 3, 4)
    assert inbox.offer(1, 0, 0, _plan(1)) == "pending"
    assert inbox.missing(0, 0) == [2]
    best = inbox.close(0, 0)
    assert set(best) == {1} and best[1][0, 0] == 1
    assert inbox.counts[(1, "in_time")] == 1 and inbox.expected == 2 and inbox.info_received() == 0.5


def test_inbox_prefers_this_iteration_then_a_later_one_then_the_last():
    inbox = Inbox(0, 3, 4)
    inbox.offer(1, 0, 0, _plan(1))
    inbox.offer(2, 0, 0, _plan(2))
    inbox.close(0, 0)
    inbox.offer(1, 0, 2, _plan(12))  # peer 1 is an iteration ahead; peer 2 sent nothing for (0, 1)
    best = inbox.close(0, 1)
    assert best[1][0, 0] == 12 and best[2][0, 0] == 2


def test_inbox_late_stale_and_far_future():
    inbox = Inbox(0, 2, 4)
    assert inbox.offer(1, 30, 0, _plan(1)) == "pending"  # joined late: not anchored yet
    inbox.close(0, 0)
    assert inbox.counts[(1, "invalid")] == 1 and not inbox.pending  # anchored at t = 0: step 30 was a lie
    assert inbox.offer(1, 0, 0, _plan(1)) == "late"  # after its iteration closed: kept as last information
    assert inbox.offer(1, 0, 0, _plan(1)) == "stale"  # the same plan again (a replay or a republish)
    assert inbox.offer(1, 50, 0, _plan(1)) == "invalid"  # nobody honest is 50 steps ahead
    assert inbox.counts[(1, "invalid")] == 2
    for t in range(1, 5):
        inbox.close(t, 0)
    assert inbox.offer(1, 1, 0, _plan(1)) == "stale"  # steps old


# --- the swarm ---


def _run(tmp_path, name: str, **options) -> tuple[dict, Swarm]:
    opts = SwarmOptions(out=tmp_path / name, metrics=False, **options)
    with Swarm(opts) as swarm:
        summary = swarm.wait(timeout_s=240)
    return summary, swarm


def _poses(run_dir, agents: int) -> tuple[np.ndarray, np.ndarray]:
    _, cols = read_run(run_dir)
    poses = np.stack([cols["x"], cols["y"], cols["theta"]], axis=1).reshape(-1, agents, 3)
    return poses, cols["value"].reshape(-1, agents)[:, 0]


def _learned_codec(tmp_path):
    """Returns (codec, models dir) of `shred`: the shipped models/, else the codecs' quick build (copied)."""
    import shutil

    from commands.swarm import REPO

    try:
        return make_codec("shred"), None
    except CodecError as err:
        reason = str(err)
    quick = REPO / "build" / "models-quick" / "shred"
    if quick.is_dir():
        shutil.copytree(quick, tmp_path / "models" / "shred")  # a private copy: a rebuild cannot race us
        try:
            return make_codec("shred", models_dir=tmp_path / "models"), tmp_path / "models"
        except CodecError as err:
            reason += f"; build/models-quick: {err}"
    pytest.skip(f"no learned codec loads here: {reason}")


@pytest.mark.parametrize("codec_name", ["none", "dct10", "shred"])
def test_sync_swarm_equals_simulate(tmp_path, codec_name):
    """`dct10` is a lossy baseline (no training needed); `shred` the learned codec, when there is a bundle."""
    codec, models = _learned_codec(tmp_path) if codec_name == "shred" else (make_codec(codec_name), None)
    policy = getattr(codec, "default_policy", "sender-exact")
    summary, _ = _run(tmp_path, codec_name, agents=3, duration_s=10.0, codec=codec_name, mode="sync",
                      models=str(models) if models else None)
    reference = simulate(test_scenario(3, 0), horizon=20, duration_s=10.0, solver=SolverConfig(policy=policy),
                         codec=codec)
    poses, values = _poses(tmp_path / codec_name, 3)
    assert summary["steps"] == 40 and poses.shape == reference.poses.shape
    np.testing.assert_allclose(poses, reference.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(values, reference.values, rtol=1e-9, atol=1e-9)
    assert summary["final_cost"] == pytest.approx(reference.final_cost, rel=1e-9, abs=1e-9)
    assert summary["info_received_per_agent"] == [1.0, 1.0, 1.0]


def test_realtime_swarm_reports_info_received_per_agent(tmp_path):
    summary, _ = _run(tmp_path, "rt", agents=4, horizon=20, iterations=3, duration_s=5.0, mode="realtime")
    assert summary["steps"] == 20 and summary["mode"] == "realtime" and summary["reason"] == "finished"
    info = summary["info_received_per_agent"]
    assert len(info) == 4 and all(0.0 <= x <= 1.0 for x in info)
    assert math.isfinite(summary["final_cost"])


def _wait_for_step(session, swarm: Swarm, step: int, timeout_s: float = 120.0) -> None:
    seen = []
    sub = session.declare_subscriber(keys.stats_key(swarm.options.swarm, "simulator"),
                                     lambda s: seen.append(wire.decode(s.payload.to_bytes(), StepRecord).t))
    deadline = time.monotonic() + timeout_s
    while not (seen and seen[-1] >= step):
        assert time.monotonic() < deadline, "the swarm made no progress"
        assert swarm.procs["simulator"].poll() is None, "the simulator ended early"
        time.sleep(0.05)
    sub.undeclare()


def _hostile_plans(t: int, replay: bytes | None) -> list[tuple[int, bytes]]:
    """Returns (key agent, bytes) pairs: each a different way to be wrong."""
    good = dict(t=t, p=0, codec="none", republish=False, sent_s=time.time())
    def raw(items, version=wire.SCHEMA_VERSION):
        return msgpack.packb([version, *items])

    out = [
        (1, b"\x93\xff garbage \x00"),
        (1, wire.encode(Input(agent=1, t=t, u=[0, 0], value_function=0.0, sent_s=0.0))),  # wrong schema
        (1, wire.encode(Plan(agent=1, payload=np.full(40, np.nan).tobytes(), **good))),  # NaN latent
        (1, wire.encode(Plan(agent=1, payload=np.full(40, np.inf).tobytes(), **good))),  # Inf latent
        (1, raw(["plan", 1, t, 0, "none", np.zeros(40).tobytes(), False, math.nan])),  # NaN send time
        (1, wire.encode(Plan(agent=0, payload=np.zeros(40).tobytes(), **good))),  # id does not match its key
        (1, raw(["plan", 1, t, 0, "none", b"\x00" * 100_000, False, 1.0])),  # oversized message
        (1, raw(["plan", 1, t, 0, "none", b"\x00" * 3000, False, 1.0])),  # oversized payload
        (1, wire.encode(Plan(agent=1, payload=np.zeros(7).tobytes(), **good))),  # wrong latent size
        (1, raw(["plan", 1, t, 0, "none", np.zeros(40).tobytes(), False, 1.0], version=99)),  # another schema version
    ]
    if replay:
        out.append((0, replay))  # an old iteration of agent 0, again
    return out


def _hostile_states() -> list[bytes]:
    nan_poses = msgpack.ExtType(wire.ARRAY_EXT, bytes([2]) + np.array([3, 3], "<u2").tobytes()
                                + np.full(9, np.nan).tobytes())
    return [
        b"\x00\x01 not a state",
        wire.encode(Plan(agent=0, t=0, p=0, codec="none", payload=b"", sent_s=0.0)),
        msgpack.packb([wire.SCHEMA_VERSION, "state", "x", 0, 0.0, nan_poses, 0.0]),
        msgpack.packb([wire.SCHEMA_VERSION, "state", "x", 0, 0.0, b"\x00" * 70_000, 0.0]),
    ]


def test_hostile_traffic_is_counted_and_dropped(tmp_path):
    opts = SwarmOptions(agents=3, duration_s=8.0, mode="realtime", out=tmp_path / "hostile", metrics=False)
    rounds = 5
    with Swarm(opts) as swarm, zenoh.open(client_config(swarm.endpoint)) as session:
        captured: list[bytes] = []
        sub = session.declare_subscriber(keys.plan_key(opts.swarm, 0), lambda s: captured.append(s.payload.to_bytes()))
        block = zenoh.CongestionControl.BLOCK  # the test must not lose its own messages on the way
        plan_pubs = {i: session.declare_publisher(keys.plan_key(opts.swarm, i), congestion_control=block)
                     for i in (0, 1)}
        state_pub = session.declare_publisher(keys.state_key(opts.swarm), congestion_control=block)
        _wait_for_step(session, swarm, 4)
        for _ in range(rounds):
            for agent, data in _hostile_plans(4, captured[0] if captured else None):
                plan_pubs[agent].put(data)
            for data in _hostile_states():
                state_pub.put(data)
            time.sleep(0.2)
        sub.undeclare()
        summary = swarm.wait(timeout_s=120)
    assert summary["reason"] == "finished" and summary["steps"] == 32 and summary["lost_agents"] == []
    assert all(code == 0 for name, code in summary["exit_codes"].items() if name != "router")
    invalid, stale = summary["invalid_per_agent"], summary["stale_per_agent"]
    # plan/1 is read by agents 0 and 2 (agent 1 ignores its own key); 10 kinds of bad plan per round.
    assert invalid[0] >= 10 * rounds and invalid[2] >= 10 * rounds
    assert stale[1] >= rounds and stale[2] >= rounds  # the replayed plan of agent 0
    assert all(n >= 4 * rounds for n in summary["invalid_other_per_agent"])  # bad states
    log = (tmp_path / "hostile" / "logs" / "agent-0.log").read_text()
    said = [line for line in log.splitlines() if "schema version 99" in line]
    assert len(said) == 1 and f"speaks schema version {wire.SCHEMA_VERSION}" in said[0]  # once, naming both


@pytest.mark.parametrize("mode, duration_s, kill_at", [("realtime", 6.0, 8), ("sync", 60.0, 40)])
def test_killing_an_agent_the_others_go_on_and_the_record_says_so(tmp_path, mode, duration_s, kill_at):
    opts = SwarmOptions(agents=3, duration_s=duration_s, mode=mode, out=tmp_path / "kill", metrics=False)
    with Swarm(opts) as swarm, zenoh.open(client_config(swarm.endpoint)) as session:
        _wait_for_step(session, swarm, kill_at)
        swarm.kill("agent-2")
        summary = swarm.wait(timeout_s=180)
    assert summary["reason"] == "finished" and summary["steps"] == int(duration_s / 0.25)
    assert summary["lost_agents"] == [2]
    assert any(e["event"] == "agent_lost" and e["agent"] == 2 for e in summary["events"])
    assert summary["info_received_per_agent"][0] < 1.0 and summary["info_received_per_agent"][1] < 1.0
    lines = [json.loads(line) for line in (tmp_path / "kill" / "record.jsonl").read_text().splitlines()]
    steps = [line for line in lines if line["type"] == "step"]
    assert steps[-1]["missing"] == [2] and set(steps[-1]["agents"]) == {"0", "1"}
    assert lines[-1]["type"] == "summary"


def test_a_restarted_agent_rejoins_the_run(tmp_path):
    opts = SwarmOptions(agents=3, duration_s=10.0, mode="realtime", out=tmp_path / "rejoin", metrics=False)
    with Swarm(opts) as swarm, zenoh.open(client_config(swarm.endpoint)) as session:
        _wait_for_step(session, swarm, 4)
        swarm.kill("agent-2")
        swarm.respawn("agent-2")
        summary = swarm.wait(timeout_s=120)
    assert summary["reason"] == "finished" and summary["steps"] == 40
    events = [(e["event"], e["agent"]) for e in summary["events"]]
    assert ("agent_lost", 2) in events and ("agent_alive", 2) in events
    lines = [json.loads(line) for line in (tmp_path / "rejoin" / "record.jsonl").read_text().splitlines()]
    steps = [line for line in lines if line["type"] == "step"]
    assert steps[-1]["missing"] == [] and "2" in steps[-1]["agents"]  # back in the loop by the end
    assert summary["lost_agents"] == [2]


def test_agent_fetches_its_codec_from_the_codec_server(tmp_path):
    import logging
    import subprocess
    import sys

    from commands.swarm import REPO, free_port, wait_for_port
    from services.agent.codec import load_codec
    from services.agent.config import AgentConfig

    export = pytest.importorskip("training.export")
    plans = np.random.default_rng(0).uniform(-1, 1, size=(200, 20, 2))
    export.export_pca(plans, tmp_path / "models" / "pca10", {})
    port, swarm = free_port(), "fetch"
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--swarm", swarm, "--connect", endpoint, "--no-multicast-scouting"]
    procs = [subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint], cwd=REPO)]
    try:
        assert wait_for_port(port, 15.0)
        procs.append(subprocess.Popen([sys.executable, "-m", "commands.cli", "codec-server", *common,
                                       "--models", str(tmp_path / "models")], cwd=REPO))
        with zenoh.open(client_config(endpoint)) as session:
            deadline = time.monotonic() + 30.0
            while not list(session.liveliness().get(keys.alive_key(swarm, "codec-server", 0), timeout=1.0)):
                assert time.monotonic() < deadline, "codec server did not come up"
                time.sleep(0.2)
            config = AgentConfig(agent_id=0, agents=2, codec="pca10", models=tmp_path / "empty", swarm=swarm,
                                 connect=[endpoint], codec_query_timeout_s=5.0)
            with pytest.raises(CodecError):
                make_codec("pca10", models_dir=tmp_path / "empty")  # so the codec below came over Zenoh
            codec = load_codec(config, session, logging.getLogger("test"))
        assert codec.name == "pca10" and codec.latent_size(20) == 10
        assert codec.decode(codec.encode(plans[:1]), 20).shape == (1, 20, 2)
    finally:
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(timeout=10)


def test_services_play_run_after_run_and_each_run_gets_its_record(tmp_path):
    import subprocess
    import sys

    from commands.swarm import REPO, free_port, wait_for_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--swarm", "multi", "--connect", endpoint, "--no-multicast-scouting", "--metrics-port", "0"]
    procs = {"router": subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint], cwd=REPO)}
    try:
        assert wait_for_port(port, 15.0)
        procs["metrics"] = subprocess.Popen([sys.executable, "-m", "services.metrics", *common, "--runs", "2",
                                             "--out", str(tmp_path / "runs")], cwd=REPO)
        for i in range(2):
            procs[f"agent-{i}"] = subprocess.Popen([sys.executable, "-m", "services.agent", *common, "--runs", "2",
                                                    "--agent-id", str(i), "--agents", "2"], cwd=REPO)
        procs["simulator"] = subprocess.Popen([sys.executable, "-m", "services.simulator", *common, "--agents", "2",
                                               "--duration-s", "2", "--runs", "2", "--run-id", "r",
                                               "--wait-for-metrics"], cwd=REPO)
        for name in ("simulator", "metrics", "agent-0", "agent-1"):
            assert procs[name].wait(timeout=120) == 0, name
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=10)
    for run_id in ("r-0", "r-1"):
        summary = json.loads((tmp_path / "runs" / run_id / "summary.json").read_text())
        assert summary["run_id"] == run_id and summary["reason"] == "finished" and summary["steps"] == 8
