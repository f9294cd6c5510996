import numpy as np
import pytest

from dmpc.formation import DT_S, desired_poses, line_formation, rollout, unicycle_step, y_error_m


def rk4_unicycle(z, v, om, dt, steps=2000):
    h = dt / steps

    def f(s):
        return np.array([v * np.cos(s[2]), v * np.sin(s[2]), om])

    for _ in range(steps):
        k1 = f(z)
        k2 = f(z + h / 2 * k1)
        k3 = f(z + h / 2 * k2)
        k4 = f(z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


@pytest.mark.parametrize("v,om", [(0.7, 0.0), (0.7, 0.9), (-1.0, -1.0), (0.0, 0.5), (1.0, 1e-5)])
def test_exact_discretisation_matches_fine_rk4(v, om):
    z0 = np.array([1.0, -2.0, 0.4])
    exact = unicycle_step(z0, np.array(v), np.array(om), DT_S)
    assert np.allclose(exact, rk4_unicycle(z0, v, om, DT_S), atol=1e-12)


def test_rollout_composes_steps():
    rng = np.random.default_rng(1)
    z0 = rng.normal(size=(3, 3))
    plans = rng.uniform(-1, 1, (3, 5, 2))
    traj = rollout(z0, plans)
    assert traj.shape == (3, 6, 3)
    assert np.allclose(traj[:, 1], unicycle_step(z0, plans[:, 0, 0], plans[:, 0, 1]))


def test_line_formation_is_centred_and_one_metre_apart():
    f = line_formation(4)
    assert np.allclose(f.mean(0), 0)
    assert np.allclose(np.diff(f[:, 0]), 1.0)
    assert np.allclose(line_formation(2)[:, 0], [-0.5, 0.5])  # the paper's +-0.5 m


def test_y_error_is_lateral_in_goal_frame():
    goal = np.array([3.0, -1.0, np.pi / 2])
    form = line_formation(2)
    poses = desired_poses(goal, form)
    assert y_error_m(poses, goal, form) < 1e-12
    moved = poses.copy()
    moved[1, 0] -= 0.3  # goal frame y axis points along inertial -x at heading pi/2
    moved[0, 1] += 5.0  # along the goal's x axis: not lateral
    assert y_error_m(moved, goal, form) == pytest.approx(0.3)
