"""The metrics service's run bookkeeping, fed events directly in a chosen order.

    .venv/bin/python -m pytest tests/test_metrics.py -q

Zenoh orders messages per key only: the simulator's last step record (`stats/simulator`) can reach the
metrics service after the next run's start (`run`). The node runs on a real, isolated Zenoh session
(peer mode, scouting off, nothing to connect to); the events go straight into its handler.
"""

import json
import logging

import numpy as np
import zenoh

from schemas.messages import RunControl, ScenarioModel, StepRecord
from services.metrics.config import MetricsConfig
from services.metrics.main import MetricsNode


def _run(run_id: str, command: str) -> RunControl:
    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
    return RunControl(run_id=run_id, command=command, mode="sync", scenario=scenario, horizon=20, iterations=3, steps=3,
                      codec="none", dt_s=0.25, started_s=0.0, steps_done=3 if command == "stop" else 0,
                      reason="finished" if command == "stop" else "", final_poses=poses if command == "stop" else None)


def _step(run_id: str, t: int) -> StepRecord:
    return StepRecord(run_id=run_id, t=t, time_s=0.25 * t, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                      values=[1.0, 1.0], sent_s=0.0)


def test_a_late_last_step_still_lands_in_its_own_run(tmp_path):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    config = MetricsConfig(swarm="metrics-test", out=tmp_path, runs=2, no_multicast_scouting=True, metrics_port=0)
    with zenoh.open(conf) as session:
        node = MetricsNode(config, session, logging.getLogger("test"))
        messages = [_run("r-0", "start"), _step("r-0", 0), _step("r-0", 1), _run("r-0", "stop"), _run("r-1", "start"),
                    _step("r-0", 2),  # r-0's last step, after r-1 began
                    _step("r-1", 0), _step("r-1", 1), _step("r-1", 2), _run("r-1", "stop")]
        for msg in messages:
            node.receive(msg)
        node.close_all()
    for run_id in ("r-0", "r-1"):
        summary = json.loads((tmp_path / run_id / "summary.json").read_text())
        assert summary["run_id"] == run_id and summary["steps"] == 3 and summary["reason"] == "finished"
    assert node.done == 2


def test_agent_statistics_that_lag_a_few_steps_land_in_their_own_step(tmp_path):
    from schemas.messages import AgentStats
    from services.metrics.record import LAG_STEPS, RunRecord

    def stats(agent, t):
        return AgentStats(agent=agent, t=t, value_function=1.0, expected=1, in_time=1, late=0, stale=0, invalid=0,
                          sent=3 * (t + 1), republished=0, iteration_s=0.01, solve_s=0.01, encode_s=0.0, decode_s=0.0,
                          plan_bytes=40, sent_s=0.0)

    record = RunRecord(tmp_path, _run("r-lag", "start"))
    for t in range(3 + LAG_STEPS):
        record.step(_step("r-lag", t))
        record.agent_stats(stats(0, t))
        if t >= LAG_STEPS - 1:  # agent 1's statistics come LAG_STEPS - 1 steps late
            record.agent_stats(stats(1, t - LAG_STEPS + 1))
    for t in range(4, 4 + LAG_STEPS - 1):
        record.agent_stats(stats(1, t))
    record.finish(None)
    lines = [json.loads(line) for line in (tmp_path / "record.jsonl").read_text().splitlines()]
    steps = [x for x in lines if x["type"] == "step"]
    assert [s["t"] for s in steps] == list(range(3 + LAG_STEPS))
    assert all(set(s["agents"]) == {"0", "1"} for s in steps)
