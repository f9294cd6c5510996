"""The simulator and the metrics service as services.common.node.Node subclasses, on a real Zenoh session.

    .venv/bin/python -m pytest tests/test_services_node.py -q

Each test opens one isolated session (peer mode, scouting off, a loopback listener) that plays the other
side of the swarm: its puts and liveliness tokens reach the service's own subscriptions. A malformed
message is counted and dropped on the main thread, a flood is counted at the door, and the service
still does its job.
"""

import json
import logging
import threading
import time

import numpy as np
from prometheus_client import REGISTRY

from schemas import keys, wire
from schemas.messages import AgentStats, Input, RunControl, ScenarioModel, State, StepRecord
from services.metrics.config import MetricsConfig
from services.metrics.main import MetricsNode
from services.simulator.config import SimulatorConfig
from services.simulator.main import SimulatorNode

LOG = logging.getLogger("test")


def _until(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def _input(agent: int, t: int, u: list[float]) -> bytes:
    return wire.encode(Input(agent=agent, t=t, u=u, value_function=float(agent), sent_s=time.time()))


# --- the simulator ---


def _simulator(session, swarm: str, max_queued: int = 100, **options) -> SimulatorNode:
    options = {"start_timeout_s": 10.0, **options}
    config = SimulatorConfig(swarm=swarm, agents=2, duration_s=0.5, timing="sync", sync_timeout_s=10.0,
                             no_multicast_scouting=True, **options)
    return SimulatorNode(config, session, LOG, max_queued=max_queued)


def test_the_simulator_counts_and_drops_malformed_inputs_and_plays_on(session):
    swarm = "sim-node-bad"
    node = _simulator(session, swarm)
    steps: list[StepRecord] = []

    def agents_answer(sample):  # two fake agents: each state gets two bad inputs, then the real ones
        state = wire.decode(sample.payload.to_bytes(), State)
        session.put(keys.input_key(swarm, 0), b"\x93 not an input")
        session.put(keys.input_key(swarm, 0), _input(1, state.t, [0.0, 0.0]))  # agent 1 speaking on agent 0's key
        for i in range(2):
            session.put(keys.input_key(swarm, i), _input(i, state.t, [0.1 * (i + 1), 0.0]))

    subs = [session.declare_subscriber(keys.state_key(swarm), agents_answer),
            session.declare_subscriber(keys.stats_key(swarm, "simulator"),
                                       lambda s: steps.append(wire.decode(s.payload.to_bytes(), StepRecord)))]
    tokens = [session.liveliness().declare_token(keys.alive_key(swarm, "agent", i)) for i in range(2)]
    started = time.monotonic()
    stop = node.play("r-bad")
    assert stop is not None and stop.reason == "finished" and stop.steps_done == 2
    assert time.monotonic() - started < 5.0  # every step ended on its inputs, not on sync_timeout_s
    assert node.invalid_inputs == 4 and node.overflowed == 0
    assert _until(lambda: len(steps) == 2)
    for record in steps:
        assert record.missing == []
        np.testing.assert_array_equal(record.inputs, [[0.1, 0.0], [0.2, 0.0]])
    for token in tokens:
        token.undeclare()
    for sub in subs:
        sub.undeclare()


def test_a_flood_of_inputs_is_counted_at_the_simulators_door(session):
    swarm = "sim-node-flood"
    node = _simulator(session, swarm, max_queued=3)
    for _ in range(10):  # nobody handles events meanwhile
        session.put(keys.input_key(swarm, 0), b"garbage")
    assert _until(lambda: node.overflowed == 7)
    node.drain()
    assert node.invalid_inputs == 3  # the three queued ones, decoded and dropped on this thread


def test_a_stopped_simulator_stops_waiting_for_agents(session):
    node = _simulator(session, "sim-node-stop", start_timeout_s=60.0)
    threading.Timer(0.3, node.stopping.set).start()  # as SIGTERM does
    started = time.monotonic()
    assert node.play("r-stop") is None
    assert time.monotonic() - started < 2.0


# --- the metrics service ---


def _invalid(swarm: str, key: str) -> float:
    return REGISTRY.get_sample_value("dmpc_swarm_invalid_messages_total",
                                     {"swarm": swarm, "codec": "none", "codec_version": "1", "key": key}) or 0.0


def _stats(agent: int, t: int) -> AgentStats:
    return AgentStats(agent=agent, t=t, value_function=1.0, expected=1, in_time=1, late=0, stale=0, invalid=0,
                      sent=3, republished=0, iteration_s=0.01, solve_s=0.01, encode_s=0.0, decode_s=0.0,
                      plan_bytes=40, sent_s=time.time())


def _run(run_id: str, command: str) -> RunControl:
    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
    stop = command == "stop"
    return RunControl(run_id=run_id, command=command, mode="sync", scenario=scenario, horizon=20, iterations=3, steps=3,
                      codec="none", dt_s=0.25, started_s=time.time(), steps_done=3 if stop else 0,
                      reason="finished" if stop else "", final_poses=poses if stop else None)


def _step(run_id: str, t: int) -> StepRecord:
    return StepRecord(run_id=run_id, t=t, time_s=0.25 * t, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                      values=[1.0, 1.0], sent_s=time.time())


def test_the_metrics_service_counts_and_drops_malformed_messages_and_records_the_run(session, tmp_path):
    swarm = "metrics-node-bad"
    config = MetricsConfig(swarm=swarm, out=tmp_path, runs=1, no_multicast_scouting=True, metrics_port=0)
    node = MetricsNode(config, session, LOG)
    session.put(keys.run_key(swarm), b"\x00 not a run")
    session.put(keys.stats_key(swarm, 0), b"\x00 not statistics")
    session.put(keys.stats_key(swarm, 0), wire.encode(_stats(1, 0)))  # agent 1 speaking on agent 0's key
    session.put(keys.stats_key(swarm, "simulator"), wire.encode(_stats(0, 0)))  # not a step record
    # Zenoh orders messages per key only: each phase is queued before the next one is sent.
    session.put(keys.run_key(swarm), wire.encode(_run("r-0", "start")))
    assert _until(lambda: node.events.qsize() == 5)
    for t in range(3):
        session.put(keys.stats_key(swarm, "simulator"), wire.encode(_step("r-0", t)))
        session.put(keys.stats_key(swarm, 1), wire.encode(_stats(1, t)))
    assert _until(lambda: node.events.qsize() == 11)
    session.put(keys.run_key(swarm), wire.encode(_run("r-0", "stop")))
    assert _until(lambda: node.events.qsize() == 12)
    started = time.monotonic()
    assert node.serve() == 0  # runs=1: returns once the grace period after the stop message is over
    assert 0.9 <= time.monotonic() - started < 5.0
    assert _invalid(swarm, "run") == 1 and _invalid(swarm, "stats") == 3 and _invalid(swarm, "overflow") == 0
    summary = json.loads((tmp_path / "r-0" / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["reason"] == "finished"
    lines = [json.loads(line) for line in (tmp_path / "r-0" / "record.jsonl").read_text().splitlines()]
    assert [set(x["agents"]) for x in lines if x["type"] == "step"] == [{"1"}] * 3


def test_a_flood_is_counted_at_the_metrics_services_door(session, tmp_path):
    swarm = "metrics-node-flood"
    config = MetricsConfig(swarm=swarm, out=tmp_path, no_multicast_scouting=True, metrics_port=0)
    node = MetricsNode(config, session, LOG, max_queued=2)
    for _ in range(5):
        session.put(keys.stats_key(swarm, 0), b"garbage")
    assert _until(lambda: _invalid(swarm, "overflow") == 3)
    node.drain()
    assert _invalid(swarm, "stats") == 2
