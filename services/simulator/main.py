"""The plant simulator process: integrates the robots and publishes their poses, one step per input round.

    dmpc simulator --agents 3 --duration-s 10 --timing sync --connect tcp/127.0.0.1:7447
    python -m services.simulator --help

Waits until every agent is alive (liveliness `alive/agent/<i>`), publishes the run (scenario,
horizon, p_bar, codec, timing) on `run`, then per step t: publishes `state`, collects `input/<i>`,
applies them to the plant and publishes the step record on `stats/simulator`. Timing:
- sync: the step ends when every live agent's input of step t is there (the state is resent
  every `RESEND_S` while waiting, `sync_timeout_s` at most).
- realtime: a tick every dt on the wall clock; an agent whose input missed the tick keeps its
  previous input (zero before the first), an agent that vanished gets zero.
Zenoh callbacks only queue the samples (services.common.node); inputs are decoded and checked on the main
thread, and a malformed one is counted (`invalid_inputs`) and dropped. With `--plant ros2` the robots are real, on
ROS 2 (services/simulator/ros2_plant.py): a robot whose pose goes stale ends the run, every robot commanded zero.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from dmpc.formation import DT_S
from dmpc.plant import make_plant
from dmpc.scenarios import make_scenario
from schemas import keys, wire
from schemas.messages import Input, RunControl, ScenarioModel, State, StepRecord
from services.common.node import MAX_QUEUED, Event, Node, Presence, Received
from services.common.settings import log_dropped, run_cli, service_session
from services.simulator.config import SimulatorConfig
from services.simulator.ros2_plant import PoseStale, Ros2Plant, predicted

RESEND_S = 2.0
SETTLE_S = 0.3  # between the run message and the first state, so every agent has set up the run
STOP_POLL_S = 0.2  # a wait looks at the stop flag this often (SIGTERM does not end a blocked queue get)


class SimulatorNode(Node):
    """The plant of one swarm on a Zenoh session; `play()` runs one scenario."""

    def __init__(self, config: SimulatorConfig, session: zenoh.Session, log, max_queued: int = MAX_QUEUED):
        super().__init__(session, max_queued)
        self.config, self.log = config, log
        self.stopping = threading.Event()
        self.alive: dict[str, set[int]] = {"agent": set(), "metrics": set()}
        self.lost: list[tuple[int, int]] = []  # (agent, step) of agents that vanished during a run
        self.t = -1
        self.inputs: dict[int, Input] = {}  # agent -> its input of step t
        self.invalid_inputs = 0
        self.overflowed = 0  # inputs dropped at the door (a flood); counted on Zenoh threads
        self._overflow_lock = threading.Lock()
        swarm = config.swarm
        self.state_pub = session.declare_publisher(keys.state_key(swarm), express=True,
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
        self.run_pub = session.declare_publisher(keys.run_key(swarm), congestion_control=zenoh.CongestionControl.BLOCK)
        self.step_pub = session.declare_publisher(keys.stats_key(swarm, "simulator"),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self.current: RunControl | None = None  # answered on `run` as a queryable (late joiners)
        self.queryable = session.declare_queryable(keys.run_key(swarm), self._on_query)
        self.subscribe("input", keys.input_key(swarm))
        self.watch_alive(keys.alive_key(swarm))
        self.ros2 = Ros2Plant(config, session, log) if config.plant == "ros2" else None  # lives as long as the node

    def _on_query(self, query: zenoh.Query) -> None:  # on a Zenoh thread: reads one reference, no state changes
        current = self.current
        if current is not None:
            query.reply(keys.run_key(self.config.swarm), wire.encode(current))

    # --- events, on the main thread (services.common.node.Node.wait) ---
    def overflow(self, topic: str) -> None:
        with self._overflow_lock:
            self.overflowed += 1

    def handle(self, event: Event) -> None:
        match event:
            case Received(topic="input"):
                self._on_input(event)
            case Presence(role=role, ident=ident) if role in self.alive and ident.isdigit():
                self._on_presence(role, int(ident), event.alive)

    def _on_input(self, event: Received) -> None:
        try:
            msg = wire.decode(event.payload, Input)
            if msg.agent != keys.agent_of(event.key) or msg.agent >= self.config.agents:
                raise wire.WireError(f"agent id {msg.agent} does not fit key {event.key}")
        except wire.WireError as err:
            self.invalid_inputs += 1
            log_dropped(self.log, "input", err)
            return
        if msg.t == self.t:  # else late for its step (realtime) or of no step at all
            self.inputs[msg.agent] = msg

    def _on_presence(self, role: str, ident: int, alive: bool) -> None:
        if alive:
            self.alive[role].add(ident)
        elif ident in self.alive[role]:
            self.alive[role].discard(ident)
            if role == "agent" and self.t >= 0:
                self.lost.append((ident, self.t))
                self.log.warning("agent %d vanished at step %d", ident, self.t)

    def _wait(self, until: float, done: Callable[[], bool]) -> bool:
        """Returns done(), after handling events until it holds, the monotonic time `until` passes or we stop."""
        while not self.stopping.is_set() and not self.wait(min(until, time.monotonic() + STOP_POLL_S), done):
            if time.monotonic() >= until:
                break
        return done()

    def _ready(self) -> bool:
        cfg = self.config
        agents_ok = len(self.alive["agent"] & set(range(cfg.agents))) == cfg.agents
        return agents_ok and (not cfg.wait_for_metrics or bool(self.alive["metrics"]))

    def _wait_ready(self) -> bool:
        """Returns whether to start: every agent (and metrics, if asked) alive, or some agent at start_timeout_s."""
        ready = self._wait(time.monotonic() + self.config.start_timeout_s, self._ready)
        if self.stopping.is_set():
            return False
        if ready:
            return True
        self.log.warning("starting with agents %s alive of %d", sorted(self.alive["agent"]), self.config.agents)
        return bool(self.alive["agent"])

    def play(self, run_id: str) -> RunControl | None:
        """Runs one scenario; returns the stop message published at its end (None if never started)."""
        cfg = self.config
        if not self._wait_ready():
            return None
        scenario = make_scenario(cfg.family, cfg.agents, cfg.seed)
        steps = math.ceil(round(cfg.duration_s / DT_S, 9))
        start = RunControl(run_id=run_id, command="start", mode=cfg.timing, plant=cfg.plant,
                           scenario=ScenarioModel(initial=scenario.initial, goal=scenario.goal,
                                                  formation=scenario.formation),
                           horizon=cfg.horizon, iterations=cfg.iterations, steps=steps, codec=cfg.codec,
                           dt_s=DT_S, started_s=time.time())
        self.current = start
        self.run_pub.put(wire.encode(start))
        self.log.info("run %s started: N=%d, %d steps, %s", run_id, cfg.agents, steps, cfg.timing)
        time.sleep(SETTLE_S)
        plant = self.ros2.begin(scenario.initial, cfg.codec) if self.ros2 else make_plant(cfg.plant, scenario.initial)
        self.lost = []
        last_inputs = np.zeros((cfg.agents, 2))
        epoch = time.monotonic()
        done, reason = 0, "finished"
        for t in range(steps):
            if self.stopping.is_set():
                reason = "interrupted"
                break
            self.t, self.inputs = t, {}
            try:
                poses = plant.poses.copy()
            except PoseStale as err:  # the ros2 plant has sent every robot zero
                reason = str(err)
                break
            planned_from = poses  # realtime on robots: where they are when this step's inputs reach them
            if self.ros2 and cfg.timing == "realtime" and cfg.ros_predict:
                planned_from = predicted(poses, last_inputs)
            state = State(run_id=run_id, t=t, time_s=t * DT_S, poses=planned_from, sent_s=time.time())
            self.state_pub.put(wire.encode(state))
            if cfg.timing == "sync":
                got = self._collect_sync(t, state)
            else:
                got = self._collect_until(epoch + (t + 1) * DT_S)
            inputs, values = last_inputs.copy(), np.zeros(cfg.agents)
            if cfg.timing == "sync":
                inputs[:] = 0.0
            for i in range(cfg.agents):
                if i in got:
                    inputs[i], values[i] = got[i].u, got[i].value_function
                elif i not in self.alive["agent"]:
                    inputs[i] = 0.0
            missing = [i for i in range(cfg.agents) if i not in got]
            last_inputs = inputs
            plant.step(inputs)
            record = StepRecord(run_id=run_id, t=t, time_s=t * DT_S, poses=poses, inputs=inputs,
                                values=np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0),
                                missing=missing, sent_s=time.time())
            self.step_pub.put(wire.encode(record))
            done = t + 1
            if done % max(1, steps // 10) == 0 or done == steps:
                self.log.info("step %d/%d J=%.3e missing %s", done, steps, values[0], missing)
        self.t = -1
        if self.ros2:
            self.ros2.halt()  # zero commands, whatever ended the run
        stop = start.model_copy(update={"command": "stop", "steps_done": done, "reason": reason,
                                        "lost": sorted({a for a, _ in self.lost}), "final_poses": plant.poses.copy()})
        self.current = None
        self.run_pub.put(wire.encode(stop))
        return stop

    def _collect_sync(self, t: int, state: State) -> dict[int, Input]:
        """Returns the inputs of step t once every live agent's is there, or after sync_timeout_s."""
        deadline = time.monotonic() + self.config.sync_timeout_s
        while not self._wait(min(deadline, time.monotonic() + RESEND_S),
                             lambda: all(i in self.inputs for i in self.alive["agent"])):
            if self.stopping.is_set():
                break
            if time.monotonic() >= deadline:
                self.log.warning("step %d: no input from %s after %.1f s", t,
                                 sorted(set(self.alive["agent"]) - set(self.inputs)), self.config.sync_timeout_s)
                break
            self.state_pub.put(wire.encode(state))  # an agent that missed the state (or joined late) gets it again
        return self.inputs

    def _collect_until(self, tick: float) -> dict[int, Input]:
        """Returns the inputs of the step that came before the monotonic time `tick`."""
        self._wait(tick, lambda: False)
        return self.inputs


def main(config: SimulatorConfig) -> int:
    """Runs the simulator for `runs` scenarios (0: forever); returns the exit code."""
    with service_session(config, "simulator") as (session, log):
        node = SimulatorNode(config, session, log)
        signal.signal(signal.SIGTERM, lambda *_: node.stopping.set())
        token = session.liveliness().declare_token(keys.alive_key(config.swarm, "simulator", 0))
        try:
            count = 0
            while not node.stopping.is_set() and (config.runs == 0 or count < config.runs):
                run_id = config.run_id or f"run-{int(time.time() * 1000)}"
                if config.run_id and config.runs != 1:
                    run_id = f"{config.run_id}-{count}"
                stop = node.play(run_id)
                if stop is None:
                    log.error("no agent alive after %.0f s; giving up", config.start_timeout_s)
                    return 1
                log.info("run %s %s after %d steps; lost agents %s; malformed inputs dropped: %d, flooded: %d",
                         run_id, stop.reason, stop.steps_done, stop.lost, node.invalid_inputs, node.overflowed)
                count += 1
            time.sleep(0.2)  # let the stop message leave before the session closes
        except KeyboardInterrupt:
            return 130
        finally:
            if node.ros2:
                node.ros2.close()
            token.undeclare()
    return 0


def cli(argv: list[str] | None = None) -> int:
    """`dmpc simulator ...`: returns the exit code."""
    return run_cli(SimulatorConfig, main, argv, "dmpc simulator")


if __name__ == "__main__":
    sys.exit(cli())
