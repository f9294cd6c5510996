"""Benchmark: operations per agent iteration, the time around the kernels, and the floor (issue 25, item 1).

    nice -n 5 python -m tools.bench.count            # N = 2, 4, 6, 8, 16 at H = 20 and N = 8 at H = 25
    python -m tools.bench.count --quick              # fewer iterations, one run per size

Agent 0 of a `dmpc simulate` closed loop (test scenario, seed 1, p_bar = 3, ideal channel), after
20 warm-up steps, over a fixed number of steps. One agent iteration is what a swarm agent does:
its own step (`Agent.propose`), the codec (encode its candidate, decode the N - 1 peers' plans in
one call) and its convex step (`Agent.combine`); begin_step's value (once per time step) is left
out. Native calls are counted by wrapping each kernel's `Mapped.get` (called once per call) for
the run; columns, seconds and instructions are dmpc.problem's counters. The time outside the
kernels is split by timing the calls: the codec's encode and decode, and every numpy.linalg
function (wrapped for the run; timed rather than profiled, as cProfile's own overhead lands in what
it attributes); Python (with numpy's elementwise work) is what remains. Prints Markdown rows for BENCHMARKS.md.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass

import casadi as ca
import numpy as np

from dmpc import agent
from dmpc.agent import Agent, SolverConfig
from dmpc.channel import IdealChannel
from dmpc.codec import CodecError, make_codec
from dmpc.exchange import Exchange
from dmpc.formation import DT_S
from dmpc.plant import make_plant
from dmpc.problem import FormationProblem, Kernels, kernel_instructions
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core

SIZES = [(2, 20), (4, 20), (6, 20), (8, 20), (16, 20), (8, 25)]  # (N, H); N = 8, H = 25: the target
CATEGORIES = {"derivatives": ("others_", "batch_own_derivs_"), "line search": ("own_value_", "own_trials_"),
              "convex step": ("value_",)}
AGENT_LINALG = ("_cholesky_or_nan", "_solve", "_eigvalsh")  # numpy.linalg's LAPACK calls, made by dmpc.agent directly
RATE_COLUMNS = {"own_derivs": 64, "own_value": 256}  # the tight loops: each H-only kernel at its largest chunk


def category(kernel: str) -> str:
    return next(c for c, prefixes in CATEGORIES.items() if kernel.startswith(prefixes))


@dataclass(frozen=True)
class Count:
    """Totals over `iterations` agent iterations of agent 0; per-iteration numbers are methods."""

    agents: int
    horizon: int
    codec: str
    iterations: int
    instructions: dict[str, int]  # kernel -> CasADi's scalar instructions per column
    calls: dict[str, int]  # kernel -> native calls
    columns: dict[str, int]  # kernel -> columns asked for (Mapped.columns)
    computed: dict[str, int]  # kernel -> columns computed (a call pads to its chunk size)
    native_s: dict[str, float]  # kernel -> seconds inside the native calls (Mapped.seconds)
    wall_s: float
    cpu_s: float
    codec_s: float  # encode and decode, timed around the calls
    linalg_s: float  # numpy.linalg's functions, timed around the calls
    rate_ns: float  # ns per instruction of the H-only kernels in tight loops (RATE_COLUMNS), the best
    one_column_ns: float  # the same for the own-block derivatives called one column at a time
    needed_ops: dict[str, float]  # floor (b): operations one iteration needs, by category (see `needed_ops`)
    forward_over_reverse: int  # operations of the own-block Hessian by vector forward-over-reverse

    def per_iteration(self, table: dict[str, float], cat: str | None = None) -> float:
        """Returns table's sum over the kernels of `cat` (all if None), per iteration."""
        return sum(v for k, v in table.items() if cat in (None, category(k))) / self.iterations

    @property
    def ops(self) -> dict[str, int]:
        """Returns kernel -> operations asked for: instructions per column x columns."""
        return {k: self.instructions[k] * self.columns[k] for k in self.columns}

    def achieved_ns(self, cat: str | None = None) -> float:
        """Returns ns per operation computed inside the kernels of `cat` (padding counted as computed)."""
        done = sum(self.instructions[k] * self.computed[k] for k in self.computed if cat in (None, category(k)))
        return 1e9 * self.per_iteration(self.native_s, cat) * self.iterations / done

    @property
    def best_ns(self) -> float:
        """Returns the best rate seen: the tight loops or any kernel of the iterations (so floor (a) <= native)."""
        return min(self.rate_ns, self.one_column_ns, *(1e9 * self.native_s[k] / (self.instructions[k] * self.computed[k])
                                   for k in self.computed if self.computed[k]))

    @property
    def python_s(self) -> float:
        return self.wall_s - sum(self.native_s.values()) - self.codec_s - self.linalg_s

    @property
    def floor_a_s(self) -> float:
        """Returns today's operations per iteration at the best rate, with nothing around the kernels."""
        return self.per_iteration(self.ops) * self.best_ns * 1e-9

    def floor_b_s(self, senders_values: bool = False) -> float:
        """Returns the operations the algorithm needs per iteration (see `needed_ops`) at the best rate; with
        senders_values, less the N single values of the convex step (each sender's line search has its own)."""
        ops = sum(self.needed_ops.values())
        if senders_values:
            ops -= self.agents * self.instructions[f"value_n{self.agents}_h{self.horizon}"]
        return ops * self.best_ns * 1e-9


def needed_ops(kern: Kernels, agents: int, horizon: int, instructions: dict[str, int]) -> tuple[dict[str, float], int]:
    """Returns (floor (b) by category: what one iteration of this algorithm needs at least, the operations of the
    own-block Hessian by forward-over-reverse).

    Derivatives: the others' summary as today, and the own block's value, gradient and exact Hessian:
    the cheaper of today's kernel and vector forward-over-reverse (one gradient, then per direction
    of the 2H its Hessian-vector product less the gradient it shares; counts by CasADi). Line search:
    one own value (the first trial accepted). Convex step: the N single values of the bound and the
    first joint value tried (w = 1 accepted). Newton direction: one Cholesky factor and two
    triangular solves of the 2H system, (2H)^3 / 3 + 2 (2H)^2 flops (no shift, nothing on a bound).
    """
    value = kern.own_value.fn
    ins = value.sx_in()
    (cost,) = value.call(ins)
    grad = ca.gradient(cost, ins[1])
    c_grad = ca.Function("grad", ins, [cost, grad]).n_instructions()
    c_hvp = ca.Function("hvp", [*ins, v := ca.SX.sym("v", 2 * horizon)], [ca.jtimes(grad, ins[1], v)]).n_instructions()
    name = {m: getattr(kern, m).fn.name() for m in ("others", "own_derivs", "own_value", "value")}
    forward_over_reverse = c_grad + 2 * horizon * (c_hvp - c_grad)
    m = 2 * horizon
    return {"derivatives": instructions[name["others"]] + min(instructions[name["own_derivs"]], forward_over_reverse),
            "line search": instructions[name["own_value"]], "convex step": (agents + 1) * instructions[name["value"]],
            "newton direction": m**3 / 3 + 2 * m**2}, forward_over_reverse


class _Tally:
    """Sums agent 0's windows: wall and CPU time, the codec's and numpy.linalg's time, the kernels' counters."""

    def __init__(self, kern: Kernels):
        self.mapped = {m.fn.name(): m for m in kern.all()}
        self.calls, self.computed, self.columns, self.native = Counter(), Counter(), Counter(), Counter()
        self.wall = self.cpu = self.codec = self.linalg = 0.0
        self.seen = Counter(), Counter()  # native calls and columns computed, all agents
        self.inside = False  # in a window: numpy.linalg's calls are timed

    @contextmanager
    def wrapped(self):
        """Counts native calls and computed columns (Mapped.__call__ takes `get(size)` once per call) and times
        numpy.linalg's functions, restoring both afterwards."""
        calls, computed = self.seen
        for name, m in self.mapped.items():
            def get(size: int, name=name, inner=m.get):
                calls[name] += 1
                computed[name] += size
                return inner(size)
            m.get = get
        linalg = {name: fn for name, fn in vars(np.linalg).items() if name in np.linalg.__all__
                  and callable(fn) and not isinstance(fn, type)}
        for name, fn in linalg.items():
            setattr(np.linalg, name, self._timed(fn))
        direct = {name: getattr(agent, name) for name in AGENT_LINALG}  # the gufuncs dmpc.agent calls itself
        for name, fn in direct.items():
            setattr(agent, name, self._timed(fn))
        try:
            yield
        finally:
            for m in self.mapped.values():
                del m.get
            for name, fn in linalg.items():
                setattr(np.linalg, name, fn)
            for name, fn in direct.items():
                setattr(agent, name, fn)

    def _timed(self, fn):
        def call(*args, **kwargs):
            if not self.inside:
                return fn(*args, **kwargs)
            self.inside = False  # numpy.linalg calling itself is timed once
            started = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.linalg += time.perf_counter() - started
                self.inside = True
        return call

    @contextmanager
    def window(self, timed: bool, codec: bool = False):
        if not timed:
            yield
            return
        calls, computed = self.seen
        before = {k: (m.seconds, m.columns, calls[k], computed[k]) for k, m in self.mapped.items()}
        self.inside = True
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        self.inside = False
        self.wall += wall
        self.cpu += cpu
        self.codec += wall if codec else 0.0
        for k, m in self.mapped.items():
            s, c, n, d = before[k]
            self.native[k] += m.seconds - s
            self.columns[k] += m.columns - c
            self.calls[k] += calls[k] - n
            self.computed[k] += computed[k] - d


def _closed_loop(agents: int, horizon: int, codec_name: str, warm_steps: int, steps: int,
                 seed: int) -> tuple[_Tally, FormationProblem, Agent]:
    """Runs `dmpc simulate`'s loop (same agents, Exchange and plant) and tallies agent 0's iterations after warm-up."""
    scenario, codec = test_scenario(agents, seed), make_codec(codec_name)
    solver = SolverConfig(policy=getattr(codec, "default_policy", "sender-exact"))
    problem = FormationProblem(agents, horizon)
    team = [Agent(i, problem, scenario.goal, scenario.formation, solver) for i in range(agents)]
    plant = make_plant("kinematic", scenario.initial)
    exchange = Exchange(1, agents, horizon, codec, [IdealChannel()], solver.policy, 8 * codec.latent_size(horizon),
                        DT_S / solver.iterations_per_step, codec_batch=False)
    tally, me = _Tally(problem.kernels), team[0]
    with tally.wrapped():
        for t in range(warm_steps + steps):
            timed = t >= warm_steps
            for a in team:
                a.begin_step(plant.poses.copy())
            for p in range(solver.iterations_per_step):
                with tally.window(timed):
                    mine = me.propose()
                proposals = np.stack([mine] + [a.propose() for a in team[1:]])
                received = exchange(t, p, proposals[None], np.stack([a.iterate for a in team])[None])[0]
                peers = codec.encode(proposals[1:])
                with tally.window(timed, codec=True):  # what agent 0 of a swarm does with the codec
                    codec.encode(mine[None])
                    codec.decode(peers, horizon)
                with tally.window(timed):
                    me.combine(dict(enumerate(received[0])))
                for a, cand in zip(team[1:], received[1:], strict=True):
                    a.combine(dict(enumerate(cand)))
            plant.step(np.stack([a.applied_input() for a in team]))
            for a in team:
                a.end_step()
    return tally, problem, me


def scalar_rate_ns(problem: FormationProblem, me: Agent, repeats: int = 50) -> tuple[float, float]:
    """Returns the best ns per instruction of the own-block kernels called in tight loops on agent 0's current
    view: of RATE_COLUMNS columns a call, and of the derivatives one column a call."""
    kern, h = problem.kernels, problem.horizon
    instructions = kernel_instructions(problem.agents, h)
    block = problem.own_derivatives(me.index, me.poses, me.iterate, me.goal, me.formation)
    own = me.iterate[me.index].reshape(1, 1, 2 * h)
    best = {}
    for name, k in [*RATE_COLUMNS.items(), ("own_derivs", 1)]:
        mapped = getattr(kern, name)
        args = [np.repeat(x, k, axis=0) for x in (block.fixed[0], own, *block.fixed[1:])]
        mapped(*args)  # compiled and loaded before timing
        for _ in range(repeats):
            started = mapped.seconds
            mapped(*args)
            ns = 1e9 * (mapped.seconds - started) / (k * instructions[mapped.fn.name()])
            best[name, k] = min(best.get((name, k), np.inf), ns)
    return min(best[key] for key in RATE_COLUMNS.items()), best["own_derivs", 1]


def count(agents: int, horizon: int, codec: str = "none", warm_steps: int = 20, steps: int = 40, seed: int = 1) -> Count:
    """Returns the counts and times of agent 0's iterations over `steps` time steps after `warm_steps` of warm-up."""
    tally, problem, me = _closed_loop(agents, horizon, codec, warm_steps, steps, seed)
    instructions = kernel_instructions(agents, horizon)
    return Count(agents, horizon, codec, steps * SolverConfig().iterations_per_step, instructions, dict(tally.calls),
                 dict(tally.columns), dict(tally.computed), dict(tally.native), tally.wall, tally.cpu, tally.codec,
                 tally.linalg, *scalar_rate_ns(problem, me), *needed_ops(problem.kernels, agents, horizon, instructions))


# -- printing -------------------------------------------------------------------------------------


def _k(x: float) -> str:
    return f"{x / 1e3:.1f}k"


def ops_rows(counts: list[Count]) -> list[str]:
    rows = ["| N | H | derivatives calls / columns / ops | line search | convex step | total |", "|---|---|---|---|---|---|"]
    for c in counts:
        cells = [f"{c.per_iteration(c.calls, cat):.2f} / {c.per_iteration(c.columns, cat):.2f} / "
                 f"{_k(c.per_iteration(c.ops, cat))}" for cat in (*CATEGORIES, None)]
        rows.append(f"| {c.agents} | {c.horizon} | " + " | ".join(cells) + " |")
    return rows


def time_rows(counts: list[Count]) -> list[str]:
    rows = ["| N | H | codec | wall us | CPU us | native us | numpy.linalg us | codec us | Python us | "
            "kernel ns/op: all, derivatives, line search, convex step |", "|---|---|---|---|---|---|---|---|---|---|"]
    for c in counts:
        us = 1e6 / c.iterations
        rates = ", ".join(f"{c.achieved_ns(cat):.2f}" for cat in (None, *CATEGORIES))
        rows.append(f"| {c.agents} | {c.horizon} | {c.codec} | {c.wall_s * us:.0f} | {c.cpu_s * us:.0f} | "
                    f"{sum(c.native_s.values()) * us:.0f} | {c.linalg_s * us:.0f} | {c.codec_s * us:.0f} | "
                    f"{c.python_s * us:.0f} | {rates} |")
    return rows


def floor_rows(counts: list[Count]) -> list[str]:
    rows = ["| N | H | kernel ops today | kernel ops needed (convex step) | Newton flops | ns/op: best (tight loops: "
            "64/256 columns; 1 column) | floor (a) us | floor (b) us | (b), senders' values us | measured us | "
            "measured / (a) | measured / (b) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in counts:
        wall = c.wall_s / c.iterations
        need = c.needed_ops
        rows.append(f"| {c.agents} | {c.horizon} | {_k(c.per_iteration(c.ops))} | "
                    f"{_k(need['derivatives'] + need['line search'] + need['convex step'])} ({_k(need['convex step'])}) | "
                    f"{_k(need['newton direction'])} | {c.best_ns:.2f} ({c.rate_ns:.2f}; {c.one_column_ns:.2f}) | "
                    f"{1e6 * c.floor_a_s:.0f} | {1e6 * c.floor_b_s():.0f} | {1e6 * c.floor_b_s(True):.0f} | "
                    f"{1e6 * wall:.0f} | {wall / c.floor_a_s:.1f}x | {wall / c.floor_b_s():.1f}x |")
    return rows


def markdown(quick: bool) -> list[str]:
    """Returns the BENCHMARKS.md section: operations, time and floor per agent iteration for SIZES, each from the
    fastest (wall) of `repeats` runs, every size once per round (the counts are the same each time; the machine is
    shared)."""
    steps, repeats = (10, 1) if quick else (40, 5)
    jobs = []
    for agents, horizon in SIZES:
        for codec in ("none", "shred"):
            try:
                if make_codec(codec).supports(horizon):
                    jobs.append((agents, horizon, codec))
            except CodecError:  # no shred bundle here
                pass
    best: dict[tuple, Count] = {}
    for round_ in range(repeats):
        for job in jobs:
            got = count(*job, steps=steps)
            if job not in best or got.wall_s < best[job].wall_s:
                best[job] = got
        print(f"round {round_ + 1} of {repeats}: done", file=sys.stderr, flush=True)
    counts = list(best.values())
    none = [c for c in counts if c.codec == "none"]
    hessians = ", ".join(f"{_k(c.forward_over_reverse)} against {_k(c.instructions[f'batch_own_derivs_h{c.horizon}'])} "
                         f"at H = {c.horizon}" for c in {c.horizon: c for c in none}.values())
    return ["## Core: operations per agent iteration and the floor", "",
            f"Command: `python -m tools.bench.count{' --quick' if quick else ''}` on {time.strftime('%Y-%m-%d', time.gmtime())}.",
            f"Agent 0 of the `dmpc simulate` loop (test scenario, seed 1, p_bar = 3), {none[0].iterations} iterations after",
            "20 warm-up steps; an iteration is its own step, the codec (encode its candidate, decode the N - 1 peers'",
            f"plans in one call) and its convex step; the fastest of {repeats} runs (wall). Per iteration, codec `none`:",
            "native calls / columns / scalar operations (CasADi's instructions per column x columns):", "", *ops_rows(none), "",
            "Time per iteration (means), each part timed around its calls: `native` inside the compiled kernels (with",
            "their buffer copies), `numpy.linalg` its functions (Cholesky, eigvalsh, solves, norm), `codec` encode and",
            "decode (onnxruntime for `shred`); `Python` is the rest (with numpy's elementwise work). ns/op: native time",
            "over the operations computed (a call pads to its chunk size).", "", *time_rows(counts), "",
            "The floor. Best ns/op: the best of the own-block kernels in tight loops (in brackets: 64 and 256 columns a",
            "call; the derivatives one column a call) and of every kernel in the iterations. (a): today's kernel",
            "operations at that rate, nothing around the kernels. (b): what the algorithm needs at that rate: the",
            "others' summary; the own value, gradient and exact Hessian, the cheaper of today's kernel and vector",
            "forward-over-reverse (one gradient, then 2H Hessian-vector products less the gradient they share;",
            f"CasADi's counts {hessians});",
            "one line-search value (the first trial accepted); N + 1 team values for the convex step (the N single",
            "values of its bound, and w = 1 accepted); a Cholesky factor and two triangular solves of the 2H Newton",
            "system, (2H)^3 / 3 + 2 (2H)^2 flops. `senders' values`: (b) without the N single values, if each sender",
            "sent J(u~_j, u_-j), which its line search has, with its plan.", "",
            *floor_rows(none)]


def main(argv: list[str] | None = None) -> int:
    from tools.bench.main import section_cli

    return section_cli(markdown, __doc__.splitlines()[0], argv, "10 steps per size instead of 40, one run instead of 5")


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
