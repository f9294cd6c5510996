"""Seeded formation tasks: the paper's test distribution (section 5) and training one (section 4).

    python -c "from dmpc.scenarios import test_scenario; print(test_scenario(4, seed=0))"
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmpc.formation import desired_poses, line_formation


@dataclass(frozen=True)
class Scenario:
    """Initial robot poses (N, 3), goal centre pose (3,), formation offsets (N, 2) in the goal frame."""

    initial: np.ndarray
    goal: np.ndarray
    formation: np.ndarray

    @property
    def agents(self) -> int:
        return len(self.initial)

    def to_dict(self) -> dict:
        return {"initial": self.initial.tolist(), "goal": self.goal.tolist(), "formation": self.formation.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        return cls(np.asarray(d["initial"], float), np.asarray(d["goal"], float), np.asarray(d["formation"], float))


def _pose(rng: np.random.Generator, half_width_m: float) -> np.ndarray:
    return np.array([*rng.uniform(-half_width_m, half_width_m, 2), rng.uniform(-np.pi, np.pi)])


def formation_at(centre: np.ndarray, formation: np.ndarray) -> np.ndarray:
    """Returns (N, 3) poses of the formation shape placed at a centre pose (all share its heading)."""
    return desired_poses(centre, formation)


def test_scenario(agents: int, seed: int, half_width_m: float = 20.0, spacing_m: float = 1.0) -> Scenario:
    """The paper's test task: initial and goal centre uniform in [-w, w)^2 x [-pi, pi)."""
    rng = np.random.default_rng([agents, seed])
    form = line_formation(agents, spacing_m)
    start, goal = _pose(rng, half_width_m), _pose(rng, half_width_m)
    return Scenario(formation_at(start, form), goal, form)


def training_scenario(seed: int, agents: int = 2, half_width_m: float = 10.0) -> Scenario:
    """The paper's data-generation task: start centre in [-10, 10)^2 x [-pi, pi), goal at the origin."""
    rng = np.random.default_rng([1_000_003, agents, seed])
    form = line_formation(agents)
    return Scenario(formation_at(_pose(rng, half_width_m), form), np.zeros(3), form)


test_scenario.__test__ = False  # a scenario maker, not a pytest test
