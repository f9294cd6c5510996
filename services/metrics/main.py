"""The metrics service: swarm-wide Prometheus metrics, and the run record of every run as it goes.

    dmpc metrics --out runs/swarm --metrics-port 9100 --connect tcp/127.0.0.1:7447
    python -m services.metrics --help

Subscribes to `run`, `stats/*` and the liveliness tokens `alive/**`. Each run's record goes to
<out>/<run_id>/ (or <out>/ with --flat): see services/metrics/record.py. Malformed messages are
counted (`dmpc_swarm_invalid_messages_total`) and dropped. Zenoh callbacks only queue the samples
(services.common.node); decoding, validation and the records happen on the main thread, in `serve`.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

import zenoh
from prometheus_client import Counter, Gauge

from schemas import keys, wire
from schemas.messages import AgentStats, RunControl, StepRecord
from services.common.node import MAX_QUEUED, Event, Node, Presence, Received
from services.common.settings import log_dropped, run_cli, service_session
from services.metrics.config import MetricsConfig
from services.metrics.record import AppendFile, RunRecord

STATS_GRACE_S = 1.0  # after the stop message, wait this long for the agents' last statistics
RETRY_WRITES_S = 1.0  # a finished run's record that waits for disk space is tried again this often
STOP_POLL_S = 0.1  # serve looks at the stop flag and the grace periods at least this often

# Every metric has the labels `swarm` and `codec` (the current run's; "none" before the first run), so that two
# swarms on one Prometheus never sum together and a dashboard can select a codec.
IDS = ["swarm", "codec", "codec_version"]
SWARM_INFO_RECEIVED = Gauge("dmpc_swarm_info_received_ratio", "Plans used in time / plans expected, all agents", IDS)
SWARM_VALUE_FUNCTION = Gauge("dmpc_swarm_value_function", "Value function of the last step (agent 0's)", IDS)
SWARM_TIME_STEP = Gauge("dmpc_swarm_time_step", "Last time step t the simulator applied", IDS)
SWARM_AGENTS_ALIVE = Gauge("dmpc_swarm_agents_alive", "Agents with a liveliness token", IDS)
SWARM_INVALID = Counter("dmpc_swarm_invalid_messages_total", "Malformed messages dropped", [*IDS, "key"])
SWARM_RUNS = Counter("dmpc_swarm_runs_total", "Runs recorded, by how they ended", [*IDS, "reason"])
SWARM_AGENT_UP = Gauge("dmpc_swarm_agent_up", "1 while the agent's liveliness token is visible, 0 once it is gone "
                       "(agents of the last run and agents ever seen)", [*IDS, "agent"])
SWARM_STEPS_LOST = Counter("dmpc_swarm_steps_lost_total", "Steps the simulator made whose record never came (router or "
                           "link down), written as `lost` lines", IDS)
SWARM_RECORD_WRITE_ERRORS = Counter("dmpc_swarm_record_write_errors_total", "Writes of the run record that failed "
                                    "(full disk): the lines wait in memory", IDS)
SWARM_AGENT_MISSING_STEPS = Gauge("dmpc_swarm_agent_missing_steps", "Steps in a row, up to the last one, whose input "
                                  "from the agent did not come (0: it came)", [*IDS, "agent"])
GAUGES = (SWARM_INFO_RECEIVED, SWARM_VALUE_FUNCTION, SWARM_TIME_STEP, SWARM_AGENTS_ALIVE, SWARM_AGENT_UP,
          SWARM_AGENT_MISSING_STEPS)


class MetricsNode(Node):
    """Collects one swarm's statistics from a Zenoh session; `serve()` records runs until stopped."""

    def __init__(self, config: MetricsConfig, session: zenoh.Session, log, max_queued: int = MAX_QUEUED):
        super().__init__(session, max_queued)
        self.config, self.log = config, log
        self.stopping = threading.Event()
        self.alive: set[str] = set()
        self.record: RunRecord | None = None
        self.last_t = -1
        self.run_over = False
        self.stop_msg: RunControl | None = None  # the current run's stop message, once it came
        self.stop_at: float | None = None  # when the grace period for the last statistics ends
        # The previous run while its grace period lasts (record, stop message, deadline): Zenoh orders messages per
        # key only, so its last step record can arrive after the next run's start.
        self.closing: tuple[RunRecord, RunControl, float] | None = None
        self.done = 0  # runs recorded
        self.ids = (config.swarm, "none", "1")  # IDS: the current run's codec, and the newest version its agents use
        self.known: set[str] = set()  # agent ids of the last run and every agent ever alive
        self.folders_used: set[Path] = set()  # run folders this process has recorded into
        self.unwritten: list[AppendFile] = []  # files of finished runs whose last bytes wait for space (a full disk)
        self.missing_run: dict[int, int] = {}  # agent -> steps in a row of the current run without its input
        self.retry_at = 0.0
        SWARM_AGENTS_ALIVE.labels(*self.ids).set(0)
        self._zero_counters()
        swarm = config.swarm
        self.subscribe("run", keys.run_key(swarm))
        self.subscribe("stats", keys.stats_key(swarm))  # the agents' AgentStats and the simulator's StepRecord
        self.watch_alive(keys.alive_key(swarm, "agent"))

    # --- events, on the main thread (services.common.node.Node.wait) ---
    def overflow(self, topic: str) -> None:
        SWARM_INVALID.labels(*self.ids, "overflow").inc()

    def handle(self, event: Event) -> None:
        match event:
            case Presence(role="agent"):
                self._on_presence(event.ident, event.alive)
            case Received(topic="run" | "stats"):
                try:
                    msg = self._decode(event)
                except wire.WireError as err:
                    SWARM_INVALID.labels(*self.ids, event.topic).inc()
                    log_dropped(self.log, event.topic, err)
                    return
                self.receive(msg)

    @staticmethod
    def _decode(event: Received) -> RunControl | StepRecord | AgentStats:
        """Returns the message of a `run` or `stats/<who>` sample; raises WireError if it is malformed."""
        if event.topic == "run":
            return wire.decode(event.payload, RunControl)
        who = keys.last_segment(event.key)
        if who == "simulator":
            return wire.decode(event.payload, StepRecord)
        msg = wire.decode(event.payload, AgentStats)
        if str(msg.agent) != who:
            raise wire.WireError(f"agent id {msg.agent} does not match key {event.key}")
        return msg

    def receive(self, msg: RunControl | StepRecord | AgentStats) -> None:
        """Takes one valid message into the records (a stop message starts the grace period for the last statistics)."""
        match msg:
            case RunControl():
                self._on_run(msg)
            case StepRecord():
                self._on_step(msg)
            case AgentStats():
                self._on_agent_stats(msg)

    def _on_presence(self, ident: str, up: bool) -> None:
        rec = self.record
        if up:
            self.alive.add(ident)
            if rec:
                rec.event("agent_alive", agent=int(ident) if ident.isdigit() else ident, t=self.last_t)
        elif ident in self.alive:
            self.alive.discard(ident)
            if rec and not self.run_over:  # agents leave after the stop message: that is no loss
                rec.event("agent_lost", agent=int(ident) if ident.isdigit() else ident, t=self.last_t)
                self.log.warning("agent %s lost at step %d", ident, self.last_t)
        self._agents_up()

    def _on_run(self, msg: RunControl) -> None:
        rec = self.record
        if msg.command == "start" and (rec is None or rec.start.run_id != msg.run_id):
            if rec and self.stop_msg is not None:  # the previous run ended: keep it for its late statistics
                self._close_previous()
                self.closing = (rec, self.stop_msg, self.stop_at)
                self.record, self.stop_msg, self.stop_at = None, None, None
            elif rec:  # the next run begins without a stop message for this one: it ends now
                self._close_run()
            if self.config.runs and self.done + (self.closing is not None) >= self.config.runs:
                return
            self.known |= {str(i) for i in range(len(msg.scenario.formation))}
            self._relabel(msg.codec, "1")
            self._agents_up()
            folder = self._fresh_folder(self.config.out if self.config.flat else self.config.out / msg.run_id)
            self.record, self.last_t, self.run_over = RunRecord(folder, msg), -1, False
            self.missing_run = {}
            self.log.info("recording run %s into %s", msg.run_id, folder)
        elif msg.command == "stop" and rec and rec.start.run_id == msg.run_id and not self._misfit(rec, msg):
            self.run_over = True
            self.stop_msg, self.stop_at = msg, time.monotonic() + STATS_GRACE_S

    def _fresh_folder(self, folder: Path) -> Path:
        """Returns `folder`, or `<folder>.<k>` for the first free k if this process recorded into it already: a
        restarted simulator numbers its runs from <run id>-0 again, and its second soak-0 must not replace the
        first one's record (issue 28)."""
        chosen, k = folder, 0
        while chosen in self.folders_used or (k and chosen.exists()):
            k += 1
            chosen = folder.with_name(f"{folder.name}.{k}")
        if k:
            self.log.warning("run folder %s holds an earlier run of this id; recording into %s", folder, chosen)
        self.folders_used.add(chosen)
        return chosen

    def _on_step(self, step: StepRecord) -> None:
        rec = self.record
        if rec and step.run_id == rec.start.run_id:
            if self._misfit(rec, step):
                return
            rec.step(step)
            self._count(rec)
            if step.t > self.last_t:  # an agent silent on the bus while its liveliness token stays (a link down)
                for i in range(rec.agents):
                    self.missing_run[i] = self.missing_run.get(i, 0) + 1 if i in step.missing else 0
                    SWARM_AGENT_MISSING_STEPS.labels(*self.ids, str(i)).set(self.missing_run[i])
            self.last_t = step.t
            SWARM_TIME_STEP.labels(*self.ids).set(step.t)
            SWARM_VALUE_FUNCTION.labels(*self.ids).set(rec.value_of(step))
        elif self.closing and step.run_id == self.closing[0].start.run_id and not self._misfit(self.closing[0], step):
            self.closing[0].step(step)
            self._count(self.closing[0])

    def _count(self, rec: RunRecord) -> None:
        """Returns nothing; adds the record's new lost steps and failed writes to their counters."""
        lost, errors = rec.unreported()
        if lost:
            SWARM_STEPS_LOST.labels(*self.ids).inc(lost)
        if errors:
            SWARM_RECORD_WRITE_ERRORS.labels(*self.ids).inc(errors)

    def _on_agent_stats(self, stats: AgentStats) -> None:
        rec = self.record
        if rec and not self._misfit(rec, stats):
            rec.agent_stats(stats)
            version = str(max(s.codec_version for s in rec.latest.values()))
            if version != self.ids[2]:
                self._relabel(self.ids[1], version)
                self._agents_up()
            expected = sum(s.expected for s in rec.latest.values())
            in_time = sum(s.in_time for s in rec.latest.values())
            SWARM_INFO_RECEIVED.labels(*self.ids).set(in_time / expected if expected else 1.0)

    def _misfit(self, rec: RunRecord, msg: RunControl | StepRecord | AgentStats) -> bool:
        """Returns True, after counting it invalid, for a valid message that does not fit the run's N robots."""
        if rec.fits(msg):
            return False
        SWARM_INVALID.labels(*self.ids, "run" if isinstance(msg, RunControl) else "stats").inc()
        self.log.debug("dropped a %s message that does not fit the %d robots of run %s", msg.kind, rec.agents,
                       rec.start.run_id)
        return True

    def _relabel(self, codec: str, version: str) -> None:
        """Returns nothing; moves the swarm's gauges to the series of codec@version (the old series go; the caller
        sets the agents' series again)."""
        if (codec, version) == self.ids[1:]:
            return
        for gauge in GAUGES:
            gauge.clear()
        self.ids = (self.config.swarm, codec, version)
        self._zero_counters()

    def _zero_counters(self) -> None:
        """Returns nothing; makes the counters the alerts watch exist at 0 in the current series (new at each codec
        version): increase() sees no rise in a series whose first sample already holds it (issue 28's soak)."""
        SWARM_STEPS_LOST.labels(*self.ids)
        SWARM_RECORD_WRITE_ERRORS.labels(*self.ids)
        for reason in ("finished", "unfinished", "interrupted"):
            SWARM_RUNS.labels(*self.ids, reason)

    def _agents_up(self) -> None:
        """Returns nothing; sets the alive count and one up/down series per known agent."""
        SWARM_AGENTS_ALIVE.labels(*self.ids).set(len(self.alive))
        self.known |= self.alive
        for ident in self.known:
            SWARM_AGENT_UP.labels(*self.ids, ident).set(1 if ident in self.alive else 0)

    def _finish(self, record: RunRecord, stop: RunControl | None) -> dict:
        """Writes a run's summary (with its stop message, if one came); returns it."""
        summary = record.finish(stop)
        self._count(record)
        self.unwritten += record.unwritten
        SWARM_RUNS.labels(*self.ids, stop.reason if stop else "unfinished").inc()
        self.log.info("run %s recorded: %d steps, info received %.3f", summary["run_id"], summary["steps"],
                      summary["info_received"])
        self.done += 1
        return summary

    def _close_run(self) -> dict:
        """Writes the current run's summary; returns it."""
        summary = self._finish(self.record, self.stop_msg)
        self.record, self.stop_msg, self.stop_at = None, None, None
        return summary

    def _close_previous(self) -> None:
        """Writes the previous run's summary, if one is still in its grace period."""
        if self.closing:
            self._finish(*self.closing[:2])
            self.closing = None

    def serve(self) -> int:
        """Records runs until `runs` are done or the process is stopped; returns the exit code."""
        while not self.stopping.is_set():
            self.wait(self._next_deadline(), self._runs_done)
            now = time.monotonic()
            if self.closing and now >= self.closing[2]:
                self._close_previous()
            if self.stop_at is not None and now >= self.stop_at and self.record:
                self._close_run()
            if self.unwritten and now >= self.retry_at:  # finished runs' records that wait for disk space
                self.retry_at = now + RETRY_WRITES_S
                self.unwritten = [f for f in self.unwritten if not f.close()]
            if self._runs_done():
                return 0
        self.close_all()
        return 0

    def _next_deadline(self) -> float:
        """Returns the monotonic time serve must look up by: the first grace period's end, or STOP_POLL_S from now."""
        ends = [time.monotonic() + STOP_POLL_S]
        if self.closing:
            ends.append(self.closing[2])
        if self.stop_at is not None:
            ends.append(self.stop_at)
        return min(ends)

    def _runs_done(self) -> bool:
        return bool(self.config.runs) and self.done >= self.config.runs

    def close_all(self) -> None:
        """Writes the summaries of the runs still open (stopped in the middle of a run: keep what we have)."""
        self._close_previous()
        if self.record:
            self._close_run()
        self.unwritten = [f for f in self.unwritten if not f.close()]
        for f in self.unwritten:  # the disk is still full as the service stops: say what is lost
            self.log.error("%s: %d bytes never written (no space)", f.path, len(f.backlog))


def main(config: MetricsConfig) -> int:
    """Runs the metrics service; returns the exit code."""
    with service_session(config, "metrics") as (session, log):
        node = MetricsNode(config, session, log)
        signal.signal(signal.SIGTERM, lambda *_: node.stopping.set())
        token = session.liveliness().declare_token(keys.alive_key(config.swarm, "metrics", 0))
        try:
            return node.serve()
        except KeyboardInterrupt:
            node.close_all()
            return 130
        finally:
            token.undeclare()


def cli(argv: list[str] | None = None) -> int:
    """`dmpc metrics ...`: returns the exit code."""
    return run_cli(MetricsConfig, main, argv, "dmpc metrics")


if __name__ == "__main__":
    sys.exit(cli())
