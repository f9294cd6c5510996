"""The Stewart-Wright-Rawlings iteration (DESIGN section 4), one vectorised step for one agent or many.

    python -m dmpc.closed_loop   # the in-process loop that drives N agents

Per time step:  begin_step(poses); p_bar times { propose() -> exchange -> combine(candidates) };
applied_input(); end_step().  `own_steps` and `convex_steps` compute these for K agents at once,
every native call batched over them: `Agent` is K = 1 (the swarm's agent, `dmpc simulate`), and
dmpc.batch runs K = S N agents of S scenarios in lockstep. One implementation, so the two round
the same way. The agent knows arrays only; who carries the candidates (a channel model in
`dmpc simulate`, Zenoh in the swarm) is the caller's business.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dmpc.problem import CHUNKS, FEW_CHUNKS, TRIALS, FormationProblem

Direction = Literal["newton", "gradient"]
Combination = Literal["bold", "safeguarded", "plain"]
Policy = Literal["sender-exact", "consistent"]
BOLD_STEPS = (1.0, 0.5)  # convex-step weights tried before 1/N, see `convex_steps`
FEW_ROWS = FEW_CHUNKS[0]  # line searches of at most this many agents value all TRIALS step sizes in one call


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


# -- linear algebra on stacks of K members (one agent: K = 1) ------------------------------------

try:  # numpy's own gufuncs, the LAPACK calls of np.linalg without its checks (10 to 20 us a call): a failed member
    # comes back as NaN instead of failing the whole stack
    from numpy.linalg import _umath_linalg

    def _cholesky_or_nan(a: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return _umath_linalg.cholesky_lo(a, signature="d->d")

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """np.linalg.solve of stacks a (G, m, m), b (G, m, 1); a singular member gives NaN."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return _umath_linalg.solve(a, b, signature="dd->d")

    def _eigvalsh(a: np.ndarray) -> np.ndarray:
        """np.linalg.eigvalsh of a stack (G, m, m), ascending."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return _umath_linalg.eigvalsh_lo(a, signature="d->d")
except ImportError:  # pragma: no cover - a numpy without it: np.linalg, one Cholesky call per member
    _solve, _eigvalsh = np.linalg.solve, np.linalg.eigvalsh

    def _cholesky_or_nan(a: np.ndarray) -> np.ndarray:
        out = np.full_like(a, np.nan)
        for k, m in enumerate(a):
            try:
                out[k] = np.linalg.cholesky(m)
            except np.linalg.LinAlgError:
                pass
        return out


@functools.cache
def _eye(m: int) -> np.ndarray:
    eye = np.eye(m)
    eye.flags.writeable = False
    return eye


def _failed(chol: np.ndarray) -> np.ndarray:
    return np.isnan(chol[:, -1, -1])  # a failed member is NaN throughout, a factor's corner is sqrt(> 0)


def positive_definite(hess: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns the Cholesky factors (G, m, m) of each hess (G, m, m) + tau I: tau = 0 if the member is positive
    definite, else tau = (1 + margin) |lambda_min| + floor max|H_ii| (see `shifted_cholesky`)."""
    return shifted_cholesky(hess, floor, margin)[0]


def shifted_cholesky(hess: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Returns (Cholesky factors (G, m, m), shifts tau (G,)) of each hess (G, m, m) + tau I, positive definite.

    Far from the goal the own-block Hessian is often strongly indefinite. One eigvalsh (about 60 us
    at 2H = 40) replaces the ten to twenty trial factorisations of a growing shift. The nearly
    singular result can give a Newton step that no backtracking accepts; `own_steps` then falls back
    to the gradient. docs/CONVERGENCE.md compares this with a larger margin.
    """
    diag = hess.diagonal(0, 1, 2)
    top = np.abs(diag).max(axis=1)
    scale = np.where(top > 1.0, top, 1.0)  # max(1.0, top), NaN handled like Python's max
    tau = np.zeros(len(hess))
    chol = _cholesky_or_nan(hess)  # fails, cheaply, where a diagonal entry is not positive
    todo = np.flatnonzero(_failed(chol))
    if not todo.size:
        return chol, tau
    eye = _eye(hess.shape[1])
    # Singular but not indefinite, the usual case: the last input enters J only through its own input
    # cost, so its row is exactly 0 once it is 0. The floor alone is what eigvalsh would give.
    semi = todo[diag[todo].min(axis=1) >= 0]
    if semi.size:
        tau[semi] = floor * scale[semi]
        got = _cholesky_or_nan(hess[semi] + tau[semi, None, None] * eye)
        ok = ~_failed(got)
        chol[semi[ok]] = got[ok]
        todo = np.flatnonzero(_failed(chol))
        if not todo.size:
            return chol, tau
    # Indefinite: one eigvalsh (about 60 us at 2H = 40) for the smallest shift.
    lam = -_eigvalsh(hess[todo])[:, 0]
    tau[todo] = (1 + margin) * np.where(lam > 0.0, lam, 0.0) + floor * scale[todo]
    for _ in range(2000):  # rounding can leave a shifted matrix a hair short of positive definite
        got = _cholesky_or_nan(hess[todo] + tau[todo, None, None] * eye)
        bad = _failed(got)
        chol[todo[~bad]] = got[~bad]
        if not bad.any():
            return chol, tau
        todo = todo[bad]
        tau[todo] *= 2
    raise np.linalg.LinAlgError("no shift makes the Hessian positive definite (NaN in it?)")


def newton_directions(grad: np.ndarray, hess: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      u: np.ndarray, floor: float = 1e-10, margin: float = 0.0) -> np.ndarray:
    """Returns projected-Newton directions (K, 2H) (Bertsekas 1982) for min J on the box, for rows of grad,
    u (K, 2H) and hess (K, 2H, 2H).

    Variables at a bound whose gradient pushes outward are held (gradient step, which projection
    zeroes); on the free ones the Newton system with the Hessian shifted to be positive definite,
    solved with one LU of the shifted matrix (the Cholesky factor only proves it positive definite).
    One stack per size of the free set: the reduced systems are smaller, and eigvalsh (about 50 us at
    2H = 40, the largest cost here) grows as the cube of their size.
    """
    r = u - np.clip(u - grad, lower, upper)
    norm = np.sqrt(np.matmul(r[:, None, :], r[:, :, None])[:, 0, 0])  # the same ddot as np.linalg.norm
    eps = np.where(norm < 1e-3, norm, 1e-3)[:, None]  # min(1e-3, norm)
    held = ((u <= lower + eps) & (grad > 0)) | ((u >= upper - eps) & (grad < 0))
    d = -grad.copy()
    free = ~held
    counts = free.sum(axis=1)
    full = grad.shape[1]
    for m in np.unique(counts[counts > 0]).tolist():
        rows = np.flatnonzero(counts == m)
        if m == full:  # nothing held (the common case near the goal): no gather
            a = hess.copy() if rows.size == len(grad) else hess[rows]
            g = grad if rows.size == len(grad) else grad[rows]
        else:
            idx = np.nonzero(free[rows])[1].reshape(len(rows), m)  # (G, m) free positions, ascending
            a = hess[rows[:, None, None], idx[:, :, None], idx[:, None, :]]
            g = grad[rows[:, None], idx]
        _, tau = shifted_cholesky(a, floor, margin)
        diag = np.arange(m)
        a[:, diag, diag] += tau[:, None]
        step = _solve(a, g[:, :, None])[:, :, 0]
        if m == full:
            d[rows] = -step
        else:
            d[rows[:, None], idx] = -step
    return d


# -- the own step --------------------------------------------------------------------------------


def own_steps(problem: FormationProblem, cfg: SolverConfig, poses: np.ndarray, views: np.ndarray,
              holders: np.ndarray, goals: np.ndarray, forms: np.ndarray) -> np.ndarray:
    """Returns the candidates u~ (K, H, 2) of K agents: each one projected, backtracked step on its own block.

    Agent k is number holders[k] of its formation, with poses (K, N, 3), its view of everybody's
    inputs views (K, N, H, 2), goal centre goals (K, 3) and formation offsets forms (K, N, 2).
    """
    kern, n = problem.kernels, problem.agents
    k, h = len(views), views.shape[2]
    ar = np.arange(k)
    order = _own_first(n)[holders]  # (K, N)
    own = views[ar, holders].reshape(k, 2 * h)  # (K, 2H)
    goal = goals[:, None, :]  # (K, 1, 3)
    form = forms[ar[:, None], order]
    (summary,) = kern.others(poses[ar[:, None], order], views[ar[:, None], order].reshape(k, n, 2 * h), goal, form)
    fixed = (poses[ar, holders][:, None], summary, goal, form[:, :1], np.full((k, 1, 1), float(n)))
    cost, grad, hess = kern.own_derivs(fixed[0], own[:, None], *fixed[1:])  # hess (K, 2H, 2H)
    cost, grad = cost[:, 0, 0], grad[:, 0]
    upper = problem.block_upper
    if cfg.direction == "newton":
        d = newton_directions(grad, hess, -upper, upper, own, cfg.shift_floor, cfg.shift_margin)
    else:
        d = -grad
    out = own.copy()  # an agent without an Armijo step keeps its block
    todo = _backtrack(problem, cfg, upper, np.arange(k), own, d, cost, grad, fixed, out)
    if todo.size and cfg.direction == "newton":  # Newton found no Armijo step: the gradient always can
        _backtrack(problem, cfg, upper, todo, own, -grad, cost, grad, fixed, out)
    return out.reshape(k, h, 2)


@functools.cache
def _own_first(n: int) -> np.ndarray:
    """Returns (N, N): row i lists agent i first, then the others in order (the kernels' column order)."""
    order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)])
    order.flags.writeable = False
    return order


def _backtrack(problem, cfg, upper, rows, u, d, cost, grad, fixed, out) -> np.ndarray:
    """Writes the first Armijo trial P(u + alpha d), alpha = alpha_bar beta^m, of each row into out;
    returns the rows without one."""
    alpha = cfg.step_initial
    for _ in range(0, cfg.max_trials, TRIALS):
        if not rows.size:
            break
        alphas = alpha * cfg.step_factor ** np.arange(TRIALS)
        trials = np.clip(u[rows, None] + alphas[:, None] * d[rows, None], -upper, upper)  # (R, TRIALS, 2H)
        decrease = cfg.armijo * np.matmul(trials - u[rows, None], grad[rows, :, None])[:, :, 0]
        bound = cost[rows, None] + np.minimum(decrease, 0.0)
        if len(rows) <= FEW_ROWS:  # one call for all trials, the others' summary passed once
            z0, summary, goal, form, n = (x[rows] for x in fixed)
            values = problem.kernels.own_trials(z0, trials, summary, goal, form, n)[0][:, :, 0]
            rest = np.zeros(0, dtype=int)
        else:  # value the first trial everywhere, the other seven only where it fails
            values = np.full((len(rows), TRIALS), np.inf)
            values[:, 0] = _own_values(problem, rows, trials[:, 0], fixed)
            rest = np.flatnonzero(~(values[:, 0] <= bound[:, 0]))
        if rest.size:
            again = np.repeat(rows[rest], TRIALS - 1)
            values[rest, 1:] = _own_values(problem, again, trials[rest, 1:].reshape(-1, u.shape[1]),
                                           fixed).reshape(len(rest), TRIALS - 1)
        ok = values <= bound
        hit = ok.any(axis=1)
        first = ok.argmax(axis=1)
        out[rows[hit]] = trials[hit, first[hit]]
        rows = rows[~hit]
        alpha = alphas[-1] * cfg.step_factor
    return rows


def _own_values(problem, rows: np.ndarray, trials: np.ndarray, fixed) -> np.ndarray:
    """Returns J for own blocks trials (R, 2H), the others held as for agents rows (R,)."""
    z0, summary, goal, form, n = (x[rows] for x in fixed)
    return problem.kernels.own_value(z0, trials[:, None], summary, goal, form, n)[0][:, 0, 0]


# -- the convex step ------------------------------------------------------------------------------


def convex_steps(problem: FormationProblem, cfg: SolverConfig, poses: np.ndarray, goals: np.ndarray,
                 forms: np.ndarray, views: np.ndarray, cand: np.ndarray):
    """Returns (new views (U, N, H, 2), their values (U,), weight labels) of U convex steps
    u_j <- (1 - w) u_j + w u~_j of views (U, N, H, 2) towards candidates cand (U, N, H, 2).

    `combination`: `plain` uses w = 1/N. `safeguarded` checks the paper's condition
    J(u+) <= sum_j w_j J(u~_j, u_-j) and drops the worst direction until it holds. `bold` first
    tries w = 1 and 1/2 under the same condition, then falls back to `safeguarded`. All agents
    with the same information take the same decision, so views stay equal.
    """
    n = problem.agents
    units = len(views)

    def values(rows: np.ndarray, plans: np.ndarray) -> np.ndarray:
        return problem.kernels.value(poses[rows], plans.reshape(len(plans), n, -1), goals[rows, None],
                                     forms[rows])[0][:, 0, 0]

    step = cand - views
    w_plain = 1.0 / n
    new = np.empty_like(views)
    value = np.empty(units)
    label = [""] * units
    if cfg.combination == "plain":
        new[:] = views + w_plain * step
        value[:] = values(np.arange(units), new)
        return new, value, ["1/N"] * units
    weights = (BOLD_STEPS if cfg.combination == "bold" else ()) + (w_plain,)
    singles = np.repeat(views[:, None], n, axis=1)  # (U, N, N, H, 2): each candidate alone
    singles[:, np.arange(n), np.arange(n)] = cand
    joint = None
    if units * (n + len(weights)) <= CHUNKS[1]:  # few: the joint steps valued in the call of the singles
        joint = views[:, None] + np.array(weights)[:, None, None, None] * step[:, None]  # (U, W, N, H, 2)
        both = np.concatenate([singles, joint], axis=1)
        all_values = values(np.repeat(np.arange(units), n + len(weights)), both.reshape(-1, n, *views.shape[2:]))
        single_values, joint_values = np.split(all_values.reshape(units, -1), [n], axis=1)
    else:
        single_values = values(np.repeat(np.arange(units), n), singles.reshape(units * n, n, *views.shape[2:]))
        single_values = single_values.reshape(units, n)
    bound = np.mean(single_values, axis=1)
    todo = np.arange(units)
    for j, w in enumerate(weights):  # value the next weight only where the bolder one failed
        if not todo.size:
            break
        if joint is None:
            trial = views[todo] + w * step[todo]
            v = values(todo, trial)
        else:
            trial, v = joint[todo, j], joint_values[todo, j]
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
            v = float(values(np.array([u]), trial[None])[0])
            if v <= float(np.mean(single_values[u][keep])):
                new[u], value[u] = trial, v
                break
        else:
            new[u], value[u] = singles[u, keep[0]], single_values[u, keep[0]]
        label[u] = "dropped"
    return new, value, label


# -- one agent ------------------------------------------------------------------------------------


def shift_plans(plans: np.ndarray, steps: np.ndarray | int) -> np.ndarray:
    """Returns plans (..., H, 2) made `steps` (broadcast over ...) time steps ago, aligned to now: the
    first `steps` inputs dropped, the last one repeated (the warm start of every block)."""
    h = plans.shape[-2]
    steps = np.clip(np.asarray(steps), 0, h)
    if not steps.any():
        return plans
    idx = np.minimum(np.arange(h) + steps[..., None], h - 1)  # (..., H)
    return np.take_along_axis(plans, np.broadcast_to(idx[..., None], plans.shape), axis=-2)


class Agent:
    """Agent `index` of a formation: holds its view u^p (N, H, 2) of everybody's inputs."""

    def __init__(self, index: int, problem: FormationProblem, goal: np.ndarray, formation: np.ndarray,
                 config: SolverConfig | None = None):
        self.index = index
        self.problem = problem
        self.goal = np.asarray(goal, float)
        self.formation = np.asarray(formation, float)
        self.config = config or SolverConfig()
        self.iterate = np.zeros((problem.agents, problem.horizon, 2))
        self.poses = np.zeros((problem.agents, 3))
        self.value_function = float("nan")  # J at the current iterate
        self.weight_counts: dict[str, int] = {}  # which convex-step weight was taken, how often

    def begin_step(self, poses: np.ndarray) -> None:
        self.poses = np.asarray(poses, float)
        self.value_function = self.problem.value(self.poses, self.iterate, self.goal, self.formation)

    def propose(self) -> np.ndarray:
        """Returns the candidate u~_i (H, 2): one projected, backtracked descent step on the own block."""
        return own_steps(self.problem, self.config, self.poses[None], self.iterate[None], np.array([self.index]),
                         self.goal[None], self.formation[None])[0]

    def combine(self, candidates: dict[int, np.ndarray]) -> None:
        """Convex step towards the candidates given (see `convex_steps`); missing peers stay."""
        cand = self.iterate.copy()
        for j, plan in candidates.items():
            cand[j] = plan
        new, value, label = convex_steps(self.problem, self.config, self.poses[None], self.goal[None],
                                         self.formation[None], self.iterate[None], cand[None])
        self.iterate, self.value_function = new[0], float(value[0])
        self.weight_counts[label[0]] = self.weight_counts.get(label[0], 0) + 1

    def applied_input(self) -> np.ndarray:
        """Returns u_i(t|t) (2,), the first input of the own block of the last iterate."""
        return self.iterate[self.index, 0].copy()

    def end_step(self) -> None:
        """Warm start for t+1: every block shifted by one step, last input repeated."""
        self.iterate = shift_plans(self.iterate, 1)
