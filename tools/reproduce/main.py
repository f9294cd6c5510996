"""`dmpc reproduce NAME`: the paper's tables and figures, resumable, in parallel, with an ETA.

    dmpc reproduce table-h20 --scenarios 5          # quick look
    dmpc reproduce all                              # the paper's scale, then docs/RESULTS.md

NAME is table-h20 | table-horizons | cdf-y | table-channel | figures | improved | all (`improved` runs
nothing: it puts the paper-faithful and scale-equivariant codecs side by side into docs/RESULTS.md from
the records). Runs that share everything but the scenario seed go through the batched engine together
(dmpc.batch, up to BATCH_SCENARIOS at a time; each run equals its `dmpc simulate` run). Every finished batch's runs are appended to
results/<NAME>/runs.jsonl at once, so a rerun continues where the last one stopped (a crash
loses only the batches in flight). `--cluster local:N` or `--cluster ADDRESS` runs the batches as tasks of a Dask
cluster instead of the local process pool, with the same records and resuming (services/common/cluster.py,
docs/CLUSTER.md). Tables are written as CSV and Markdown, figures as PNG.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from dmpc.onnx_codec import SCALED_SUFFIX
from services.common import cluster as cluster_engine
from services.common.environment import configure_core
from services.common.errors import UsageError
from services.common.runs import Progress

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = ("table-h20", "table-horizons", "cdf-y", "table-channel")
T_END_S = {2: 200.0, 3: 200.0, 4: 200.0, 5: 300.0, 6: 450.0}
HORIZONS = (18, 21, 22, 23, 24, 25, 26, 30)
# The shared medium of `table-channel`, chosen so that full plans overwhelm it as on the paper's Wi-Fi
# (docs/RESULTS.md explains the numbers): 1 Mbit/s multicast, 0.4 ms per-packet airtime overhead, 1 % loss.
CHANNEL = "medium:rate=1e6,overhead=4e-4,loss=0.01,jitter=2e-4"
CHANNEL_CASES = [  # (N, H, p_bar, T_end, codecs): the paper's table of embedded results
    (8, 20, 3, 800.0, ("none", "shred", "lstm-fflh")),
    (4, 20, 27, 200.0, ("none", "shred", "lstm-fflh")),
    (8, 20, 12, 200.0, ("none", "shred", "lstm-fflh")),
    (8, 25, 10, 300.0, ("none", "lstm-fflh")),
]
# The paper's numbers, for the tables beside ours (Tables "cost at T_end for H = 20" and embedded results).
PAPER_H20 = {"none": (1.66e-15, 9.38e-14, 1e-16), "ae": (3.12e-10, 9.89e-9, 2.03e-11), "shred": (5.76e-14, 2.82e-13, 4.20e-15),
             "cell-lstm": (4.14e-7, 7.29e-6, 5.33e-8), "lstmp": (4.41e-6, 2.13e-5, 2.69e-7),
             "lstm-ffl": (8.89e-9, 4.90e-7, 2.99e-11), "lstm-fflh": (9.66e-9, 6.74e-7, 6.01e-11)}
PAPER_HORIZONS = {  # the paper's Table for H = 18..30: (mean, max, min); None is "< 1e-16"
    ("none", 18): (2.29e-14, 2.26e-12, None),
    ("cell-lstm", 18): (1.24e-05, 5.25e-05, 1.57e-06), ("lstmp", 18): (8.92e-06, 3.05e-05, 6.45e-07),
    ("lstm-ffl", 18): (1.11e-08, 6.55e-08, 4.28e-10), ("lstm-fflh", 18): (1.5e-08, 2.34e-07, 9.81e-10),
    ("none", 21): (3.42e-15, 3.08e-13, None), ("cell-lstm", 21): (1.2e-07, 2.26e-06, 1.09e-08),
    ("lstmp", 21): (3.2e-07, 5.11e-06, 2.99e-08), ("lstm-ffl", 21): (1.36e-08, 7.06e-07, 8.22e-11),
    ("lstm-fflh", 21): (7.84e-08, 5.89e-06, 7.09e-11), ("none", 22): (5.27e-16, 3.02e-14, None),
    ("cell-lstm", 22): (2.48e-07, 1.08e-05, 1.4e-08), ("lstmp", 22): (6.68e-07, 3.59e-06, 3.69e-08),
    ("lstm-ffl", 22): (4.82e-08, 3.11e-06, 7.39e-11), ("lstm-fflh", 22): (4.13e-08, 2.08e-06, 4.62e-11),
    ("none", 23): (None, 1.5e-15, None), ("cell-lstm", 23): (1.08e-07, 4.84e-06, 2.22e-09),
    ("lstmp", 23): (1.47e-07, 2.77e-06, 1.76e-08), ("lstm-ffl", 23): (5.1e-08, 2.57e-06, 5.44e-11),
    ("lstm-fflh", 23): (9.66e-08, 4.88e-06, 2.37e-10), ("none", 24): (1.57e-15, 1.24e-13, None),
    ("cell-lstm", 24): (2.72e-07, 1.29e-05, 3.94e-09), ("lstmp", 24): (2.83e-07, 1.52e-05, 1.01e-08),
    ("lstm-ffl", 24): (8.43e-08, 5.59e-06, 2.24e-10), ("lstm-fflh", 24): (3.61e-07, 2.72e-05, 1.4e-09),
    ("none", 25): (None, 3.1e-15, None), ("cell-lstm", 25): (7.16e-07, 6.14e-05, 5.27e-09),
    ("lstmp", 25): (4.61e-07, 3.53e-05, 9.75e-09), ("lstm-ffl", 25): (1.69e-07, 9.95e-06, 3.16e-12),
    ("lstm-fflh", 25): (3.3e-07, 2.13e-05, 3.05e-09), ("none", 26): (7.3e-16, 5.05e-14, None),
    ("cell-lstm", 26): (5.31e-07, 3.07e-05, 2.09e-08), ("lstmp", 26): (2.86e-07, 2.01e-05, 9.02e-09),
    ("lstm-ffl", 26): (9.66e-07, 1.5e-05, 1.9e-07), ("lstm-fflh", 26): (4.39e-07, 3.13e-05, 2.55e-09),
    ("none", 30): (None, 6e-16, None), ("cell-lstm", 30): (0.00146, 0.00457, 0.00038),
    ("lstmp", 30): (0.000238, 0.00066, 3.4e-05), ("lstm-ffl", 30): (0.0207, 0.0511, 0.0038),
    ("lstm-fflh", 30): (1.45e-05, 0.00014, 2.92e-06),
}
PAPER_CHANNEL = {(8, 20, 3, "none"): 98.97, (8, 20, 3, "shred"): 99.02, (8, 20, 3, "lstm-fflh"): 99.12,
                 (4, 20, 27, "none"): 0.00, (4, 20, 27, "shred"): 98.29, (4, 20, 27, "lstm-fflh"): 90.70,
                 (8, 20, 12, "none"): 0.02, (8, 20, 12, "shred"): 98.01, (8, 20, 12, "lstm-fflh"): 87.43,
                 (8, 25, 10, "none"): 31.41, (8, 25, 10, "lstm-fflh"): 93.38}


@dataclass(frozen=True)
class Job:
    experiment: str
    codec: str
    agents: int
    horizon: int
    seed: int
    duration_s: float
    iterations: int = 3
    channel: str = "ideal"
    half_width_m: float = 20.0
    family: str = "random"  # dmpc.scenarios.FAMILIES
    plant: str = "kinematic"  # dmpc.plant: the prediction model itself, or "dynamic" (issue 26's like-for-like tables)

    @property
    def key(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @property
    def scenario(self):
        from dmpc.scenarios import make_scenario

        return make_scenario(self.family, self.agents, self.seed, half_width_m=self.half_width_m)

    @classmethod
    def from_record(cls, record: dict) -> Job:
        """Returns the job a run record (a line of runs.jsonl) was made for (records older than a field get its
        default)."""
        return cls(**{k: record[k] for k in cls.__dataclass_fields__ if k in record})


def codecs_for(horizon: int) -> list[str]:
    """Returns the registered codecs that support horizon H (the ones whose models load here)."""
    from dmpc.codec import CodecError, codec_names, make_codec

    names = []
    for name in codec_names():
        try:
            if make_codec(name).supports(horizon):
                names.append(name)
        except CodecError:
            continue
    return names


def jobs_for(name: str, scenarios: int | None, codecs: list[str] | None, plant: str = "kinematic") -> list[Job]:
    """Returns the runs of one experiment on `plant`; `scenarios` caps the paper's count per cell."""
    return [replace(j, plant=plant) for j in _paper_jobs(name, scenarios, codecs)]


def _paper_jobs(name: str, scenarios: int | None, codecs: list[str] | None) -> list[Job]:

    def count(paper: int) -> int:
        return min(paper, scenarios) if scenarios else paper

    def pick(horizon: int) -> list[str]:
        have = codecs_for(horizon)
        return [c for c in have if not codecs or c in codecs]

    if name == "table-h20":
        return [Job(name, c, n, 20, s, T_END_S[n]) for n in range(2, 7) for c in pick(20) for s in range(count(200))]
    if name == "table-horizons":
        return [Job(name, c, n, h, s, T_END_S[n]) for h in HORIZONS for c in pick(h) if c in VARIABLE_H or c == "none"
                for n in range(2, 5) for s in range(count(200) // 3 or 1)]
    if name == "cdf-y":
        per_n = count(60) // 3 or 1
        jobs = [Job(name, c, n, 20, s, 300.0, half_width_m=10.0) for c in pick(20) for n in (2, 3, 4) for s in range(per_n)]
        return jobs + [Job(name, c, n, h, s, 300.0, half_width_m=10.0) for h in HORIZONS for c in pick(h) if c in VARIABLE_H
                       for n in (2, 3, 4) for s in range(per_n)]
    if name == "table-channel":
        return [Job(name, c, n, h, s, t, p, CHANNEL, family="parking") for n, h, p, t, cs in CHANNEL_CASES for c in cs
                if c in pick(h) for s in range(count(3))]
    raise UsageError(f"dmpc reproduce: unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)} or all")


PAPER_VARIABLE_H = ("cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh")
VARIABLE_H = PAPER_VARIABLE_H + tuple(c + SCALED_SUFFIX for c in PAPER_VARIABLE_H)  # and their scaled variants (issue 14)
_CODEC_CACHE: dict = {}


def _runtime(job: Job):
    """Returns (codec, plan bytes, solver settings) of a job; the codec is loaded once per worker process."""
    from dmpc.agent import SolverConfig
    from dmpc.codec import make_codec
    from services.common.runs import plan_bytes

    if job.codec not in _CODEC_CACHE:
        _CODEC_CACHE[job.codec] = make_codec(job.codec)
    codec = _CODEC_CACHE[job.codec]
    size = plan_bytes(codec.name, codec.latent_size(job.horizon), codec.latent_dtype)
    solver = SolverConfig(iterations_per_step=job.iterations, policy=getattr(codec, "default_policy", "sender-exact"))
    return codec, size, solver


def _record(job: Job, res, size: int) -> dict:
    """Returns the runs.jsonl record of a finished run."""
    return {**asdict(job), "final_cost": res.final_cost, "final_y_error": res.final_y_error_m,
            "info_received": float(res.outcomes.in_time.sum() / max(res.outcomes.expected.sum(), 1)),
            "plan_bytes": size, "wall_seconds": res.wall_seconds}


def run_job(job: Job) -> dict:
    """Returns the record of one closed-loop run, one scenario alone (`simulate`)."""
    from dmpc.channel import parse_channel
    from dmpc.closed_loop import simulate

    codec, size, solver = _runtime(job)
    res = simulate(job.scenario, job.horizon, job.duration_s, solver, codec, parse_channel(job.channel, seed=job.seed),
                   plant=job.plant, plan_bytes=lambda _: size)
    return _record(job, res, size)


BATCH_SCENARIOS = 50  # scenarios per batched run: enough to amortise the Python around each native call


def _batch_key(job: Job) -> tuple:
    return (job.experiment, job.codec, job.agents, job.horizon, job.iterations, job.channel, job.duration_s,
            job.half_width_m, job.family, job.plant)


def _cost(batch: list[Job]) -> float:
    """Returns a batch's relative cost: agent-iterations (N x steps x p_bar, summed over its runs)."""
    return float(sum(j.agents * j.duration_s * j.iterations for j in batch))


def batches(jobs: list[Job], size: int = BATCH_SCENARIOS) -> list[list[Job]]:
    """Returns the jobs in batches of at most `size` that differ only in the seed, costliest first."""
    from dmpc.batch import in_batches

    return sorted(in_batches(jobs, _batch_key, size), key=lambda b: -_cost(b))


def run_batch(jobs: list[Job]) -> list[dict]:
    """Returns the records of jobs sharing all but the seed, run in lockstep (in a worker process)."""
    from dmpc.batch import simulate_batch
    from dmpc.channel import parse_channel

    first = jobs[0]
    if any(_batch_key(j) != _batch_key(first) for j in jobs):
        raise ValueError("run_batch: the jobs of a batch may differ in the seed only")
    codec, size, solver = _runtime(first)
    scenarios = [j.scenario for j in jobs]
    channels = [parse_channel(j.channel, seed=j.seed) for j in jobs]
    results = simulate_batch(scenarios, first.horizon, first.duration_s, solver, codec, channels, plant=first.plant,
                             plan_bytes=lambda _: size)
    return [_record(j, res, size) for j, res in zip(jobs, results, strict=True)]


def read_records(log: Path) -> list[dict]:
    """Returns the records of a JSON-lines file (none if there is no file), without a line cut by a crash or any
    other line that is not a JSON object."""
    return parse_records(log.read_text(errors="replace") if log.exists() else "")


def parse_records(text: str) -> list[dict]:
    """Returns the records of a JSON-lines text, as read_records does."""
    records = []
    for line in text.splitlines():
        try:
            record = json.loads(line)
        except (ValueError, RecursionError):  # cut or garbled (JSONDecodeError), or nested too deep
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


def run_jobs(jobs: list[Job], log: Path, workers: int, label: str, cluster: str | None = None,
             on_batch: Callable[[list[dict]], None] | None = None) -> list[dict]:
    """Returns the records of all jobs, running only those not in `log` yet (resumable): in `workers` processes, or
    as tasks on the Dask cluster that `cluster` names (local:N or a scheduler's address: services.common.cluster).
    on_batch, if given, is called with each batch's records once they are on disk."""
    log.parent.mkdir(parents=True, exist_ok=True)
    text = log.read_text(errors="replace") if log.exists() else ""
    done = {Job.from_record(rec).key: rec for rec in parse_records(text)}
    todo = [j for j in jobs if j.key not in done]
    started = time.time()
    finished = 0
    with open(log, "a") as f, ExitStack() as engine:
        if text and not text.endswith("\n"):  # a line cut by a crash: end it, so the next record starts a line
            f.write("\n")
        try:  # a kill from the first line on still writes the session line (finally)
            run, workers, where = _engine(engine, workers, cluster if todo else None)
            parts = batches(todo, min(BATCH_SCENARIOS, max(1, math.ceil(len(todo) / max(workers, 1)))))
            total_cost, done_cost = sum(map(_cost, parts)) or 1.0, 0.0
            print(f"{label}: {len(jobs)} runs, {len(jobs) - len(todo)} already done, {len(todo)} to go ({where})",
                  file=sys.stderr)
            # a bar, or a line a minute in a log
            progress = Progress(label if cluster is None else f"{label} [cluster, {workers} workers]",
                                enabled=sys.stderr.isatty(), log_every_s=60.0)
            for recs in run(parts):
                batch = [Job.from_record(rec) for rec in recs]
                for job, rec in zip(batch, recs, strict=True):
                    f.write(json.dumps(rec) + "\n")
                    done[job.key] = rec
                f.flush()
                finished += len(recs)
                done_cost += _cost(batch)
                progress(finished - 1, len(todo), work=done_cost / total_cost)  # the ETA weighs runs by their cost
                if on_batch is not None:
                    on_batch(recs)
        finally:
            engine.close()  # the pool or the cluster's tasks stop before the session line is written
            if todo:  # how long this invocation took: a resumed experiment's wall time is the sum of its lines
                with open(log.with_name("sessions.jsonl"), "a") as s:
                    s.write(json.dumps({"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
                                        "elapsed_s": round(time.time() - started, 3), "runs": finished,
                                        "runs_total": len(jobs), "workers": workers,
                                        **({"cluster": cluster} if cluster else {})}) + "\n")
    return [done[j.key] for j in jobs]


def _engine(stack: ExitStack, workers: int, spec: str | None) -> tuple[Callable, int, str]:
    """Returns (parts -> records of each part as it finishes, worker slots, where they run); what it starts is
    stopped when `stack` closes."""
    if spec is not None:
        client = stack.enter_context(cluster_engine.connect(spec))

        def on_cluster(parts: list[list[Job]]):
            results = cluster_engine.results(client, run_batch, parts)
            stack.callback(results.close)  # its tasks cancelled before the client closes
            return results

        return on_cluster, cluster_engine.slots(client), cluster_engine.describe(spec, client)

    def run(parts: list[list[Job]]):
        if workers > 1 and len(parts) > 1:
            pool = stack.enter_context(mp.get_context("spawn").Pool(min(workers, len(parts)), initializer=configure_core))
            return pool.imap_unordered(run_batch, parts)  # the pool's exit terminates it
        return map(run_batch, parts)

    return run, workers, f"{workers} workers"


def session_workers(folder: Path, default: int = 2) -> int:
    """Returns the most workers any invocation of `run_jobs` on the log in `folder` had (its sessions.jsonl)."""
    return max((s.get("workers", default) for s in read_records(folder / "sessions.jsonl")), default=default)

def wall_seconds_per_run(records: list[dict]) -> dict[tuple[str, int], float]:
    """Returns {(codec, N): mean wall_seconds of its runs}.

    A run's wall_seconds is its batch's wall time divided by the batch size, in a worker sharing the machine with
    the others, so this times the scenarios per cell, divided by the workers, is an experiment's wall time.
    """
    cells: dict[tuple[str, int], list[float]] = {}
    for r in records:
        cells.setdefault((r["codec"], r["agents"]), []).append(r.get("wall_seconds", 0.0))
    return {cell: float(np.mean(secs)) for cell, secs in sorted(cells.items(), key=lambda kv: (kv[0][1], kv[0][0]))}


def wall_seconds_per_scenario(records: list[dict]) -> dict[int, float]:
    """Returns {N: wall seconds one scenario costs over all codecs}: the mean wall_seconds per (codec, N), summed."""
    out: dict[int, float] = {}
    for (_, n), secs in wall_seconds_per_run(records).items():
        out[n] = out.get(n, 0.0) + secs
    return out


def full_scale_minutes(records: list[dict], workers: int) -> dict[int, float]:
    """Returns {N: minutes} the runs' codecs take at the paper's 200 scenarios per N on `workers`, from their
    wall time per run."""
    return {n: secs * 200 / workers / 60 for n, secs in wall_seconds_per_scenario(records).items()}


def paper_scale_minutes(full: list[dict], small: list[dict], workers: int) -> dict[int, tuple[float, float, float]]:
    """Returns {N: (minutes, ratio, projected minutes)} of a table-h20 run of some codecs at 200 scenarios per N
    (`full`): its wall time on `workers`, and that times the ratio of worker seconds per run of all codecs to these
    codecs in a smaller run of every codec (`small`), i.e. the whole table at the paper's scale."""
    codecs = {r["codec"] for r in full}
    every = wall_seconds_per_scenario(small)
    alike = wall_seconds_per_scenario([r for r in small if r["codec"] in codecs])
    everyone = len({r["codec"] for r in small}) or len(codecs)
    out = {}
    for n, minutes in full_scale_minutes(full, workers).items():
        ratio = every[n] / alike[n] if n in every and n in alike else everyone / len(codecs)
        out[n] = (minutes, ratio, minutes * ratio)
    return out


def _paper_cells(paper: tuple) -> list:
    """Returns the paper's (mean, max, min) for a table, "<1e-16" where the paper prints that."""
    return ["<1e-16" if v is None else v for v in paper]


def _stats(values) -> tuple[float, float, float]:
    v = np.asarray(values, float)
    return float(np.mean(v)), float(np.max(v)), float(np.min(v))


def _write_table(out: Path, header: list[str], rows: list[list], title: str) -> str:
    with open(out.with_suffix(".csv"), "w") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(",".join(str(x) for x in r) + "\n")
    fmt = [[f"{x:.2e}" if isinstance(x, float) else str(x) for x in r] for r in rows]
    md = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in fmt]
    text = "\n".join(md) + "\n"
    out.with_suffix(".md").write_text(text)
    return text


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    """Saves and closes a figure, after logging what figure_defects finds wrong with it."""
    from tools.reproduce.figures import figure_defects

    for defect in figure_defects(fig):
        print(f"reproduce: {path.name}: {defect}", file=sys.stderr)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)


def report(name: str, records: list[dict], out_dir: Path) -> str:
    """Returns the Markdown of one experiment's tables; writes CSV, Markdown and PNG into out_dir."""
    # here, not at the top: a cluster's workers import this module for run_batch, and need no matplotlib
    from tools.reproduce.figures import cdf_figure, channel_figure, value_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    if not records:
        text = f"### {name}\n\nNo runs (every run was filtered out by --agents/--codecs).\n"
        (out_dir / f"{name}.md").write_text(text)
        return text
    if name == "table-channel":
        groups: dict[tuple, list[dict]] = {}
        for r in records:
            groups.setdefault((r["agents"], r["horizon"], r["iterations"], r["codec"]), []).append(r)
        rows = []
        for (n, h, p, c), rs in groups.items():
            paper = PAPER_CHANNEL.get((n, h, p, c))
            info = 100 * np.mean([r["info_received"] for r in rs])
            rows.append([c, n, h, p, int(rs[0]["duration_s"]), len(rs), f"{info:.1f}",
                         "" if paper is None else f"{paper:.2f}", float(np.mean([r["final_cost"] for r in rs])),
                         rs[0]["plan_bytes"]])
        rows.sort(key=lambda r: (r[1], r[2], r[3], r[0] != "none", r[0]))
        text = _write_table(out_dir / name, ["codec", "N", "H", "p_bar", "T_end", "runs", "info received %", "paper %",
                                             "mean final value", "plan bytes"], rows, f"{name} ({CHANNEL})")
        _save(channel_figure(rows), out_dir / f"{name}.png")
        return text
    if name == "cdf-y":
        by_codec: dict[tuple[str, int], list[float]] = {}
        for r in records:
            by_codec.setdefault((r["codec"], r["horizon"]), []).append(max(r["final_y_error"], 1e-16))
        rows = []
        for (c, h), ys in sorted(by_codec.items()):
            ys = np.sort(ys)
            rows.append([c, h, len(ys), float(np.median(ys)), float(np.max(ys)), f"{100 * np.mean(ys < 1e-9):.0f}",
                         f"{100 * np.mean(ys < 1e-3):.0f}"])
        _save(cdf_figure(by_codec), out_dir / f"{name}.png")
        return _write_table(out_dir / name, ["codec", "H", "runs", "median y-error m", "max y-error m", "% below 1e-9 m",
                                             "% below 1 mm"], rows, name)
    groups = {}
    for r in records:
        groups.setdefault((r["codec"], r["horizon"], r["agents"]), []).append(r["final_cost"])
    rows = []
    for (c, h, n), vs in sorted(groups.items()):
        rows.append([c, h, n, len(vs), *_stats(vs)])
    if name in ("table-h20", "table-horizons"):  # and over all N, like the paper's tables
        pooled: dict[tuple[str, int], list[float]] = {}
        for r in records:
            pooled.setdefault((r["codec"], r["horizon"]), []).append(r["final_cost"])
        for (c, h), vs in sorted(pooled.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            paper = PAPER_H20.get(c) if name == "table-h20" else PAPER_HORIZONS.get((c, h))
            rows.append([c, h, "all", len(vs), *_stats(vs), *(_paper_cells(paper) if paper else ("", "", ""))])
    header = ["codec", "H", "N", "runs", "mean", "max", "min"]
    if name in ("table-h20", "table-horizons"):
        header += ["paper mean", "paper max", "paper min"]
    rows = [r + [""] * (len(header) - len(r)) for r in rows]
    _save(value_figure(name, rows), out_dir / f"{name}.png")
    return _write_table(out_dir / name, header, rows, name)


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc reproduce`."""
    ap = argparse.ArgumentParser(allow_abbrev=False, prog="dmpc reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("name", help=" | ".join((*EXPERIMENTS, "figures", "improved", "all")))
    ap.add_argument("--scenarios", type=int, default=None, help="cap on scenarios per table cell (default: the paper's)")
    ap.add_argument("--codecs", nargs="+", default=None, help="only these codecs")
    ap.add_argument("--agents", type=int, nargs="+", default=None, help="only these formation sizes N")
    ap.add_argument("--plant", default="kinematic", choices=["kinematic", "dynamic"],
                    help="dynamic: wheel-speed limits and actuator lag, as the paper's simulator (<out>/<name>-dynamic)")
    ap.add_argument("--workers", type=int, default=max(mp.cpu_count(), 1), help="processes (default: every core)")
    ap.add_argument("--cluster", default=None, metavar="local:N|ADDRESS",
                    help="run the batches as tasks on a Dask cluster instead: local:N starts one of N worker processes, "
                         "an address (tcp://HOST:8786) uses that scheduler's (the extra `cluster`; docs/CLUSTER.md)")
    ap.add_argument("--out", default=str(ROOT / "results"), help="folder of the records, tables and figures")
    ap.add_argument("--docs", default=str(ROOT / "docs" / "RESULTS.md"), help="where `all` writes its report")
    return ap


def run(args: argparse.Namespace) -> dict[str, tuple[list[dict], str]]:
    """Returns {experiment: (records, Markdown)} after running what is missing of the experiments `args` name and
    writing their tables and figures; raises UsageError for a bad name or cap. (`dmpc reproduce` is
    tools.reproduce.report.cli, which writes docs/RESULTS.md on top of this for `all`.)"""
    names = EXPERIMENTS if args.name == "all" else (args.name,)
    if any(n not in EXPERIMENTS for n in names):
        raise UsageError(f"dmpc reproduce: unknown experiment {args.name!r}; choose from {', '.join(EXPERIMENTS)} or all")
    if args.scenarios is not None and args.scenarios < 1:
        raise UsageError("dmpc reproduce: --scenarios must be at least 1")
    if args.cluster is not None:
        cluster_engine.parse(args.cluster)  # a bad spec fails before any work
    sections: dict[str, tuple[list[dict], str]] = {}
    for name in names:
        plant = getattr(args, "plant", "kinematic")
        out = Path(args.out) / (name if plant == "kinematic" else f"{name}-{plant}")
        jobs = [j for j in jobs_for(name, args.scenarios, args.codecs, plant) if not args.agents or j.agents in args.agents]
        records = run_jobs(jobs, out / "runs.jsonl", args.workers, name, args.cluster)
        sections[name] = (records, report(name, records, out))
        print(f"{name}: tables and figure in {out}/", file=sys.stderr)
    return sections
