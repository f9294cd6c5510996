"""The common optimal control problem J(z(t), u(.|t)) and its own-block derivatives.

    python -c "from dmpc.problem import *; p = FormationProblem(4, 20); print(p)"

Agent i needs, per iteration, J with the others' inputs held fixed, its gradient and its Hessian
with respect to its own block u_i (2H numbers). Differentiating the full cost costs O(N) work per
Hessian entry. Instead the others enter the own cost only through a few numbers per stage
(`_others_sx`): the sums of their poses and the first four moments of their offsets to the
formation, so the own-block function depends on H only and serves every N. Moments are taken
about the own robot's current contribution, so no large numbers cancel near convergence.
"""

from __future__ import annotations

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


def _full_cost_sx(agents: int, horizon: int, w: CostWeights, dt: float):
    z0 = ca.SX.sym("z0", 3, agents)
    u = ca.SX.sym("u", 2 * horizon, agents)
    goal = ca.SX.sym("goal", 3)
    form = ca.SX.sym("form", 2, agents)
    poses = [z0[:, j] for j in range(agents)]
    cost = 0
    for k in range(horizon):
        inputs = [(u[2 * k, j], u[2 * k + 1, j]) for j in range(agents)]
        cost += stage_cost_sx(poses, inputs, goal, form, w)
        poses = [unicycle_step(poses[j], *inputs[j], dt) for j in range(agents)]
    return [z0, u, goal, form], cost


def _others_sx(agents: int, horizon: int, w: CostWeights, dt: float):
    """Per-stage summary (STAGE_PARAMS, H) of the others for agent 0 (columns ordered own first)."""
    z0 = ca.SX.sym("z0", 3, agents)
    u = ca.SX.sym("u", 2 * horizon, agents)
    goal = ca.SX.sym("goal", 3)
    form = ca.SX.sym("form", 2, agents)
    d1, d2, d3 = w.d
    r1, r2 = w.r
    n = agents
    poses = [z0[:, j] for j in range(agents)]
    cols = []
    for k in range(horizon):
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
            v, om = u[2 * k, j], u[2 * k + 1, j]
            const += d3 * (poses[j][2] - goal[2]) ** 4 + r1 * v**4 + r2 * om**4
        cols.append(ca.vertcat(sx, sy, sth, qx, qy, *m, *my, const))
        poses = [unicycle_step(poses[j], u[2 * k, j], u[2 * k + 1, j], dt) for j in range(agents)]
    return [z0, u, goal, form], ca.horzcat(*cols)


def _own_cost_sx(horizon: int, w: CostWeights, dt: float):
    """J as a function of the own block u (2H) given the others' summary P (STAGE_PARAMS, H)."""
    z0 = ca.SX.sym("z0", 3)
    u = ca.SX.sym("u", 2 * horizon)
    p = ca.SX.sym("P", STAGE_PARAMS, horizon)
    goal = ca.SX.sym("goal", 3)
    form = ca.SX.sym("form", 2)
    n = ca.SX.sym("n")
    d1, d2, d3 = w.d
    r1, r2 = w.r
    pose = z0
    cost = 0
    for k in range(horizon):
        sx, sy, sth, qbx, qby, m1, m2, m3, m4, n1, n2, const = (p[i, k] for i in range(STAGE_PARAMS))
        ex, ey = _kr(goal, (pose[0] + sx) / n - goal[0], (pose[1] + sy) / n - goal[1])
        cost += d1 * ex**4 + d2 * ey**2 + d3 * ((pose[2] + sth) / n - goal[2]) ** 4
        rx, ry = _kr(goal, pose[0] * (1 - 1 / n) - sx / n, pose[1] * (1 - 1 / n) - sy / n)
        cost += d1 * (rx - form[0]) ** 4 + d2 * (ry - form[1]) ** 2 + d3 * (pose[2] - goal[2]) ** 4
        qx, qy = _kr(goal, pose[0] / n, pose[1] / n)
        qx, qy = qx - qbx, qy - qby  # zero at the point the summary was taken
        # sum_j (a_j - q)^4 and sum_j (b_j - q)^2 expanded in the moments of a_j, b_j
        cost += d1 * (m4 - 4 * qx * m3 + 6 * qx**2 * m2 - 4 * qx**3 * m1 + (n - 1) * qx**4)
        cost += d2 * (n2 - 2 * qy * n1 + (n - 1) * qy**2) + const
        v, om = u[2 * k], u[2 * k + 1]
        cost += r1 * v**4 + r2 * om**4
        pose = unicycle_step(pose, v, om, dt)
    return [z0, u, p, goal, form, n], cost


@cache
def _own_functions(horizon: int, w: CostWeights, dt: float):
    args, cost = _own_cost_sx(horizon, w, dt)
    hess, grad = ca.hessian(cost, args[1])
    derivs = ca.Function(f"own_derivs_h{horizon}", args, [cost, grad, hess])
    value = ca.Function(f"own_value_h{horizon}", args, [cost])
    return Compiled(derivs), Compiled(_batched(value, 1, TRIALS))


@cache
def _team_functions(agents: int, horizon: int, w: CostWeights, dt: float, batch: int):
    args, summary = _others_sx(agents, horizon, w, dt)
    others = ca.Function(f"others_n{agents}_h{horizon}", args, [summary])
    args, cost = _full_cost_sx(agents, horizon, w, dt)
    value = ca.Function(f"value_n{agents}_h{horizon}", args, [cost])
    return Compiled(others), Compiled(value), Compiled(_batched(value, 1, batch))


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
    formation (N, 2) desired offsets in the goal frame.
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
        self._own, self._own_trials = _own_functions(self.horizon, self.weights, self.dt)
        self.batch = self.agents + 4  # candidates per convex step, see dmpc.agent
        self._others, self._value, self._values = _team_functions(
            self.agents, self.horizon, self.weights, self.dt, self.batch
        )

    def value(self, poses: np.ndarray, plans: np.ndarray, goal: np.ndarray, formation: np.ndarray) -> float:
        """Returns J(z, u) for poses (N, 3) and plans (N, H, 2)."""
        return float(self._value(poses.T, _columns(plans), goal, formation.T)[0][0, 0])

    def values(self, poses, plans_batch: np.ndarray, goal, formation) -> np.ndarray:
        """Returns J for each of up to `batch` plan sets (K, N, H, 2), in one call."""
        k = len(plans_batch)
        if k > self.batch:
            return np.concatenate([self.values(poses, plans_batch[i : i + self.batch], goal, formation)
                                   for i in range(0, k, self.batch)])
        cols = np.concatenate([_columns(p) for p in plans_batch] + [_columns(plans_batch[-1])] * (self.batch - k), 1)
        return self._values(poses.T, cols, goal, formation.T)[0].ravel()[:k].copy()

    def _own_args(self, agent: int, poses, plans, goal, formation):
        order = [agent] + [j for j in range(self.agents) if j != agent]
        summary = self._others(poses[order].T, _columns(plans[order]), goal, formation[order].T)[0].copy()
        return poses[agent], summary, goal, formation[agent], float(self.agents)

    def own_derivatives(self, agent: int, poses, plans, goal, formation) -> OwnBlock:
        """Returns J, gradient (2H,) and Hessian (2H, 2H) with respect to plans[agent], flattened (v0, w0, v1, ...)."""
        z0, summary, goal, form, n = self._own_args(agent, poses, plans, goal, formation)
        cost, grad, hess = self._own(z0, plans[agent].ravel(), summary, goal, form, n)
        return OwnBlock(float(cost[0, 0]), grad.ravel().copy(), hess.copy(), (z0, summary, goal, form, n))

    def own_trial_values(self, block: OwnBlock, trials: np.ndarray) -> np.ndarray:
        """Returns J for up to TRIALS own blocks (K, 2H), the others held as when `block` was taken."""
        k = len(trials)
        cols = np.empty((2 * self.horizon, TRIALS))
        cols[:, :k] = trials.T
        cols[:, k:] = trials[-1][:, None]
        z0, p, goal, form, n = block.fixed
        return self._own_trials(z0, cols, p, goal, form, n)[0].ravel()[:k].copy()


def _batched(fn: ca.Function, varying: int, batch: int) -> ca.Function:
    """Returns fn evaluated on `batch` column blocks of input `varying`, the other inputs shared."""
    args = [ca.MX.sym(fn.name_in(i), *fn.sparsity_in(i).shape) for i in range(fn.n_in())]
    args[varying] = ca.MX.sym(fn.name_in(varying), fn.size1_in(varying), fn.size2_in(varying) * batch)
    return ca.Function(f"{fn.name()}_x{batch}", args, [fn.map(batch)(*args)])


def _columns(plans: np.ndarray) -> np.ndarray:
    """(N, H, 2) -> (2H, N), the column-per-robot layout of the compiled functions."""
    return plans.reshape(plans.shape[0], -1).T
