"""Run folders: `dmpc simulate` from flags to summary.json and trajectory.csv.

    dmpc simulate --agents 3 --duration-s 30 --out runs/example && cat runs/example/summary.json

summary.json holds the one JSON object `dmpc simulate` prints last; trajectory.csv has one row per
step and robot: `step,time,agent,x,y,theta,v,omega,value` (pose at the start of the step, input
applied during it, value function of that step). `read_run` loads both back.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from dmpc.agent import SolverConfig
from dmpc.channel import parse_channel
from dmpc.closed_loop import SimulationResult, simulate
from dmpc.codec import CodecError, make_codec
from dmpc.formation import DT_S
from dmpc.scenarios import make_scenario
from services.common.errors import UsageError

TRAJECTORY_HEADER = ["step", "time", "agent", "x", "y", "theta", "v", "omega", "value"]


def plan_bytes(codec_name: str, latent_size: int, latent_dtype: np.dtype) -> int:
    """Returns the wire size in bytes of one plan message of this codec."""
    try:
        from schemas.wire import plan_message_size
    except ImportError:  # before the wire format exists: payload only
        return latent_size * np.dtype(latent_dtype).itemsize
    return plan_message_size(codec_name, latent_size, latent_dtype)


def summary_dict(result: SimulationResult, extra: dict | None = None) -> dict:
    """Returns the summary object of a run (the last line `dmpc simulate` prints)."""
    info = result.outcomes.info_received()
    out = {
        "agents": result.scenario.agents,
        "horizon": result.horizon,
        "iterations": result.iterations,
        "codec": result.codec,
        "steps": result.steps,
        "final_cost": result.final_cost,
        "final_y_error": result.final_y_error_m,
        "info_received": float(np.sum(result.outcomes.in_time) / max(np.sum(result.outcomes.expected), 1)),
        "info_received_per_agent": [float(x) for x in info],
        "plan_bytes": None,
        "wall_seconds": round(result.wall_seconds, 3),
        "republished": result.outcomes.republished,
        "scenario": result.scenario.to_dict(),
    }
    out.update(extra or {})
    return out


def write_run(out_dir: Path, result: SimulationResult, summary: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with open(out_dir / "trajectory.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRAJECTORY_HEADER)
        for t in range(result.steps):
            for i in range(result.scenario.agents):
                numbers = (*result.poses[t, i], *result.inputs[t, i], result.values[t])
                w.writerow([t, f"{t * DT_S:.2f}", i, *(f"{x:.17g}" for x in numbers)])


def read_run(run_dir: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Returns (summary, columns) of a run folder; columns are arrays keyed by the CSV header."""
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    with open(run_dir / "trajectory.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = np.array([[float(x) for x in row] for row in reader]).reshape(-1, len(header))
    return summary, {name: rows[:, k] for k, name in enumerate(header)}


class Progress:
    """A progress bar on stderr (tqdm) with rate and ETA; silent when not wanted (see progress_wanted)."""

    def __init__(self, label: str, enabled: bool = True, log_every_s: float | None = None):
        self.label, self.enabled, self.log_every_s = label, enabled, log_every_s
        self.bar = None
        self.started = self.logged = time.monotonic()

    def __call__(self, done: int, total: int, value: float | None = None, work: float | None = None) -> None:
        """Shows item done (0-based) of total; work: the fraction of the work done, if items differ in cost.
        Without a bar but with log_every_s, writes a plain line that often (long jobs logging to a file)."""
        if not self.enabled:
            now = time.monotonic()
            if self.log_every_s is not None and (now - self.logged >= self.log_every_s or done + 1 >= total):
                self.logged = now
                frac = (done + 1) / total if work is None else min(max(work, 1e-9), 1.0)
                eta = (now - self.started) / max(frac, 1e-9) * (1 - frac)
                print(f"{self.label}: {done + 1}/{total} ({100 * frac:.0f} % of the work), about {eta / 60:.0f} min to go",
                      file=sys.stderr, flush=True)
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=self.label, file=sys.stderr, mininterval=0.2, dynamic_ncols=True,
                            bar_format="{desc} {bar} {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}")
        self.bar.n = done + 1 if work is None else round(min(max(work, 0.0), 1.0) * total, 3)
        if value is not None:
            self.bar.set_postfix_str(f"J={value:.2e}", refresh=False)
        self.bar.refresh()
        if done + 1 >= total:
            self.bar.close()


def add_progress_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of every command with a progress bar: on by default only when stderr is a terminal."""
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--progress", action="store_true", help="a progress bar even when stderr is not a terminal")


def progress_wanted(args: argparse.Namespace) -> bool:
    """Returns whether to draw the progress bar: --progress, else a terminal on stderr and no --quiet."""
    return bool(getattr(args, "progress", False)) or (sys.stderr.isatty() and not getattr(args, "quiet", False))


def validated(args: argparse.Namespace):
    """Returns (scenario, solver, codec, channel) from parsed flags; raises UsageError on bad input."""
    if args.agents < 2:
        raise UsageError(f"dmpc: --agents must be at least 2, got {args.agents}")
    if args.horizon < 1:
        raise UsageError(f"dmpc: --horizon must be at least 1, got {args.horizon}")
    if args.iterations < 1:
        raise UsageError(f"dmpc: --iterations must be at least 1, got {args.iterations}")
    if not args.duration_s > 0:
        raise UsageError(f"dmpc: --duration-s must be positive, got {args.duration_s}")
    try:
        codec = make_codec(args.codec, models_dir=Path(args.models) if args.models else None)
    except CodecError as err:
        raise UsageError(f"dmpc: {err}") from None
    if not codec.supports(args.horizon):
        raise UsageError(f"dmpc: codec {args.codec} does not support --horizon {args.horizon}")
    try:
        channel = parse_channel(args.channel, seed=args.seed)
    except ValueError as err:
        raise UsageError(f"dmpc: --channel: {err}") from None
    policy = args.policy or getattr(codec, "default_policy", "sender-exact")
    solver = SolverConfig(iterations_per_step=args.iterations, direction=args.direction,
                          combination=args.combination, policy=policy)
    return make_scenario(getattr(args, "family", "random"), args.agents, args.seed), solver, codec, channel


def run_simulation(args: argparse.Namespace) -> dict:
    """Runs `dmpc simulate` and returns its summary; writes the run folder if --out is given."""
    scenario, solver, codec, channel = validated(args)
    size = plan_bytes(codec.name, codec.latent_size(args.horizon), codec.latent_dtype)
    progress = Progress(f"simulate N={args.agents} {codec.name}", enabled=progress_wanted(args))
    result = simulate(scenario, args.horizon, args.duration_s, solver, codec, channel, args.plant,
                      plan_bytes=lambda _: size, on_step=progress)
    summary = summary_dict(result, {"plan_bytes": size, "seed": args.seed, "family": getattr(args, "family", "random"),
                                    "plant": args.plant, "channel": args.channel, "policy": solver.policy,
                                    "duration": args.duration_s})
    if args.out:
        out = Path(args.out)
        write_run(out, result, summary)
    return summary
