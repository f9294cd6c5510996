"""Seeded formation tasks: the paper's test distribution (section 5), its parallel-parking tasks (section 6) and its
training distribution (section 4).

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


def parking_scenario(agents: int, seed: int, half_width_m: float = 20.0, spacing_m: float = 1.0,
                     lateral_m: tuple[float, float] = (1.5, 3.0), along_m: tuple[float, float] = (-1.0, 1.0)) -> Scenario:
    """A parallel-parking task (the paper's embedded experiments): the column of robots, one behind the other along
    their common heading, parks side by side into the row of slots beside it.

    The paper shows such a task (its four-robot figure) but does not define it; our choices: the start centre
    uniform in [-w, w)^2 x [-pi, pi), the formation line along the heading (as in test_scenario), the goal
    centre shifted sideways by a uniform [1.5, 3) m to a random side and along the heading by a uniform [-1, 1) m,
    and the goal heading that of the start: each robot ends parallel to where it stood, one slot per robot, the
    slots as far apart as the robots in the formation. A sideways shift is what a unicycle cannot drive directly.
    """
    rng = np.random.default_rng([2_000_003, agents, seed])
    form = line_formation(agents, spacing_m)
    start = _pose(rng, half_width_m)
    side = rng.choice([-1.0, 1.0]) * rng.uniform(*lateral_m)
    along = rng.uniform(*along_m)
    c, s = np.cos(start[2]), np.sin(start[2])
    goal = np.array([start[0] + c * along - s * side, start[1] + s * along + c * side, start[2]])
    return Scenario(formation_at(start, form), goal, form)


FAMILIES = ("random", "parking")  # random: the paper's test distribution (section 5); parking: its embedded tasks


def make_scenario(family: str, agents: int, seed: int, half_width_m: float = 20.0) -> Scenario:
    """Returns scenario `seed` of a family (FAMILIES); raises ValueError for an unknown one."""
    if family == "random":
        return test_scenario(agents, seed, half_width_m)
    if family == "parking":
        return parking_scenario(agents, seed, half_width_m)
    raise ValueError(f"unknown scenario family {family!r}; choose from {', '.join(FAMILIES)}")


def training_scenario(seed: int, agents: int = 2, half_width_m: float = 10.0) -> Scenario:
    """The paper's data-generation task: start centre in [-10, 10)^2 x [-pi, pi), goal at the origin."""
    rng = np.random.default_rng([1_000_003, agents, seed])
    form = line_formation(agents)
    return Scenario(formation_at(_pose(rng, half_width_m), form), np.zeros(3), form)


test_scenario.__test__ = False  # a scenario maker, not a pytest test
