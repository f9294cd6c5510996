"""tools/soak.py: the fault schedule, the recovery and growth figures and the result's shape, on made-up records;
and one short soak of real processes with one fault of each kind (marker `soak`, root; not part of `make test`):

    .venv/bin/python -m pytest tests/test_soak.py -m soak      # about 5 minutes
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.soak import (
    KINDS,
    Slot,
    analyse,
    fault_schedule,
    fresh_run_id,
    growth,
    read_run,
    record_complete,
    recovery,
    slots,
    warmup_s,
)

RESULT_KEYS = {"runs_attempted", "runs_completed", "untouched_completed_pct", "records_complete", "faults",
               "rss_growth_pct", "fd_growth", "alerts_not_resolved"}


def test_the_schedule_is_the_seeds_and_has_every_kind_once_per_round():
    a, b = fault_schedule(7, 1800.0), fault_schedule(7, 1800.0)
    assert a == b and a != fault_schedule(8, 1800.0)
    for start in range(0, len(a) - len(KINDS) + 1, len(KINDS)):
        assert sorted(f.kind for f in a[start:start + len(KINDS)]) == sorted(KINDS)
    assert all(40.0 <= f.at_s <= 1800.0 - 45.0 for f in a)
    assert all(later.at_s - earlier.at_s >= 0.85 * 60.0 - 0.1 for earlier, later in zip(a, a[1:], strict=False))
    assert all(5.0 <= f.duration_s <= 30.0 for f in a if f.kind == "link_down")
    assert all(f.duration_s == 50.0 for f in a if f.kind == "codec_server_down")  # a 60-s gap leaves it 50 s
    assert all(f.duration_s == 0.0 for f in a if f.kind == "garbage")


def test_a_short_schedule_fits_its_soak_and_its_gaps():
    faults = fault_schedule(0, 120.0, first_s=12.0, gap_s=12.0, tail_s=15.0)
    assert sorted(f.kind for f in faults[:len(KINDS)]) == sorted(KINDS)
    assert all(f.at_s + f.duration_s <= 120.0 - 15.0 for f in faults)
    short = ("link_down", "disk_full", "codec_server_down")  # the shortest: a 12 s gap is tight
    assert all(f.duration_s == 5.0 for f in faults if f.kind in short)


def _timeline(full: list[bool], start_s: float = 100.0, recorded: set[int] | None = None) -> list[Slot]:
    return [Slot("r-0", t, start_s + 0.25 * t, recorded is None or t in recorded, ok and (recorded is None or
                                                                                          t in recorded))
            for t, ok in enumerate(full)]


def test_recovery_is_the_first_full_step_after_the_fault_is_undone():
    # steps 0-3 full, 4-11 not (inputs missing), 12 on full; fault at 101.0 (t=4), undone at 102.0 (t=8)
    timeline = _timeline([t < 4 or t >= 12 for t in range(20)])
    assert recovery(101.0, 102.0, timeline) == (2.0, 8)
    # a step full by chance while the fault lasts does not end it
    timeline = _timeline([t < 4 or t == 6 or t >= 12 for t in range(20)])
    assert recovery(101.0, 102.0, timeline) == (2.0, 7)


def test_steps_missing_from_the_record_are_lost_and_no_recovery_is_none():
    timeline = _timeline([True] * 20, recorded={0, 1, 2, 3, 10, 11})
    assert recovery(101.0, 101.0, timeline) == (1.5, 6)  # t = 4..9 absent
    assert recovery(101.0, 101.0, _timeline([t < 4 for t in range(20)])) == (None, 16)


def _record(tmp_path, name: str, steps: list[int], summary_steps: int | None, missing=()) -> dict:
    folder = tmp_path / name
    folder.mkdir()
    lines = [{"type": "start", "started_s": 1000.0, "steps": 8, "dt_s": 0.25, "run_id": name}]
    lines += [{"type": "step", "t": t, "missing": list(missing) if t == 2 else []} for t in steps]
    if summary_steps is not None:
        lines.append({"type": "summary", "steps": summary_steps, "reason": "finished", "info_received": 0.99})
    (folder / "record.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n" + '{"type": "st')
    return read_run(folder)


def test_a_record_accounts_for_its_steps_only_without_gaps_and_with_its_summary(tmp_path):
    whole = _record(tmp_path, "r-0", list(range(8)), 8, missing=[3])
    assert record_complete(whole)  # a torn last line is skipped
    assert not record_complete(_record(tmp_path, "r-1", [0, 1, 2, 4, 5, 6, 7], 7, ))
    assert not record_complete(_record(tmp_path, "r-2", list(range(5)), None))
    due = slots(whole, until_s=1001.0)
    assert [s.t for s in due] == [0, 1, 2, 3] and [s.full for s in due] == [True, True, False, True]


def test_growth_is_of_each_services_longest_lived_process_after_warm_up():
    samples = [{"elapsed_s": t, "service": "router", "pid": 1, "rss_kb": 1000 + 10 * t, "fds": 20 + (t >= 50)}
               for t in range(0, 100, 10)]
    samples += [{"elapsed_s": t, "service": "agent-1", "pid": 2 if t < 70 else 3, "rss_kb": 500, "fds": 9}
                for t in range(0, 100, 10)]
    rss, fds = growth(samples, warmup_s=30.0)
    assert rss["router"] == pytest.approx(100.0 * (1900 - 1300) / 1300, abs=0.01) and fds["router"] == 1
    assert rss["agent-1"] == 0.0 and fds["agent-1"] == 0  # pid 2: 30..60 s, four samples
    assert growth(samples, warmup_s=95.0) == ({"agent-1": None, "router": None}, {"agent-1": None, "router": None})
    assert warmup_s(1800.0) == 300.0 and warmup_s(90.0) == 30.0


def test_the_result_has_the_issues_keys_and_is_one_json_line(tmp_path):
    run = _record(tmp_path, "r-0", list(range(8)), 8)
    faults = [{"kind": "router_kill", "at_s": 0.5, "duration_s": 0.2, "alerts_fired": []}]
    result = analyse([run], faults, [], 60.0, 1000.0, 1010.0, None, ["no Prometheus: test"])
    assert RESULT_KEYS <= result.keys() and "\n" not in json.dumps(result)
    assert result["faults"][0].keys() >= {"kind", "at_s", "recovery_s", "steps_lost"}
    assert result["runs_attempted"] == result["runs_completed"] == 1 and result["records_complete"] is True
    assert result["runs_untouched"] == 0  # the fault fell into its only run
    assert analyse([], [], [], 60.0, 0.0, 1.0, None, [])["records_complete"] is False


def test_a_restarted_simulator_gets_its_flags_with_a_fresh_run_id():
    args = ["-m", "services.simulator", "--run-id", "soak", "--runs", "50"]
    assert fresh_run_id(args, "soak-g1") == ["-m", "services.simulator", "--run-id", "soak-g1", "--runs", "50"]
    assert args[3] == "soak"


def _soak_selected(config) -> bool:
    expr = config.getoption("markexpr") or ""
    return "soak" in expr and "not soak" not in expr


@pytest.mark.soak
def test_a_short_soak_with_one_fault_of_each_kind(request, tmp_path):
    if not _soak_selected(request.config):
        pytest.skip("a soak of real processes: run with -m soak")
    if os.geteuid() != 0:
        pytest.skip("needs root (the link_down agent lives in its own network namespace)")
    cmd = [sys.executable, "-m", "tools.soak", "--seconds", "150", "--run-s", "15", "--first-s", "12", "--gap-s", "14",
           "--seed", "2", "--out", str(tmp_path / "soak")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert RESULT_KEYS <= result.keys(), done.stderr[-2000:]
    assert {f["kind"] for f in result["faults"]} == set(KINDS), result["notes"]
    assert result["runs_attempted"] >= 3 and all(v is not None for v in result["rss_growth_pct"].values())
    for name in ("samples.csv", "faults.jsonl", "result.json", "schedule.json"):
        assert (tmp_path / "soak" / name).exists()
    leftover = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert "dmpcsoak-" not in leftover


# Issue 28, found by the soak: steps the metrics service never received (the router down for ~3 s) left a silent
# gap in record.jsonl and a summary that said `finished`. Fixed: RunRecord writes a `lost` line per missing step.
def test_a_record_marks_the_steps_it_never_received_with_a_cause(tmp_path):
    import numpy as np

    from schemas.messages import RunControl, ScenarioModel, StepRecord
    from services.metrics.record import RunRecord

    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])

    def control(command: str) -> RunControl:
        stop = command == "stop"
        return RunControl(run_id="gap", command=command, mode="realtime", scenario=scenario, horizon=20, iterations=3,
                          steps=8, codec="none", dt_s=0.25, started_s=0.0, steps_done=8 if stop else 0,
                          reason="finished" if stop else "", final_poses=poses if stop else None)

    record = RunRecord(tmp_path, control("start"))
    for t in (0, 1, 2, 5, 6, 7):  # 3 and 4 were published while the router was down
        record.step(StepRecord(run_id="gap", t=t, time_s=0.25 * t, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                               values=[1.0, 1.0], sent_s=0.0))
    record.finish(control("stop"))
    lines = [json.loads(line) for line in (tmp_path / "record.jsonl").read_text().splitlines()]
    steps = {x["t"] for x in lines if x["type"] == "step"}
    lost = {x["t"]: x for x in lines if x["type"] == "lost"}
    assert steps | set(lost) == set(range(8)), "every step is recorded or marked lost"
    assert set(lost) == {3, 4} and all(x.get("cause") for x in lost.values())
    assert json.loads((tmp_path / "summary.json").read_text())["steps_lost"] == 2


# Issue 28, found by the soak (simulator_restart): a restarted simulator numbered its runs from <run-id>-0 again and the
# metrics service opened <out>/<run id>/record.jsonl with 'w', replacing the records of the runs before the restart.
# Fixed: services/metrics/main.py records a run id seen again into <run id>.1, .2, ...
def test_a_run_id_seen_again_does_not_replace_the_record_of_the_first(tmp_path):
    import logging

    import numpy as np
    import zenoh

    from schemas.messages import RunControl, ScenarioModel, StepRecord
    from services.metrics.config import MetricsConfig
    from services.metrics.main import MetricsNode

    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])

    def control(run_id: str, command: str, started_s: float) -> RunControl:
        stop = command == "stop"
        return RunControl(run_id=run_id, command=command, mode="realtime", scenario=scenario, horizon=20,
                          iterations=3, steps=2, codec="none", dt_s=0.25, started_s=started_s,
                          steps_done=2 if stop else 0, reason="finished" if stop else "",
                          final_poses=poses if stop else None)

    def step(run_id: str, t: int) -> StepRecord:
        return StepRecord(run_id=run_id, t=t, time_s=0.25 * t, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                          values=[1.0, 1.0], sent_s=0.0)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    config = MetricsConfig(swarm="soak-test", out=tmp_path, runs=0, no_multicast_scouting=True, metrics_port=0)
    with zenoh.open(conf) as session:
        node = MetricsNode(config, session, logging.getLogger("test"))
        # soak-0 is played; the simulator is killed in the middle of soak-1, started again, and plays soak-0 again
        for msg in (control("soak-0", "start", 1000.0), step("soak-0", 0), step("soak-0", 1),
                    control("soak-0", "stop", 1000.0), control("soak-1", "start", 1100.0), step("soak-1", 0),
                    control("soak-0", "start", 2000.0), step("soak-0", 0), step("soak-0", 1),
                    control("soak-0", "stop", 2000.0)):
            node.receive(msg)
        node.close_all()
    starts = sorted(json.loads(path.read_text().splitlines()[0])["started_s"]
                    for path in tmp_path.glob("**/record.jsonl"))
    assert starts == [1000.0, 1100.0, 2000.0]


# Issue 28, found by the soak (garbage): every subscriber copied a payload of any size and queued it (up to
# MAX_QUEUED = 10,000) before wire.decode refused it; each burst of 10 puts of 1 MB from a valid identity left a
# lasting RSS step of 17-47 MB in the services. Fixed: services.common.node queues only its size (TooLarge).
def test_an_oversize_payload_is_queued_as_its_size_alone(session):
    from schemas import wire
    from services.common.node import Node, Received

    node = Node(session)
    node.subscribe("plan", "soak-test/plan/*")
    session.put("soak-test/plan/2", b"\x00" * (wire.MAX_MESSAGE_BYTES + 1))
    session.put("soak-test/plan/2", b"marker")  # Zenoh keeps the order per key: once it is queued, so is the first
    queued: list[Received] = []
    for _ in range(100):  # bounded; the callbacks run on Zenoh's threads
        queued.append(node.events.get(timeout=5.0))
        if queued[-1].payload == b"marker":
            break
    big, marker = (event.payload for event in queued)
    assert marker == b"marker" and bytes(big) == b"" and len(big) == wire.MAX_MESSAGE_BYTES + 1  # its size, no copy
    with pytest.raises(wire.WireError, match="exceeds"):  # refused by the decoder as an oversized message always was
        wire.decode_plan(big)


# Issue 28, found by the soak (disk_full): on a full disk RunRecord's writes raised OSError ENOSPC, the metrics service
# exited 1 and restarted into the same error while the disk stayed full, and the open run kept no summary. Fixed:
# services/metrics/record.py's AppendFile keeps what it could not write in memory and writes it first once there is space.
def test_a_full_disk_does_not_stop_the_record(tmp_path):
    import numpy as np

    from schemas.messages import RunControl, ScenarioModel, StepRecord
    from services.metrics.record import RunRecord

    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    folder = tmp_path / "full"
    folder.mkdir()
    (folder / "record.jsonl").symlink_to("/dev/full")  # every write of the record: ENOSPC
    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
    start = RunControl(run_id="full", command="start", mode="realtime", scenario=scenario, horizon=20, iterations=3,
                       steps=2, codec="none", dt_s=0.25, started_s=0.0)
    record = RunRecord(folder, start)
    for t in range(2):
        record.step(StepRecord(run_id="full", t=t, time_s=0.25 * t, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                               values=[1.0, 1.0], sent_s=0.0))
    assert record.finish(None)["steps"] == 2


def test_a_record_written_while_the_disk_was_full_is_whole_once_there_is_space(tmp_path):
    """A child process whose file-size limit stands for the disk (writes beyond it fail with EFBIG, as ENOSPC would):
    the run goes on and ends while its files cannot grow, and once the limit is lifted every line is there, once, in
    order (found by the soak: the record of a run that ended on the full disk had no summary and a torn last line)."""
    script = f"""
import json, resource, signal
from pathlib import Path
import numpy as np
from schemas.messages import RunControl, ScenarioModel, StepRecord
from services.metrics.record import RunRecord
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write beyond the limit then fails with EFBIG instead of killing
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
start = RunControl(run_id="r", command="start", mode="realtime", scenario=scenario, horizon=20, iterations=3,
                   steps=40, codec="none", dt_s=0.25, started_s=0.0)
record = RunRecord(Path({str(tmp_path)!r}), start)
for t in range(40):
    if t == 5:
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, hard))  # the disk is full from step 5 on
    record.step(StepRecord(run_id="r", t=t, time_s=0.25 * t, poses=poses, inputs=np.zeros((2, 2)),
                           values=[float(t), 1.0], sent_s=0.0))
summary = record.finish(None)  # the run ends while the disk is still full
waiting = len(record.unwritten)
resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))  # space again: the metrics service tries them again
left = [f for f in record.unwritten if not f.close()]
print(json.dumps(dict(summary, waiting=waiting, left=len(left))))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.splitlines()[-1])
    assert summary["record_write_errors"] > 0 and summary["record_lines_dropped"] == 0
    assert summary["waiting"] == 3 and summary["left"] == 0  # record, trajectory and summary.json waited for space
    lines = [json.loads(line) for line in (tmp_path / "record.jsonl").read_text().splitlines()]
    assert [x["type"] for x in lines] == ["start", *["step"] * 40, "summary"]
    assert [x["t"] for x in lines[1:-1]] == list(range(40))
    rows = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 40 * 2 and [int(r.split(",")[0]) for r in rows[1::2]] == list(range(40))
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 40


def test_lost_lines_never_go_beyond_the_runs_planned_steps(tmp_path):
    """Found by tests/test_properties_config.py once lost lines existed: a step number of 1e7 or a stop's count of 2**62 from
    a message made the record write lost lines without end. They stop at the run's planned steps."""
    import numpy as np

    from schemas.messages import RunControl, ScenarioModel, StepRecord
    from services.metrics.record import RunRecord

    poses = np.zeros((2, 3))
    scenario = ScenarioModel(initial=poses, goal=[0.0, 0.0, 0.0], formation=[[-0.5, 0.0], [0.5, 0.0]])
    common = dict(run_id="big", mode="sync", scenario=scenario, horizon=20, iterations=3, steps=5, codec="none",
                  dt_s=0.25, started_s=0.0)
    record = RunRecord(tmp_path, RunControl(command="start", **common))
    record.step(StepRecord(run_id="big", t=10_000_000, time_s=0.0, poses=poses, inputs=np.zeros((2, 2)), values=[1.0, 1.0],
                           sent_s=0.0))
    record.finish(RunControl(command="stop", steps_done=2**62, reason="finished", final_poses=poses, **common))
    lines = [json.loads(line) for line in (tmp_path / "record.jsonl").read_text().splitlines()]
    assert sorted(x["t"] for x in lines if x["type"] == "lost") == [0, 1, 2, 3, 4]


def test_a_faults_own_alert_counts_when_it_fires_after_the_fault_and_resolves_later():
    from tools.soak import alert_outcome

    seen = [(10.0, ["DmpcServiceRestarted:127.0.0.1:9102"]), (20.0, []), (30.0, ["DmpcStepsLost:"]),
            (35.0, ["DmpcStepsLost:", "DmpcServiceRestarted:127.0.0.1:9101"]), (60.0, ["DmpcServiceRestarted:127.0.0.1:9101"]),
            (95.0, [])]
    out = alert_outcome(["DmpcStepsLost", "DmpcServiceRestarted:127.0.0.1:9101", "DmpcRunUnfinished"], 25.0, 27.0, seen)
    assert out["DmpcStepsLost"] == {"fired_s": 5.0, "resolved_s": 35.0}  # resolved at 60 s: it no longer fired
    assert out["DmpcServiceRestarted:127.0.0.1:9101"] == {"fired_s": 10.0, "resolved_s": 70.0}
    assert out["DmpcRunUnfinished"] == {"fired_s": None, "resolved_s": None}
    # another instance's restart before the fault is not this fault's alert
    assert alert_outcome(["DmpcServiceRestarted:127.0.0.1:9102"], 25.0, 27.0, seen)["DmpcServiceRestarted:127.0.0.1:9102"] \
        == {"fired_s": None, "resolved_s": None}


# Issue 28, found by the soak (link_down): the router kept the session of the agent whose link was down until the link
# came back, so its liveliness token stayed and DmpcAgentDown never fired (lost and alive at the same step after 23 s
# of silence). Fixed: the metrics service counts each agent's steps in a row without its input
# (dmpc_swarm_agent_missing_steps), and DmpcAgentSilent fires on 20.
def test_an_agent_whose_inputs_stop_coming_is_counted_step_by_step(tmp_path):
    import logging

    import numpy as np
    import zenoh
    from prometheus_client import REGISTRY

    from schemas.messages import RunControl, ScenarioModel, StepRecord
    from services.metrics.config import MetricsConfig
    from services.metrics.main import MetricsNode

    poses = np.array([[0.0, 1.0, 0.5], [1.5, -2.0, 3.0]])
    scenario = ScenarioModel(initial=poses, goal=[1.0, 2.0, 0.1], formation=[[-0.5, 0.0], [0.5, 0.0]])
    start = RunControl(run_id="silent", command="start", mode="realtime", scenario=scenario, horizon=20, iterations=3,
                       steps=40, codec="none", dt_s=0.25, started_s=0.0)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    config = MetricsConfig(swarm="soak-silent", out=tmp_path, runs=0, no_multicast_scouting=True, metrics_port=0)

    def missing_steps(agent: int) -> float:
        return REGISTRY.get_sample_value("dmpc_swarm_agent_missing_steps", {
            "swarm": "soak-silent", "codec": "none", "codec_version": "1", "agent": str(agent)})

    with zenoh.open(conf) as session:
        node = MetricsNode(config, session, logging.getLogger("test"))
        node.receive(start)
        for t in range(30):  # agent 1 silent from step 5 on; agent 0 misses step 7 only
            missing = [i for i in (0, 1) if (i == 1 and t >= 5) or (i == 0 and t == 7)]
            node.receive(StepRecord(run_id="silent", t=t, time_s=0.25 * t, poses=np.zeros((2, 3)),
                                    inputs=np.zeros((2, 2)), values=[1.0, 1.0], missing=missing, sent_s=0.0))
            if t == 7:
                assert missing_steps(0) == 1
        assert missing_steps(1) == 25 and missing_steps(0) == 0
        node.receive(StepRecord(run_id="silent", t=30, time_s=7.5, poses=np.zeros((2, 3)), inputs=np.zeros((2, 2)),
                                values=[1.0, 1.0], missing=[], sent_s=0.0))
        assert missing_steps(1) == 0  # its input came again
        node.close_all()


def test_a_record_is_complete_when_every_step_is_a_step_or_a_lost_line_with_a_cause():
    steps = [{"t": t, "missing": []} for t in range(10) if t not in (4, 5)]
    lost = [{"t": 4, "cause": "not received"}, {"t": 5, "cause": "not received"}]
    summary = {"steps": 8, "steps_lost": 2, "reason": "finished"}
    assert record_complete({"steps": steps, "lost": lost, "summary": summary})
    assert not record_complete({"steps": steps, "lost": lost[:1], "summary": {**summary, "steps_lost": 1}})  # t=5 gone
    assert not record_complete({"steps": steps, "lost": [{"t": 4}, {"t": 5}], "summary": summary})  # no cause
    assert not record_complete({"steps": steps, "lost": lost, "summary": None})
