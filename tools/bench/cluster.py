"""Benchmark rows of `dmpc reproduce --cluster`: the overhead of Dask distributed per batch against the process pool.

    python -m tools.bench.cluster            # the full rows (about 3 minutes)
    python -m tools.bench.cluster --quick    # a short look

`make bench` (tools/bench/main.py) adds these rows to BENCHMARKS.md. One sweep of N = 4 batches goes through the
spawn Pool of `--workers 2` and through the LocalCluster of `--cluster local:2` (services.common.cluster), both
started and warmed up once, then alternated; the overhead is counted in CPU seconds, which other work on a shared
machine disturbs less than wall time. Every sweep's records are held to the first sweep's, bit for bit but
wall_seconds.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from contextlib import ExitStack

import numpy as np

from services.common.environment import configure_core
from tools.reproduce.main import Job, batches, run_batch

WORKERS = 2


def _cpu_s(procs) -> float:
    """Returns the user and system CPU seconds of the processes so far."""
    return sum(p.cpu_times().user + p.cpu_times().system for p in procs)


def _sweep(run, parts, procs) -> tuple[float, float, list[dict]]:
    """Returns (wall seconds, CPU seconds of `procs`, records) of one sweep of `parts` through an engine."""
    cpu, started = _cpu_s(procs), time.perf_counter()
    records = [rec for recs in run(parts) for rec in recs]
    return time.perf_counter() - started, _cpu_s(procs) - cpu, records


def _without_timing(records: list[dict]) -> list[str]:
    return sorted(json.dumps({k: v for k, v in r.items() if k != "wall_seconds"}, sort_keys=True) for r in records)


def measure(n_batches: int, per_batch: int, duration_s: float, repeats: int) -> dict:
    """Returns the start-up seconds and, per repeat, the wall and CPU seconds of a sweep of both engines over the same
    batches (codec `none`, N = 4, H = 20), and whether all their records were the same. An engine's CPU is that of
    its worker processes and of this process (the pool's result threads; the cluster's scheduler and nannies)."""
    import psutil  # a dependency of distributed

    from services.common import cluster

    jobs = [Job("table-h20", "none", 4, 20, seed, duration_s) for seed in range(n_batches * per_batch)]
    parts = batches(jobs, per_batch)
    warm = batches([Job("table-h20", "none", 4, 20, 1000 + s, duration_s) for s in range(WORKERS)], 1)
    me = psutil.Process()
    with ExitStack() as stack:
        started, before = time.perf_counter(), set(me.children(recursive=True))
        pool = stack.enter_context(mp.get_context("spawn").Pool(WORKERS, initializer=configure_core))
        engines = {"pool": lambda ps: pool.imap_unordered(run_batch, ps)}
        procs = {"pool": [me, *(set(me.children(recursive=True)) - before)]}
        _sweep(engines["pool"], warm, [])  # imports, codec and kernels loaded in every worker
        startup = {"pool": time.perf_counter() - started}
        started, before = time.perf_counter(), set(me.children(recursive=True))
        client = stack.enter_context(cluster.connect(f"local:{WORKERS}"))
        engines["cluster"] = lambda ps: cluster.results(client, run_batch, ps)
        procs["cluster"] = [me, *(set(me.children(recursive=True)) - before)]
        _sweep(engines["cluster"], warm, [])
        startup["cluster"] = time.perf_counter() - started
        wall: dict[str, list[float]] = {"pool": [], "cluster": []}
        cpu: dict[str, list[float]] = {"pool": [], "cluster": []}
        reference, same = None, True
        for r in range(repeats):
            for name in ("pool", "cluster") if r % 2 == 0 else ("cluster", "pool"):
                secs, cpu_s, records = _sweep(engines[name], parts, procs[name])
                wall[name].append(secs)
                cpu[name].append(cpu_s)
                reference = reference or _without_timing(records)
                same = same and _without_timing(records) == reference
                print(f"cluster bench: {name} sweep {secs:.2f} s, CPU {cpu_s:.2f} s", file=sys.stderr)
    return {"startup": startup, "wall": wall, "cpu": cpu, "batches": len(parts), "same": same}


def markdown(quick: bool) -> list[str]:
    """Returns the BENCHMARKS.md rows of the cluster engine's overhead (a note instead when dask is missing)."""
    n_batches, per_batch, duration_s, repeats = (4, 2, 40.0, 1) if quick else (8, 2, 100.0, 5)
    rows = ["## Reproduce: the cluster engine's overhead (issue 31)", "",
            f"`dmpc reproduce --cluster local:{WORKERS}` (Dask distributed, services/common/cluster.py) against "
            f"`--workers {WORKERS}` (a spawn process pool):",
            f"the same {n_batches} batches of {per_batch} scenarios, N = 4, H = 20, p_bar = 3, {duration_s:g} s, codec "
            f"`none`, through both engines in one process, each started and warmed up once, then alternated; median of "
            f"{repeats} sweeps. CPU: user + system seconds of the engine's worker processes and of the client process",
            "(which holds the pool's result threads, or the cluster's scheduler and nannies) over a sweep; it does not",
            "grow when other work shares the cores, as wall time does. Overhead per batch: the cluster's CPU over the",
            "pool's in each back-to-back pair of sweeps, minus 1 (median over the pairs), times the pool's CPU per batch.",
            f"Command: `python -m tools.bench.cluster{' --quick' if quick else ''}`.", ""]
    try:
        import distributed  # noqa: F401
    except ModuleNotFoundError:
        return rows + ["Not measured: the extra `cluster` is not installed (pip install -e '.[cluster]')."]
    got = measure(n_batches, per_batch, duration_s, repeats)
    wall = {k: float(np.median(v)) for k, v in got["wall"].items()}
    cpu = {k: float(np.median(v)) for k, v in got["cpu"].items()}
    per_batch_cpu = {k: v / got["batches"] for k, v in cpu.items()}
    # Each repeat's pair ran back to back, so its difference leaves out the machine's slower drifts.
    pairs = np.subtract(got["cpu"]["cluster"], got["cpu"]["pool"]) / np.array(got["cpu"]["pool"])
    overhead = float(np.median(pairs)) * per_batch_cpu["pool"]
    rows += ["| engine | start-up and one warm-up batch per worker, s | sweep wall s | sweep CPU s | CPU per batch s |",
             "|---|---|---|---|---|"]
    rows += [f"| {flag} | {got['startup'][k]:.2f} | {wall[k]:.2f} | {cpu[k]:.2f} | {per_batch_cpu[k]:.3f} |"
             for k, flag in (("pool", f"--workers {WORKERS}"), ("cluster", f"--cluster local:{WORKERS}"))]
    rows += ["", f"Overhead per batch: {1e3 * overhead:.0f} ms of CPU, {100 * overhead / per_batch_cpu['pool']:.1f} % "
             f"of a batch's (the median of the {len(pairs)} back-to-back pairs; they ranged from {100 * pairs.min():.1f} "
             f"to {100 * pairs.max():.1f} %; target: at most 5 % at N = 4); wall-time ratio of the sweeps "
             f"{wall['cluster'] / wall['pool']:.3f} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the "
             f"end). Records of every sweep the same on both engines, bit for bit but wall_seconds: "
             f"{'yes' if got['same'] else 'NO'}."]
    print(rows[-1], file=sys.stderr)
    return rows


def main(argv: list[str] | None = None) -> int:
    from tools.bench.main import section_cli

    return section_cli(markdown, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
