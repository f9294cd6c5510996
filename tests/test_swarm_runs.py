"""`dmpc swarm --runs K [--trainer]`: K runs one after the other, one record each; the trainer's checks at the door.

    .venv/bin/pytest tests/test_swarm_runs.py
"""

from __future__ import annotations

import json

import pytest

from commands.swarm import SIMULATOR_WAITS, Swarm, SwarmOptions
from commands.swarm import cli as swarm_cli
from dmpc.scenarios import parking_scenario


def test_two_runs_each_get_their_record_and_the_summary_lists_both(tmp_path):
    options = SwarmOptions(agents=2, duration_s=5.0, runs=2, mode="sync", out=tmp_path / "s", metrics=False,
                           family="parking")
    with Swarm(options) as swarm:
        summary = swarm.wait(timeout_s=240)
    assert [r["run_id"] for r in summary["runs"]] == [f"{options.swarm}-0", f"{options.swarm}-1"]
    for k in range(2):  # the same scenario twice, sync timing: the same trajectory
        record = json.loads((tmp_path / "s" / f"{options.swarm}-{k}" / "summary.json").read_text())
        assert record["steps"] == 20 and record["codec_version_per_agent"] == [1, 1]
        assert record["scenario"]["goal"] == parking_scenario(2, 0).goal.tolist()  # --family reaches the simulator
    assert summary["runs"][0]["final_cost"] == summary["runs"][1]["final_cost"]


def test_an_external_agent_is_left_out_until_it_joins_from_elsewhere(tmp_path):
    import time

    options = SwarmOptions(agents=2, duration_s=2.0, mode="sync", out=tmp_path / "s", metrics=False,
                           external_agents=(1,), sync_timeout_s=30.0)
    with Swarm(options) as swarm:
        assert "agent-0" in swarm.procs and "agent-1" not in swarm.procs  # the simulator waits for it
        sim = swarm.args["simulator"]  # the swarm's timeout reaches the simulator too (before: its env or default)
        assert float(sim[sim.index("--sync-timeout-s") + 1]) == SIMULATOR_WAITS * 30.0
        time.sleep(2.0)
        assert swarm.procs["simulator"].poll() is None
        swarm.respawn("agent-1")  # "elsewhere": the flags the swarm kept for it, as a Pi would be configured
        summary = swarm.wait(timeout_s=180)
    assert summary["steps"] == 8 and summary["info_received"] == 1.0


@pytest.mark.parametrize("argv, message", [
    (["--trainer", "--codec", "dct10"], "not one"),
    (["--runs", "0"], "at least 1"),
    (["--agents", "2", "--external-agents", "2"], "agent ids 0..1"),
])
def test_bad_trainer_settings_are_refused_with_one_line(argv, message, capsys, tmp_path):
    assert swarm_cli([*argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
