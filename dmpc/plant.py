"""Plants: what the robots really do with the inputs the agents apply.

    python -c "from dmpc.plant import make_plant; import numpy as np; print(make_plant('dynamic', np.zeros((2, 3))))"

`kinematic` integrates the controller's own model exactly (zero-order hold), so prediction and
plant agree. `dynamic` adds the mismatch of a real differential drive: wheel speeds saturate and
follow their commands with a first-order lag. The paper's simulator used a multi-body model with
actuation dynamics and inertia; this is the smallest model with the same kind of mismatch.

Dynamic model (per robot, commands v_c, omega_c held over dt):
  wheel commands  w_R,L = (v_c +- omega_c * track_m / 2) / wheel_radius_m, clipped to +-wheel_speed_max
  wheel dynamics  dw/dt = (w_cmd - w) / lag_s
  body            v = r (w_R + w_L) / 2, omega = r (w_R - w_L) / track_m, unicycle kinematics
  integrated with RK4 in `substeps` steps per dt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmpc.formation import DT_S, unicycle_step


class KinematicPlant:
    def __init__(self, poses: np.ndarray, dt: float = DT_S):
        self.poses = np.array(poses, dtype=float)
        self.dt = dt

    def step(self, inputs: np.ndarray) -> np.ndarray:
        """Returns the poses (N, 3) after applying inputs (N, 2) for dt."""
        self.poses = unicycle_step(self.poses, inputs[:, 0], inputs[:, 1], self.dt)
        return self.poses


@dataclass(frozen=True)
class WheelParameters:
    wheel_radius_m: float = 0.05
    track_m: float = 0.30
    wheel_speed_max: float = 24.0  # rad/s: 1.2 m/s straight ahead
    lag_s: float = 0.08
    substeps: int = 10


class DynamicPlant:
    def __init__(self, poses: np.ndarray, dt: float = DT_S, params: WheelParameters | None = None):
        self.poses = np.array(poses, dtype=float)
        self.dt = dt
        self.p = params or WheelParameters()
        self.wheels = np.zeros((len(self.poses), 2))  # (right, left) speeds in rad/s

    def _rhs(self, x: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        p = self.p
        wr, wl = x[:, 3], x[:, 4]
        v = p.wheel_radius_m * (wr + wl) / 2
        om = p.wheel_radius_m * (wr - wl) / p.track_m
        th = x[:, 2]
        return np.column_stack([v * np.cos(th), v * np.sin(th), om, (cmd[:, 0] - wr) / p.lag_s, (cmd[:, 1] - wl) / p.lag_s])

    def step(self, inputs: np.ndarray) -> np.ndarray:
        p = self.p
        half = inputs[:, 1] * p.track_m / 2
        cmd = np.column_stack([inputs[:, 0] + half, inputs[:, 0] - half]) / p.wheel_radius_m
        cmd = np.clip(cmd, -p.wheel_speed_max, p.wheel_speed_max)
        x = np.column_stack([self.poses, self.wheels])
        h = self.dt / p.substeps
        for _ in range(p.substeps):
            k1 = self._rhs(x, cmd)
            k2 = self._rhs(x + h / 2 * k1, cmd)
            k3 = self._rhs(x + h / 2 * k2, cmd)
            k4 = self._rhs(x + h * k3, cmd)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.poses, self.wheels = x[:, :3], x[:, 3:]
        return self.poses


PLANTS = ("kinematic", "dynamic")


def make_plant(name: str, poses: np.ndarray, dt: float = DT_S):
    if name == "kinematic":
        return KinematicPlant(poses, dt)
    if name == "dynamic":
        return DynamicPlant(poses, dt)
    raise ValueError(f"unknown plant {name!r}; known: {', '.join(PLANTS)}")
