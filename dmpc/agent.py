"""One DMPC agent: the Stewart-Wright-Rawlings iteration on its own block (DESIGN section 4).

    python -m dmpc.closed_loop   # the in-process loop that drives N of these

Per time step:  begin_step(poses); p_bar times { propose() -> exchange -> combine(candidates) };
applied_input(); end_step().  The agent knows arrays only; who carries the candidates (a channel
model in `dmpc simulate`, Zenoh in the swarm) is the caller's business.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dmpc.problem import TRIALS, FormationProblem

Direction = Literal["newton", "gradient"]
Combination = Literal["bold", "safeguarded", "plain"]
Policy = Literal["sender-exact", "consistent"]
BOLD_STEPS = (1.0, 0.5)  # convex-step weights tried before 1/N, see `combine`


@dataclass(frozen=True)
class SolverConfig:
    iterations_per_step: int = 3  # p_bar
    direction: Direction = "newton"
    step_initial: float = 0.1  # alpha bar
    step_factor: float = 0.5  # beta
    armijo: float = 0.5  # sigma
    max_trials: int = 32  # backtracking steps before giving up on this iteration
    combination: Combination = "bold"
    policy: Policy = "sender-exact"
    shift_floor: float = 1e-10  # Hessian shift, see positive_definite
    shift_margin: float = 0.0

    def __post_init__(self) -> None:
        if self.iterations_per_step < 1:
            raise ValueError(f"iterations_per_step must be >= 1, got {self.iterations_per_step}")
        if not (0 < self.step_factor < 1 and 0 < self.armijo < 1 and self.step_initial > 0):
            raise ValueError("need step_initial > 0 and step_factor, armijo in (0, 1)")


def positive_definite(hess: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns the Cholesky factor of hess + tau I: tau = 0 if hess is positive definite, else
    tau = (1 + margin) |lambda_min| + floor max|H_ii|.

    Far from the goal the own-block Hessian is often strongly indefinite. One eigvalsh (about
    60 us at 2H = 50) replaces the ten to twenty trial factorisations of a growing shift. The
    nearly singular result can give a Newton step that no backtracking accepts; `propose` then
    falls back to the gradient. docs/CONVERGENCE.md compares this with a larger margin.
    """
    diag = np.diag(hess)
    scale = max(1.0, float(np.max(np.abs(diag))))
    eye = np.eye(len(hess))
    if np.min(diag) > 0:
        try:
            return np.linalg.cholesky(hess)
        except np.linalg.LinAlgError:
            pass
    if np.min(diag) >= 0:
        # Singular but not indefinite, the usual case: the last input enters J only through its own
        # input cost, so its row is exactly 0 once it is 0. The floor alone is what eigvalsh would give.
        try:
            return np.linalg.cholesky(hess + floor * scale * eye)
        except np.linalg.LinAlgError:
            pass
    tau = (1 + margin) * max(0.0, -float(np.linalg.eigvalsh(hess)[0])) + floor * scale
    while True:  # rounding can leave the shifted matrix a hair short of positive definite
        try:
            return np.linalg.cholesky(hess + tau * eye)
        except np.linalg.LinAlgError:
            tau = 2 * tau


def newton_direction(grad: np.ndarray, hess: np.ndarray, lower, upper, u: np.ndarray,
                     floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns the projected-Newton direction (Bertsekas 1982) for min J on the box.

    Variables at a bound whose gradient pushes outward are held (gradient step, which projection
    zeroes); on the free ones the Newton system with the Hessian shifted to be positive definite.
    """
    eps = min(1e-3, float(np.linalg.norm(u - np.clip(u - grad, lower, upper))))
    held = ((u <= lower + eps) & (grad > 0)) | ((u >= upper - eps) & (grad < 0))
    d = -grad.copy()
    free = ~held
    if free.any():
        chol = positive_definite(hess[np.ix_(free, free)], floor, margin)
        d[free] = -np.linalg.solve(chol.T, np.linalg.solve(chol, grad[free]))
    return d


class Agent:
    """Agent `index` of a formation: holds its view u^p (N, H, 2) of everybody's inputs."""

    def __init__(self, index: int, problem: FormationProblem, goal: np.ndarray, formation: np.ndarray,
                 config: SolverConfig | None = None):
        self.index = index
        self.problem = problem
        self.goal = np.asarray(goal, float)
        self.formation = np.asarray(formation, float)
        self.config = config or SolverConfig()
        n, h = problem.agents, problem.horizon
        self.iterate = np.zeros((n, h, 2))
        self.poses = np.zeros((n, 3))
        self.upper = np.tile(problem.box.upper, h)
        self.value_function = float("nan")  # J at the current iterate
        self.last_step_size = 0.0
        self.weight_counts: dict[str, int] = {}  # which convex-step weight was taken, how often

    def begin_step(self, poses: np.ndarray) -> None:
        self.poses = np.asarray(poses, float)
        self.value_function = self._value(self.iterate)

    def _value(self, plans: np.ndarray) -> float:
        return self.problem.value(self.poses, plans, self.goal, self.formation)

    def propose(self) -> np.ndarray:
        """Returns the candidate u~_i (H, 2): one projected, backtracked descent step on the own block."""
        cfg, i = self.config, self.index
        block = self.problem.own_derivatives(i, self.poses, self.iterate, self.goal, self.formation)
        grad = block.grad
        u = self.iterate[i].ravel()
        if cfg.direction == "newton":
            d = newton_direction(grad, block.hess, -self.upper, self.upper, u, cfg.shift_floor, cfg.shift_margin)
        else:
            d = -grad
        step = self._backtrack(block, u, d)
        if step is None and cfg.direction == "newton":  # Newton found no Armijo step: the gradient always can
            step = self._backtrack(block, u, -grad)
        if step is None:
            self.last_step_size = 0.0
            return self.iterate[i].copy()
        return step.reshape(-1, 2)

    def _backtrack(self, block, u: np.ndarray, d: np.ndarray) -> np.ndarray | None:
        """Returns the first projected trial P(u + alpha d), alpha = alpha_bar beta^m, meeting Armijo."""
        cfg = self.config
        alpha = cfg.step_initial
        for _ in range(0, cfg.max_trials, TRIALS):
            alphas = alpha * cfg.step_factor ** np.arange(TRIALS)
            trials = np.clip(u + alphas[:, None] * d, -self.upper, self.upper)
            values = self.problem.own_trial_values(block, trials)
            decrease = cfg.armijo * ((trials - u) @ block.grad)
            ok = np.flatnonzero(values <= block.cost + np.minimum(decrease, 0.0))
            if ok.size:
                self.last_step_size = float(alphas[ok[0]])
                return trials[ok[0]]
            alpha = alphas[-1] * cfg.step_factor
        return None

    def combine(self, candidates: dict[int, np.ndarray]) -> None:
        """Convex step: u_j <- (1 - w) u_j + w u~_j for the candidates given; missing peers stay.

        `combination`: `plain` uses w = 1/N. `safeguarded` checks the paper's condition
        J(u+) <= sum_j w_j J(u~_j, u_-j) and drops the worst direction until it holds. `bold`
        first tries w = 1 and 1/2 under the same condition, then falls back to `safeguarded`.
        All agents with the same information take the same decision, so views stay equal.
        """
        n = self.problem.agents
        cand = self.iterate.copy()
        for j, plan in candidates.items():
            cand[j] = plan
        step = cand - self.iterate
        w_plain = 1.0 / n
        if self.config.combination == "plain":
            self._take(self.iterate + w_plain * step, self._value(self.iterate + w_plain * step), "1/N")
            return
        weights = (BOLD_STEPS if self.config.combination == "bold" else ()) + (w_plain,)
        # One batched call: each agent's candidate alone, then the joint steps.
        singles = np.repeat(self.iterate[None], n, axis=0)
        singles[np.arange(n), np.arange(n)] = cand
        batch = np.concatenate([singles, self.iterate[None] + np.array(weights)[:, None, None, None] * step[None]])
        values = self.problem.values(self.poses, batch, self.goal, self.formation)
        single_values, joint_values = values[:n], values[n:]
        bound = float(np.mean(single_values))
        for w, v in zip(weights, joint_values, strict=True):
            if v <= bound:
                self._take(self.iterate + w * step, float(v), "1/N" if w == w_plain else f"{w:g}")
                return
        # Safeguard: drop the worst direction, renormalise the weights, retry.
        keep = list(np.argsort(single_values))
        while len(keep) > 1:
            keep.pop()
            mask = np.zeros((n, 1, 1))
            mask[keep] = 1.0 / len(keep)
            trial = self.iterate + mask * step
            v = self._value(trial)
            if v <= float(np.mean(single_values[keep])):
                self._take(trial, v, "dropped")
                return
        self._take(singles[keep[0]], float(single_values[keep[0]]), "dropped")

    def _take(self, iterate: np.ndarray, value: float, weight: str) -> None:
        self.iterate = iterate
        self.value_function = value
        self.weight_counts[weight] = self.weight_counts.get(weight, 0) + 1

    def applied_input(self) -> np.ndarray:
        """Returns u_i(t|t) (2,), the first input of the own block of the last iterate."""
        return self.iterate[self.index, 0].copy()

    def end_step(self) -> None:
        """Warm start for t+1: every block shifted by one step, last input repeated."""
        self.iterate = np.concatenate([self.iterate[:, 1:], self.iterate[:, -1:]], axis=1)

    def shifted(self, plan: np.ndarray, steps: int) -> np.ndarray:
        """Returns a plan (H, 2) received `steps` time steps ago, aligned to now the same way."""
        if steps <= 0:
            return plan
        steps = min(steps, len(plan))
        return np.concatenate([plan[steps:], np.repeat(plan[-1:], steps, axis=0)])
