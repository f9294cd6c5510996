import numpy as np
import pytest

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


def test_parking_tasks_shift_the_column_sideways_into_parallel_slots():
    from dmpc.scenarios import FAMILIES, make_scenario, parking_scenario

    sides = set()
    for seed in range(40):
        sc = parking_scenario(4, seed)
        start = sc.initial.mean(axis=0)  # the column's centre (the formation is centred)
        assert sc.goal[2] == pytest.approx(start[2])  # parked parallel to where it stood
        c, s = np.cos(start[2]), np.sin(start[2])
        along, side = np.array([[c, s], [-s, c]]) @ (sc.goal[:2] - start[:2])  # in the start frame
        assert 1.5 <= abs(side) < 3.0 and -1.0 <= along < 1.0
        sides.add(np.sign(side))
        assert np.allclose(sc.initial[:, 2], start[2])  # a column, one heading
    assert sides == {-1.0, 1.0}
    assert np.array_equal(make_scenario("parking", 4, 3).goal, parking_scenario(4, 3).goal)
    assert not np.array_equal(parking_scenario(4, 3).goal, parking_scenario(4, 4).goal)
    assert np.array_equal(make_scenario("random", 3, 1).goal, test_scenario(3, 1).goal)
    assert FAMILIES == ("random", "parking")
    with pytest.raises(ValueError, match="unknown scenario family"):
        make_scenario("slalom", 2, 0)


def test_a_parking_task_is_solved_sideways():
    from dmpc.closed_loop import simulate
    from dmpc.scenarios import parking_scenario

    sc = parking_scenario(2, 0)
    res = simulate(sc, 20, 60.0)
    assert res.final_cost < 1e-10 and res.final_y_error_m < 1e-5
