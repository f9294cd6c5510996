"""The run record the metrics service writes as a swarm runs: record.jsonl, trajectory.csv, summary.json.

    python -m services.metrics --out runs/swarm --flat      # writes into runs/swarm/

record.jsonl has one JSON object per line, flushed as it is written, so a crash loses at most the
last step: `start` (the run message), `step` (the simulator's step plus every agent's statistics of
that step), `lost` (a step the simulator made that never reached this service, e.g. while the router
was down, with its cause), `event` (an agent vanished or came back), `summary` (the last line, the
same object as summary.json). Every step of a finished run is a `step` or a `lost` line (issue 28).
trajectory.csv has the header and number format of `dmpc simulate`'s run folders.

A full disk stops no record (issue 28): the lines that could not be written wait in memory (up to
MAX_BACKLOG_BYTES per file) and go first, in order, once there is space again, also after the run ended
(`RunRecord.unwritten`: the metrics service tries them again every second); the summary counts the
failed writes (`record_write_errors`) and the lines dropped beyond the bound (`record_lines_dropped`).
"""

from __future__ import annotations

import json
import logging
from collections import deque
from pathlib import Path

import numpy as np

from dmpc.closed_loop import SimulationResult
from dmpc.exchange import Outcomes
from dmpc.formation import DT_S
from dmpc.scenarios import Scenario
from schemas.messages import AgentStats, RunControl, StepRecord
from services.common.runs import TRAJECTORY_HEADER, summary_dict

# A step line is written once this many later steps have come: an agent's statistics that lag the
# simulator's step record by up to this many steps (2 s at dt = 0.25 s, e.g. on a loaded machine) still
# land in their own step's line.
LAG_STEPS = 8
MAX_BACKLOG_BYTES = 64 * 1024 * 1024  # per file: what a full disk may keep waiting in memory

log = logging.getLogger(__name__)


class AppendFile:
    """A file written line by line that survives a full disk: unwritten bytes wait in memory, oldest first.

    Unbuffered, so no hidden buffer holds (and later repeats) half of a failed write: `write` returns True once
    everything given so far is on disk, False while some waits (ENOSPC, EDQUOT, EIO, or the file not yet created).
    """

    def __init__(self, path: Path, max_backlog: int = MAX_BACKLOG_BYTES):
        self.path, self.max_backlog = path, max_backlog
        self.raw = None
        self.backlog = bytearray()
        self.errors = 0  # writes (or opens) that failed
        self.dropped = 0  # lines refused because the backlog was full
        self.write("")  # creates the file now when it can: an empty record shows the run began

    def write(self, text: str) -> bool:
        data = text.encode()
        if len(self.backlog) + len(data) > self.max_backlog:
            self.dropped += 1
        else:
            self.backlog += data
        try:
            if self.raw is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.raw = open(self.path, "wb", buffering=0)
            while self.backlog:
                written = self.raw.write(self.backlog)
                del self.backlog[:written]
        except OSError as err:
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.warning("cannot write %s (%s); %d bytes wait in memory", self.path, err, len(self.backlog))
            return False
        return True

    def close(self) -> bool:
        """Returns True once everything is written and the file closed; False while some still waits (call again)."""
        if not self.write(""):
            return False
        if self.raw is not None:
            self.raw.close()
        return True


class RunRecord:
    """One run's files in `folder`; feed it the run's messages in arrival order."""

    def __init__(self, folder: Path, start: RunControl):
        self.folder, self.start = folder, start
        n = start.scenario.initial.shape[0]
        self.agents = n
        self.record = AppendFile(folder / "record.jsonl")
        self.trajectory = AppendFile(folder / "trajectory.csv")
        self.trajectory.write(",".join(TRAJECTORY_HEADER) + "\n")
        self.steps: list[StepRecord] = []
        self.latest: dict[int, AgentStats] = {}  # agent -> newest statistics
        self.by_step: dict[int, dict[int, AgentStats]] = {}
        self.events: list[dict] = []
        self.pending: deque[StepRecord] = deque()  # written LAG_STEPS steps later (their agent stats may lag)
        self.written = -1  # the last step t accounted for in record.jsonl (a step or a lost line)
        self.lost = 0
        self.unwritten: list[AppendFile] = []  # after finish: the files whose last bytes wait for space
        self._reported = (0, 0)  # (lost steps, failed writes) the service's counters have seen
        self._line({"type": "start", **start.model_dump(mode="json")})

    def _line(self, obj: dict) -> None:
        self.record.write(json.dumps(obj) + "\n")

    def unreported(self) -> tuple[int, int]:
        """Returns the lost steps and failed writes since the last call (what the service's counters have not seen)."""
        now = (self.lost, self.record.errors + self.trajectory.errors)
        new, self._reported = (now[0] - self._reported[0], now[1] - self._reported[1]), now
        return new

    def fits(self, msg: StepRecord | AgentStats | RunControl) -> bool:
        """Returns whether a valid message of this run is of its N robots (one of another N would break the record)."""
        n = self.agents
        match msg:
            case StepRecord():
                return len(msg.poses) == len(msg.inputs) == len(msg.values) == n and all(i < n for i in msg.missing)
            case AgentStats():
                return msg.agent < n
        return msg.final_poses is None or len(msg.final_poses) == n

    def agent_stats(self, stats: AgentStats) -> None:
        old = self.latest.get(stats.agent)
        if old is None or stats.t >= old.t:
            self.latest[stats.agent] = stats
        self.by_step.setdefault(stats.t, {})[stats.agent] = stats

    def step(self, record: StepRecord) -> None:
        self.pending.append(record)
        while len(self.pending) > LAG_STEPS:
            self._write_step(self.pending.popleft())
        self.steps.append(record)
        value = self.value_of(record)
        rows = []
        for i in range(self.agents):
            numbers = (*record.poses[i], *record.inputs[i], value)
            rows.append(",".join([str(record.t), f"{record.t * DT_S:.2f}", str(i), *(f"{x:.17g}" for x in numbers)]))
        self.trajectory.write("\n".join(rows) + "\n")

    def value_of(self, record: StepRecord) -> float:
        # The value function of the step as `dmpc simulate` logs it: agent 0's, else the first one reported.
        reported = [i for i in range(self.agents) if i not in record.missing]
        return float(record.values[reported[0]]) if reported else float("nan")

    def _mark_lost(self, until: int, cause: str) -> None:
        """Writes a `lost` line for every step after the last one accounted for, up to `until` (excluded) and never
        beyond the run's planned steps (a step number or count from a hostile message must not make it write more)."""
        for t in range(self.written + 1, min(until, self.start.steps)):
            self._line({"type": "lost", "t": t, "time_s": t * DT_S, "cause": cause})
            self.lost += 1
        self.written = max(self.written, until - 1)

    def _write_step(self, record: StepRecord) -> None:
        if record.t <= self.written:  # a duplicate or a step older than one already written: keep the first
            return
        self._mark_lost(record.t, "not received (the bus lost it: router or link down)")
        self.written = record.t
        stats = self.by_step.pop(record.t, {})
        self._line({"type": "step", "t": record.t, "time_s": record.time_s, "missing": record.missing,
                    "value_function": self.value_of(record),
                    "agents": {str(i): s.model_dump(mode="json", exclude={"kind"}) for i, s in sorted(stats.items())}})

    def event(self, what: str, **details) -> None:
        entry = {"type": "event", "event": what, **details}
        self.events.append(entry)
        self._line(entry)

    def finish(self, stop: RunControl | None) -> dict:
        """Writes the last step, the summary line and summary.json; returns the summary."""
        while self.pending:
            self._write_step(self.pending.popleft())
        if stop is not None:  # the simulator's count of the steps it made: the rest never came
            self._mark_lost(stop.steps_done, "not received (the bus lost it: router or link down)")
        summary = self.summary(stop)
        self._line({"type": "summary", **summary})
        summary_file = AppendFile(self.folder / "summary.json")
        summary_file.write(json.dumps(summary, indent=2) + "\n")
        self.unwritten = [f for f in (self.record, self.trajectory, summary_file) if not f.close()]
        return summary

    def summary(self, stop: RunControl | None) -> dict:
        """Returns the summary object with the keys of `dmpc simulate` plus what happened in the swarm."""
        start, n = self.start, self.agents
        sc = start.scenario
        scenario = Scenario(np.array(sc.initial), np.array(sc.goal), np.array(sc.formation))
        outcomes = Outcomes.zeros(n)
        for i, s in self.latest.items():
            outcomes.expected[i], outcomes.in_time[i] = s.expected, s.in_time
            outcomes.late[i], outcomes.invalid[i] = s.late, s.invalid
        outcomes.republished = sum(s.republished for s in self.latest.values())
        poses = np.array([r.poses for r in self.steps]).reshape(-1, n, 3)
        inputs = np.array([r.inputs for r in self.steps]).reshape(-1, n, 2)
        values = np.array([self.value_of(r) for r in self.steps])
        if stop is not None and stop.final_poses is not None:
            final = np.array(stop.final_poses)
        else:
            final = poses[-1] if len(poses) else np.array(sc.initial)
        ended = max((s.sent_s for s in self.latest.values()), default=start.started_s)
        wall = max(ended - start.started_s, 0.0)
        result = SimulationResult(scenario, start.horizon, start.iterations, start.codec, poses, inputs, values,
                                  final, outcomes, wall)
        plan_bytes = max((s.plan_bytes for s in self.latest.values()), default=None)
        return summary_dict(result, {
            "plan_bytes": plan_bytes, "mode": start.mode, "run_id": start.run_id, "steps_lost": self.lost,
            "steps_planned": start.steps,
            "record_write_errors": self.record.errors + self.trajectory.errors,
            "record_lines_dropped": self.record.dropped + self.trajectory.dropped,
            "reason": stop.reason if stop else "no stop message (simulator gone)",
            "lost_agents": stop.lost if stop else sorted({e["agent"] for e in self.events
                                                          if e["event"] == "agent_lost"}),
            "late_per_agent": [int(x) for x in outcomes.late],
            "stale_per_agent": [self.latest[i].stale if i in self.latest else 0 for i in range(n)],
            "invalid_per_agent": [int(x) for x in outcomes.invalid],
            "invalid_other_per_agent": [self.latest[i].invalid_other if i in self.latest else 0 for i in range(n)],
            "codec_version_per_agent": [self.latest[i].codec_version if i in self.latest else None for i in range(n)],
            "events": self.events,
        })
