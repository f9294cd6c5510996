import numpy as np
import pytest

from dmpc.agent import Agent, SolverConfig, newton_directions, positive_definite
from dmpc.formation import InputBox
from dmpc.plant import KinematicPlant
from dmpc.problem import FormationProblem
from dmpc.scenarios import test_scenario


def _team(n, h, config):
    sc = test_scenario(n, seed=3)
    prob = FormationProblem(n, h)
    return sc, [Agent(i, prob, sc.goal, sc.formation, config) for i in range(n)]


@pytest.mark.parametrize("combination", ["safeguarded", "bold"])
def test_convex_step_never_increases_value_with_exact_communication(combination):
    n, h = 3, 12
    sc, agents = _team(n, h, SolverConfig(combination=combination))
    plant = KinematicPlant(sc.initial)
    rises = []
    for _ in range(25):
        for a in agents:
            a.begin_step(plant.poses)
        for _ in range(3):
            before = [a.value_function for a in agents]
            cands = {a.index: a.propose() for a in agents}
            for a, b in zip(agents, before, strict=True):
                a.combine(cands)
                rises.append(a.value_function - b)
        # exact communication: all views are the same
        for a in agents[1:]:
            assert np.array_equal(a.iterate, agents[0].iterate)
        plant.step(np.stack([a.applied_input() for a in agents]))
        for a in agents:
            a.end_step()
    assert max(rises) <= 0.0
    assert min(rises) < 0.0  # and it does descend


def test_candidate_satisfies_armijo_and_box():
    n, h = 2, 10
    sc, agents = _team(n, h, SolverConfig())
    a = agents[0]
    a.iterate[:] = np.random.default_rng(0).uniform(-1, 1, a.iterate.shape)
    a.begin_step(sc.initial)
    block = a.problem.own_derivatives(0, a.poses, a.iterate, a.goal, a.formation)
    cost, grad = block.cost, block.grad
    cand = a.propose()
    trial = a.iterate.copy()
    trial[0] = cand
    new = a.problem.value(a.poses, trial, a.goal, a.formation)
    assert np.all(np.abs(cand) <= InputBox().upper + 1e-15)
    assert new <= cost + 0.5 * grad @ (cand.ravel() - a.iterate[0].ravel())
    assert new < cost


def test_projected_newton_holds_variables_pushed_out_of_the_box():
    hess = np.diag([2.0, 2.0])
    u = np.array([1.0, 0.0])
    grad = np.array([-1.0, 1.0])  # first variable at its upper bound, pushed further up
    d = newton_directions(grad[None], hess[None], -np.ones(2), np.ones(2), u[None])[0]
    assert d[1] == pytest.approx(-0.5)  # Newton on the free one
    assert np.clip(u + d, -1, 1)[0] == 1.0  # the held one does not move after projection


def test_positive_definite_shift_makes_cholesky_work():
    indefinite = np.array([[1.0, 0.0], [0.0, -3.0]])
    chol = positive_definite(indefinite[None])[0]
    shifted = chol @ chol.T
    assert np.all(np.linalg.eigvalsh(shifted) > 0)
    # The smallest shift: |lambda_min| plus the floor times the largest diagonal entry.
    assert np.allclose(shifted - indefinite, (3.0 + 1e-10 * 3.0) * np.eye(2), rtol=0, atol=1e-12)
    assert np.allclose(positive_definite(np.eye(2)[None])[0], np.eye(2))  # no shift when not needed


def test_gradient_direction_also_descends():
    sc, agents = _team(2, 8, SolverConfig(direction="gradient"))
    for a in agents:
        a.begin_step(sc.initial)
    start = agents[0].value_function
    for _ in range(5):
        cands = {a.index: a.propose() for a in agents}
        for a in agents:
            a.combine(cands)
    assert agents[0].value_function < start


def test_warm_start_shifts_and_repeats_last_input():
    _, agents = _team(2, 4, SolverConfig())
    a = agents[0]
    a.iterate[0] = np.arange(8.0).reshape(4, 2)
    a.end_step()
    assert np.array_equal(a.iterate[0], [[2, 3], [4, 5], [6, 7], [6, 7]])


def test_bad_solver_config_is_rejected():
    with pytest.raises(ValueError):
        SolverConfig(iterations_per_step=0)
    with pytest.raises(ValueError):
        SolverConfig(step_factor=1.5)
