"""`dmpc reproduce NAME`: the paper's tables and figures, resumable, in parallel, with an ETA.

    dmpc reproduce table-h20 --scenarios 5          # quick look
    dmpc reproduce all                              # the paper's scale, then docs/RESULTS.md

NAME is table-h20 | table-horizons | cdf-y | table-channel | all. Runs that share everything but
the scenario seed go through the batched engine together (dmpc.batch, up to BATCH_SCENARIOS at a
time; each run equals its `dmpc simulate` run). Every finished batch's runs are appended to
results/<NAME>/runs.jsonl at once, so a rerun continues where the last one stopped (a crash
loses only the batches in flight). Tables are written as CSV and Markdown, figures as PNG.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from services.errors import UsageError
from services.runs import Progress

ROOT = Path(__file__).resolve().parents[1]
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

    @property
    def key(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def _codecs(horizon: int) -> list[str]:
    from dmpc.codec import CodecError, codec_names, make_codec

    names = []
    for name in codec_names():
        try:
            if make_codec(name).supports(horizon):
                names.append(name)
        except CodecError:
            continue
    return names


def jobs_for(name: str, scenarios: int | None, codecs: list[str] | None) -> list[Job]:
    """Returns the runs of one experiment; `scenarios` caps the paper's count per cell."""

    def count(paper: int) -> int:
        return min(paper, scenarios) if scenarios else paper

    def pick(horizon: int) -> list[str]:
        have = _codecs(horizon)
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
        return [Job(name, c, n, h, s, t, p, CHANNEL) for n, h, p, t, cs in CHANNEL_CASES for c in cs if c in pick(h)
                for s in range(count(3))]
    raise UsageError(f"dmpc reproduce: unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)} or all")


VARIABLE_H = ("cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh")
_CODEC_CACHE: dict = {}


def run_job(job: Job) -> dict:
    """Returns the record of one closed-loop run (in a worker process)."""
    from dmpc.agent import SolverConfig
    from dmpc.channel import parse_channel
    from dmpc.closed_loop import simulate
    from dmpc.codec import make_codec
    from dmpc.scenarios import test_scenario
    from services.runs import plan_bytes

    if job.codec not in _CODEC_CACHE:
        _CODEC_CACHE[job.codec] = make_codec(job.codec)
    codec = _CODEC_CACHE[job.codec]
    size = plan_bytes(codec.name, codec.latent_size(job.horizon), codec.latent_dtype)
    solver = SolverConfig(iterations_per_step=job.iterations, policy=getattr(codec, "default_policy", "sender-exact"))
    res = simulate(test_scenario(job.agents, job.seed, half_width_m=job.half_width_m), job.horizon, job.duration_s, solver,
                   codec, parse_channel(job.channel, seed=job.seed), plan_bytes=lambda _: size)
    return {**asdict(job), "final_cost": res.final_cost, "final_y_error": res.final_y_error_m,
            "info_received": float(res.outcomes.in_time.sum() / max(res.outcomes.expected.sum(), 1)),
            "plan_bytes": size, "wall_seconds": res.wall_seconds}


BATCH_SCENARIOS = 50  # scenarios per batched run: enough to amortise the Python around each native call


def _batch_key(job: Job) -> tuple:
    return (job.experiment, job.codec, job.agents, job.horizon, job.iterations, job.channel, job.duration_s,
            job.half_width_m)


def batches(jobs: list[Job], size: int = BATCH_SCENARIOS) -> list[list[Job]]:
    """Returns the jobs in batches of at most `size` that differ only in the seed, costliest first."""
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        groups.setdefault(_batch_key(job), []).append(job)
    out = []
    for group in groups.values():
        parts = math.ceil(len(group) / size)
        step = math.ceil(len(group) / parts)  # equal parts: 120 runs are 60 + 60, not 100 + 20
        out += [group[k : k + step] for k in range(0, len(group), step)]
    return sorted(out, key=lambda b: -len(b) * b[0].agents * b[0].duration_s * b[0].iterations)


def run_batch(jobs: list[Job]) -> list[dict]:
    """Returns the records of jobs sharing all but the seed, run in lockstep (in a worker process)."""
    from dmpc.agent import SolverConfig
    from dmpc.batch import simulate_batch
    from dmpc.channel import parse_channel
    from dmpc.codec import make_codec
    from dmpc.scenarios import test_scenario
    from services.runs import plan_bytes

    first = jobs[0]
    if any(_batch_key(j) != _batch_key(first) for j in jobs):
        raise ValueError("run_batch: the jobs of a batch may differ in the seed only")
    if first.codec not in _CODEC_CACHE:
        _CODEC_CACHE[first.codec] = make_codec(first.codec)
    codec = _CODEC_CACHE[first.codec]
    size = plan_bytes(codec.name, codec.latent_size(first.horizon), codec.latent_dtype)
    solver = SolverConfig(iterations_per_step=first.iterations, policy=getattr(codec, "default_policy", "sender-exact"))
    scenarios = [test_scenario(j.agents, j.seed, half_width_m=j.half_width_m) for j in jobs]
    channels = [parse_channel(j.channel, seed=j.seed) for j in jobs]
    results = simulate_batch(scenarios, first.horizon, first.duration_s, solver, codec, channels,
                             plan_bytes=lambda _: size)
    return [{**asdict(j), "final_cost": res.final_cost, "final_y_error": res.final_y_error_m,
             "info_received": float(res.outcomes.in_time.sum() / max(res.outcomes.expected.sum(), 1)),
             "plan_bytes": size, "wall_seconds": res.wall_seconds} for j, res in zip(jobs, results, strict=True)]


def run_jobs(jobs: list[Job], log: Path, workers: int, label: str) -> list[dict]:
    """Returns the records of all jobs, running only those not in `log` yet (resumable)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    done: dict[str, dict] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash
                continue
            done[Job(**{k: rec[k] for k in Job.__dataclass_fields__}).key] = rec
    todo = [j for j in jobs if j.key not in done]
    print(f"{label}: {len(jobs)} runs, {len(jobs) - len(todo)} already done, {len(todo)} to go ({workers} workers)",
          file=sys.stderr)
    progress = Progress(label)
    parts = batches(todo, min(BATCH_SCENARIOS, max(1, math.ceil(len(todo) / max(workers, 1)))))
    finished = 0
    with open(log, "a") as f:
        if workers > 1 and len(parts) > 1:
            pool = mp.get_context("spawn").Pool(min(workers, len(parts)))
            results = pool.imap_unordered(run_batch, parts)
        else:
            pool, results = None, map(run_batch, parts)
        try:
            for recs in results:
                for rec in recs:
                    f.write(json.dumps(rec) + "\n")
                    done[Job(**{x: rec[x] for x in Job.__dataclass_fields__}).key] = rec
                f.flush()
                finished += len(recs)
                progress(finished - 1, len(todo))
        finally:
            if pool is not None:
                pool.terminate()
    return [done[j.key] for j in jobs]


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


def report(name: str, records: list[dict], out_dir: Path) -> str:
    """Returns the Markdown of one experiment's tables; writes CSV, Markdown and PNG into out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    if name == "table-channel":
        groups: dict[tuple, list[dict]] = {}
        for r in records:
            groups.setdefault((r["agents"], r["horizon"], r["iterations"], r["codec"]), []).append(r)
        rows = []
        for (n, h, p, c), rs in groups.items():
            paper = PAPER_CHANNEL.get((n, h, p, c))
            rows.append([c, n, h, p, rs[0]["duration_s"], len(rs), round(100 * np.mean([r["info_received"] for r in rs]), 2),
                         "" if paper is None else paper, float(np.mean([r["final_cost"] for r in rs])), rs[0]["plan_bytes"]])
        text = _write_table(out_dir / name, ["codec", "N", "H", "p_bar", "T_end", "runs", "info received %", "paper %",
                                             "mean final value", "plan bytes"], rows, f"{name} ({CHANNEL})")
        fig, ax = plt.subplots(figsize=(9, 4))
        labels = [f"{r[0]}\nN={r[1]} H={r[2]} p={r[3]}" for r in rows]
        ax.bar(range(len(rows)), [r[6] for r in rows], color="tab:blue", label="ours")
        ax.scatter(range(len(rows)), [r[7] if r[7] != "" else np.nan for r in rows], color="k", marker="_", s=300, label="paper")
        ax.set_xticks(range(len(rows)), labels, fontsize=7)
        ax.set_ylabel("info received in %")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / f"{name}.png", dpi=110)
        plt.close(fig)
        return text
    if name == "cdf-y":
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        by_codec: dict[tuple[str, int], list[float]] = {}
        for r in records:
            by_codec.setdefault((r["codec"], r["horizon"]), []).append(max(r["final_y_error"], 1e-16))
        rows = []
        for (c, h), ys in sorted(by_codec.items()):
            ys = np.sort(ys)
            rows.append([c, h, len(ys), float(np.median(ys)), float(np.max(ys)), float(np.mean(ys < 1e-3))])
            ax = axes[0] if h == 20 else axes[1]
            if h == 20 or c in VARIABLE_H:
                ax.step(ys, np.arange(1, len(ys) + 1) / len(ys), where="post", label=f"{c}" if h == 20 else f"{c} H={h}")
        for ax, title in zip(axes, ["H = 20, every codec", "variable-horizon codecs, other H"], strict=True):
            ax.set_xscale("log")
            ax.set_xlabel("y-error at 300 s in m")
            ax.set_ylabel("empirical CDF")
            ax.set_title(title)
            ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out_dir / f"{name}.png", dpi=110)
        plt.close(fig)
        return _write_table(out_dir / name, ["codec", "H", "runs", "median y-error m", "max y-error m", "share below 1 mm"],
                            rows, name)
    groups = {}
    for r in records:
        groups.setdefault((r["codec"], r["horizon"], r["agents"]), []).append(r["final_cost"])
    rows = []
    for (c, h, n), vs in sorted(groups.items()):
        rows.append([c, h, n, len(vs), *_stats(vs)])
    if name == "table-h20":  # and over all N, like the paper's table
        per_codec: dict[str, list[float]] = {}
        for r in records:
            per_codec.setdefault(r["codec"], []).append(r["final_cost"])
        for c, vs in sorted(per_codec.items()):
            paper = PAPER_H20.get(c)
            rows.append([c, 20, "all", len(vs), *_stats(vs), *(paper or ("", "", ""))])
    header = ["codec", "H", "N", "runs", "mean", "max", "min"]
    if name == "table-h20":
        header += ["paper mean", "paper max", "paper min"]
    rows = [r + [""] * (len(header) - len(r)) for r in rows]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    xs = sorted({r[2] for r in rows if r[2] != "all"}) if name == "table-h20" else sorted({r[1] for r in rows})
    for c in sorted({r[0] for r in rows}):
        if name == "table-h20":
            ys = [next((r[4] for r in rows if r[0] == c and r[2] == x), np.nan) for x in xs]
        else:
            ys = [np.mean([r[4] for r in rows if r[0] == c and r[1] == x] or [np.nan]) for x in xs]
        ax.semilogy(xs, np.maximum(ys, 1e-30), marker="o", label=c)
    ax.set_xlabel("N" if name == "table-h20" else "H")
    ax.set_ylabel("mean value function at T_end")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / f"{name}.png", dpi=110)
    plt.close(fig)
    return _write_table(out_dir / name, header, rows, name)


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dmpc reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("name", help=" | ".join((*EXPERIMENTS, "all")))
    ap.add_argument("--scenarios", type=int, default=None, help="cap on scenarios per table cell (default: the paper's)")
    ap.add_argument("--codecs", nargs="+", default=None, help="only these codecs")
    ap.add_argument("--agents", type=int, nargs="+", default=None, help="only these formation sizes N")
    ap.add_argument("--workers", type=int, default=max(mp.cpu_count(), 1))
    ap.add_argument("--out", default=str(ROOT / "results"))
    ap.add_argument("--docs", default=str(ROOT / "docs" / "RESULTS.md"), help="where `all` writes its report")
    try:
        args = ap.parse_args(argv)
    except SystemExit as err:
        return int(err.code or 0) and 2
    names = EXPERIMENTS if args.name == "all" else (args.name,)
    if any(n not in EXPERIMENTS for n in names):
        raise UsageError(f"dmpc reproduce: unknown experiment {args.name!r}; choose from {', '.join(EXPERIMENTS)} or all")
    if args.scenarios is not None and args.scenarios < 1:
        raise UsageError("dmpc reproduce: --scenarios must be at least 1")
    sections = []
    for name in names:
        out = Path(args.out) / name
        jobs = [j for j in jobs_for(name, args.scenarios, args.codecs) if not args.agents or j.agents in args.agents]
        records = run_jobs(jobs, out / "runs.jsonl", args.workers, name)
        sections.append(report(name, records, out))
        print(f"{name}: tables and figure in {out}/", file=sys.stderr)
    if args.name == "all":
        Path(args.docs).parent.mkdir(parents=True, exist_ok=True)
        Path(args.docs).write_text("# Results\n\nGenerated by `dmpc reproduce all"
                                   + (f" --scenarios {args.scenarios}" if args.scenarios else "") + "`.\n\n"
                                   + "\n".join(sections))
    return 0
