import numpy as np

from dmpc.agent import SolverConfig
from dmpc.channel import parse_channel
from dmpc.closed_loop import simulate
from dmpc.exchange import PlanBook
from dmpc.formation import line_formation
from dmpc.scenarios import Scenario, formation_at


def _near(n=2):
    form = line_formation(n)
    return Scenario(formation_at(np.array([2.0, 1.5, 0.5]), form), np.array([0.0, 0.0, 0.2]), form)


def test_closed_loop_drives_the_formation_to_its_goal():
    res = simulate(_near(), horizon=20, duration_s=60.0)
    assert res.steps == 240
    assert res.values[-1] < 1e-6 * res.values[0]
    assert res.final_y_error_m < 1e-2
    assert res.outcomes.info_received().tolist() == [1.0, 1.0]


def test_consistent_policy_equals_sender_exact_for_a_lossless_codec():
    a = simulate(_near(), horizon=10, duration_s=5.0, solver=SolverConfig(policy="sender-exact"))
    b = simulate(_near(), horizon=10, duration_s=5.0, solver=SolverConfig(policy="consistent"))
    assert np.array_equal(a.poses, b.poses)


def test_lossy_channel_is_counted_and_the_loop_still_descends():
    res = simulate(_near(3), horizon=10, duration_s=10.0,
                   channel=parse_channel("medium:rate=1e6,overhead=2e-4,loss=0.3", seed=1))
    info = res.outcomes.info_received()
    assert np.all(info < 1.0) and np.all(info > 0.3)
    assert res.outcomes.republished > 0
    assert res.values[-1] < res.values[0]


def test_dynamic_plant_differs_from_the_model_but_still_converges():
    kin = simulate(_near(), horizon=20, duration_s=40.0, plant="kinematic")
    dyn = simulate(_near(), horizon=20, duration_s=40.0, plant="dynamic")
    assert not np.allclose(kin.poses, dyn.poses)
    assert dyn.values[-1] < 1e-2 * dyn.values[0]


def test_plan_book_prefers_newest_and_shifts_old_plans():
    book = PlanBook((3,), horizon=4)  # one receiver, senders 0..2
    one = np.array([False, True, False])
    old = np.arange(8.0).reshape(4, 2)
    assert not book.held().any()
    book.put(one, old, t=3, p=2)
    book.put(one, np.zeros((4, 2)), t=3, p=1)  # older than what it holds: ignored
    assert book.held().tolist() == [False, True, False]
    assert np.array_equal(book.best(t=3)[1], old)
    assert np.array_equal(book.best(t=5)[1], [[4, 5], [6, 7], [6, 7], [6, 7]])
    newer = np.ones((4, 2))
    book.put(one, newer, t=4, p=0)
    assert np.array_equal(book.best(t=4)[1], newer)
    assert np.array_equal(book.best(t=40)[1], newer)  # older than the horizon: the last input held
