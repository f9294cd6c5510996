"""One DMPC agent process: the step code of `dmpc simulate`, with Zenoh as the channel.

    dmpc agent --agent-id 0 --agents 3 --connect tcp/127.0.0.1:7447 --no-multicast-scouting
    python -m services.agent --help

Per time step (state t from the simulator), p_bar times: propose -> encode (batch 1) -> publish
plan/<i> -> wait for the peers' plans -> decode them (one codec call for all the plans of a wait) ->
best information (`Inbox`) -> combine; then publish input/<i> and stats/<i>. Timing (from the run message):
- sync: wait until every live peer's plan of iteration p is there, or `sync_timeout_s`.
- realtime: iteration p of step t ends at tick + (p + 1) (dt - guard) / p_bar; at half of that
  budget, if a plan is missing, republish the own plan once; at the deadline go on with what is there.
Zenoh callbacks only queue the samples (services.common.node); decoding and solving happen on the main thread.
A plan message is validated when it is handled and its payload decoded when the wait ends, with every
other payload of that wait in one batch (a batch size is used only once it has decoded bit for bit as
one at a time, so the numbers are those of `dmpc simulate`). Before it announces itself the agent plays
one throwaway iteration (`warm_up`), and its Zenoh runtimes share one thread (`ZENOH_RUNTIME`).

Why one module of about 560 lines: `AgentNode` is one state machine. The run, its steps and iterations, the
waits, the batched decoding and the codec switch at a run boundary share its state, and a step reads best top
to bottom. What stands alone is beside it: where the codec comes from (codec.py), best information (inbox.py)
and the metrics (telemetry.py).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from dmpc.agent import Agent, SolverConfig
from dmpc.codec import Codec, CodecError
from dmpc.formation import InputBox
from dmpc.problem import FormationProblem, warm_up
from schemas import keys, wire
from schemas.codec import BundleError, CodecVersion, PlanSample
from schemas.messages import AgentStats, Input, RunControl, State
from services.agent import telemetry as tm
from services.agent.codec import CodecRefused, codec_version, fetch_codec, load_codec, unfit
from services.agent.config import AgentConfig
from services.agent.inbox import OUTCOMES, Inbox
from services.common.node import Event, Node, Presence, Received
from services.common.settings import log_dropped, run_cli, service_session

BOX_SLACK = 2.0  # a decoded plan beyond twice the input box is hostile, not a codec error
MAX_RUN_QUERIES = 100  # states of unknown runs we ask the simulator about (bounded: states can be forged)
# Zenoh's runtimes (RON, see the zenoh-runtime crate) handed over to one with one worker: two threads instead
# of six. An agent sends and receives a few small messages per iteration, and on a shared CPU every thread
# woken costs more than it carries (tools/bench/agent.py: 6 % less CPU per iteration, info received no
# lower). A ZENOH_RUNTIME of the environment wins.
ZENOH_RUNTIME = "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"
MAX_UNDECODED = 64  # plans held for one batched decode; a flood is decoded (and counted) as it comes


@dataclass
class StepTimes:
    """Seconds spent in one time step, summed over its iterations."""

    iteration_s: list[float] = field(default_factory=list)
    solve_s: float = 0.0
    encode_s: float = 0.0
    decode_s: float = 0.0


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Returns whether two decoded plans (or refusals, None) are equal bit for bit."""
    return (a is None and b is None) or (a is not None and b is not None and a.tobytes() == b.tobytes())


class AgentNode(Node):
    """Agent `config.agent_id` on one Zenoh session; `serve()` plays runs until stopped."""

    def __init__(self, config: AgentConfig, session: zenoh.Session, codec: Codec, log):
        super().__init__(session)
        self.config, self.codec, self.log = config, codec, log
        self.index, self.agents, self.horizon = config.agent_id, config.agents, config.horizon
        self.problem = FormationProblem(self.agents, self.horizon, box=InputBox())
        self.codec_name, self.pinned = keys.codec_ref(config.codec)  # `shred@2` pins version 2
        self.public_key = config.codec_public_key.read_bytes() if config.codec_public_key else None
        self.ids = (config.swarm, self.codec_name, str(self.index))  # telemetry.IDS
        tm.declare(self.ids, [j for j in range(self.agents) if j != self.index], OUTCOMES)
        self.metric = tm.bound(self.ids)
        self.stopping = threading.Event()
        self.alive: set[int] = set()
        self.plan_bound = BOX_SLACK * self.problem.box.upper  # (2,)
        self.inbox = Inbox(self.index, self.agents, self.horizon)
        self.received: list[wire.PlanFields] = []  # valid plan messages whose payloads are not decoded yet, in arrival order
        self._use(codec)
        self.announced = self.codec_version  # the newest version the codec server announced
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
        self.sample_pub = session.declare_publisher(keys.sample_key(swarm, self.index)) if config.sample_every else None
        if self.codec_name != "none" and self.pinned is None:  # newer versions are fetched between runs
            self.subscribe("codec_version", keys.codec_version_key(swarm, self.codec_name))
        self.subscribe("plan", keys.plan_key(swarm), remote_only=True)  # not our own plans back
        self.plan_keys = {keys.plan_key(swarm, j): j for j in range(self.agents)}  # key -> agent, looked up once
        self.subscribe("state", keys.state_key(swarm))
        self.subscribe("run", keys.run_key(swarm))
        self.watch_alive(keys.alive_key(swarm, "agent"))

    # --- events, on the main thread (services.common.node.Node.wait) ---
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
        elif event.topic == "codec_version":
            try:
                announced = wire.decode(event.payload, CodecVersion)
            except wire.WireError as err:
                self._bad("codec_version", err)
                return
            if announced.name == self.codec_name and announced.version > self.announced:
                self.announced = announced.version
                self.log.info("codec %s@%d announced; fetched before the next run", announced.name, announced.version)

    def _bad(self, key: str, err: Exception) -> None:
        tm.INVALID_MESSAGES.labels(*self.ids, key).inc()
        self.invalid_other += 1
        log_dropped(self.log, key, err)

    def _on_plan(self, event: Received) -> None:
        peer = self.plan_keys.get(event.key)
        if peer is None:
            peer = keys.agent_of(event.key)
        if peer == self.index:
            return  # our own publication (a remote_only subscriber should not see it)
        try:
            msg = wire.decode_plan(event.payload)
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
        self.received.append(msg)  # decoded when the wait ends (`wait`), with the others that came meanwhile
        if len(self.received) >= MAX_UNDECODED:
            self._decode_received()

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

    def wait(self, until: float, done: Callable[[], bool] = lambda: False) -> bool:
        """Node.wait, then the plans it received decoded and offered to the inbox; returns done() after that.

        While waiting, a plan not decoded yet counts as arrived (`_missing`); one that then decodes to
        nothing valid is missing again, and the wait goes on until the deadline."""
        while True:
            held = super().wait(until, done)
            if not self.received:
                return held
            self._decode_received()
            if done() or time.monotonic() >= until:
                return done()

    def _decode_received(self) -> None:
        """Decodes the payloads of the plans received since the last call (one codec call), then offers them
        to the inbox in the order they came."""
        messages, self.received = self.received, []
        started = time.perf_counter()
        plans = self._decode_all([msg.payload for msg in messages])
        elapsed = time.perf_counter() - started
        for _ in messages:
            self.metric.decode_seconds.observe(elapsed / len(messages))
        self.step_times.decode_s += elapsed
        for msg, plan in zip(messages, plans, strict=True):
            if plan is None:
                self.inbox.invalid(msg.agent)
            else:
                self.inbox.offer(msg.agent, msg.t, msg.p, plan)

    def _missing(self, t: int, p: int, peers: list[int] | None = None) -> list[int]:
        """Returns the peers (of `peers`, default all) with no plan of (t, p) in the inbox or waiting to be decoded."""
        missing = self.inbox.missing(t, p, peers)
        if missing and self.received:
            queued = {msg.agent for msg in self.received if msg.t == t and msg.p == p}
            missing = [j for j in missing if j not in queued]
        return missing

    def _report_outcomes(self) -> None:
        """Brings dmpc_plans_received_total up to the inbox's counts (in_time is only known at close)."""
        for (peer, outcome), n in self.inbox.counts.items():
            delta = n - self.reported[(peer, outcome)]
            if delta > 0:
                tm.PLANS_RECEIVED.labels(*self.ids, str(peer), outcome).inc(delta)
                self.reported[(peer, outcome)] = n

    def _decode(self, payload: bytes) -> np.ndarray | None:
        """Returns the plan (H, 2) a payload decodes to, or None if it is not a valid latent."""
        return self._decode_all([payload])[0]

    def _decode_all(self, payloads: list[bytes]) -> list[np.ndarray | None]:
        """Returns the plan (H, 2) each payload decodes to, None where it is not a valid latent."""
        plans: list[np.ndarray | None] = [None] * len(payloads)
        rows = [k for k, b in enumerate(payloads) if len(b) == self.latent_size * self.latent_dtype.itemsize]
        if not rows:
            return plans
        latents = np.frombuffer(b"".join(payloads[k] for k in rows), dtype=self.latent_dtype)
        for k, plan in zip(rows, self._decode_latents(latents.reshape(len(rows), self.latent_size)), strict=True):
            plans[k] = plan
        return plans

    def _decode_latents(self, latents: np.ndarray) -> list[np.ndarray | None]:
        """Returns the plans of latents (B, L), None for each invalid one: in one codec call where that
        batch size decodes bit for bit as one at a time (checked on its first batch), else one at a time."""
        size = len(latents)
        if size == 1 or self.batch_exact.get(size) is False:
            return [self._decode_one(z) for z in latents]
        try:
            batch = self.codec.decode(latents, self.horizon)  # (B, H, 2)
        except CodecError:  # one of them is invalid: find which, one at a time
            return [self._decode_one(z) for z in latents]
        inside = np.abs(batch) <= self.plan_bound  # (B, H, 2); NaN and Inf fail too
        plans = list(batch) if inside.all() else [plan if ok else None
                                                  for plan, ok in zip(batch, inside.all(axis=(1, 2)), strict=True)]
        if size not in self.batch_exact:
            alone = [self._decode_one(z) for z in latents]
            self.batch_exact[size] = all(_same(a, b) for a, b in zip(alone, plans, strict=True))
            return alone
        return plans

    def _decode_one(self, latent: np.ndarray) -> np.ndarray | None:
        """Returns the plan (H, 2) of one latent (L,), or None if it is invalid or beyond the input box."""
        try:
            plan = self.codec.decode(latent[None], self.horizon)[0]
        except CodecError:
            return None
        return plan if (np.abs(plan) <= self.plan_bound).all() else None  # NaN and Inf fail too

    # --- the run ---
    def warm_up(self) -> None:
        """Plays one iteration of a throwaway agent: kernels loaded (compiled the first time), codec sessions
        and every batch size of the peers' plans run once, so that the first step of a run costs (and takes)
        what every other step does."""
        warm_up(self.agents, self.horizon, agent_only=True)
        formation = np.column_stack([np.arange(self.agents) - (self.agents - 1) / 2, np.zeros(self.agents)])
        agent = Agent(self.index, self.problem, np.zeros(3), formation,
                      SolverConfig(direction=self.config.direction, combination=self.config.combination))
        agent.begin_step(np.column_stack([formation - 3.0, np.zeros(self.agents)]))
        candidate = agent.propose()
        plans = candidate[None] * np.linspace(1.0, -1.0, self.agents - 1)[:, None, None]  # (N - 1, H, 2), distinct
        payloads = [np.ascontiguousarray(self.codec.encode(plan[None]), dtype=self.latent_dtype).tobytes()
                    for plan in plans]
        for size in range(1, len(payloads) + 1):
            self._decode_all(payloads[:size])
        agent.combine({self.index: candidate})

    def _update_codec(self) -> None:
        """Between runs: switches to the newest announced version of the codec, if it fetches and checks out."""
        if self.announced <= self.codec_version:
            return
        try:
            codec = fetch_codec(self.session, self.config.swarm, self.codec_name, self.announced,
                                max(self.config.codec_query_timeout_s, 1.0), self.public_key)
            problem = "the codec server did not answer" if codec is None else unfit(codec, self.horizon)
            if problem:
                raise CodecError(problem)
        except BundleError as err:
            tm.CODEC_BUNDLES_REFUSED.labels(*self.ids, "served").inc()
            self.log.warning("codec %s@%d refused (%s); staying on version %d", self.codec_name, self.announced, err,
                             self.codec_version)
            self.announced = self.codec_version
            return
        except (CodecError, ValueError, OSError) as err:
            self.log.warning("codec %s@%d unusable (%s); staying on version %d", self.codec_name, self.announced, err,
                             self.codec_version)
            self.announced = self.codec_version
            return
        self._use(codec)
        self.warm_up()
        self.log.info("codec %s@%d in use from this run on", self.codec_name, self.codec_version)

    def _use(self, codec: Codec) -> None:
        """Takes a codec into use (at start, or between runs): its version, latent layout, no batch size checked."""
        self.codec, self.codec_version = codec, codec_version(codec)
        self.latent_dtype = np.dtype(codec.latent_dtype).newbyteorder("<")
        self.latent_size = codec.latent_size(self.horizon)
        self.batch_exact: dict[int, bool] = {}  # batch size -> decoding that many at once equals one at a time

    def _publish_sample(self, run: RunControl, t: int, p: int, plan: np.ndarray) -> None:
        """Publishes one raw plan for the live codec trainer (sample/<i>)."""
        sample = PlanSample(run_id=run.run_id, agent=self.index, agents=self.agents, t=t, p=p,
                            codec=f"{self.codec_name}@{self.codec_version}", plant=run.plant,
                            plan=np.ascontiguousarray(plan, dtype="<f8").tobytes(), sent_s=time.time())
        self.sample_pub.put(wire.encode(sample))

    def serve(self) -> int:
        """Plays runs until `runs` are done or the process is stopped; returns the exit code."""
        self.warm_up()  # before announcing this agent: a run starts only when every agent is ready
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
                self._update_codec()  # at a run boundary only, never mid-run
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
            data = self._publish_plan(t, p, payload, republish=False)
            if self.sample_pub is not None and self.sent % self.config.sample_every == 0:
                self._publish_sample(run, t, p, candidate)
            own = candidate
            if agent.config.policy == "consistent":
                rebuilt = self._decode(payload)
                own = rebuilt if rebuilt is not None else candidate
            if realtime:
                self._wait_realtime(t, p, tick + (p + 1) * budget_s, budget_s, payload)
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
        self._publish_stats(t, value, times, len(data))

    def _publish_plan(self, t: int, p: int, payload: bytes, republish: bool) -> bytes:
        """Publishes the own plan of iteration (t, p); returns the message's wire bytes."""
        data = wire.encode_plan(wire.PlanFields(self.index, t, p, self.codec.name, payload, republish, time.time()))
        self.plan_pubs[self.run.mode if self.run else "sync"].put(data)
        self.sent += 1
        self.metric.plans_sent.inc()
        self.metric.plan_bytes.inc(len(data))
        self.metric.plan_message_bytes.set(len(data))
        if republish:
            self.republished += 1
            self.metric.plans_republished.inc()
        return data

    def _live_peers(self) -> list[int]:
        return [j for j in self.inbox.peers() if j in self.alive]

    def _over(self) -> bool:
        return self.stop_seen or self.stopping.is_set()

    def _wait_sync(self, t: int, p: int) -> None:
        """Until every live peer's plan of (t, p) is here, or sync_timeout_s."""
        deadline = time.monotonic() + self.config.sync_timeout_s
        while not self.wait(min(deadline, time.monotonic() + 0.2),
                            lambda: self._over() or not self._missing(t, p, self._live_peers())):
            if time.monotonic() >= deadline:  # (else: woke to look at the stop flag set by SIGTERM)
                self.log.warning("step %d iteration %d: no plan from %s after %.1f s", t, p,
                                 self.inbox.missing(t, p, self._live_peers()), self.config.sync_timeout_s)
                return

    def _wait_realtime(self, t: int, p: int, deadline: float, budget_s: float, payload: bytes) -> None:
        """Until every peer's plan of (t, p) is here or the deadline; at half the budget, if one is missing,
        the own plan is republished once."""
        def done() -> bool:
            return self._over() or not self._missing(t, p)

        if not self.wait(deadline - budget_s / 2, done) and time.monotonic() < deadline:
            self._publish_plan(t, p, payload, republish=True)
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
                           cpu_s=time.process_time() - self.run_cpu_s, codec_version=self.codec_version,
                           sent_s=time.time())
        self.stats_pub.put(wire.encode(stats))


def main(config: AgentConfig) -> int:
    """Runs one agent until its runs are done or SIGTERM / Ctrl-C; returns the exit code."""
    with service_session(config, f"agent-{config.agent_id}") as (session, log):
        try:
            codec = load_codec(config, session, log)
        except (CodecError, CodecRefused, BundleError, OSError) as err:  # OSError: an unreadable --codec-public-key
            log.error("%s", err)
            return 2
        problem = unfit(codec, config.horizon)
        if problem:
            log.error("%s", problem)
            return 2
        node = AgentNode(config, session, codec, log)
        signal.signal(signal.SIGTERM, lambda *_: node.stopping.set())
        try:
            return node.serve()
        except KeyboardInterrupt:
            return 130


def cli(argv: list[str] | None = None) -> int:
    """`dmpc agent ...`: returns the exit code."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)  # the process's Zenoh runtimes start with its session
    return run_cli(AgentConfig, main, argv, "dmpc agent")


if __name__ == "__main__":
    sys.exit(cli())
