"""Benchmark rows of `dmpc reproduce`: closed loops batched vs one at a time, and the table-h20 projection.

    python -m tools.reproduce.bench           # the full rows (about 4 minutes)
    python -m tools.reproduce.bench --quick   # a short look

`make bench` (tools/bench/main.py) adds these rows to BENCHMARKS.md. Both engines run the same
scenarios in the same process, interleaved, so the ratio holds on a shared machine; the absolute
rates move with the load.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dmpc.batch import simulate_batch
from dmpc.closed_loop import simulate
from dmpc.codec import make_codec
from dmpc.problem import warm_up
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core
from tools.reproduce.main import (
    ROOT,
    T_END_S,
    codecs_for,
    full_scale_minutes,
    paper_scale_minutes,
    read_records,
    session_workers,
    wall_seconds_per_scenario,
)
from tools.reproduce.report import wall_table

PAPER_SCENARIOS = 200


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


def whole_runs(job: tuple[str, int, int]) -> dict:
    """Returns CPU seconds per scenario of a batched run over the paper's whole T_end, and the part of it spent
    in each native CasADi kernel (job: codec, N, scenarios; run in a worker process)."""
    from dmpc.problem import kernel_instructions, kernel_seconds
    from tools.reproduce.main import Job, _runtime

    codec_name, agents, scenarios = job
    codec, size, solver = _runtime(Job("table-h20", codec_name, agents, 20, 0, T_END_S[agents]))
    warm_up(agents, 20)
    before = kernel_seconds(agents)
    cpu = time.process_time()
    simulate_batch([test_scenario(agents, seed) for seed in range(scenarios)], 20, T_END_S[agents], solver, codec,
                   plan_bytes=lambda _: size)
    cpu = time.process_time() - cpu
    after = kernel_seconds(agents)
    native = {k: (v[0] - before[k][0]) / scenarios for k, v in after.items()}
    columns = {k: (v[1] - before[k][1]) / scenarios for k, v in after.items()}
    return {"codec": codec_name, "agents": agents, "cpu_s": cpu / scenarios, "native_s": native, "columns": columns,
            "instructions": kernel_instructions(agents)}


def _codec_spread(small: list[dict]) -> float:
    """Returns the costliest codec's worker seconds over the cheapest one's, summed over N (1 without records)."""
    per_codec: dict[str, float] = {}
    for codec in {r["codec"] for r in small}:
        per_codec[codec] = sum(wall_seconds_per_scenario([r for r in small if r["codec"] == codec]).values())
    return max(per_codec.values()) / min(per_codec.values()) if per_codec else 1.0


def where_the_time_goes(scenarios: int, workers: int, small: list[dict]) -> list[str]:
    """Returns rows: per N, CPU seconds per scenario of `none` and `shred` over whole runs, the share of the
    native kernels, and the full-scale table-h20 projected from them (none once, shred for each other codec of table-h20)."""
    import multiprocessing as mp

    jobs = [(c, n, scenarios) for n in sorted(T_END_S, reverse=True) for c in ("none", "shred")]
    with mp.get_context("spawn").Pool(workers, initializer=configure_core) as pool:
        got = {(r["codec"], r["agents"]): r for r in pool.imap_unordered(whole_runs, jobs)}
    codecs = len({r["codec"] for r in small}) or len(codecs_for(20))  # the codecs of table-h20
    rows = ["", f"Where the time goes: batched runs of {scenarios} scenarios over the paper's whole T_end, `none` and",
            f"`shred`, CPU time per scenario in one process each ({workers} at a time). `native` is the time inside the",
            "compiled CasADi kernels (dmpc.problem.kernel_seconds: the others' summary, the own-block derivatives",
            "with the exact Hessian, the line-search values, the convex-step values); the rest is numpy linear",
            "algebra, onnxruntime and Python. Full scale: the paper's 200 scenarios, `none` once and `shred`'s cost",
            f"for each of the other {codecs - 1} codecs (in the 20-scenario runs below the costliest codec takes",
            f"{_codec_spread(small):.2f}x the cheapest), on {workers} workers.", "",
            "| N | T_end s | codec | CPU s per scenario | native share | derivatives | line search | convex step |",
            "|---|---|---|---|---|---|---|---|"]
    total = native_total = 0.0
    for n in sorted(T_END_S):
        for c in ("none", "shred"):
            r = got[(c, n)]
            nat = r["native_s"]
            parts = [sum(v for k, v in nat.items() if k.startswith(p)) for p in ("batch_own_derivs", "own_value", "value_")]
            share = sum(nat.values()) / r["cpu_s"]
            rows.append(f"| {n} | {T_END_S[n]:.0f} | {c} | {r['cpu_s']:.2f} | {100 * share:.0f} % | "
                        + " | ".join(f"{100 * x / r['cpu_s']:.0f} %" for x in parts) + " |")
            weight = 1 if c == "none" else codecs - 1
            total += weight * r["cpu_s"] * PAPER_SCENARIOS / workers / 60
            native_total += weight * sum(nat.values()) * PAPER_SCENARIOS / workers / 60
    rows += ["", f"Projected full-scale table-h20: {total:.0f} minutes on {workers} workers, of which the native kernels "
             f"alone are {native_total:.0f} minutes (target: 60).", ""]
    print(rows[-2], file=sys.stderr)
    big = got[("shred", max(T_END_S))]
    rows += [f"The kernels themselves, N = {big['agents']}, `shred` (instructions: CasADi's count of scalar operations "
             "per column; the generated C is compiled with gcc -O1):", "",
             "| kernel | instructions per column | columns per scenario | us per column | ns per instruction |",
             "|---|---|---|---|---|"]
    for name, secs in big["native_s"].items():
        cols, ins = big["columns"][name], big["instructions"][name]
        per_col = secs / cols if cols else 0.0
        rows.append(f"| {name} | {ins} | {cols:.0f} | {1e6 * per_col:.2f} | {1e9 * per_col / ins:.2f} |")
    return rows


def small_run(log: Path) -> list[dict]:
    """Returns the records of a capped table-h20 run in `log`: the seeds below the fewest runs of any cell (cells
    seeded from the paper-scale run have more)."""
    records = read_records(log)
    fewest = min(Counter((r["codec"], r["agents"]) for r in records).values(), default=0)
    return [r for r in records if r["seed"] < fewest]


def measured_table_h20(log: Path) -> list[str]:
    """Returns rows with the wall time of the table-h20 runs in `log` and their scaling to the paper's 200 scenarios."""
    records = small_run(log)
    if not records:
        return []
    per_n = wall_seconds_per_scenario(records)
    workers = min(2, os.cpu_count() or 1)
    minutes = full_scale_minutes(records, workers)
    codecs = sorted({r["codec"] for r in records})
    runs = min(Counter((r["codec"], r["agents"]) for r in records).values())
    where = os.path.relpath(log, ROOT)
    rows = ["", f"Measured: `dmpc reproduce table-h20 --scenarios {runs}` ({len(records)} runs in {where}), {len(codecs)} codecs,",
            f"{workers} workers on this machine. Mean worker seconds per run, summed over codecs, times the paper's",
            f"{PAPER_SCENARIOS} scenarios, divided by the {workers} workers (ONNX encode/decode included):", "",
            "| N | T_end s | worker seconds per run (mean over codecs) | full-scale minutes |", "|---|---|---|---|"]
    for n, secs in per_n.items():
        rows.append(f"| {n} | {T_END_S[n]:.0f} | {secs / len(codecs):.2f} | {minutes[n]:.0f} |")
    rows.append(f"| all | | | {sum(minutes.values()):.0f} (target: 60) |")
    return rows


def measured_paper_scale(folder: Path, small_log: Path) -> list[str]:
    """Returns rows with the measured wall time of the paper-scale table-h20 run in `folder` (the paper's codecs at
    200 scenarios per N: each run's wall_seconds, and the invocations' elapsed time in sessions.jsonl), and its
    projection to every codec of the smaller run in small_log with the codecs' cost ratios there."""
    records, small = read_records(folder / "runs.jsonl"), small_run(small_log)
    sessions = read_records(folder / "sessions.jsonl")
    if not records:
        return []
    codecs = sorted({r["codec"] for r in records})
    everyone = len({r["codec"] for r in small}) or len(codecs)
    workers = session_workers(folder)
    where = os.path.relpath(folder, ROOT)
    command = f"dmpc reproduce table-h20 --codecs {' '.join(codecs)} --out {os.path.relpath(folder.parent, ROOT)}"
    logged = sum(s["runs"] for s in sessions)
    rows = ["", f"Measured at the paper's scale: `{command}`, {len(records)} runs of", f"{', '.join(codecs)} in {where}, "
            f"{sum(r.get('wall_seconds', 0.0) for r in records) / 3600:.1f} worker-hours (the records' wall_seconds); "
            f"the invocations in sessions.jsonl ran {logged} of them in {sum(s['elapsed_s'] for s in sessions) / 60:.0f} "
            f"minutes on {workers} workers (earlier sittings predate that log).",
            f"Projection to all {everyone} codecs of {os.path.relpath(small_log, ROOT)}: each N's minutes times the "
            "ratio (all codecs / these codecs) of worker seconds per run there:", "",
            f"| N | T_end s | runs | worker seconds per run (mean over {len(codecs)} codecs) | minutes on {workers} workers | "
            f"ratio | projected minutes, {everyone} codecs |", "|---|---|---|---|---|---|---|"]
    runs = Counter(r["agents"] for r in records)
    per_run = wall_seconds_per_scenario(records)
    scale = paper_scale_minutes(records, small, workers)
    for n, (minutes, ratio, projected) in scale.items():
        rows.append(f"| {n} | {T_END_S[n]:.0f} | {runs[n]} | {per_run[n] / len(codecs):.2f} | {minutes:.0f} | "
                    f"{ratio:.2f} | {projected:.0f} |")
    total, projected = (sum(v[i] for v in scale.values()) for i in (0, 2))
    rows.append(f"| all | | {len(records)} | | {total:.0f} | | {projected:.0f} (target: 60) |")
    return rows + [""] + wall_table(records, workers)


def markdown(quick: bool) -> list[str]:
    """Returns the BENCHMARKS.md rows: batched vs one at a time, where the time goes, and table-h20's wall time."""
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
    workers = min(2, os.cpu_count() or 1)
    small = ROOT / "results" / "table-h20" / "runs.jsonl"
    rows += where_the_time_goes(1 if quick else 16, workers, small_run(small))
    return rows + measured_table_h20(small) + measured_paper_scale(ROOT / "results" / "paper-scale" / "table-h20", small)


def main(argv: list[str] | None = None) -> int:
    from tools.bench.main import section_cli

    return section_cli(markdown, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
