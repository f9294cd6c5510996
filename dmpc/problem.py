"""The common optimal control problem J(z(t), u(.|t)) and its own-block derivatives.

    python -c "from dmpc.problem import warm_up; warm_up(4, 20)"   # compile the kernels of N = 4, H = 20

Agent i needs, per iteration, J with the others' inputs held fixed, its gradient and its Hessian
with respect to its own block u_i (2H numbers). Differentiating the full cost costs O(N) work per
Hessian entry. Instead the others enter the own cost only through a few numbers per stage
(`_others_sx`): the sums of their poses and the first four moments of their offsets to the
formation, so the own-block function depends on H only and serves every N. Moments are taken
about the own robot's current contribution, so no large numbers cancel near convergence.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cache

import casadi as ca
import numpy as np

from dmpc.compiled import Compiled
from dmpc.formation import DT_S, CostWeights, InputBox, stage_cost_sx, unicycle_step

STAGE_PARAMS = 12  # rows of the per-stage summary of the others, see _others_sx
TRIALS = 8  # line-search step sizes evaluated per call


def _kr(goal, x, y):
    c, s = ca.cos(goal[2]), ca.sin(goal[2])
    return c * x + s * y, -s * x + c * y


# The value functions are a loop over the horizon of one stage's function (CasADi's mapaccum): the same
# operations in the same order as the whole cost written out stage after stage, so the same numbers bit for bit
# (tests/test_problem.py compares), in about a twentieth of the machine code. Code that size stays in the
# processor's caches between calls, where the written-out functions (200 kB to 1 MB each) were fetched again at
# every call of an agent iteration: 3 to 7 ns per operation instead of 0.3 (BENCHMARKS.md, issue 25).


def _team_stage(agents: int, w: CostWeights, dt: float) -> ca.Function:
    """One stage of J for N robots: (poses (3N) and J so far, inputs (2N: the N speeds, then the N turn rates),
    goal, form (2, N)) -> the poses after the stage and J with the stage's cost added."""
    acc = ca.SX.sym("acc", 3 * agents + 1)
    uk = ca.SX.sym("uk", 2 * agents)
    goal = ca.SX.sym("goal", 3)
    form = ca.SX.sym("form", 2, agents)
    poses = [acc[3 * j : 3 * j + 3] for j in range(agents)]
    inputs = [(uk[j], uk[agents + j]) for j in range(agents)]
    cost = acc[-1] + stage_cost_sx(poses, inputs, goal, form, w)
    after = [unicycle_step(poses[j], *inputs[j], dt) for j in range(agents)]
    return ca.Function(f"team_stage_n{agents}", [acc, uk, goal, form], [ca.vertcat(*after, cost)])


def _stage_inputs(u: ca.MX, agents: int, horizon: int) -> ca.MX:
    """Returns the plans u (2H, N) as one column per stage (2N, H): the N speeds, then the N turn rates."""
    return ca.reshape(u.T, 2 * agents, horizon)


def _team_value(agents: int, horizon: int, w: CostWeights, dt: float) -> ca.Function:
    """J(z0 (3, N), U (2H, N), goal (3), form (2, N))."""
    roll = _team_stage(agents, w, dt).mapaccum(f"team_roll_n{agents}_h{horizon}", horizon, [0], [0])
    z0, u = ca.MX.sym("z0", 3, agents), ca.MX.sym("u", 2 * horizon, agents)
    goal, form = ca.MX.sym("goal", 3), ca.MX.sym("form", 2, agents)
    end = roll(ca.vertcat(ca.vec(z0), 0), _stage_inputs(u, agents, horizon), goal, form)
    return ca.Function(f"value_n{agents}_h{horizon}", [z0, u, goal, form], [end[-1, -1]])


def _others_stage(agents: int, w: CostWeights, dt: float) -> ca.Function:
    """One stage of the others' summary for agent 0 (columns ordered own first): (poses (3N), inputs (2N), goal,
    form) -> (the poses after the stage, the stage's column (STAGE_PARAMS) of `_others`)."""
    acc = ca.SX.sym("acc", 3 * agents)
    uk = ca.SX.sym("uk", 2 * agents)
    goal = ca.SX.sym("goal", 3)
    form = ca.SX.sym("form", 2, agents)
    d1, d2, d3 = w.d
    r1, r2 = w.r
    n = agents
    poses = [acc[3 * j : 3 * j + 3] for j in range(agents)]
    sx = sum(p[0] for p in poses[1:])
    sy = sum(p[1] for p in poses[1:])
    sth = sum(p[2] for p in poses[1:])
    qx, qy = _kr(goal, poses[0][0] / n, poses[0][1] / n)  # own share of the centre, in K_R
    m = [0, 0, 0, 0]
    my = [0, 0]
    const = 0
    for j in range(1, agents):
        ax, ay = _kr(goal, poses[j][0] - sx / n, poses[j][1] - sy / n)
        ax, ay = ax - form[0, j] - qx, ay - form[1, j] - qy
        for e in range(4):
            m[e] += ax ** (e + 1)
        my[0] += ay
        my[1] += ay**2
        v, om = uk[j], uk[agents + j]
        const += d3 * (poses[j][2] - goal[2]) ** 4 + r1 * v**4 + r2 * om**4
    after = [unicycle_step(poses[j], uk[j], uk[agents + j], dt) for j in range(agents)]
    return ca.Function(f"others_stage_n{agents}", [acc, uk, goal, form],
                       [ca.vertcat(*after), ca.vertcat(sx, sy, sth, qx, qy, *m, *my, const)])


def _others(agents: int, horizon: int, w: CostWeights, dt: float) -> ca.Function:
    """The per-stage summary (STAGE_PARAMS, H) of the others for agent 0: (z (3, N) own first, U (2H, N), goal, form)."""
    roll = _others_stage(agents, w, dt).mapaccum(f"others_roll_n{agents}_h{horizon}", horizon, [0], [0])
    z0, u = ca.MX.sym("z0", 3, agents), ca.MX.sym("u", 2 * horizon, agents)
    goal, form = ca.MX.sym("goal", 3), ca.MX.sym("form", 2, agents)
    _, summary = roll(ca.vec(z0), _stage_inputs(u, agents, horizon), goal, form)
    return ca.Function(f"others_n{agents}_h{horizon}", [z0, u, goal, form], [summary])


def _own_stage(pose, cost, v, om, pk, goal, form, n, w: CostWeights, dt: float):
    """Returns (pose after the stage, cost with the stage's terms added) of J as a function of the own block, given
    the stage's column pk of the others' summary. Adds the terms one group at a time, as the written-out cost always has."""
    d1, d2, d3 = w.d
    r1, r2 = w.r
    sx, sy, sth, qbx, qby, m1, m2, m3, m4, n1, n2, const = (pk[i] for i in range(STAGE_PARAMS))
    ex, ey = _kr(goal, (pose[0] + sx) / n - goal[0], (pose[1] + sy) / n - goal[1])
    cost += d1 * ex**4 + d2 * ey**2 + d3 * ((pose[2] + sth) / n - goal[2]) ** 4
    rx, ry = _kr(goal, pose[0] * (1 - 1 / n) - sx / n, pose[1] * (1 - 1 / n) - sy / n)
    cost += d1 * (rx - form[0]) ** 4 + d2 * (ry - form[1]) ** 2 + d3 * (pose[2] - goal[2]) ** 4
    qx, qy = _kr(goal, pose[0] / n, pose[1] / n)
    qx, qy = qx - qbx, qy - qby  # zero at the point the summary was taken
    # sum_j (a_j - q)^4 and sum_j (b_j - q)^2 expanded in the moments of a_j, b_j
    cost += d1 * (m4 - 4 * qx * m3 + 6 * qx**2 * m2 - 4 * qx**3 * m1 + (n - 1) * qx**4)
    cost += d2 * (n2 - 2 * qy * n1 + (n - 1) * qy**2) + const
    cost += r1 * v**4 + r2 * om**4
    return unicycle_step(pose, v, om, dt), cost


def _own_derivs(horizon: int, w: CostWeights, dt: float) -> ca.Function:
    """J, its gradient and its exact Hessian with respect to the own block u (2H), from the derivatives of one stage
    (issue 25): (z0 (3), u (2H), P, goal, form (2), n) -> (J, gradient (2H), Hessian (2H, 2H)).

    The rollout x_{k+1} = f(x_k, u_k) with stage costs l_k gives the gradient by the adjoint recursion
    lambda_k = l_x + f_x' lambda_{k+1}, g_k = l_u + f_u' lambda_{k+1} (lambda_H = 0), and the Hessian from the
    Hessians Q_k of the stage Lagrangians l_k + lambda_{k+1}' f_k in (x_k, u_k): with M_H = 0,
    M_k = Q_xx + f_x' M_{k+1} f_x, the diagonal blocks are Q_uu + f_u' M_{k+1} f_u and the block (i, j), i < j, is
    S_ji' (Q_xu + f_x' M_{j+1} f_u) at stage j, S_ji = dx_j/du_i (S_{i+1,i} = f_u,i, S_{j+1,i} = f_x,j S_ji). About a
    third of the operations of automatic differentiation of the written-out cost (28k against 96k at H = 25; it
    agrees with it to about 1e-12 of the largest entry: tests/test_problem.py).
    """
    x, uk, pk, lam = ca.SX.sym("x", 3), ca.SX.sym("uk", 2), ca.SX.sym("pk", STAGE_PARAMS), ca.SX.sym("lam", 3)
    goal, form, n = ca.SX.sym("goal", 3), ca.SX.sym("form", 2), ca.SX.sym("n")
    after, cost = _own_stage(x, 0, uk[0], uk[1], pk, goal, form, n, w, dt)
    first = ca.Function("own_stage_first", [x, uk, pk, goal, form, n],
                        [ca.gradient(cost, x), ca.gradient(cost, uk), ca.jacobian(after, x), ca.jacobian(after, uk)])
    second = ca.Function("own_stage_second", [x, uk, pk, goal, form, n, lam],
                         [ca.hessian(cost + ca.dot(lam, after), ca.vertcat(x, uk))[0]])
    z0, u, p = ca.SX.sym("z0", 3), ca.SX.sym("u", 2 * horizon), ca.SX.sym("P", STAGE_PARAMS, horizon)
    goal, form, n = ca.SX.sym("goal", 3), ca.SX.sym("form", 2), ca.SX.sym("n")
    pose, total, stage = z0, 0, []
    for k in range(horizon):  # J written out stage after stage: the same numbers as `_own_value`'s loop
        stage.append((pose, u[2 * k : 2 * k + 2], p[:, k], goal, form, n))
        pose, total = _own_stage(pose, total, u[2 * k], u[2 * k + 1], p[:, k], goal, form, n, w, dt)
    lx, lu, fx, fu = zip(*(first(*a) for a in stage), strict=True)
    lam = [ca.SX.zeros(3)] * (horizon + 1)
    grad = [None] * horizon
    for k in reversed(range(horizon)):
        lam[k] = lx[k] + fx[k].T @ lam[k + 1]
        grad[k] = lu[k] + fu[k].T @ lam[k + 1]
    m = ca.SX.zeros(3, 3)
    cross, diag = [None] * horizon, [None] * horizon
    for k in reversed(range(horizon)):
        q = second(*stage[k], lam[k + 1])
        cross[k] = q[:3, 3:] + fx[k].T @ m @ fu[k]
        diag[k] = q[3:, 3:] + fu[k].T @ m @ fu[k]
        m = q[:3, :3] + fx[k].T @ m @ fx[k]
    hess = ca.SX.zeros(2 * horizon, 2 * horizon)
    for i in range(horizon):
        hess[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = diag[i]
        sens = fu[i]
        for j in range(i + 1, horizon):
            block = sens.T @ cross[j]
            hess[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = block
            hess[2 * j : 2 * j + 2, 2 * i : 2 * i + 2] = block.T
            sens = fx[j] @ sens
    return ca.Function(f"own_derivs_h{horizon}", [z0, u, p, goal, form, n], [total, ca.vertcat(*grad), hess])


def _own_value(horizon: int, w: CostWeights, dt: float) -> ca.Function:
    """J of the own block, a loop over the stages: (z0 (3), u (2H), P, goal, form (2), n) -> J."""
    acc, uk, pk = ca.SX.sym("acc", 4), ca.SX.sym("uk", 2), ca.SX.sym("pk", STAGE_PARAMS)
    goal, form, n = ca.SX.sym("goal", 3), ca.SX.sym("form", 2), ca.SX.sym("n")
    pose, cost = _own_stage(acc[:3], acc[3], uk[0], uk[1], pk, goal, form, n, w, dt)
    stage = ca.Function("own_stage", [acc, uk, pk, goal, form, n], [ca.vertcat(pose, cost)])
    roll = stage.mapaccum(f"own_roll_h{horizon}", horizon, [0], [0])
    z0, u, p = ca.MX.sym("z0", 3), ca.MX.sym("u", 2 * horizon), ca.MX.sym("P", STAGE_PARAMS, horizon)
    goal, form, n = ca.MX.sym("goal", 3), ca.MX.sym("form", 2), ca.MX.sym("n")
    end = roll(ca.vertcat(z0, 0), ca.reshape(u, 2, horizon), p, goal, form, n)
    return ca.Function(f"own_value_h{horizon}", [z0, u, p, goal, form, n], [end[-1, -1]])


CHUNKS = (64, 8, 1)  # columns per native call; a count is split greedily into these
VALUE_CHUNKS = (256, *CHUNKS)  # the cheap value functions: fewer calls, less Python per column
WIDE = 64  # chunks from which a loop over the horizon is written out, see Mapped
FEW_CHUNKS = (2, 1)  # own_trials: the line search of one agent or two (dmpc.agent.FEW_ROWS)


class Mapped:
    """fn over K column blocks of every input: `f(*blocks) -> list of blocks`, compiled per chunk size.

    A block stack is a C-ordered array (K, cols, rows): the transposed (rows, cols) blocks, which
    is exactly the memory of the column-major (rows, K cols) buffer the compiled code reads. One
    agent (K = 1) and a batch of S N agents call the same functions, so they round the same way.
    A loop over the horizon (the value functions) is mapped as it is for the small chunks an agent
    calls, and written out (`expand`: the same operations, the same numbers) from WIDE columns on,
    where the code stays in the caches over a call's columns and the loop's own work would show.
    """

    def __init__(self, fn: ca.Function, chunks: tuple[int, ...] = CHUNKS):
        self.fn, self.chunks = fn, chunks
        self._out_shapes = [(fn.size2_out(i), fn.size1_out(i)) for i in range(fn.n_out())]
        self._compiled: dict[int, Compiled] = {}
        self.seconds, self.columns = 0.0, 0  # in the native calls (with their buffer copies), for benchmarks

    def get(self, size: int) -> Compiled:
        """Returns the compiled function of `size` column blocks (compiling or loading it the first time)."""
        if size not in self._compiled:
            fn = self.fn
            if size >= WIDE and not fn.is_a("SXFunction"):
                fn = fn.expand()
            if size > 1:
                ins = [ca.MX.sym(fn.name_in(i), fn.size1_in(i), fn.size2_in(i) * size) for i in range(fn.n_in())]
                fn = ca.Function(f"{fn.name()}_k{size}", ins, fn.map(size).call(ins))
            self._compiled[size] = Compiled(fn)
        return self._compiled[size]

    def __call__(self, *blocks: np.ndarray) -> list[np.ndarray]:
        k_all = len(blocks[0])
        if k_all in self._compiled:  # one call of a size already loaded (an agent's usual case): no chunking
            fn = self.get(k_all)  # through get, which tools.bench.count wraps to count the calls
            args = [b.reshape(k_all * b.shape[1], b.shape[2]).T for b in blocks]
            started = time.perf_counter()
            results = fn(*args)
            self.seconds += time.perf_counter() - started
            self.columns += k_all
            return [res.T.reshape(k_all, *shape).copy() for res, shape in zip(results, self._out_shapes, strict=True)]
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
            fn = self.get(size)
            started = time.perf_counter()
            results = fn(*args)
            self.seconds += time.perf_counter() - started
            for out, res in zip(outs, results, strict=True):
                out[k : k + take] = res.T.reshape(size, *out.shape[1:])[:take]
            k += take
        self.columns += k_all
        return outs


@dataclass(frozen=True)
class Kernels:
    """The native functions of J for N agents and horizon H, each mapped over column blocks."""

    others: Mapped  # (z (3, N) own first, U (2H, N), goal (3), form (2, N)) -> summary (12, H)
    own_derivs: Mapped  # (z0 (3), u (2H), summary, goal, form (2), n) -> J, grad (2H), Hessian (2H, 2H)
    own_value: Mapped  # same inputs -> J
    own_trials: Mapped  # own_value of TRIALS own blocks u (2H, TRIALS), the other inputs shared -> J (1, TRIALS)
    value: Mapped  # (z (3, N), U (2H, N), goal, form (2, N)) -> J

    def all(self) -> tuple[Mapped, ...]:
        return self.others, self.own_derivs, self.own_value, self.own_trials, self.value


DEFAULT_WEIGHTS = CostWeights()


def kernels(agents: int, horizon: int, weights: CostWeights = DEFAULT_WEIGHTS, dt: float = DT_S) -> Kernels:
    """Returns the compiled functions of J (one set per process and size; shared by every agent of it)."""
    return _kernels(agents, horizon, weights, float(dt))


@cache
def _kernels(agents: int, horizon: int, weights: CostWeights, dt: float) -> Kernels:
    derivs = _own_derivs(horizon, weights, dt)
    ins = [ca.MX.sym(derivs.name_in(i), *derivs.sparsity_in(i).shape) for i in range(derivs.n_in())]
    c, g, h = derivs(*ins)
    # Dense, so it is written straight into its buffer; transposed, so a block stack reads H[k, i, j].
    dense = ca.Function(f"batch_own_derivs_h{horizon}", ins, [c, g, ca.densify(h).T])
    value = _own_value(horizon, weights, dt)
    vins = [ca.MX.sym(value.name_in(i), *value.sparsity_in(i).shape) for i in range(value.n_in())]
    vins[1] = ca.MX.sym("u", 2 * horizon, TRIALS)
    trials = ca.Function(f"own_trials_h{horizon}", vins, [value.map(TRIALS)(*vins)])
    return Kernels(Mapped(_others(agents, horizon, weights, dt)), Mapped(dense), Mapped(value, VALUE_CHUNKS),
                   Mapped(trials, FEW_CHUNKS), Mapped(_team_value(agents, horizon, weights, dt), VALUE_CHUNKS))


AGENT_CHUNKS = {"others": (1,), "own_derivs": (1,), "own_value": (), "own_trials": (1,), "value": (8, 1)}


def warm_up(agents: int, horizon: int = 20, agent_only: bool = False) -> None:
    """Compiles (first time) and loads the functions for N agents, so timings exclude it. agent_only: just
    the chunk sizes one agent process calls (dmpc.agent with K = 1: what the runtime image precompiles,
    see Dockerfile, stage `kernels`); else every chunk size (the batched engine)."""
    kern = kernels(agents, horizon)
    for name, sizes in AGENT_CHUNKS.items():
        mapped = getattr(kern, name)
        for size in sizes if agent_only else mapped.chunks:
            mapped.get(size)


def kernel_seconds(agents: int, horizon: int = 20) -> dict[str, tuple[float, int]]:
    """Returns {kernel: (seconds, columns)} spent so far in this process's mapped functions for N agents."""
    return {m.fn.name(): (m.seconds, m.columns) for m in kernels(agents, horizon).all()}


def kernel_instructions(agents: int, horizon: int = 20) -> dict[str, int]:
    """Returns {kernel: scalar instructions per column} of the mapped functions for N agents."""
    return {m.fn.name(): (m.fn if m.fn.is_a("SXFunction") else m.fn.expand()).n_instructions()
            for m in kernels(agents, horizon).all()}


@dataclass(frozen=True)
class OwnBlock:
    """What agent i knows of J around its current view: value, own gradient and Hessian."""

    cost: float
    grad: np.ndarray  # (2H,)
    hess: np.ndarray  # (2H, 2H)
    fixed: tuple  # the others' summary, for evaluating trial own blocks


@dataclass
class FormationProblem:
    """J for N robots with horizon H, and what an agent needs to descend on its own block.

    Plans are arrays (N, H, 2) of (v, omega); poses (N, 3); goal the centre pose (3,);
    formation (N, 2) desired offsets in the goal frame. `kernels` are the compiled functions that
    dmpc.agent's steps call for one agent or for many.
    """

    agents: int
    horizon: int
    dt: float = DT_S
    weights: CostWeights = field(default_factory=CostWeights)
    box: InputBox = field(default_factory=InputBox)

    def __post_init__(self) -> None:
        if self.agents < 2:
            raise ValueError(f"a formation needs at least 2 agents, got {self.agents}")
        if self.horizon < 1:
            raise ValueError(f"the horizon must be at least 1, got {self.horizon}")
        self.kernels = kernels(self.agents, self.horizon, self.weights, self.dt)
        self.block_upper = np.tile(self.box.upper, self.horizon)  # bound of a flattened own block (2H,)
        self.block_upper.flags.writeable = False

    def value(self, poses: np.ndarray, plans: np.ndarray, goal: np.ndarray, formation: np.ndarray) -> float:
        """Returns J(z, u) for poses (N, 3) and plans (N, H, 2)."""
        return float(self.values(poses, plans[None], goal, formation)[0])

    def values(self, poses, plans_batch: np.ndarray, goal, formation) -> np.ndarray:
        """Returns J for each of the plan sets (K, N, H, 2), in as few calls as the chunks allow."""
        k, n = len(plans_batch), self.agents
        rep = (k, 1, 1)
        return self.kernels.value(np.tile(poses, rep), plans_batch.reshape(k, n, -1), np.tile(goal, rep),
                                  np.tile(formation, rep))[0][:, 0, 0]

    def own_derivatives(self, agent: int, poses, plans, goal, formation) -> OwnBlock:
        """Returns J, gradient (2H,) and Hessian (2H, 2H) with respect to plans[agent], flattened (v0, w0, v1, ...)."""
        order = [agent] + [j for j in range(self.agents) if j != agent]
        goal_b, n = np.asarray(goal, float)[None, None], self.agents
        (summary,) = self.kernels.others(poses[order][None], plans[order].reshape(1, n, -1), goal_b,
                                         formation[order][None])
        fixed = (poses[agent][None, None], summary, goal_b, formation[agent][None, None], np.full((1, 1, 1), float(n)))
        cost, grad, hess = self.kernels.own_derivs(fixed[0], plans[agent].reshape(1, 1, -1), *fixed[1:])
        return OwnBlock(float(cost[0, 0, 0]), grad[0, 0], hess[0], fixed)

    def own_trial_values(self, block: OwnBlock, trials: np.ndarray) -> np.ndarray:
        """Returns J for own blocks trials (K, 2H), the others held as when `block` was taken."""
        k = len(trials)
        fixed = [np.repeat(x, k, axis=0) for x in block.fixed]
        return self.kernels.own_value(fixed[0], trials[:, None], *fixed[1:])[0][:, 0, 0]
