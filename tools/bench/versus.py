"""Benchmark: the core before issue 25's cuts against today's, in one run, pair by pair (issue 25, items 2 and 4).

    python -m tools.bench.versus                 # base ad7fc24 (the code before the cuts), 3 pairs per figure
    python -m tools.bench.versus --base REV --pairs 5 --quick

The base revision is unpacked by `git archive` into build/bench-base/<rev>/ (kept: a second run reuses it). Each
figure is one child process per tree, the trees in turn (A B A B ...), the child's own process CPU time, so a drift
of the shared machine's speed hits both alike; the ratio is taken pair by pair and its median quoted. A child uses
only what both trees have (dmpc.closed_loop.simulate, dmpc.batch.simulate_batch, dmpc.scenarios.test_scenario,
dmpc.problem.warm_up and kernel_seconds), with its tree first on the path; the kernel cache is shared (its names
hash the generated code, so the trees never load each other's kernels). `make bench` adds these rows.

Figures: the CPU time per agent iteration of the `dmpc simulate` loop (all N agents in one process, codec `none`,
test scenario, seed 1, p_bar = 3, 20 s; begin_step's value included) and the part of it inside the kernels; the
batched engine's scenario-steps per CPU second (12 test scenarios, 30 s, H = 20).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
BASE = "ad7fc24"  # main before issue 25's cuts (2026-12-18)
AGENT_SIZES = [(2, 20), (4, 20), (8, 20), (16, 20), (8, 25)]
BATCH_SIZES = [4, 6]

CHILD = r"""
import json, sys, time
from dmpc.problem import warm_up, kernel_seconds
from dmpc.scenarios import test_scenario
kind, n, h, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
warm_up(n, h)
if kind == "agent":
    from dmpc.closed_loop import simulate
    before = kernel_seconds(n, h)
    cpu = time.process_time()
    res = simulate(test_scenario(n, 1), h, seconds)
    cpu = time.process_time() - cpu
    native = sum(v[0] for v in kernel_seconds(n, h).values()) - sum(v[0] for v in before.values())
    iterations = res.steps * 3 * n
    print(json.dumps({"cpu_us": 1e6 * cpu / iterations, "native_us": 1e6 * native / iterations}))
else:
    from dmpc.batch import simulate_batch
    scenarios = [test_scenario(n, seed) for seed in range(12)]
    cpu = time.process_time()
    res = simulate_batch(scenarios, h, seconds)
    cpu = time.process_time() - cpu
    print(json.dumps({"steps_per_cpu_s": len(scenarios) * res[0].steps / cpu}))
"""


def base_tree(rev: str) -> Path:
    """Returns build/bench-base/<rev>/ holding the tree of `rev` (unpacked by git archive the first time)."""
    sha = subprocess.run(["git", "rev-parse", "--short=12", rev], cwd=ROOT, capture_output=True, text=True, check=True)
    folder = ROOT / "build" / "bench-base" / sha.stdout.strip()
    if not (folder / "dmpc" / "problem.py").exists():
        folder.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", "--format=tar", rev, "dmpc"], cwd=ROOT, capture_output=True,
                                 check=True)
        subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def child(tree: Path, kind: str, agents: int, horizon: int, seconds: float) -> dict:
    """Returns the figures of one child process run on `tree`'s dmpc."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, "-c", CHILD, kind, str(agents), str(horizon), str(seconds)], cwd=tree,
                          env=env, capture_output=True, text=True, timeout=1800)
    if proc.returncode:
        raise RuntimeError(f"{kind} N={agents} H={horizon} on {tree}: {proc.stderr.strip()[-500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def pairs(base: Path, kind: str, agents: int, horizon: int, seconds: float, count: int) -> tuple[dict, dict]:
    """Returns ({figure: median} before, {figure: median} after) and adds {figure: median ratio after/before}."""
    runs = []
    for _ in range(count):
        runs.append((child(base, kind, agents, horizon, seconds), child(ROOT, kind, agents, horizon, seconds)))
        print(f"versus: {kind} N={agents} H={horizon}: {runs[-1]}", file=sys.stderr)
    keys = runs[0][0].keys()
    before = {k: float(np.median([b[k] for b, _ in runs])) for k in keys}
    after = {k: float(np.median([a[k] for _, a in runs])) for k in keys}
    ratio = {k: float(np.median([a[k] / b[k] for b, a in runs])) for k in keys}
    return before, {**after, **{f"{k}_ratio": v for k, v in ratio.items()}}


def markdown(quick: bool, rev: str = BASE, count: int | None = None) -> list[str]:
    count = count or (1 if quick else 3)
    base = base_tree(rev)
    started = time.time()
    rows = ["## Core: before and after the cuts of issue 25", "",
            f"Command: `python -m tools.bench.versus --base {rev} --pairs {count}` on {time.strftime('%Y-%m-%d')} "
            f"(base: the code before the cuts). Each figure: {count} pairs of child processes, base and today in turn; "
            "medians, and the median of the pairwise ratios (today / base). CPU time of the child process.", "",
            "Agent iteration of the `dmpc simulate` loop (all N agents in one process, codec `none`, seed 1, "
            "p_bar = 3, 20 s of the test scenario):", "",
            "| N | H | base CPU us | today CPU us | today / base | base kernels us | today kernels us |"
            " today / base (kernels) |", "|---|---|---|---|---|---|---|---|"]
    for agents, horizon in AGENT_SIZES[:2] if quick else AGENT_SIZES:
        before, after = pairs(base, "agent", agents, horizon, 20.0, count)
        rows.append(f"| {agents} | {horizon} | {before['cpu_us']:.0f} | {after['cpu_us']:.0f} | "
                    f"{after['cpu_us_ratio']:.2f} | {before['native_us']:.0f} | {after['native_us']:.0f} | "
                    f"{after['native_us_ratio']:.2f} |")
    rows += ["", "Batched engine (`simulate_batch`, 12 test scenarios, 30 s, H = 20, codec `none`):", "",
             "| N | base scenario-steps per CPU s | today | today / base |", "|---|---|---|---|"]
    for agents in BATCH_SIZES[:1] if quick else BATCH_SIZES:
        before, after = pairs(base, "batch", agents, 20, 30.0, count)
        rows.append(f"| {agents} | {before['steps_per_cpu_s']:.0f} | {after['steps_per_cpu_s']:.0f} | "
                    f"{after['steps_per_cpu_s_ratio']:.2f} |")
    rows += ["", f"({time.time() - started:.0f} s wall.)"]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=BASE, help="the revision to compare with (default: %(default)s)")
    ap.add_argument("--pairs", type=int, default=None, help="pairs per figure (default 3, --quick 1)")
    ap.add_argument("--quick", action="store_true", help="two agent sizes and one batch size, one pair each")
    args = ap.parse_args(argv)
    if args.pairs is not None and args.pairs < 1:
        ap.error("--pairs must be at least 1")
    print("\n".join(markdown(args.quick, args.base, args.pairs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
