"""The in-process closed loop: N agents, a codec, a channel and a plant (what `dmpc simulate` runs).

    python -m dmpc.closed_loop        # N = 2, 20 s, prints the final value function

    for t in steps:                    # the loop, as in do-mpc's examples
        for p in range(p_bar):
            candidates = [agent.propose() for agent in agents]
            received = exchange(candidates)          # encode, channel, decode, best information
            for agent in agents: agent.combine(received[agent])
        poses = plant.step([agent.applied_input() for agent in agents])
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dmpc.agent import Agent, SolverConfig
from dmpc.channel import IdealChannel
from dmpc.codec import Codec, CodecError, IdentityCodec
from dmpc.exchange import Exchange, Outcomes
from dmpc.formation import DT_S, InputBox, y_error_m
from dmpc.plant import make_plant
from dmpc.problem import FormationProblem
from dmpc.scenarios import Scenario


@dataclass
class SimulationResult:
    scenario: Scenario
    horizon: int
    iterations: int
    codec: str
    poses: np.ndarray  # (T, N, 3) at the start of each step
    inputs: np.ndarray  # (T, N, 2) applied during it
    values: np.ndarray  # (T,) value function of agent 0 at the last iterate
    final_poses: np.ndarray  # (N, 3) after the last step
    outcomes: Outcomes
    wall_seconds: float
    weight_counts: dict[str, int] = field(default_factory=dict)  # agent 0's convex-step weights taken

    @property
    def steps(self) -> int:
        return len(self.values)

    @property
    def final_cost(self) -> float:
        return float(self.values[-1]) if len(self.values) else float("nan")

    @property
    def final_y_error_m(self) -> float:
        return y_error_m(self.final_poses, self.scenario.goal, self.scenario.formation)


def simulate(scenario: Scenario, horizon: int = 20, duration_s: float = 200.0, solver: SolverConfig | None = None,
             codec: Codec | None = None, channel=None, plant: str = "kinematic", box: InputBox | None = None,
             plan_bytes: Callable[[int], int] | None = None,
             on_step: Callable[[int, int, float], None] | None = None,
             record: Callable[[int, int, np.ndarray], None] | None = None) -> SimulationResult:
    """Returns the closed-loop run of `scenario`; `on_step(t, steps, value)` reports progress.

    record(t, p, plan) receives agent 0's own block u_0^[p](.|t) (H, 2) for p = 0..p_bar (the
    codec training data of the paper's section 4).

    plan_bytes(latent_size) gives the wire size of one plan message (for the channel model).
    """
    solver = solver or SolverConfig()
    codec = codec or IdentityCodec(box)
    n = scenario.agents
    if not codec.supports(horizon):
        raise CodecError(f"codec {codec.name} does not support horizon {horizon}")
    problem = FormationProblem(n, horizon, box=box or InputBox())
    agents = [Agent(i, problem, scenario.goal, scenario.formation, solver) for i in range(n)]
    world = make_plant(plant, scenario.initial)
    steps = math.ceil(round(duration_s / DT_S, 9))
    size = plan_bytes(codec.latent_size(horizon)) if plan_bytes else 8 * codec.latent_size(horizon)
    # One message at a time (codec_batch=False), as the swarm's agents send them, so both give the same numbers.
    exchange = Exchange(1, n, horizon, codec, [channel or IdealChannel()], solver.policy, size,
                        DT_S / solver.iterations_per_step, codec_batch=False)
    poses_log, inputs_log, values = np.zeros((steps, n, 3)), np.zeros((steps, n, 2)), np.zeros(steps)
    started = time.perf_counter()
    for t in range(steps):
        poses = world.poses.copy()
        poses_log[t] = poses
        for agent in agents:
            agent.begin_step(poses)
        for p in range(solver.iterations_per_step):
            if record:
                record(t, p, agents[0].iterate[0].copy())
            proposals = np.stack([agent.propose() for agent in agents])
            views = np.stack([agent.iterate for agent in agents])
            received = exchange(t, p, proposals[None], views[None])[0]  # encode, channel, decode, best information
            for agent, candidates in zip(agents, received, strict=True):
                agent.combine(dict(enumerate(candidates)))
        if record:
            record(t, solver.iterations_per_step, agents[0].iterate[0].copy())
        values[t] = agents[0].value_function
        inputs_log[t] = [agent.applied_input() for agent in agents]
        world.step(inputs_log[t].copy())
        for agent in agents:
            agent.end_step()
        if on_step:
            on_step(t, steps, values[t])
    return SimulationResult(scenario, horizon, solver.iterations_per_step, codec.name, poses_log, inputs_log,
                            values, world.poses.copy(), exchange.outcomes[0], time.perf_counter() - started,
                            dict(agents[0].weight_counts))


if __name__ == "__main__":
    from dmpc.scenarios import test_scenario

    res = simulate(test_scenario(2, 0), duration_s=20.0)
    print(f"steps={res.steps} final value function={res.final_cost:.3e} wall={res.wall_seconds:.1f}s")
