"""Plots of a run folder, like the paper's figure of an example task.

    dmpc plot runs/demo      # writes runs/demo/run.png

Left: robot paths with orientation arrows whose opacity grows with time, start and goal poses.
Right: the value function on a log axis over time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.common.runs import read_run


def draw_pose_arrows(ax, poses: np.ndarray, color, span_m: float, count: int = 25, **kw) -> None:
    """Draws `count` orientation arrows along one robot's poses (T, 3), their opacity growing with time."""
    steps = np.unique(np.linspace(0, len(poses) - 1, count).astype(int))
    for k, t in enumerate(steps):
        x, y, th = poses[t]
        ax.arrow(x, y, 0.04 * span_m * np.cos(th), 0.04 * span_m * np.sin(th), width=0.004 * span_m, color=color,
                 alpha=0.15 + 0.85 * k / max(len(steps) - 1, 1), length_includes_head=True, **kw)


def plot_run(run_dir: str | Path) -> list[Path]:
    """Returns the paths of the PNGs drawn for the run folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dmpc.formation import desired_poses

    run_dir = Path(run_dir)
    summary, cols = read_run(run_dir)
    n = summary["agents"]
    steps = int(cols["step"].max()) + 1
    xy = np.stack([cols["x"], cols["y"], cols["theta"]], 1).reshape(steps, n, 3)
    goal = np.asarray(summary["scenario"]["goal"])
    goal_poses = desired_poses(goal, np.asarray(summary["scenario"]["formation"]))
    fig, (ax, axv) = plt.subplots(1, 2, figsize=(12, 5.5))
    colors = plt.cm.tab10(np.arange(n) % 10)
    span = max(np.ptp(xy[..., 0]), np.ptp(xy[..., 1]), 1.0)
    for i in range(n):
        ax.plot(xy[:, i, 0], xy[:, i, 1], color=colors[i], lw=1.5, label=f"robot {i}")
        draw_pose_arrows(ax, xy[:, i], colors[i], span)
        ax.plot(*xy[0, i, :2], "o", color=colors[i], ms=6)
        ax.plot(*goal_poses[i, :2], "x", color="k", ms=9)
    ax.set_xlabel("x in m")
    ax.set_ylabel("y in m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"N={n}, H={summary['horizon']}, codec {summary['codec']} (o start, x goal)")
    ax.legend(loc="best", fontsize=8)
    t = cols["time"].reshape(steps, n)[:, 0]
    value = cols["value"].reshape(steps, n)[:, 0]
    axv.semilogy(t, np.maximum(value, 1e-300), color="k")
    axv.set_xlabel("t in s")
    axv.set_ylabel("value function")
    axv.set_title(f"final {summary['final_cost']:.2e}, y-error {summary['final_y_error']:.1e} m")
    axv.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    out = run_dir / "run.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [out]
