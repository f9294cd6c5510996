"""Benchmark: what an agent process costs beyond its maths (CPU per iteration, swarm vs in-process).

    nice .venv/bin/python -m tools.bench.agent --agents 4 --iterations 27 --duration-s 15 --codec shred --seeds 6 7 8

For each seed, in one run: `dmpc simulate` of the scenario in this process (process CPU of the
closed loop, after a warm-up step, divided by N x steps x p_bar agent iterations), then the same
scenario on a local swarm (`dmpc swarm`, loopback, Prometheus endpoints on, as users run it) in
each timing mode: every agent's own `cpu_s` (process CPU since its run began, all threads, from
the run record) divided by the iterations it played (plans sent minus republished). Prints
Markdown rows for BENCHMARKS.md (with --json, then one JSON line of the same numbers).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from commands.swarm import Swarm, SwarmOptions
from dmpc.agent import SolverConfig
from dmpc.closed_loop import simulate
from dmpc.codec import make_codec
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core


def in_process_us(agents: int, horizon: int, iterations: int, duration_s: float, codec_name: str, seed: int) -> float:
    """Returns process CPU microseconds per agent iteration of `dmpc simulate` of the scenario."""
    codec = make_codec(codec_name)
    solver = SolverConfig(iterations_per_step=iterations, policy=getattr(codec, "default_policy", "sender-exact"))
    scenario = test_scenario(agents, seed)
    simulate(scenario, horizon, 0.25, solver, codec)  # warm-up: kernels and codec sessions loaded
    started = time.process_time()
    result = simulate(scenario, horizon, duration_s, solver, codec)
    return 1e6 * (time.process_time() - started) / (agents * result.steps * iterations)


def swarm_run(agents: int, horizon: int, iterations: int, duration_s: float, codec_name: str, seed: int,
              mode: str, out: Path) -> dict:
    """Returns {us_per_iteration (per agent), info_received, steps} of one local swarm run."""
    options = SwarmOptions(agents=agents, horizon=horizon, iterations=iterations, duration_s=duration_s,
                           codec=codec_name, seed=seed, mode=mode, out=out, metrics=True)
    with Swarm(options) as swarm:
        summary = swarm.wait()
    last: dict[str, dict] = {}
    for line in (out / "record.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row.get("type") == "step":
            for agent, stats in row.get("agents", {}).items():
                last[agent] = stats
    per_agent = [1e6 * s["cpu_s"] / max(1, s["sent"] - s["republished"]) for _, s in sorted(last.items())]
    return {"us_per_iteration": per_agent, "info_received": summary["info_received"],
            "info_per_agent": summary["info_received_per_agent"], "steps": summary["steps"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=4, help="number of robots N")
    ap.add_argument("--horizon", type=int, default=20, help="prediction horizon H")
    ap.add_argument("--iterations", type=int, default=27, help="iterations per time step p_bar")
    ap.add_argument("--duration-s", type=float, default=15.0, help="simulated time T_end of each run, seconds")
    ap.add_argument("--codec", default="shred", help="codec name (see `dmpc codecs`)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[6, 7, 8], help="scenario seeds")
    ap.add_argument("--modes", nargs="+", default=["realtime", "sync"], choices=["realtime", "sync"],
                    help="swarm timing modes to run")
    ap.add_argument("--json", action="store_true", help="also print the numbers as one JSON line, last")
    args = ap.parse_args(argv)
    rows, results = [], []
    with tempfile.TemporaryDirectory(prefix="dmpc-bench-agent-") as tmp:
        for seed in args.seeds:
            base = in_process_us(args.agents, args.horizon, args.iterations, args.duration_s, args.codec, seed)
            for mode in args.modes:
                run = swarm_run(args.agents, args.horizon, args.iterations, args.duration_s, args.codec, seed, mode,
                                Path(tmp) / f"{mode}-{seed}")
                swarm_us = float(np.mean(run["us_per_iteration"]))
                results.append({"seed": seed, "mode": mode, "in_process_us": round(base, 1),
                                "swarm_us": round(swarm_us, 1), "ratio": round(swarm_us / base, 2),
                                "info_received": round(run["info_received"], 4), "steps": run["steps"]})
                rows.append(f"| {seed} | {mode} | {args.agents} | {args.iterations} | {args.codec} | {base:.0f} | "
                            f"{swarm_us:.0f} ({', '.join(f'{u:.0f}' for u in run['us_per_iteration'])}) | "
                            f"{swarm_us / base:.2f} | {run['info_received']:.3f} | {run['steps']} |")
                print(rows[-1], file=sys.stderr, flush=True)
    print("| seed | timing | agents | p_bar | codec | in-process us per agent iteration | swarm us per agent "
          "iteration (each agent) | ratio | info received | steps |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(row)
    if args.json:
        print(json.dumps({"runs": results}))
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
