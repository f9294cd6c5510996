"""The formation model of the paper's section 2: unicycle dynamics, output map C^R, stage cost.

    python -c "from dmpc.formation import *; print(line_formation(4))"

Everything here is pure: numpy functions for the plant and the metrics, CasADi SX builders for
the cost (the solver in `dmpc.problem` compiles them). Poses are (x, y, theta), inputs (v, omega).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

DT_S = 0.25  # the paper's sampling time


@dataclass(frozen=True)
class CostWeights:
    """Weights of the stage cost (the paper's values, after Worthmann et al. 2015)."""

    d: tuple[float, float, float] = (1.0, 5.0, 0.1)  # x^4, y^2, theta^4 for centre and each robot
    r: tuple[float, float] = (0.125, 0.0125)  # v^4, omega^4 per robot


@dataclass(frozen=True)
class InputBox:
    """Symmetric box |v| <= v_max, |omega| <= omega_max (not in the paper; DESIGN section 3)."""

    v_max: float = 1.0
    omega_max: float = 1.0

    def __post_init__(self) -> None:
        if not (self.v_max > 0 and self.omega_max > 0):
            raise ValueError(f"input bounds must be positive, got v_max={self.v_max}, omega_max={self.omega_max}")

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.v_max, self.omega_max])

    def clip(self, plans: np.ndarray) -> np.ndarray:
        """Returns plans (..., 2) projected onto the box."""
        return np.clip(plans, -self.upper, self.upper)


def line_formation(agents: int, spacing_m: float = 1.0) -> np.ndarray:
    """Returns (N, 2) offsets in the goal frame: a centred line along x, spacing_m apart."""
    x = (np.arange(agents) - (agents - 1) / 2.0) * spacing_m
    return np.stack([x, np.zeros(agents)], axis=1)


def rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _sinc(a):
    # sin(a)/a with a Taylor branch near 0, so value and derivatives stay smooth for AD.
    if isinstance(a, (ca.SX, ca.MX)):
        return ca.if_else(ca.fabs(a) < 1e-3, 1 - a**2 / 6 + a**4 / 120, ca.sin(a) / ca.if_else(a == 0, 1, a))
    a = np.asarray(a, dtype=float)
    small = np.abs(a) < 1e-3
    safe = np.where(small, 1.0, a)
    return np.where(small, 1 - a**2 / 6 + a**4 / 120, np.sin(safe) / safe)


def unicycle_step(z, v, omega, dt: float = DT_S):
    """Returns the pose after dt under constant (v, omega): exact zero-order hold.

    Works on numpy arrays (poses (..., 3), inputs (...)) and on CasADi SX scalars.
    """
    a = omega * dt / 2
    dist = v * dt * _sinc(a)
    if isinstance(z, (ca.SX, ca.MX)):
        return ca.vertcat(z[0] + dist * ca.cos(z[2] + a), z[1] + dist * ca.sin(z[2] + a), z[2] + omega * dt)
    z = np.asarray(z, dtype=float)
    heading = z[..., 2] + a
    return np.stack([z[..., 0] + dist * np.cos(heading), z[..., 1] + dist * np.sin(heading), z[..., 2] + omega * dt], -1)


def rollout(z0: np.ndarray, plans: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """Returns predicted poses (N, H+1, 3) from poses z0 (N, 3) under plans (N, H, 2)."""
    traj = [np.asarray(z0, dtype=float)]
    for k in range(plans.shape[1]):
        traj.append(unicycle_step(traj[-1], plans[:, k, 0], plans[:, k, 1], dt))
    return np.stack(traj, axis=1)


def desired_poses(goal: np.ndarray, formation: np.ndarray) -> np.ndarray:
    """Returns (N, 3) goal poses of the robots: centre goal plus the rotated formation offsets."""
    pos = goal[:2] + formation @ rotation(goal[2]).T
    return np.column_stack([pos, np.full(len(formation), goal[2])])


def y_error_m(poses: np.ndarray, goal: np.ndarray, formation: np.ndarray) -> float:
    """Returns the largest |lateral error| over the robots, in the goal frame (the paper's y-error)."""
    err = poses[:, :2] - desired_poses(goal, formation)[:, :2]
    lateral = err @ np.array([-np.sin(goal[2]), np.cos(goal[2])])
    return float(np.max(np.abs(lateral)))


def stage_cost_sx(poses: list, inputs: list, goal, formation, w: CostWeights):
    """Returns the stage cost l(z, u) of the paper's eq. (formation_stage_cost) as SX.

    poses: N SX 3-vectors, inputs: N (v, omega) pairs, goal: SX 3-vector (centre pose),
    formation: SX (2, N) desired offsets in K_R. No angle wrapping, so the cost stays smooth.
    """
    n = len(poses)
    d1, d2, d3 = w.d
    r1, r2 = w.r
    c, s = ca.cos(goal[2]), ca.sin(goal[2])

    def to_kr(x, y):  # R(theta_d)^T (x, y)
        return c * x + s * y, -s * x + c * y

    cx = sum(p[0] for p in poses) / n
    cy = sum(p[1] for p in poses) / n
    cth = sum(p[2] for p in poses) / n
    ex, ey = to_kr(cx - goal[0], cy - goal[1])
    cost = d1 * ex**4 + d2 * ey**2 + d3 * (cth - goal[2]) ** 4
    for j, p in enumerate(poses):
        rx, ry = to_kr(p[0] - cx, p[1] - cy)
        cost += d1 * (rx - formation[0, j]) ** 4 + d2 * (ry - formation[1, j]) ** 2 + d3 * (p[2] - goal[2]) ** 4
        v, om = inputs[j]
        cost += r1 * v**4 + r2 * om**4
    return cost
