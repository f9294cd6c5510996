"""Many closed-loop runs in lockstep: the agents of S scenarios are K = S N agents of one vectorised step.

    python -m dmpc.batch        # 8 scenarios of N = 4 for 10 s: batched vs one at a time

`simulate` (dmpc.closed_loop) runs one scenario, each agent its own K = 1 step. `simulate_batch`
runs S scenarios of the same N side by side and makes each kind of work one call over all K = S N
agents: dmpc.agent.own_steps and convex_steps (the same code as one agent's, so every run equals its
`simulate` run bit for bit: tests/test_batch.py) and dmpc.exchange.Exchange for all scenarios.

Where all agents of a scenario hold the same view and the same candidates (a lossless codec or
the `consistent` policy on the ideal channel), their convex steps are the same computation, so it
runs once per scenario. That is detected by comparing the arrays, not assumed from the codec.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from dmpc.agent import SolverConfig, convex_steps, own_steps, shift_plans
from dmpc.channel import IdealChannel
from dmpc.closed_loop import SimulationResult
from dmpc.codec import Codec, CodecError, IdentityCodec
from dmpc.exchange import Exchange
from dmpc.formation import DT_S, InputBox
from dmpc.plant import make_plant
from dmpc.problem import FormationProblem
from dmpc.scenarios import Scenario


def in_batches(items: Sequence, key: Callable, size: int) -> list[list]:
    """Returns the items in batches of at most `size` that share key(item), in the order given, each group cut into
    equal parts (120 items of one key in batches of 100 are 60 + 60, not 100 + 20, so the workers finish together)."""
    groups: dict = {}
    for item in items:
        groups.setdefault(key(item), []).append(item)
    out = []
    for group in groups.values():
        step = math.ceil(len(group) / math.ceil(len(group) / size))
        out += [group[k : k + step] for k in range(0, len(group), step)]
    return out


class _Team:
    """S scenarios of N agents: views (S, N, N, H, 2) [scenario, holder, block] and plants."""

    def __init__(self, scenarios: Sequence[Scenario], horizon: int, solver: SolverConfig, box: InputBox,
                 plant: str):
        self.s, self.n, self.h = len(scenarios), scenarios[0].agents, horizon
        s, n, h = self.s, self.n, self.h
        self.cfg = solver
        self.problem = FormationProblem(n, h, box=box)  # the cost weights of simulate's problem
        self.goals = np.stack([sc.goal for sc in scenarios]).astype(float)  # (S, 3)
        self.forms = np.stack([sc.formation for sc in scenarios]).astype(float)  # (S, N, 2)
        self.views = np.zeros((s, n, n, h, 2))
        self.value_function = np.full((s, n), np.nan)
        self.plants = [make_plant(plant, sc.initial) for sc in scenarios]
        self.poses = np.stack([p.poses for p in self.plants])  # (S, N, 3)
        self.weight_counts: list[dict[str, int]] = [{} for _ in range(s)]  # agent 0's, as SimulationResult
        self.shared_steps = 0  # convex steps computed once for all agents of a scenario
        self.all_steps = 0

    def propose(self) -> np.ndarray:
        """Returns the candidates u~ (S, N, H, 2) of every agent."""
        s, n = self.s, self.n
        rep = np.repeat(np.arange(s), n)  # agent k = (scenario k // N, holder k % N)
        out = own_steps(self.problem, self.cfg, self.poses[rep], self.views.reshape(s * n, n, self.h, 2),
                        np.tile(np.arange(n), s), self.goals[rep], self.forms[rep])
        return out.reshape(s, n, self.h, 2)

    def combine(self, cand: np.ndarray) -> None:
        """Convex step of every agent with candidates cand (S, N, N, H, 2) [scenario, holder, block]."""
        s, n = self.s, self.n
        bits_v, bits_c = self.views.view(np.int64), cand.view(np.int64)
        same = ((bits_v == bits_v[:, :1]).all(axis=(2, 3, 4)) & (bits_c == bits_c[:, :1]).all(axis=(2, 3, 4))).all(1)
        scen = np.concatenate([np.flatnonzero(same), np.repeat(np.flatnonzero(~same), n)])
        holder = np.concatenate([np.zeros(same.sum(), int), np.tile(np.arange(n), (~same).sum())])
        self.shared_steps += int(same.sum())
        self.all_steps += s
        new, value, label = convex_steps(self.problem, self.cfg, self.poses[scen], self.goals[scen], self.forms[scen],
                                         self.views[scen, holder], cand[scen, holder])
        shared = np.arange(same.sum())
        for unit in range(len(scen)):  # agent 0's weight statistics
            if holder[unit] == 0:
                counts = self.weight_counts[scen[unit]]
                counts[label[unit]] = counts.get(label[unit], 0) + 1
        views = self.views.copy()
        views[scen[shared]] = new[shared, None]
        value_function = self.value_function.copy()
        value_function[scen[shared]] = value[shared, None]
        rest = np.arange(same.sum(), len(scen))
        views[scen[rest], holder[rest]] = new[rest]
        value_function[scen[rest], holder[rest]] = value[rest]
        self.views, self.value_function = views, value_function

    def applied_inputs(self) -> np.ndarray:
        """Returns u_i(t|t) (S, N, 2) of every agent."""
        ar = np.arange(self.n)
        return self.views[:, ar, ar, 0].copy()

    def end_step(self, inputs: np.ndarray) -> None:
        """Applies inputs (S, N, 2) to the plants and shifts every view by one step (warm start)."""
        for plant, u in zip(self.plants, inputs, strict=True):
            plant.step(u)
        self.poses = np.stack([p.poses for p in self.plants])
        self.views = shift_plans(self.views, 1)


def simulate_batch(scenarios: Sequence[Scenario], horizon: int = 20, duration_s: float = 200.0,
                   solver: SolverConfig | None = None, codec: Codec | None = None, channels: Sequence | None = None,
                   plant: str = "kinematic", box: InputBox | None = None,
                   plan_bytes: Callable[[int], int] | None = None,
                   on_step: Callable[[int, int, np.ndarray], None] | None = None,
                   codec_batch: bool | None = None,
                   record: Callable[[int, int, np.ndarray], None] | None = None) -> list[SimulationResult]:
    """Returns the closed-loop run of each scenario, equal to `simulate` run on it alone.

    All scenarios must have the same number of agents. channels: one channel object per scenario
    (a medium channel has state, so scenarios must not share one); None means ideal for all.
    on_step(t, steps, values (S,)) reports progress. codec_batch: encode and decode all plans of an
    iteration in one call (True), one message at a time as `simulate` does (False), or None: batch
    if the first iteration's batched round trip equals the one-at-a-time one bit for bit (it does for
    the numpy codecs and, measured, for SHRED; onnxruntime float32 kernels may round differently with
    the batch size). wall_seconds of each result is the batch's wall time divided by S. record(t, p, plans (S, H, 2))
    receives every scenario's agent 0's own block u_0^[p](.|t) for p = 0..p_bar, as `simulate`'s record does.
    """
    if not scenarios:
        return []
    solver = solver or SolverConfig()
    box = box or InputBox()
    codec = codec or IdentityCodec(box)
    n = scenarios[0].agents
    if any(sc.agents != n for sc in scenarios):
        raise ValueError("simulate_batch: all scenarios need the same number of agents")
    if not codec.supports(horizon):
        raise CodecError(f"codec {codec.name} does not support horizon {horizon}")
    channels = list(channels) if channels is not None else [IdealChannel()] * len(scenarios)
    if len(channels) != len(scenarios):
        raise ValueError(f"simulate_batch: {len(channels)} channels for {len(scenarios)} scenarios")
    if len({id(c) for c in channels if type(c) is not IdealChannel}) < sum(type(c) is not IdealChannel for c in channels):
        raise ValueError("simulate_batch: scenarios must not share a stateful channel object")
    s = len(scenarios)
    steps = math.ceil(round(duration_s / DT_S, 9))
    size = plan_bytes(codec.latent_size(horizon)) if plan_bytes else 8 * codec.latent_size(horizon)
    team = _Team(scenarios, horizon, solver, box, plant)
    exchange = Exchange(s, n, horizon, codec, channels, solver.policy, size, DT_S / solver.iterations_per_step,
                        codec_batch)
    poses_log, inputs_log, values = np.zeros((steps, s, n, 3)), np.zeros((steps, s, n, 2)), np.zeros((steps, s))
    started = time.perf_counter()
    for t in range(steps):
        poses_log[t] = team.poses
        for p in range(solver.iterations_per_step):
            if record:
                record(t, p, team.views[:, 0, 0].copy())
            proposals = team.propose()
            team.combine(exchange(t, p, proposals, team.views))
        if record:
            record(t, solver.iterations_per_step, team.views[:, 0, 0].copy())
        values[t] = team.value_function[:, 0]
        inputs_log[t] = team.applied_inputs()
        team.end_step(inputs_log[t])
        if on_step:
            on_step(t, steps, values[t])
    wall = (time.perf_counter() - started) / s
    return [SimulationResult(sc, horizon, solver.iterations_per_step, codec.name, poses_log[:, k].copy(),
                             inputs_log[:, k].copy(), values[:, k].copy(), team.poses[k].copy(), exchange.outcomes[k],
                             wall, dict(team.weight_counts[k])) for k, sc in enumerate(scenarios)]


if __name__ == "__main__":
    from dmpc.closed_loop import simulate
    from dmpc.scenarios import test_scenario

    batch = [test_scenario(4, seed) for seed in range(8)]
    t0 = time.perf_counter()
    together = simulate_batch(batch, duration_s=10.0)
    t1 = time.perf_counter()
    alone = [simulate(sc, duration_s=10.0) for sc in batch]
    t2 = time.perf_counter()
    same = all(np.array_equal(a.poses, b.poses) and np.array_equal(a.values, b.values)
               for a, b in zip(together, alone, strict=True))
    print(f"8 scenarios N=4 10 s: batched {t1 - t0:.1f} s, one at a time {t2 - t1:.1f} s, identical={same}")
