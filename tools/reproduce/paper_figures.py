"""The paper's figures of single runs for docs/RESULTS.md: which closed loops each draws (FIGURE_RUNS), running them
into results/figures/ (kept, so a rerun only redraws), drawing them with tools.reproduce.figures, and putting each
beside its table in docs/RESULTS.md. Captions take their numbers of repetitions from FIGURE_RUNS.

    dmpc reproduce figures      # tools.reproduce.report's cli: runs what is missing, redraws, updates docs/RESULTS.md
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tools.reproduce import figures as paper
from tools.reproduce import main as reproduce
from tools.reproduce.main import (
    CHANNEL,
    CHANNEL_CASES,
    PAPER_H20,
    PAPER_HORIZONS,
    ROOT,
    T_END_S,
    read_records,
)

# The headings of docs/RESULTS.md's tables (tools.reproduce.report writes them; the table figures read them back).
TITLES = {"table-h20": "Value function at T_end for H = 20 (the paper's Table \"Overview of cost at T_end for H = 20\")",
          "table-horizons": "Value function at T_end for H = 18..30, variable-horizon codecs (the paper's Table for H = 18..30)",
          "cdf-y": "Lateral (y) error at 300 s (the paper's CDF figures)",
          "table-channel": "Info received on a constrained shared medium (the paper's Table of embedded results)"}


# The paper's figures of single runs. Each names the closed loops it draws: the codecs on one task, N, H, p_bar,
# T_end and channel, and repetitions (the channel's seeds 0..r-1 on the same task: the paper repeated its embedded
# experiments and depicts the best repetition). The embedded ones are the cases of table-channel (CHANNEL_CASES).
PAPER_CODECS = ("none", "ae", "shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh")


@dataclass(frozen=True)
class FigureRuns:
    """The closed loops behind one figure of the paper: each codec on one task."""

    name: str
    codecs: tuple[str, ...]
    agents: int
    horizon: int
    iterations: int
    duration_s: float
    channel: str = "ideal"
    repetitions: int = 1
    parking: bool = False  # the embedded experiments' parallel-parking task, else the paper's random test task
    seed: int = 0

    def cost(self) -> float:
        """Returns the relative cost of one codec's runs: agent-iterations (repetitions run in one batch)."""
        return self.agents * self.duration_s * self.iterations


def _embedded(name: str, agents: int, horizon: int, iterations: int, repetitions: int) -> FigureRuns:
    n, h, p, t_end, codecs = next(c for c in CHANNEL_CASES if c[:3] == (agents, horizon, iterations))
    return FigureRuns(name, tuple(codecs), n, h, p, t_end, CHANNEL, repetitions, parking=True)


FIGURE_RUNS = (
    FigureRuns("example-n2-h20", PAPER_CODECS, 2, 20, 3, T_END_S[2]),
    _embedded("parking-n4-p27", 4, 20, 27, 3),
    _embedded("n8-h20-p3", 8, 20, 3, 3),  # as many as table-channel ran (the paper did not repeat p_bar = 3)
    _embedded("n8-h20-p12", 8, 20, 12, 3),
    _embedded("n8-h25-p10", 8, 25, 10, 3),
)


N8_H20 = ("n8-h20-p3", "n8-h20-p12")  # the two panels of value-n8-h20


def _n8_title(runs: FigureRuns) -> str:
    return f"N = {runs.agents}, H = {runs.horizon}, p_bar = {runs.iterations}, T_end = {runs.duration_s:.0f} s"


def _paper_bounds() -> dict[str, list[int]]:
    """Returns {codec: the H at which the paper's mean is "<1e-16"}."""
    out: dict[str, list[int]] = {}
    for (c, h), v in sorted(PAPER_HORIZONS.items(), key=lambda kv: kv[0][1]):
        if v[0] is None:
            out.setdefault(c, []).append(h)
    return out


def _repetitions(name: str) -> int:
    return next(r.repetitions for r in FIGURE_RUNS if r.name == name)


# Where docs/RESULTS.md shows the paper's figures of single runs: beside the table each belongs to. The numbers of
# repetitions come from FIGURE_RUNS, so that a caption cannot say other than what was run.
PAPER_FIGURES = {
    "table-h20": [("example-n2-h20", "The paper's example task (its Fig. of two robots at H = 20): left, the paths "
                   "with no reduction (arrows: orientation, spaced along the path, opacity growing with time), SHRED "
                   "and LSTM+FFL; middle, robot 0's value function with every paper codec, each with its marker; "
                   "right, on the same axis, each codec's value over the second half of the run (median and 10..90 "
                   "%), where the variable-horizon codecs' floors, on top of each other over time, stand apart. Test "
                   "task N = 2, seed 0, p_bar = 3, ideal channel, one run per codec.")],
    "table-horizons": [("mean-cost-over-h", "The paper's figure of the mean value function at T_end over H, every "
                        "codec (a codec trained for H = 20 only is one mark), ours over N = 2..4 from the table-h20 and "
                        "table-horizons cells, the paper's dotted; the paper's `<1e-16` ("
                        + "; ".join(f"{c} at H = {', '.join(str(h) for h in hs)}" for c, hs in _paper_bounds().items())
                        + ") is an upper bound, drawn as a bar at 1e-16 with an arrow down.")],
    "table-channel": [
        ("parking-n4-p27", "The paper's four-robot parallel-parking figure: N = 4, H = 20, p_bar = 27 on the channel "
         "model, the paths with no reduction (arrows), SHRED and LSTM+FFLH, and robot 0's value function; of "
         f"{_repetitions('parking-n4-p27')} repetitions (channel seeds, on parking task 0) each codec's best, as the "
         "paper depicts."),
        ("value-n8-h20", "The paper's value functions of the two N = 8, H = 20 experiments (p_bar = 3 and 12) on "
         "the channel model, parallel-parking task 0, each codec's best of "
         + " and ".join(dict.fromkeys(f"{_repetitions(n)}" for n in N8_H20)) + " repetitions (channel seeds) at "
         "each p_bar."),
        ("n8-h25-p10", "The paper's H = 25, p_bar = 10 figure: robot 0's path with no reduction and LSTM+FFLH "
         "(N = 8, parallel parking, channel model; the best repetition), and robot 0's value function in every "
         f"repetition ({_repetitions('n8-h25-p10')} per codec)."),
    ],
}


def _run_figure(task: tuple[FigureRuns, str]) -> list[paper.Trace]:
    """Returns the traces of one codec's runs of a figure, its repetitions in one batch (in a worker process)."""
    from dmpc.batch import simulate_batch
    from dmpc.channel import parse_channel

    runs, codec_name = task
    job = reproduce.Job("figures", codec_name, runs.agents, runs.horizon, runs.seed, runs.duration_s, runs.iterations,
                        runs.channel, family="parking" if runs.parking else "random")
    codec, size, solver = reproduce._runtime(job)
    results = simulate_batch([job.scenario] * runs.repetitions, runs.horizon, runs.duration_s, solver, codec,
                             [parse_channel(runs.channel, seed=r) for r in range(runs.repetitions)],
                             plan_bytes=lambda _: size)
    return [paper.Trace.of(res, codec_name, r) for r, res in enumerate(results)]


def _save_traces(path: Path, runs: FigureRuns, traces: list[paper.Trace]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, runs=json.dumps(asdict(runs)), poses=np.stack([t.poses for t in traces]),
                        values=np.stack([t.values for t in traces]), goal_poses=traces[0].goal_poses,
                        info_received=np.array([t.info_received for t in traces]))


def _load_traces(path: Path, runs: FigureRuns, codec: str) -> list[paper.Trace] | None:
    """Returns the kept traces of one codec's runs, or None if there are none made for exactly these runs."""
    if not path.exists():
        return None
    with np.load(path) as f:
        if str(f["runs"]) != json.dumps(asdict(runs)):
            return None
        return [paper.Trace(codec, f["poses"][r], f["values"][r], f["goal_poses"], float(f["info_received"][r]), r)
                for r in range(len(f["values"]))]


def figure_traces(out_dir: Path, workers: int, runs: tuple[FigureRuns, ...] = FIGURE_RUNS
                  ) -> dict[str, list[paper.Trace]]:
    """Returns {figure runs' name: traces}, running only the codecs' runs not kept in out_dir yet (costliest first,
    on `workers` processes)."""
    from services.common.environment import configure_core

    traces: dict[str, list[paper.Trace]] = {r.name: [] for r in runs}
    todo = []
    for r in runs:
        for codec in r.codecs:
            kept = _load_traces(out_dir / r.name / f"{codec}.npz", r, codec)
            if kept is None:
                todo.append((r, codec))
            else:
                traces[r.name] += kept
    todo.sort(key=lambda task: -task[0].cost())
    print(f"figures: {sum(len(r.codecs) for r in runs)} codec runs, {len(todo)} to run ({workers} workers)",
          file=sys.stderr)
    started = time.time()
    pool = mp.get_context("spawn").Pool(min(workers, len(todo)), initializer=configure_core) \
        if workers > 1 and len(todo) > 1 else None
    try:
        results = pool.imap(_run_figure, todo) if pool else map(_run_figure, todo)
        for k, ((r, codec), got) in enumerate(zip(todo, results, strict=True)):
            _save_traces(out_dir / r.name / f"{codec}.npz", r, got)
            traces[r.name] += got
            print(f"figures: {r.name} {codec} done ({k + 1}/{len(todo)}, {time.time() - started:.0f} s)", file=sys.stderr)
    finally:
        if pool is not None:
            pool.terminate()
    return traces


def markdown_rows(text: str, title: str) -> list[list]:
    """Returns the rows of the first table under the heading `## title` of a Markdown text (numbers as numbers)."""
    def cell(v: str):
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                continue
        return v

    lines = text.splitlines()
    start = lines.index(f"## {title}") if f"## {title}" in lines else len(lines)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("|"):
            rows.append([cell(v.strip()) for v in line.strip().strip("|").split("|")])
        elif rows:
            break
    return [r for r in rows[2:]]  # without the header and its rule


def _cells(records: list[dict]) -> list[tuple[str, int, int, int, float]]:
    """Returns the table cells (codec, H, N, runs, mean final value) of an experiment's records."""
    groups: dict[tuple[str, int, int], list[float]] = {}
    for r in records:
        groups.setdefault((r["codec"], r["horizon"], r["agents"]), []).append(r["final_cost"])
    return [(c, h, n, len(vs), float(np.mean(vs))) for (c, h, n), vs in sorted(groups.items())]


def cdf_cells(records: list[dict]) -> dict[tuple[str, int], list[float]]:
    """Returns {(codec, H): final y-errors} of cdf-y's records, as tools.reproduce.main.report draws them."""
    by_codec: dict[tuple[str, int], list[float]] = {}
    for r in records:
        by_codec.setdefault((r["codec"], r["horizon"]), []).append(max(r["final_y_error"], 1e-16))
    return by_codec


def make_figures(out_root: Path, docs: Path, workers: int, records: dict[str, list[dict]] | None = None) -> list[Path]:
    """Returns the PNGs written: the paper's figures of single runs into docs/figures/paper/ (running what is not
    kept in out_root/figures/) and its mean value over H from the table-h20 and table-horizons cells. The cells come
    from `records` (`all` passes its experiments'); without them from the tables in `docs`, whose table figures
    are then redrawn into docs/figures/results/ from the same tables (cdf-y's from its records in out_root)."""
    folder = docs.parent / "figures" / "paper"
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, path: Path) -> None:
        reproduce._save(fig, path)
        written.append(path)

    cells = []
    for name in ("table-h20", "table-horizons", "table-channel"):
        if records is not None:
            cells += _cells(records.get(name, [])) if name != "table-channel" else []
            continue
        rows = markdown_rows(docs.read_text(), TITLES[name]) if docs.exists() else []
        print(f"figures: {name} from its table in {docs} ({len(rows)} rows)", file=sys.stderr)
        if rows:
            fig = paper.channel_figure(rows) if name == "table-channel" else paper.value_figure(name, rows)
            save(fig, docs.parent / "figures" / "results" / f"{name}.png")
            cells += [tuple(r[:5]) for r in rows if name != "table-channel" and r[2] != "all"]
    cdf = read_records(out_root / "cdf-y" / "runs.jsonl") if records is None else []
    if cdf:
        print(f"figures: cdf-y from its {len(cdf)} records in {out_root / 'cdf-y'}", file=sys.stderr)
        save(paper.cdf_figure(cdf_cells(cdf)), docs.parent / "figures" / "results" / "cdf-y.png")
    means = paper.horizon_means(cells)
    theirs = {(c, 20): v[0] for c, v in PAPER_H20.items()}
    theirs |= {k: v[0] for k, v in PAPER_HORIZONS.items()}  # None: the paper's "< 1e-16", drawn as an upper bound
    if means:
        save(paper.mean_cost_over_h_figure(means, theirs), folder / "mean-cost-over-h.png")
    traces = figure_traces(out_root / "figures", workers)
    save(paper.example_task_figure(traces["example-n2-h20"]), folder / "example-n2-h20.png")
    save(paper.parking_figure(traces["parking-n4-p27"], ", H = 20, p_bar = 27"), folder / "parking-n4-p27.png")
    save(paper.value_panels_figure({_n8_title(r): traces[r.name] for r in FIGURE_RUNS if r.name in N8_H20}),
         folder / "value-n8-h20.png")
    save(paper.one_robot_figure(traces["n8-h25-p10"], 0, ", H = 25, p_bar = 10"), folder / "n8-h25-p10.png")
    for path in written:
        print(f"figures: {os.path.relpath(path, ROOT) if path.is_relative_to(ROOT) else path}", file=sys.stderr)
    return written


def _paper_figures(name: str, docs: Path) -> list[str]:
    """Returns the Markdown lines of the paper's figures that belong to an experiment's table (those drawn)."""
    lines = []
    for stem, caption in PAPER_FIGURES.get(name, []):
        path = docs.parent / "figures" / "paper" / f"{stem}.png"
        if path.exists():
            lines += [f"![{stem}]({os.path.relpath(path, docs.parent)})", "", f"{caption} `dmpc reproduce figures`", ""]
    return lines


def insert_paper_figures(docs: Path) -> None:
    """Puts the paper's figures of single runs into an existing docs/RESULTS.md, each block after its table's
    figure, in place of what an earlier run put there."""
    if not docs.exists():
        return
    stems = [stem for blocks in PAPER_FIGURES.values() for stem, _ in blocks]
    lines, out, k = docs.read_text().splitlines(), [], 0
    while k < len(lines):
        line = lines[k]
        k += 1
        if any(line.startswith(f"![{stem}](") for stem in stems) or line.endswith("`dmpc reproduce figures`"):
            k += k < len(lines) and not lines[k].strip()  # and the blank line after it
            continue
        out.append(line)
        name = next((n for n in PAPER_FIGURES if line.startswith(f"![{n}](")), None)
        if name and k < len(lines) and not lines[k].strip():
            out.append(lines[k])
            k += 1
            out += _paper_figures(name, docs)
    docs.write_text("\n".join(out) + "\n")
