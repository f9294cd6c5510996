import casadi as ca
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


@pytest.mark.parametrize("n, h", [(2, 5), (4, 20)])
def test_the_looped_value_functions_equal_the_written_out_ones_bit_for_bit(n, h):
    """The value kernels are loops over the horizon (mapaccum, a twentieth of the machine code); expanding one into
    plain SX gives the written-out cost, and both, compiled, must give the same numbers to the last bit, over scales
    from converged plans (1e-9) to inputs far outside the box."""
    from dmpc.compiled import Compiled
    from dmpc.formation import DT_S, CostWeights
    from dmpc.problem import _others, _own_value, _team_value

    rng = np.random.default_rng(5)
    w = CostWeights()
    for build in (_team_value(n, h, w, DT_S), _others(n, h, w, DT_S), _own_value(h, w, DT_S)):
        expanded = build.expand()  # SX: every stage inlined, the same operations in the same order
        loop, flat = Compiled(build), Compiled(ca.Function(f"{build.name()}_flat", expanded.sx_in(),
                                                           expanded.call(expanded.sx_in())))
        assert loop.native and flat.native
        for _ in range(200):
            scale = rng.choice([1e-9, 1e-3, 0.3, 3.0])
            args = [rng.standard_normal(build.sparsity_in(i).shape) * (scale if i == 1 else 1.0)
                    for i in range(build.n_in())]
            if build.n_in() == 6:
                args[5] = np.array([[float(n)]])
            got, want = (np.array(c(*args)[0]) for c in (loop, flat))
            assert np.array_equal(got, want), build.name()


@pytest.mark.parametrize("h", [3, 20])
def test_the_structured_derivatives_equal_automatic_differentiation_of_the_written_out_cost(h):
    """The own-block gradient and Hessian come from the stages' derivatives (adjoint and second-order adjoint
    recursions); automatic differentiation of the whole written-out cost is the reference. Agreement to rounding,
    relative to the largest entry, on plans from converged to far outside the box."""
    from dmpc.formation import DT_S, CostWeights
    from dmpc.problem import _own_derivs, _own_value

    w = CostWeights()
    flat = _own_value(h, w, DT_S).expand()
    ins = flat.sx_in()
    cost = flat.call(ins)[0]
    hess, grad = ca.hessian(cost, ins[1])
    reference = ca.Function("reference", ins, [cost, grad, hess])
    structured = _own_derivs(h, w, DT_S)
    rng = np.random.default_rng(11)
    for _ in range(100):
        scale = rng.choice([1e-9, 1e-3, 0.3, 3.0])
        args = [rng.standard_normal(structured.sparsity_in(i).shape) * (scale if i == 1 else 2.0) for i in range(6)]
        args[5] = np.array([[float(rng.integers(2, 9))]])
        for got, want in zip(structured(*args), reference(*args), strict=True):
            got, want = np.array(ca.densify(got)), np.array(ca.densify(want))
            assert np.max(np.abs(got - want)) <= 1e-11 * max(np.max(np.abs(want)), 1e-300)
