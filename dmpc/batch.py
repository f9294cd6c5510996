"""Many closed-loop runs in lockstep, every native call batched over (scenario, agent) pairs.

    python -m dmpc.batch        # 8 scenarios of N = 4 for 10 s: batched vs one at a time

`simulate` (dmpc.closed_loop) runs one scenario and spends most of its time in Python around
small native calls. `simulate_batch` runs S scenarios of the same N side by side and makes each
kind of work one call over all K = S N (scenario, agent) pairs: the others' summaries, the
own-block derivatives, the line-search values, the convex-step values (CasADi functions mapped
over column blocks, every input varying), and the linear algebra (numpy stacks grouped by the
number of free variables). It takes the same decisions with the same floating-point operations as
`Agent`, so every run equals its `simulate` run bit for bit (tests/test_batch.py checks this).

Where all agents of a scenario hold the same view and the same candidates (a lossless codec or
the `consistent` policy on the ideal channel), their convex steps are the same computation, so it
runs once per scenario. That is detected by comparing the arrays, not assumed from the codec.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from dmpc.agent import BOLD_STEPS, SolverConfig
from dmpc.channel import IdealChannel
from dmpc.closed_loop import Outcomes, SimulationResult
from dmpc.codec import Codec, CodecError, IdentityCodec
from dmpc.compiled import Compiled
from dmpc.formation import DT_S, CostWeights, InputBox
from dmpc.plant import make_plant
from dmpc.problem import TRIALS, _full_cost_sx, _others_sx, _own_cost_sx
from dmpc.scenarios import Scenario

CHUNKS = (64, 8, 1)  # columns per native call; a count is split greedily into these
VALUE_CHUNKS = (256, *CHUNKS)  # the cheap value functions: fewer calls, less Python per column


class _Mapped:
    """fn over K column blocks of every input: `f(*blocks) -> list of blocks`, compiled per chunk size.

    A block stack is a C-ordered array (K, cols, rows): the transposed (rows, cols) blocks, which
    is exactly the memory of the column-major (rows, K cols) buffer the compiled code reads.
    """

    def __init__(self, fn: ca.Function, chunks: tuple[int, ...] = CHUNKS):
        self.fn, self.chunks = fn, chunks
        self._out_shapes = [(fn.size2_out(i), fn.size1_out(i)) for i in range(fn.n_out())]
        self._compiled: dict[int, Compiled] = {}
        self.seconds, self.columns = 0.0, 0  # in the native calls (with their buffer copies), for benchmarks

    def _get(self, size: int) -> Compiled:
        if size not in self._compiled:
            fn = self.fn
            if size > 1:
                ins = [ca.MX.sym(fn.name_in(i), fn.size1_in(i), fn.size2_in(i) * size) for i in range(fn.n_in())]
                fn = ca.Function(f"{fn.name()}_k{size}", ins, fn.map(size).call(ins))
            self._compiled[size] = Compiled(fn)
        return self._compiled[size]

    def __call__(self, *blocks: np.ndarray) -> list[np.ndarray]:
        k_all = len(blocks[0])
        outs = [np.empty((k_all, *shape)) for shape in self._out_shapes]
        k = 0
        while k < k_all:
            take = k_all - k
            size = next(s for s in self.chunks if s <= take)
            if size == 1 < take:  # one call padded with copies of the last block beats several single ones
                size = self.chunks[-2]
            take = min(take, size)
            args = []
            for b in blocks:
                part = b[k : k + take]
                if take < size:
                    part = np.concatenate([part, np.repeat(part[-1:], size - take, axis=0)])
                args.append(part.reshape(size * b.shape[1], b.shape[2]).T)
            fn = self._get(size)
            started = time.perf_counter()
            results = fn(*args)
            self.seconds += time.perf_counter() - started
            for out, res in zip(outs, results, strict=True):
                out[k : k + take] = res.T.reshape(size, *out.shape[1:])[:take]
            k += take
        self.columns += k_all
        return outs


@dataclass(frozen=True)
class _Kernels:
    others: _Mapped  # (z (3, N) own first, U (2H, N), goal (3), form (2, N)) -> summary (12, H)
    own_derivs: _Mapped  # (z0 (3), u (2H), summary, goal, form (2), n) -> J, grad (2H), Hessian (2H, 2H)
    own_value: _Mapped  # same inputs -> J
    value: _Mapped  # (z (3, N), U (2H, N), goal, form (2, N)) -> J

    def all(self) -> tuple[_Mapped, ...]:
        return self.others, self.own_derivs, self.own_value, self.value


@cache
def _kernels(agents: int, horizon: int, weights: CostWeights, dt: float) -> _Kernels:
    """Returns the native functions of dmpc.problem, rebuilt the same way and mapped over blocks."""
    args, cost = _own_cost_sx(horizon, weights, dt)
    hess, grad = ca.hessian(cost, args[1])
    derivs = ca.Function(f"own_derivs_h{horizon}", args, [cost, grad, hess])
    value = ca.Function(f"own_value_h{horizon}", args, [cost])
    ins = [ca.MX.sym(derivs.name_in(i), *derivs.sparsity_in(i).shape) for i in range(derivs.n_in())]
    c, g, h = derivs(*ins)
    # Dense, so it is written straight into its buffer; transposed, so a block stack reads H[k, i, j].
    dense = ca.Function(f"batch_own_derivs_h{horizon}", ins, [c, g, ca.densify(h).T])
    oargs, summary = _others_sx(agents, horizon, weights, dt)
    others = ca.Function(f"others_n{agents}_h{horizon}", oargs, [summary])
    fargs, full = _full_cost_sx(agents, horizon, weights, dt)
    team = ca.Function(f"value_n{agents}_h{horizon}", fargs, [full])
    return _Kernels(_Mapped(others), _Mapped(dense), _Mapped(value, VALUE_CHUNKS), _Mapped(team, VALUE_CHUNKS))


def kernel_seconds(agents: int, horizon: int = 20) -> dict[str, tuple[float, int]]:
    """Returns {kernel: (seconds, columns)} spent so far in this process's mapped functions for N agents."""
    kern = _kernels(agents, horizon, CostWeights(), DT_S)
    return {m.fn.name(): (m.seconds, m.columns) for m in kern.all()}


def kernel_instructions(agents: int, horizon: int = 20) -> dict[str, int]:
    """Returns {kernel: scalar instructions per column} of the mapped functions for N agents."""
    kern = _kernels(agents, horizon, CostWeights(), DT_S)
    return {m.fn.name(): (m.fn if m.fn.is_a("SXFunction") else m.fn.expand()).n_instructions()
            for m in kern.all()}


def warm_up(agents: int, horizon: int = 20) -> None:
    """Compiles (first time) and loads every mapped function for N agents, so timings exclude it."""
    kern = _kernels(agents, horizon, CostWeights(), DT_S)
    for mapped in kern.all():
        for size in mapped.chunks:
            mapped._get(size)


# -- linear algebra on stacks, the same LAPACK calls as dmpc.agent on each member ---------------

try:  # numpy's own gufunc: a failed member comes back as NaN instead of failing the whole stack
    from numpy.linalg import _umath_linalg

    def _cholesky_or_nan(a: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return _umath_linalg.cholesky_lo(a, signature="d->d")
except ImportError:  # pragma: no cover - a numpy without it: one call per member

    def _cholesky_or_nan(a: np.ndarray) -> np.ndarray:
        out = np.full_like(a, np.nan)
        for k, m in enumerate(a):
            try:
                out[k] = np.linalg.cholesky(m)
            except np.linalg.LinAlgError:
                pass
        return out


def _failed(chol: np.ndarray) -> np.ndarray:
    return np.isnan(chol[:, -1, -1])  # a failed member is NaN throughout, a factor's corner is sqrt(> 0)


def positive_definite_batch(hess: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns the Cholesky factors (G, m, m) of each hess + tau I, tau as in dmpc.agent.positive_definite."""
    diag = hess.diagonal(0, 1, 2)
    top = np.abs(diag).max(axis=1)
    scale = np.where(top > 1.0, top, 1.0)  # max(1.0, top), NaN handled like Python's max
    first = diag.min(axis=1) > 0
    chol = None  # None: nobody factored yet (the usual case for own-block Hessians, see below)
    if first.all():
        chol = _cholesky_or_nan(hess)
    elif first.any():
        chol = np.full_like(hess, np.nan)
        chol[first] = _cholesky_or_nan(hess[first])
    shift = np.flatnonzero(~first) if chol is None else np.flatnonzero(_failed(chol))
    if not shift.size:
        return chol
    eye = np.eye(hess.shape[1])
    # As in dmpc.agent.positive_definite: a singular, non-indefinite diagonal tries the floor shift first.
    semi = shift[diag[shift].min(axis=1) >= 0]
    if semi.size:
        got = _cholesky_or_nan(hess[semi] + (floor * scale[semi])[:, None, None] * eye)
        ok = ~_failed(got)
        if chol is None:
            chol = np.full_like(hess, np.nan)
        chol[semi[ok]] = got[ok]
        shift = np.setdiff1d(shift, semi[ok])
        if not shift.size:
            return chol
    # Indefinite: one eigvalsh (about 60 us at 2H = 40) for the smallest shift.
    h = hess if shift.size == len(hess) else hess[shift]
    lam = -np.linalg.eigvalsh(h)[:, 0]
    tau = (1 + margin) * np.where(lam > 0.0, lam, 0.0) + floor * scale[shift]
    for _ in range(2000):  # rounding can leave a shifted matrix a hair short of positive definite
        got = _cholesky_or_nan(h + tau[:, None, None] * eye)
        bad = _failed(got)
        if chol is None:  # shift is every member, in order
            chol = got
        else:
            chol[shift[~bad]] = got[~bad]
        if not bad.any():
            return chol
        shift, tau, h = shift[bad], 2 * tau[bad], h[bad]
    raise np.linalg.LinAlgError("no shift makes the Hessian positive definite (NaN in it?)")


def newton_directions(grad: np.ndarray, hess: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      u: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns projected-Newton directions (K, 2H) for rows of grad, u (K, 2H) and hess (K, 2H, 2H)."""
    r = u - np.clip(u - grad, lower, upper)
    norm = np.sqrt(np.matmul(r[:, None, :], r[:, :, None])[:, 0, 0])  # the same ddot as np.linalg.norm
    eps = np.where(norm < 1e-3, norm, 1e-3)[:, None]  # min(1e-3, norm)
    held = ((u <= lower + eps) & (grad > 0)) | ((u >= upper - eps) & (grad < 0))
    d = -grad.copy()
    free = ~held
    counts = free.sum(axis=1)
    full = grad.shape[1]
    for m in np.unique(counts[counts > 0]):  # one stack per size of the free set
        rows = np.flatnonzero(counts == m)
        if m == full:  # nothing held (the common case near the goal): no gather
            a, g = (hess, grad) if rows.size == len(grad) else (hess[rows], grad[rows])
            chol = positive_definite_batch(a, floor, margin)
            d[rows] = -np.linalg.solve(chol.transpose(0, 2, 1), np.linalg.solve(chol, g[:, :, None]))[:, :, 0]
            continue
        idx = np.nonzero(free[rows])[1].reshape(len(rows), m)  # (G, m) free positions, ascending
        chol = positive_definite_batch(hess[rows[:, None, None], idx[:, :, None], idx[:, None, :]], floor, margin)
        g = grad[rows[:, None], idx][:, :, None]  # (G, m, 1)
        step = np.linalg.solve(chol.transpose(0, 2, 1), np.linalg.solve(chol, g))[:, :, 0]
        d[rows[:, None], idx] = -step
    return d


# -- the lockstep team ----------------------------------------------------------------------------


class _Team:
    """S scenarios of N agents: views (S, N, N, H, 2) [scenario, holder, block], books, plants."""

    def __init__(self, scenarios: Sequence[Scenario], horizon: int, solver: SolverConfig, box: InputBox,
                 plant: str):
        self.s, self.n, self.h = len(scenarios), scenarios[0].agents, horizon
        s, n, h = self.s, self.n, self.h
        self.cfg = solver
        self.kern = _kernels(n, h, CostWeights(), DT_S)  # FormationProblem's defaults, as in simulate
        self.goals = np.stack([sc.goal for sc in scenarios]).astype(float)  # (S, 3)
        self.forms = np.stack([sc.formation for sc in scenarios]).astype(float)  # (S, N, 2)
        self.upper = np.tile(box.upper, h)  # (2H,)
        self.views = np.zeros((s, n, n, h, 2))
        self.value_function = np.full((s, n), np.nan)
        self.plants = [make_plant(plant, sc.initial) for sc in scenarios]
        self.poses = np.stack([p.poses for p in self.plants])  # (S, N, 3)
        self.order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)])  # own first
        self.weight_counts: list[dict[str, int]] = [{} for _ in range(s)]  # agent 0's, as SimulationResult
        self.shared_steps = 0  # convex steps computed once for all agents of a scenario
        self.all_steps = 0

    # Own step -----------------------------------------------------------------------------------

    def propose(self) -> np.ndarray:
        """Returns the candidates u~ (S, N, H, 2): each agent's projected, backtracked step on its block."""
        s, n, h, cfg, kern = self.s, self.n, self.h, self.cfg, self.kern
        k = s * n
        ar = np.arange(n)
        own = self.views[:, ar, ar].reshape(k, 2 * h)  # (K, 2H) each agent's own block in its view
        goal = np.repeat(self.goals, n, axis=0)[:, None, :]  # (K, 1, 3)
        form = self.forms[:, self.order].reshape(k, n, 2)
        zs = self.poses[:, self.order].reshape(k, n, 3)
        plans = self.views[:, ar[:, None], self.order].reshape(k, n, 2 * h)
        (summary,) = kern.others(zs, plans, goal, form)  # (K, H, 12)
        fixed = (self.poses.reshape(k, 1, 3), summary, goal, form[:, :1], np.full((k, 1, 1), float(n)))
        cost, grad, hess = kern.own_derivs(fixed[0], own[:, None], *fixed[1:])  # hess (K, 2H, 2H)
        cost, grad = cost[:, 0, 0], grad[:, 0]
        lower = -self.upper
        if cfg.direction == "newton":
            d = newton_directions(grad, hess, lower, self.upper, own, cfg.shift_floor, cfg.shift_margin)
        else:
            d = -grad
        out = own.copy()
        todo = self._backtrack(np.arange(k), own, d, cost, grad, fixed, out)
        if todo.size and cfg.direction == "newton":  # Newton found no Armijo step: the gradient always can
            self._backtrack(todo, own, -grad, cost, grad, fixed, out)
        return out.reshape(s, n, h, 2)

    def _backtrack(self, rows, u, d, cost, grad, fixed, out) -> np.ndarray:
        """Writes the first Armijo trial P(u + alpha d) of each row into out; returns the rows without one."""
        cfg, lower, upper = self.cfg, -self.upper, self.upper
        alpha = cfg.step_initial
        for _ in range(0, cfg.max_trials, TRIALS):
            if not rows.size:
                break
            alphas = alpha * cfg.step_factor ** np.arange(TRIALS)
            trials = np.clip(u[rows, None] + alphas[:, None] * d[rows, None], lower, upper)  # (R, TRIALS, 2H)
            decrease = cfg.armijo * np.matmul(trials - u[rows, None], grad[rows, :, None])[:, :, 0]
            bound = cost[rows, None] + np.minimum(decrease, 0.0)
            # Value the first trial everywhere, the other seven only where it fails (elsewhere they are not needed).
            values = np.full((len(rows), TRIALS), np.inf)
            values[:, 0] = self._own_values(rows, trials[:, 0], fixed)
            rest = np.flatnonzero(~(values[:, 0] <= bound[:, 0]))
            if rest.size:
                again = np.repeat(rows[rest], TRIALS - 1)
                values[rest, 1:] = self._own_values(again, trials[rest, 1:].reshape(-1, u.shape[1]),
                                                    fixed).reshape(len(rest), TRIALS - 1)
            ok = values <= bound
            hit = ok.any(axis=1)
            first = ok.argmax(axis=1)
            out[rows[hit]] = trials[hit, first[hit]]
            rows = rows[~hit]
            alpha = alphas[-1] * cfg.step_factor
        return rows

    def _own_values(self, rows: np.ndarray, trials: np.ndarray, fixed) -> np.ndarray:
        """Returns J for own blocks trials (R, 2H), the others held as in pair rows (R,)."""
        z0, summary, goal, form, n = (x[rows] for x in fixed)
        return self.kern.own_value(z0, trials[:, None], summary, goal, form, n)[0][:, 0, 0]

    # Convex step --------------------------------------------------------------------------------

    def combine(self, cand: np.ndarray) -> None:
        """Convex step of every agent with candidates cand (S, N, N, H, 2) [scenario, holder, block]."""
        s, n = self.s, self.n
        bits_v, bits_c = self.views.view(np.int64), cand.view(np.int64)
        same = ((bits_v == bits_v[:, :1]).all(axis=(2, 3, 4)) & (bits_c == bits_c[:, :1]).all(axis=(2, 3, 4))).all(1)
        scen = np.concatenate([np.flatnonzero(same), np.repeat(np.flatnonzero(~same), n)])
        holder = np.concatenate([np.zeros(same.sum(), int), np.tile(np.arange(n), (~same).sum())])
        self.shared_steps += int(same.sum())
        self.all_steps += s
        new, value, label = self._convex(scen, self.views[scen, holder], cand[scen, holder])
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

    def _values(self, scen: np.ndarray, plans: np.ndarray) -> np.ndarray:
        """Returns J for plan sets plans (M, N, H, 2) of scenarios scen (M,)."""
        m, n = len(plans), self.n
        return self.kern.value(self.poses[scen], plans.reshape(m, n, -1), self.goals[scen, None],
                               self.forms[scen])[0][:, 0, 0]

    def _convex(self, scen: np.ndarray, views: np.ndarray, cand: np.ndarray):
        """Returns (new views (U, N, H, 2), values (U,), weight labels) of Agent.combine for each unit."""
        n, cfg = self.n, self.cfg
        units = len(scen)
        step = cand - views
        w_plain = 1.0 / n
        new = np.empty_like(views)
        value = np.empty(units)
        label = [""] * units
        if cfg.combination == "plain":
            new[:] = views + w_plain * step
            value[:] = self._values(scen, new)
            return new, value, ["1/N"] * units
        weights = (BOLD_STEPS if cfg.combination == "bold" else ()) + (w_plain,)
        singles = np.repeat(views[:, None], n, axis=1)  # (U, N, N, H, 2): each candidate alone
        singles[:, np.arange(n), np.arange(n)] = cand
        single_values = self._values(np.repeat(scen, n), singles.reshape(units * n, n, *views.shape[2:]))
        single_values = single_values.reshape(units, n)
        bound = np.mean(single_values, axis=1)
        todo = np.arange(units)
        for w in weights:  # value the next weight only where the bolder one failed
            if not todo.size:
                break
            trial = views[todo] + w * step[todo]
            v = self._values(scen[todo], trial)
            hit = v <= bound[todo]
            new[todo[hit]], value[todo[hit]] = trial[hit], v[hit]
            for u in todo[hit]:
                label[u] = "1/N" if w == w_plain else f"{w:g}"
            todo = todo[~hit]
        for u in todo:  # safeguard: drop the worst direction, renormalise the weights, retry
            keep = list(np.argsort(single_values[u]))
            while len(keep) > 1:
                keep.pop()
                mask = np.zeros((n, 1, 1))
                mask[keep] = 1.0 / len(keep)
                trial = views[u] + mask * step[u]
                v = float(self._values(scen[u : u + 1], trial[None])[0])
                if v <= float(np.mean(single_values[u][keep])):
                    new[u], value[u] = trial, v
                    break
            else:
                new[u], value[u] = singles[u, keep[0]], single_values[u, keep[0]]
            label[u] = "dropped"
        return new, value, label

    # Time step ----------------------------------------------------------------------------------

    def applied_inputs(self) -> np.ndarray:
        """Returns u_i(t|t) (S, N, 2) of every agent."""
        ar = np.arange(self.n)
        return self.views[:, ar, ar, 0].copy()

    def end_step(self, inputs: np.ndarray) -> None:
        """Applies inputs (S, N, 2) to the plants and shifts every view by one step (warm start)."""
        for plant, u in zip(self.plants, inputs, strict=True):
            plant.step(u)
        self.poses = np.stack([p.poses for p in self.plants])
        self.views = np.concatenate([self.views[:, :, :, 1:], self.views[:, :, :, -1:]], axis=3)


class _Exchange:
    """Codec, channel and plan books of S scenarios: what each agent holds of each peer."""

    def __init__(self, s: int, n: int, horizon: int, codec: Codec, channels: list, policy: str, size: int,
                 budget_s: float, iterations: int, codec_batch: bool | None):
        self.s, self.n, self.h = s, n, horizon
        self.codec, self.channels, self.policy, self.size = codec, channels, policy, size
        self.budget_s, self.iterations, self.codec_batch = budget_s, iterations, codec_batch
        self.ideal = all(type(c) is IdealChannel for c in channels)
        self.book = np.zeros((s, n, n, horizon, 2))  # [scenario, receiver, sender]
        self.book_key = np.full((s, n, n), -1)  # t * p_bar + p of the plan held, -1 for none
        self.book_t = np.zeros((s, n, n), dtype=int)
        self.late = np.zeros((s, n, n), dtype=bool)  # arrived after the deadline of the last iteration
        self.late_plans = np.zeros((s, n, horizon, 2))
        self.late_t, self.late_key = 0, -1
        self.offdiag = ~np.eye(n, dtype=bool)
        self.outcomes = [Outcomes.zeros(n) for _ in range(s)]

    def codec_roundtrip(self, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns (rebuilt plans (K, H, 2), valid (K,)) for plans (K, H, 2), as if sent one message each."""
        if self.codec_batch is False:
            return self._one_by_one(plans)
        try:
            rebuilt = np.array(self.codec.decode(self.codec.encode(plans), self.h), dtype=float)
        except CodecError:  # find which message is invalid, one at a time
            return self._one_by_one(plans)
        if self.codec_batch is None:  # auto: batch only if it rounds exactly as one message at a time does
            alone = self._one_by_one(plans)
            self.codec_batch = bool(alone[1].all() and np.array_equal(alone[0].view(np.int64), rebuilt.view(np.int64)))
            return alone
        return rebuilt, np.ones(len(plans), dtype=bool)

    def _one_by_one(self, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = len(plans)
        rebuilt, valid = np.zeros((k, self.h, 2)), np.zeros(k, dtype=bool)
        for j, plan in enumerate(plans):
            try:
                rebuilt[j] = self.codec.decode(self.codec.encode(plan[None]), self.h)[0]
                valid[j] = True
            except CodecError:
                pass
        return rebuilt, valid

    def deliver(self, t: int, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Returns in_time, late (S, N, N) [scenario, receiver, sender] of this iteration's plans."""
        s, n = self.s, self.n
        if self.ideal:
            return np.broadcast_to(self.offdiag, (s, n, n)), np.zeros((s, n, n), dtype=bool)
        in_time, late = np.zeros((s, n, n), dtype=bool), np.zeros((s, n, n), dtype=bool)
        for k, channel in enumerate(self.channels):
            d = channel.deliver(t, p, [self.size] * n, self.budget_s)
            in_time[k], late[k] = d.in_time, d.late
            self.outcomes[k].republished += d.republished
            self.outcomes[k].dropped += d.dropped
        return in_time, late

    def __call__(self, t: int, p: int, proposals: np.ndarray, views: np.ndarray) -> np.ndarray:
        """Returns each agent's candidates (S, N, N, H, 2) [scenario, holder, block] for its convex step."""
        s, n, h = self.s, self.n, self.h
        rebuilt, valid = self.codec_roundtrip(proposals.reshape(s * n, h, 2))
        rebuilt, valid = rebuilt.reshape(s, n, h, 2), valid.reshape(s, n)
        in_time, late = self.deliver(t, p)
        if self.late.any():  # last iteration's late plans first, as PlanBook.put in closed_loop
            put = self.late & (self.late_key >= self.book_key)
            self._put(put, self.late_plans, self.late_t, self.late_key)
        arrived = (in_time | late) & self.offdiag
        ok = valid[:, None, :]
        now_in_time = arrived & in_time & ok
        now_late = arrived & ~in_time & ok
        key = t * self.iterations + p
        for k, out in enumerate(self.outcomes):
            out.expected += n - 1
            out.invalid += (arrived[k] & ~ok[k]).sum(axis=1)
            out.in_time += now_in_time[k].sum(axis=1)
            out.late += now_late[k].sum(axis=1)
        self._put(now_in_time & (key >= self.book_key), rebuilt, t, key)
        self.late = now_late
        if now_late.any():
            self.late_plans, self.late_t, self.late_key = rebuilt.copy(), t, key
        cand = np.where((self.book_key >= 0)[..., None, None], self._best(t), views)
        ar = np.arange(n)
        own = rebuilt if self.policy == "consistent" else proposals
        own = np.where(valid[..., None, None], own, proposals)
        cand[:, ar, ar] = own
        return cand

    def _put(self, mask: np.ndarray, plans: np.ndarray, t: int, key: int) -> None:
        """Stores plans (S, N_sender, H, 2) where mask (S, N_receiver, N_sender)."""
        if mask.any():
            self.book = np.where(mask[..., None, None], plans[:, None], self.book)
            self.book_key = np.where(mask, key, self.book_key)
            self.book_t = np.where(mask, t, self.book_t)

    def _best(self, t: int) -> np.ndarray:
        """Returns the book's plans, those meant for an earlier step shifted to t (PlanBook.best)."""
        steps = np.where(self.book_key >= 0, np.clip(t - self.book_t, 0, self.h), 0)
        if not steps.any():
            return self.book
        idx = np.minimum(np.arange(self.h) + steps[..., None], self.h - 1)  # (S, N, N, H)
        return np.take_along_axis(self.book, idx[..., None], axis=3)


def simulate_batch(scenarios: Sequence[Scenario], horizon: int = 20, duration_s: float = 200.0,
                   solver: SolverConfig | None = None, codec: Codec | None = None, channels: Sequence | None = None,
                   plant: str = "kinematic", box: InputBox | None = None,
                   plan_bytes: Callable[[int], int] | None = None,
                   on_step: Callable[[int, int, np.ndarray], None] | None = None,
                   codec_batch: bool | None = None) -> list[SimulationResult]:
    """Returns the closed-loop run of each scenario, equal to `simulate` run on it alone.

    All scenarios must have the same number of agents. channels: one channel object per scenario
    (a medium channel has state, so scenarios must not share one); None means ideal for all.
    on_step(t, steps, values (S,)) reports progress. codec_batch: encode and decode all plans of an
    iteration in one call (True), one message at a time as `simulate` does (False), or None: batch
    if the first iteration's batched round trip equals the one-at-a-time one bit for bit (it does for
    the numpy codecs and, measured, for SHRED; onnxruntime float32 kernels may round differently with
    the batch size). wall_seconds of each result is the batch's wall time divided by S.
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
    exchange = _Exchange(s, n, horizon, codec, channels, solver.policy, size, DT_S / solver.iterations_per_step,
                         solver.iterations_per_step, codec_batch)
    poses_log, inputs_log, values = np.zeros((steps, s, n, 3)), np.zeros((steps, s, n, 2)), np.zeros((steps, s))
    started = time.perf_counter()
    for t in range(steps):
        poses_log[t] = team.poses
        for p in range(solver.iterations_per_step):
            proposals = team.propose()
            team.combine(exchange(t, p, proposals, team.views))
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
