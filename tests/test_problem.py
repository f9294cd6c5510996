import numpy as np
import pytest

from dmpc.formation import line_formation
from dmpc.problem import FormationProblem


def _case(n, h, seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.uniform(-5, 5, (n, 3))
    plans = rng.uniform(-1, 1, (n, h, 2))
    goal = np.array([1.0, -2.0, 0.7])
    return poses, plans, goal, line_formation(n)


@pytest.mark.parametrize("n,h", [(2, 6), (3, 8)])
def test_own_derivatives_match_finite_differences(n, h):
    prob = FormationProblem(n, h)
    poses, plans, goal, form = _case(n, h)
    for i in range(n):
        block = prob.own_derivatives(i, poses, plans, goal, form)
        cost, grad, hess = block.cost, block.grad, block.hess
        assert cost == pytest.approx(prob.value(poses, plans, goal, form), rel=1e-12)
        u = plans[i].ravel()
        eps = 1e-5
        fd_grad = np.zeros_like(u)
        fd_hess = np.zeros((u.size, u.size))
        for m in range(u.size):
            shifted = []
            for sign in (1, -1):
                p = plans.copy()
                p[i] = (u + sign * eps * np.eye(u.size)[m]).reshape(h, 2)
                shifted.append(p)
                fd_hess[:, m] += sign * prob.own_derivatives(i, poses, p, goal, form).grad / (2 * eps)
            fd_grad[m] = (prob.value(poses, shifted[0], goal, form) - prob.value(poses, shifted[1], goal, form)) / (2 * eps)
        assert np.allclose(grad, fd_grad, rtol=1e-6, atol=1e-6 * np.abs(grad).max())
        assert np.allclose(hess, fd_hess, rtol=1e-5, atol=1e-5 * np.abs(hess).max())
        assert np.allclose(hess, hess.T)


def test_own_value_has_no_cancellation_near_the_goal():
    # At the goal every term is tiny; the moment form must not lose it to rounding.
    n, h = 3, 10
    prob = FormationProblem(n, h)
    goal = np.array([15.0, -12.0, 0.3])
    from dmpc.scenarios import formation_at

    form = line_formation(n)
    poses = formation_at(goal, form) + 1e-6
    plans = np.full((n, h, 2), 1e-7)
    exact = prob.value(poses, plans, goal, form)
    own = prob.own_derivatives(1, poses, plans, goal, form).cost
    assert 0 < exact < 1e-9
    assert own == pytest.approx(exact, rel=1e-8)


def test_batched_values_equal_single_values():
    n, h = 3, 5
    prob = FormationProblem(n, h)
    poses, plans, goal, form = _case(n, h, seed=2)
    batch = np.stack([plans * s for s in np.linspace(0, 1, 300)])  # more than one call's worth (256 columns)
    values = prob.values(poses, batch, goal, form)
    assert np.allclose(values, [prob.value(poses, b, goal, form) for b in batch], rtol=1e-13)
    block = prob.own_derivatives(0, poses, plans, goal, form)
    trials = np.stack([(plans[0] * s).ravel() for s in (0.0, 0.5, 1.0)])
    own = prob.own_trial_values(block, trials)
    for s, v in zip((0.0, 0.5, 1.0), own, strict=True):
        p = plans.copy()
        p[0] *= s
        assert v == pytest.approx(prob.value(poses, p, goal, form), rel=1e-12)


def test_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match="at least 2 agents"):
        FormationProblem(1, 5)
    with pytest.raises(ValueError, match="horizon"):
        FormationProblem(2, 0)
