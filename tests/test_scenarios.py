import numpy as np

from dmpc.formation import desired_poses
from dmpc.scenarios import Scenario, test_scenario, training_scenario


def test_scenarios_are_reproducible_by_seed_and_differ_across_seeds():
    a, b, c = test_scenario(3, 5), test_scenario(3, 5), test_scenario(3, 6)
    assert np.array_equal(a.initial, b.initial) and np.array_equal(a.goal, b.goal)
    assert not np.array_equal(a.goal, c.goal)
    assert np.array_equal(training_scenario(4).initial, training_scenario(4).initial)


def test_test_distribution_ranges():
    goals = np.array([test_scenario(2, s).goal for s in range(300)])
    assert goals[:, :2].min() >= -20 and goals[:, :2].max() < 20
    assert goals[:, 2].min() >= -np.pi and goals[:, 2].max() < np.pi
    assert goals[:, :2].max() > 15  # it really spans the area


def test_training_distribution_starts_in_formation_and_ends_at_origin():
    sc = training_scenario(7)
    assert np.array_equal(sc.goal, np.zeros(3))
    centre = sc.initial.mean(0)
    assert np.all(np.abs(centre[:2]) < 10)
    assert np.allclose(sc.initial, desired_poses(centre, sc.formation))  # +-0.5 m along its heading


def test_scenario_round_trips_through_dict():
    sc = test_scenario(4, 1)
    back = Scenario.from_dict(sc.to_dict())
    assert np.array_equal(back.initial, sc.initial) and np.array_equal(back.formation, sc.formation)
