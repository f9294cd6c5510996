"""Benchmark rows of `dmpc reproduce`: closed loops batched vs one at a time, and the table-h20 projection.

    python -m services.reproduce_bench           # the full rows (about 4 minutes)
    python -m services.reproduce_bench --quick   # a short look

`make bench` (services/bench.py) adds these rows to BENCHMARKS.md. Both engines run the same
scenarios in the same process, interleaved, so the ratio holds on a shared machine; the absolute
rates move with the load.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dmpc.batch import simulate_batch, warm_up
from dmpc.closed_loop import simulate
from dmpc.codec import make_codec
from dmpc.formation import DT_S
from dmpc.scenarios import test_scenario
from services.reproduce import BATCH_SCENARIOS, ROOT, T_END_S, wall_seconds_per_scenario

PAPER_SCENARIOS, PAPER_CODECS = 200, 11  # table-h20: the paper's six codecs, none and four baselines


def batched_rate(agents: int, scenarios: int, duration_s: float, codec: str = "none") -> tuple[float, float]:
    """Returns scenario-steps per second (wall clock, process CPU time) of simulate_batch on test scenarios."""
    batch = [test_scenario(agents, seed) for seed in range(scenarios)]
    warm_up(agents, 20)  # compiled functions loaded before timing
    wall, cpu = time.perf_counter(), time.process_time()
    res = simulate_batch(batch, 20, duration_s, codec=make_codec(codec))
    steps = scenarios * res[0].steps
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def alone_rate(agents: int, scenarios: int, duration_s: float, codec: str = "none") -> tuple[float, float]:
    """Returns scenario-steps per second (wall clock, process CPU time) of `simulate`, one after the other."""
    steps, wall, cpu = 0, time.perf_counter(), time.process_time()
    for seed in range(scenarios):
        steps += simulate(test_scenario(agents, seed), 20, duration_s, codec=make_codec(codec)).steps
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def speedup(agents: int, scenarios: int, duration_s: float, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns median (wall, CPU) scenario-steps per second, batched and one at a time, over interleaved repeats."""
    rates = [(batched_rate(agents, scenarios, duration_s), alone_rate(agents, scenarios, duration_s))
             for _ in range(repeats)]
    return np.median([r[0] for r in rates], axis=0), np.median([r[1] for r in rates], axis=0)


def projected_seconds(rate_n2: float, rate_n4: float, lossy_factor: float, workers: int) -> dict[int, float]:
    """Returns projected wall seconds of table-h20 per N from batched rates at N = 2 and 4.

    Per (scenario, agent) iteration the cost is taken linear in N, fitted through the two rates
    (a scenario-step is p_bar N of them); codecs other than `none` cost lossy_factor times more.
    """
    c2, c4 = 1 / (rate_n2 * 2), 1 / (rate_n4 * 4)  # seconds per scenario-step and agent
    slope = (c4 - c2) / 2
    out = {}
    for n, t_end in T_END_S.items():
        per_step = n * max(c2 + slope * (n - 2), c2)
        steps = PAPER_SCENARIOS * math.ceil(round(t_end / DT_S, 9))
        out[n] = steps * per_step * (1 + (PAPER_CODECS - 1) * lossy_factor) / workers
    return out


def measured_table_h20(log: Path) -> list[str]:
    """Returns rows with the wall time of the table-h20 runs in `log` and their scaling to the paper's 200 scenarios."""
    if not log.exists():
        return []
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip().startswith("{")]
    if not records:
        return []
    per_n = wall_seconds_per_scenario(records)
    workers = min(2, os.cpu_count() or 1)
    codecs = sorted({r["codec"] for r in records})
    runs = min(Counter((r["codec"], r["agents"]) for r in records).values())
    where = os.path.relpath(log, ROOT)
    rows = ["", f"Measured: `dmpc reproduce table-h20 --scenarios {runs}` ({len(records)} runs in {where}), {len(codecs)} codecs,",
            f"{workers} workers on this machine. Mean worker seconds per run, summed over codecs, times the paper's",
            f"{PAPER_SCENARIOS} scenarios, divided by the {workers} workers (ONNX encode/decode included):", "",
            "| N | T_end s | worker seconds per run (mean over codecs) | full-scale minutes |", "|---|---|---|---|"]
    total = 0.0
    for n, secs in per_n.items():
        minutes = secs * PAPER_SCENARIOS / workers / 60
        total += minutes
        rows.append(f"| {n} | {T_END_S[n]:.0f} | {secs / len(codecs):.2f} | {minutes:.0f} |")
    rows.append(f"| all | | | {total:.0f} (target: 60) |")
    return rows


def markdown(quick: bool) -> list[str]:
    """Returns the BENCHMARKS.md rows: batched vs one at a time, and the projected table-h20 wall time."""
    scenarios, window_s, repeats = (4, 10.0, 1) if quick else (12, 40.0, 3)
    rows = ["## Reproduce: batched closed loops", "",
            f"`simulate_batch` (dmpc/batch.py) vs `simulate` one scenario after the other, the same {scenarios}",
            f"test scenarios, first {window_s:g} s, H = 20, p_bar = 3, codec `none`, ideal channel, one process;",
            f"median of {repeats} interleaved repeats. Both give bit-identical runs (tests/test_batch.py). The last",
            "column compares process CPU time, which the other users of a shared machine disturb less.", "",
            "| N | batched scenario-steps/s | one at a time scenario-steps/s | speedup | speedup in CPU time |",
            "|---|---|---|---|---|"]
    for agents in (2, 4):
        fast, slow = speedup(agents, scenarios, window_s, repeats)
        rows.append(f"| {agents} | {fast[0]:.0f} | {slow[0]:.0f} | {fast[0] / slow[0]:.1f}x | {fast[1] / slow[1]:.1f}x |")
        print(rows[-1], file=sys.stderr)
    # The projection needs whole runs: near the goal an iteration costs about twice what it costs early on.
    full_s = 20.0 if quick else T_END_S[2]
    size = scenarios if quick else BATCH_SCENARIOS // 3
    r2, r4 = batched_rate(2, size, full_s)[1], batched_rate(4, size, full_s)[1]  # CPU time: a core per worker
    lossy = r4 / batched_rate(4, size, full_s, "f16")[1]
    workers = min(2, os.cpu_count() or 1)
    per_n = projected_seconds(r2, r4, lossy, workers)
    total_min = sum(per_n.values()) / 60
    rows += ["", f"Projection (not a measurement) of `dmpc reproduce table-h20` at full scale ({PAPER_SCENARIOS} scenarios x",
             f"N = 2..6 x {PAPER_CODECS} codecs, T_end 200/200/200/300/450 s) on {workers} worker processes with a core each,",
             f"from the CPU time of batched runs of {size} scenarios over the first {full_s:g} s: {r2:.0f} (N = 2) and",
             f"{r4:.0f} (N = 4) scenario-steps per CPU second with `none`. `f16` (sender-exact, so every agent makes",
             f"its own convex step) costs {lossy:.2f}x that at N = 4, applied to every codec but `none`; ONNX",
             "encode/decode time is not included. Cost per agent-iteration is extrapolated linearly in N to N = 3, 5, 6.", "",
             "| N | projected minutes |", "|---|---|"]
    rows += [f"| {n} | {s / 60:.0f} |" for n, s in per_n.items()]
    rows.append(f"| all | {total_min:.0f} (target: 60) |")
    print(rows[-1], file=sys.stderr)
    return rows + measured_table_h20(ROOT / "results" / "table-h20" / "runs.jsonl")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    print("\n".join(markdown(args.quick)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
