"""Record the training data of the paper's section 4: agent 0's candidates u^[p](.|t), p = 0..p_bar.

    python -m training.record --scenarios 8 --out build/codec_trainer/plans.npz

N = 2 training scenarios (start centre in [-10, 10) m, goal at the origin, 50 s) run through the
core's batched closed loop (dmpc.batch, up to BATCH_SCENARIOS scenarios of one H in lockstep: the same plans
as one `simulate` each); H = 20 for the main set and H = 21..25 on a random subset of the same scenarios.
The result is one compressed .npz (no pickle): `h<H>` float32 (S, H, 2) plans in physical units,
`seeds_h<H>` and `fingerprint` (sha256 of the arrays and the recording settings).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from services.common.environment import configure_core
from training.config import RecordConfig

BATCH_SCENARIOS = 50  # scenarios of one H run in lockstep by the batched engine (dmpc.batch): a kill costs one batch


def record_scenario(task: tuple[int, int, float, int]) -> tuple[int, int, np.ndarray]:
    """Returns (seed, H, plans (T * (p_bar + 1), H, 2) float32) of one training scenario."""
    return record_batch([task])[0]


def record_batch(tasks: list[tuple[int, int, float, int]]) -> list[tuple[int, int, np.ndarray]]:
    """Returns (seed, H, plans (T * (p_bar + 1), H, 2) float32) of training scenarios sharing H, T_end and p_bar, run
    in lockstep by the batched engine: bit for bit the plans one `simulate` per scenario records (tests)."""
    from dmpc.agent import SolverConfig
    from dmpc.batch import simulate_batch
    from dmpc.scenarios import training_scenario

    horizon, duration_s, iterations = tasks[0][1:]
    if any(task[1:] != tasks[0][1:] for task in tasks):
        raise ValueError("record_batch: the scenarios of a batch may differ in the seed only")
    plans: list[np.ndarray] = []  # (S, H, 2) per (t, p)
    simulate_batch([training_scenario(task[0]) for task in tasks], horizon=horizon, duration_s=duration_s,
                   solver=SolverConfig(iterations_per_step=iterations), record=lambda t, p, block: plans.append(block))
    stacked = np.asarray(plans, dtype=np.float32)  # (T * (p_bar + 1), S, H, 2)
    return [(task[0], horizon, np.ascontiguousarray(stacked[:, k])) for k, task in enumerate(tasks)]


def batches(jobs: list[tuple[int, int, float, int]], size: int = BATCH_SCENARIOS) -> list[list[tuple[int, int, float, int]]]:
    """Returns the jobs in batches of at most `size` that share H, T_end and p_bar (dmpc.batch.in_batches)."""
    from dmpc.batch import in_batches

    return in_batches(jobs, lambda job: job[1:], size)


def tasks(config: RecordConfig) -> list[tuple[int, int, float, int]]:
    """Returns the (seed, H, duration, p_bar) jobs: the main set, then the extra-horizon subsets."""
    main = [(s, config.main_horizon, config.duration_s, config.iterations) for s in range(config.scenarios_main)]
    rng = np.random.default_rng(config.seed)
    extra = []
    for horizon in config.extra_horizons:
        k = min(config.scenarios_per_extra_horizon, config.scenarios_main)
        for s in sorted(rng.choice(config.scenarios_main, size=k, replace=False).tolist()):
            extra.append((int(s), horizon, config.duration_s, config.iterations))
    # Longest first keeps both workers busy until the end.
    return sorted(extra, key=lambda t: -t[1]) + main


def fingerprint(arrays: dict[str, np.ndarray], settings: dict) -> str:
    """Returns the sha256 of the arrays (name, dtype, shape, bytes) and the recording settings."""
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def record(config: RecordConfig, out: Path, log=sys.stderr) -> dict:
    """Returns {"path", "fingerprint", "counts"} after writing the recording to `out` (.npz).

    Resumable: each finished scenario is kept in `<out>.parts/` (one .npy per scenario and H, with the settings it
    was recorded with), so a recording stopped part-way goes on with the scenarios it has not got; the folder is
    removed once the .npz is written. Parts of other settings are discarded.
    """
    jobs = tasks(config)
    started = time.perf_counter()
    parts = _parts_folder(out, config.settings())
    results: dict[int, list[tuple[int, np.ndarray]]] = {}
    todo = []
    for job in jobs:
        path = parts / f"h{job[1]}_s{job[0]}.npy"
        if path.is_file():
            results.setdefault(job[1], []).append((job[0], np.load(path, allow_pickle=False)))
        else:
            todo.append(job)
    if len(todo) < len(jobs):
        print(f"record: resuming with {len(jobs) - len(todo)} of {len(jobs)} scenarios from {parts}", file=log, flush=True)
    ctx = multiprocessing.get_context("fork")
    # Batches small enough that every worker has some: the engine's gain is per batch, the workers' across them.
    size = max(1, min(BATCH_SCENARIOS, -(-len(todo) // max(1, config.workers))))
    done, reported = 0, 0
    with ctx.Pool(config.workers) as pool:
        for batch in pool.imap_unordered(record_batch, batches(todo, size)):
            for seed, horizon, plans in batch:
                tmp = parts / f"h{horizon}_s{seed}.tmp.npy"
                np.save(tmp, plans, allow_pickle=False)
                tmp.replace(parts / f"h{horizon}_s{seed}.npy")  # whole or absent, whenever the run stops
                results.setdefault(horizon, []).append((seed, plans))
            done += len(batch)
            if done - reported >= max(1, len(todo) // 20) or done == len(todo):
                reported = done
                elapsed = time.perf_counter() - started
                print(f"record: {done}/{len(todo)} scenarios, {elapsed:.0f} s, eta {elapsed / done * (len(todo) - done):.0f} s",
                      file=log, flush=True)
    arrays: dict[str, np.ndarray] = {}
    for horizon, runs in sorted(results.items()):
        runs.sort(key=lambda r: r[0])
        arrays[f"h{horizon}"] = np.concatenate([p for _, p in runs])
        arrays[f"seeds_h{horizon}"] = np.repeat([s for s, _ in runs], [len(p) for _, p in runs]).astype(np.int64)
    settings = config.settings()
    fp = fingerprint(arrays, settings)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, fingerprint=np.array(fp), settings=np.array(json.dumps(settings)), **arrays)
    shutil.rmtree(parts)
    counts = {k: int(len(v)) for k, v in arrays.items() if k.startswith("h")}
    print(f"record: wrote {out} {counts} fingerprint {fp[:12]} in {time.perf_counter() - started:.0f} s", file=log)
    return {"path": str(out), "fingerprint": fp, "counts": counts}


def _parts_folder(out: Path, settings: dict) -> Path:
    """Returns the folder of the finished scenarios of a recording to `out` with these settings (emptied when they
    were recorded with others)."""
    parts = out.with_name(out.name.removesuffix(".npz") + ".parts")
    meta = parts / "settings.json"
    settings = json.loads(json.dumps(settings, sort_keys=True))
    if parts.is_dir() and (not meta.is_file() or json.loads(meta.read_text()) != settings):
        shutil.rmtree(parts)
    parts.mkdir(parents=True, exist_ok=True)
    meta.write_text(json.dumps(settings, sort_keys=True))
    return parts


def load(path: Path) -> tuple[dict[int, np.ndarray], str, dict]:
    """Returns ({H: plans (S, H, 2)}, fingerprint, settings) of a recording; checks the fingerprint."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k.startswith(("h", "seeds_h"))}
        fp, settings = str(f["fingerprint"]), json.loads(str(f["settings"]))
    if fingerprint(arrays, settings) != fp:
        raise ValueError(f"{path}: fingerprint does not match its arrays")
    return {int(k[1:]): v for k, v in arrays.items() if k.startswith("h")}, fp, settings


def load_seeds(path: Path) -> dict[int, np.ndarray]:
    """Returns {H: the scenario seed of each row} of a recording (rows are a scenario's steps x candidates, in order)."""
    with np.load(path, allow_pickle=False) as f:
        return {int(k[len("seeds_h"):]): f[k] for k in f.files if k.startswith("seeds_h")}


def main(argv: list[str] | None = None) -> int:
    """Returns the exit code after recording to --out."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="record", description="record codec training data")
    p.add_argument("--scenarios", type=int, default=RecordConfig().scenarios_main)
    p.add_argument("--extra", type=int, default=RecordConfig().scenarios_per_extra_horizon)
    p.add_argument("--out", type=Path, default=Path("build/codec_trainer/plans.npz"))
    args = p.parse_args(argv)
    record(RecordConfig(scenarios_main=args.scenarios, scenarios_per_extra_horizon=args.extra), args.out)
    return 0


if __name__ == "__main__":
    configure_core()
    raise SystemExit(main())
