"""One DMPC agent process: the step code of `dmpc simulate`, with Zenoh as the channel.

    dmpc agent --agent-id 0 --agents 3 --connect tcp/127.0.0.1:7447 --no-multicast-scouting
    python -m services.agent --help

Per time step (state t from the simulator), p_bar times: propose -> encode (batch 1) -> publish
plan/<i> -> wait for the peers' plans -> decode each (batch 1) -> best information (`Inbox`) ->
combine; then publish input/<i> and stats/<i>. Timing (from the run message):
- sync: wait until every live peer's plan of iteration p is there, or `sync_timeout_s`.
- realtime: iteration p of step t ends at tick + (p + 1) (dt - guard) / p_bar; at half of that
  budget, if a plan is missing, republish the own plan once; at the deadline go on with what is there.
Zenoh callbacks only queue the samples (services.node); decoding and solving happen on the main thread.
"""

from __future__ import annotations

import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from dmpc.agent import Agent, SolverConfig
from dmpc.codec import Codec, CodecError, make_codec
from dmpc.formation import InputBox
from dmpc.onnx_codec import default_models_dir
from dmpc.problem import FormationProblem
from schemas import keys, wire
from schemas.messages import AgentStats, Input, Plan, RunControl, State
from services.agent import telemetry as tm
from services.agent.config import AgentConfig
from services.agent.inbox import OUTCOMES, Inbox
from services.node import Event, Node, Presence, Received
from services.settings import log_dropped, run_cli, service_session

BOX_SLACK = 2.0  # a decoded plan beyond twice the input box is hostile, not a codec error
MAX_RUN_QUERIES = 100  # states of unknown runs we ask the simulator about (bounded: states can be forged)


@dataclass
class StepTimes:
    """Seconds spent in one time step, summed over its iterations."""

    iteration_s: list[float] = field(default_factory=list)
    solve_s: float = 0.0
    encode_s: float = 0.0
    decode_s: float = 0.0


class CodecRefused(Exception):
    """No codec bundle signed by the swarm's key: the agent cannot run (exit code 2)."""


def load_codec(config: AgentConfig, session: zenoh.Session, log) -> Codec:
    """Returns the codec: the bundle from dmpc/<swarm>/codec/<name> if served, else the local models/.

    With --codec-public-key, a bundle (served or local) must carry the swarm's signature of its manifest;
    a refused one is counted (dmpc_codec_bundles_refused_total) and logged, and with none left CodecRefused."""
    from schemas.codec import SIGNATURE_FILE, BundleError, verify_manifest

    local = Path(config.models) if config.models else None
    public_key = config.codec_public_key.read_bytes() if config.codec_public_key else None
    ids = (config.swarm, config.codec, str(config.agent_id))
    if config.codec != "none" and config.codec_query_timeout_s > 0:
        try:
            fetched = _fetch_codec(config, session, public_key)
            if fetched is not None:
                log.info("codec %s fetched from %s%s", config.codec, keys.codec_key(config.swarm, config.codec),
                         ", signature verified" if public_key else "")
                return fetched
        except BundleError as err:
            tm.CODEC_BUNDLES_REFUSED.labels(*ids, "served").inc()
            log.warning("codec %s from the queryable refused (%s); trying local models", config.codec, err)
        except (CodecError, ImportError, ValueError, OSError) as err:
            log.warning("codec %s from the queryable unusable (%s); using local models", config.codec, err)
    folder = (local or default_models_dir()) / config.codec
    if public_key is not None and (folder / "manifest.json").exists():  # a learned codec's files: check them
        sig = folder / SIGNATURE_FILE
        try:
            verify_manifest((folder / "manifest.json").read_text(), sig.read_bytes() if sig.exists() else b"", public_key)
        except BundleError as err:
            tm.CODEC_BUNDLES_REFUSED.labels(*ids, "local").inc()
            raise CodecRefused(f"codec {config.codec}: local bundle {folder} refused ({err}); sign it with "
                               "`dmpc secure sign-codecs` or serve a signed one") from None
    elif public_key is None and (folder / "manifest.json").exists():
        log.warning("codec %s: bundle signatures not checked (no --codec-public-key)", config.codec)
    return make_codec(config.codec, InputBox(), local)


def _fetch_codec(config: AgentConfig, session: zenoh.Session, public_key: bytes | None) -> Codec | None:
    """Returns the codec of the first bundle the codec server answers with (verified, given the key), or None."""
    from schemas.codec import unpack_bundle

    for reply in session.get(keys.codec_key(config.swarm, config.codec), timeout=config.codec_query_timeout_s):
        if reply.ok is None:
            continue
        root = Path(tempfile.mkdtemp(prefix="dmpc-codec-"))
        (root / config.codec).mkdir()
        unpack_bundle(reply.ok.payload.to_bytes(), root / config.codec, public_key)
        return make_codec(config.codec, InputBox(), root)
    return None


class AgentNode(Node):
    """Agent `config.agent_id` on one Zenoh session; `serve()` plays runs until stopped."""

    def __init__(self, config: AgentConfig, session: zenoh.Session, codec: Codec, log):
        super().__init__(session)
        self.config, self.codec, self.log = config, codec, log
        self.index, self.agents, self.horizon = config.agent_id, config.agents, config.horizon
        self.problem = FormationProblem(self.agents, self.horizon, box=InputBox())
        self.ids = (config.swarm, config.codec, str(self.index))  # telemetry.IDS
        tm.declare(self.ids, [j for j in range(self.agents) if j != self.index], OUTCOMES)
        self.metric = tm.bound(self.ids)
        self.stopping = threading.Event()
        self.alive: set[int] = set()
        self.latent_dtype = np.dtype(codec.latent_dtype).newbyteorder("<")
        self.latent_size = codec.latent_size(self.horizon)
        self.inbox = Inbox(self.index, self.agents, self.horizon)
        self.reported: Counter[tuple[int | str, str]] = Counter()  # outcomes already on Prometheus
        self.run: RunControl | None = None
        self.next_state: State | None = None
        self.stop_seen = False
        self.step_times = StepTimes()
        self.sent = self.republished = self.invalid_other = 0
        self.run_cpu_s = 0.0  # process CPU when the run began
        self.asked: set[str] = set()  # run ids already queried
        self.to_ask: list[str] = []  # states of runs never heard of: asked between steps, never inside a handler
        swarm = config.swarm
        # realtime: a plan that cannot leave now is worthless later (drop); sync: every plan must arrive.
        self.plan_pubs = {
            "realtime": session.declare_publisher(keys.plan_key(swarm, self.index), express=True,
                                                  congestion_control=zenoh.CongestionControl.DROP),
            "sync": session.declare_publisher(keys.plan_key(swarm, self.index), express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK),
        }
        self.input_pub = session.declare_publisher(keys.input_key(swarm, self.index),
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
        self.stats_pub = session.declare_publisher(keys.stats_key(swarm, self.index))
        self.subscribe("plan", keys.plan_key(swarm), remote_only=True)  # not our own plans back
        self.subscribe("state", keys.state_key(swarm))
        self.subscribe("run", keys.run_key(swarm))
        self.watch_alive(keys.alive_key(swarm, "agent"))

    # --- events, on the main thread (services.node.Node.wait) ---
    def overflow(self, topic: str) -> None:
        tm.INVALID_MESSAGES.labels(*self.ids, "overflow").inc()

    def handle(self, event: Event) -> None:
        if isinstance(event, Presence):
            if event.role == "agent" and event.ident.isdigit():
                (self.alive.add if event.alive else self.alive.discard)(int(event.ident))
        elif event.topic == "plan":
            self._on_plan(event)
        elif event.topic == "state":
            self._on_state(event)
        elif event.topic == "run":
            try:
                self._receive_run(wire.decode(event.payload, RunControl))
            except wire.WireError as err:
                self._bad("run", err)

    def _bad(self, key: str, err: Exception) -> None:
        tm.INVALID_MESSAGES.labels(*self.ids, key).inc()
        self.invalid_other += 1
        log_dropped(self.log, key, err)

    def _on_plan(self, event: Received) -> None:
        peer = keys.agent_of(event.key)
        if peer == self.index:
            return  # our own publication (a remote_only subscriber should not see it)
        try:
            msg = wire.decode(event.payload, Plan)
            if msg.agent != peer:
                raise wire.WireError(f"agent id {msg.agent} does not match key {event.key}")
            if msg.agent >= self.agents:
                raise wire.WireError(f"agent id {msg.agent} outside the formation of {self.agents}")
            if msg.codec != self.codec.name:
                raise wire.WireError(f"codec {msg.codec!r}, expected {self.codec.name!r}")
        except wire.WireError as err:
            self.inbox.invalid(peer if self._peer_label(peer) != "unknown" else "unknown")
            log_dropped(self.log, "plan", err)
            return
        self._receive_plan(msg)

    def _on_state(self, event: Received) -> None:
        try:
            msg = wire.decode(event.payload, State)
        except wire.WireError as err:
            self._bad("state", err)
            return
        unknown = self.run is None or msg.run_id != self.run.run_id
        if unknown and msg.run_id not in self.asked and len(self.asked) < MAX_RUN_QUERIES:
            self.asked.add(msg.run_id)
            self.to_ask.append(msg.run_id)
        if self.run and msg.run_id == self.run.run_id and (self.next_state is None or msg.t > self.next_state.t):
            self.next_state = msg

    def _peer_label(self, peer: int | None) -> str:
        return str(peer) if peer is not None and 0 <= peer < self.agents and peer != self.index else "unknown"

    def _ask_runs(self) -> None:
        """Asks the simulator (`run` queryable) about the runs of states we saw but never heard of:
        we joined late or restarted. Called between steps, never from inside a handler."""
        while self.to_ask:
            run_id = self.to_ask.pop(0)
            for reply in self.session.get(keys.run_key(self.config.swarm), timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    msg = wire.decode(reply.ok.payload.to_bytes(), RunControl)
                except wire.WireError:
                    continue
                if msg.run_id == run_id:
                    self.log.info("joined run %s late", run_id)
                    self._receive_run(msg)

    def _receive_run(self, msg: RunControl) -> None:
        if msg.command == "stop":
            if self.run and msg.run_id == self.run.run_id:
                self.stop_seen = True
            return
        if self.run and msg.run_id == self.run.run_id:
            return
        problems = []
        if msg.scenario.initial.shape[0] != self.agents:
            problems.append(f"{msg.scenario.initial.shape[0]} agents, this agent has --agents {self.agents}")
        if msg.horizon != self.horizon:
            problems.append(f"horizon {msg.horizon}, this agent has --horizon {self.horizon}")
        if msg.codec != self.codec.name:
            problems.append(f"codec {msg.codec}, this agent runs {self.codec.name}")
        if problems:
            self.log.error("ignoring run %s: %s", msg.run_id, "; ".join(problems))
            return
        self.run, self.next_state, self.stop_seen = msg, None, False

    def _receive_plan(self, msg: Plan) -> None:
        started = time.perf_counter()
        plan = self._decode(msg.payload)
        elapsed = time.perf_counter() - started
        self.metric.decode_seconds.observe(elapsed)
        self.step_times.decode_s += elapsed
        if plan is None:
            self.inbox.invalid(msg.agent)
        else:
            self.inbox.offer(msg.agent, msg.t, msg.p, plan)

    def _report_outcomes(self) -> None:
        """Brings dmpc_plans_received_total up to the inbox's counts (in_time is only known at close)."""
        for (peer, outcome), n in self.inbox.counts.items():
            delta = n - self.reported[(peer, outcome)]
            if delta > 0:
                tm.PLANS_RECEIVED.labels(*self.ids, str(peer), outcome).inc(delta)
                self.reported[(peer, outcome)] = n

    def _decode(self, payload: bytes) -> np.ndarray | None:
        """Returns the plan (H, 2) a payload decodes to, or None if it is not a valid latent."""
        if len(payload) != self.latent_size * self.latent_dtype.itemsize:
            return None
        latents = np.frombuffer(payload, dtype=self.latent_dtype).reshape(1, self.latent_size)
        try:
            plan = self.codec.decode(latents, self.horizon)[0]
        except CodecError:
            return None
        if not np.all(np.isfinite(plan)) or np.any(np.abs(plan) > BOX_SLACK * self.problem.box.upper):
            return None
        return plan

    # --- the run ---
    def serve(self) -> int:
        """Plays runs until `runs` are done or the process is stopped; returns the exit code."""
        token = self.session.liveliness().declare_token(keys.alive_key(self.config.swarm, "agent", self.index))
        self.log.info("agent %d of %d alive (codec %s, H=%d)", self.index, self.agents, self.codec.name, self.horizon)
        done = 0
        try:
            while not self.stopping.is_set():
                self._ask_runs()
                if self.run is None or self.stop_seen:
                    self.wait(time.monotonic() + 0.2, lambda: bool(self.to_ask) or self.stopping.is_set())
                    continue
                run = self.run
                self.play(run)
                done += 1
                if self.run is run:  # else a new run came in meanwhile: play it next
                    self.run = None
                if self.config.runs and done >= self.config.runs:
                    break
        finally:
            token.undeclare()
        return 0

    def play(self, run: RunControl) -> None:
        """Plays one run: steps as the simulator's states come, until it stops."""
        solver = SolverConfig(iterations_per_step=run.iterations, direction=self.config.direction,
                              combination=self.config.combination,
                              policy=self.config.policy or getattr(self.codec, "default_policy", "sender-exact"))
        agent = Agent(self.index, self.problem, run.scenario.goal, run.scenario.formation, solver)
        self.inbox = Inbox(self.index, self.agents, self.horizon)
        self.reported = Counter()
        self.step_times = StepTimes()
        self.sent = self.republished = 0
        self.run_cpu_s = time.process_time()
        tm.INFO_RECEIVED.labels(*self.ids).set(1.0)
        tm.ITERATION_BUDGET_SECONDS.labels(*self.ids).set(run.dt_s / run.iterations)
        self.log.info("run %s: %s, %d steps, p_bar=%d, policy %s", run.run_id, run.mode, run.steps,
                      run.iterations, solver.policy)
        t_next = 0
        while not self.stopping.is_set() and not self.stop_seen and self.run is run:
            self._ask_runs()
            if self.next_state is None or self.next_state.t < t_next:
                self.next_state = None
                self.wait(time.monotonic() + 0.2, lambda: self.next_state is not None or self.stop_seen
                          or bool(self.to_ask) or self.stopping.is_set())
                continue
            state, self.next_state = self.next_state, None
            for _ in range(state.t - t_next):  # realtime: steps missed while busy; keep the warm start aligned
                agent.end_step()
            self.step(agent, state, run)
            agent.end_step()
            t_next = state.t + 1
        self.log.info("run %s over after step %d; info received %.3f; %.2f CPU s for %d iterations", run.run_id,
                      t_next - 1, self.inbox.info_received(), time.process_time() - self.run_cpu_s,
                      self.sent - self.republished)

    def step(self, agent: Agent, state: State, run: RunControl) -> None:
        """One time step: p_bar iterations of propose / exchange / combine, then the input and the stats."""
        realtime = run.mode == "realtime"
        budget_s = (run.dt_s - self.config.input_guard_s) / run.iterations
        # Deadlines on this host's monotonic clock, anchored at the simulator's tick (wall clock).
        tick = time.monotonic() - max(0.0, time.time() - state.sent_s)
        self.step_times = times = StepTimes()
        agent.begin_step(state.poses)
        t = state.t
        for p in range(run.iterations):
            if realtime and (self.next_state is not None or self.stop_seen):
                return  # a newer state is here: this step's input would come too late
            started = time.perf_counter()
            candidate = agent.propose()  # (H, 2)
            solved = time.perf_counter()
            latent = self.codec.encode(candidate[None])  # (1, L)
            payload = np.ascontiguousarray(latent, dtype=self.latent_dtype).tobytes()
            encoded = time.perf_counter()
            message = self._publish_plan(t, p, payload, republish=False)
            own = candidate
            if agent.config.policy == "consistent":
                rebuilt = self._decode(payload)
                own = rebuilt if rebuilt is not None else candidate
            if realtime:
                self._wait_realtime(t, p, tick + (p + 1) * budget_s, budget_s, message)
            else:
                self._wait_sync(t, p)
            combining = time.perf_counter()
            received = self.inbox.close(t, p)
            received[self.index] = own
            agent.combine(received)
            finished = time.perf_counter()
            times.solve_s += (solved - started) + (finished - combining)
            times.encode_s += encoded - solved
            times.iteration_s.append(finished - started)
            self.metric.solve_seconds.observe((solved - started) + (finished - combining))
            self.metric.encode_seconds.observe(encoded - solved)
            self.metric.iteration_seconds.observe(finished - started)
        if realtime and self.next_state is not None:
            return
        value = float(agent.value_function)
        now = time.time()
        self.input_pub.put(wire.encode(Input(agent=self.index, t=t, u=agent.applied_input(),
                                             value_function=value, sent_s=now)))
        self._publish_stats(t, value, times, len(wire.encode(message)))

    def _publish_plan(self, t: int, p: int, payload: bytes, republish: bool) -> Plan:
        message = Plan(agent=self.index, t=t, p=p, codec=self.codec.name, payload=payload,
                       republish=republish, sent_s=time.time())
        data = wire.encode(message)
        self.plan_pubs[self.run.mode if self.run else "sync"].put(data)
        self.sent += 1
        self.metric.plans_sent.inc()
        self.metric.plan_bytes.inc(len(data))
        self.metric.plan_message_bytes.set(len(data))
        if republish:
            self.republished += 1
            self.metric.plans_republished.inc()
        return message

    def _live_peers(self) -> list[int]:
        return [j for j in self.inbox.peers() if j in self.alive]

    def _over(self) -> bool:
        return self.stop_seen or self.stopping.is_set()

    def _wait_sync(self, t: int, p: int) -> None:
        """Until every live peer's plan of (t, p) is here, or sync_timeout_s."""
        deadline = time.monotonic() + self.config.sync_timeout_s
        while not self.wait(min(deadline, time.monotonic() + 0.2),
                            lambda: self._over() or not self.inbox.missing(t, p, self._live_peers())):
            if time.monotonic() >= deadline:  # (else: woke to look at the stop flag set by SIGTERM)
                self.log.warning("step %d iteration %d: no plan from %s after %.1f s", t, p,
                                 self.inbox.missing(t, p, self._live_peers()), self.config.sync_timeout_s)
                return

    def _wait_realtime(self, t: int, p: int, deadline: float, budget_s: float, message: Plan) -> None:
        """Until every peer's plan of (t, p) is here or the deadline; at half the budget, if one is missing,
        the own plan is republished once."""
        def done() -> bool:
            return self._over() or not self.inbox.missing(t, p)

        if not self.wait(deadline - budget_s / 2, done) and time.monotonic() < deadline:
            self._publish_plan(t, p, message.payload, republish=True)
            self.wait(deadline, done)

    def _publish_stats(self, t: int, value: float, times: StepTimes, plan_bytes: int) -> None:
        self._report_outcomes()
        inbox = self.inbox
        info = inbox.info_received()
        tm.INFO_RECEIVED.labels(*self.ids).set(info)
        tm.VALUE_FUNCTION.labels(*self.ids).set(value)
        tm.TIME_STEP.labels(*self.ids).set(t)
        stats = AgentStats(agent=self.index, t=t, value_function=value if np.isfinite(value) else 0.0,
                           expected=inbox.expected, in_time=inbox.total("in_time"), late=inbox.total("late"),
                           stale=inbox.total("stale"), invalid=inbox.total("invalid"), sent=self.sent,
                           republished=self.republished,
                           iteration_s=float(np.mean(times.iteration_s)) if times.iteration_s else 0.0,
                           solve_s=times.solve_s, encode_s=times.encode_s, decode_s=times.decode_s,
                           plan_bytes=plan_bytes, invalid_other=self.invalid_other,
                           cpu_s=time.process_time() - self.run_cpu_s, sent_s=time.time())
        self.stats_pub.put(wire.encode(stats))


def main(config: AgentConfig) -> int:
    """Runs one agent until its runs are done or SIGTERM / Ctrl-C; returns the exit code."""
    with service_session(config, f"agent-{config.agent_id}") as (session, log):
        try:
            codec = load_codec(config, session, log)
        except (CodecError, CodecRefused, OSError) as err:  # OSError: an unreadable --codec-public-key
            log.error("%s", err)
            return 2
        if not codec.supports(config.horizon):
            log.error("codec %s does not support horizon %d", codec.name, config.horizon)
            return 2
        node = AgentNode(config, session, codec, log)
        signal.signal(signal.SIGTERM, lambda *_: node.stopping.set())
        try:
            return node.serve()
        except KeyboardInterrupt:
            return 130


def cli(argv: list[str] | None = None) -> int:
    """`dmpc agent ...`: returns the exit code."""
    return run_cli(AgentConfig, main, argv, "dmpc agent")


if __name__ == "__main__":
    sys.exit(cli())
