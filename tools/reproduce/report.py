"""docs/RESULTS.md from the records of `dmpc reproduce all`: our tables beside the paper's, figures, findings.

    dmpc reproduce all --scenarios 10       # runs what is missing, then writes docs/RESULTS.md
    dmpc reproduce figures                  # the paper's figures of single runs, into docs/RESULTS.md beside their tables

`figures` runs the few closed loops the paper's figures of single runs need (FIGURE_RUNS, kept in
results/figures/ so a rerun only redraws), draws them (tools.reproduce.figures) into docs/figures/paper/
with the mean value over H, redraws the table figures from the tables in docs/RESULTS.md (cdf-y's from
its records), and puts every figure into docs/RESULTS.md beside the table it belongs to (`all` does the
same from its records). Captions take their numbers of repetitions from FIGURE_RUNS.

The findings are computed from the records (so they change when the numbers do); the discussion of
why we differ states what is known about our set-up (training scale, solver, channel model) and
quotes the numbers it rests on from the records and the shipped manifests. The paper's figures of single runs
(FIGURE_RUNS, their runs and captions) are tools.reproduce.paper_figures.

Why one module of about 530 lines: it writes one page, docs/RESULTS.md, whose findings, discussion, scale and
wall-time sections all read the same records; split further, they would hand the records from module to module.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dmpc.onnx_codec import SCALED_SUFFIX
from tools.reproduce import main as reproduce
from tools.reproduce.main import (
    CHANNEL,
    HORIZONS,
    PAPER_CHANNEL,
    PAPER_H20,
    PAPER_HORIZONS,
    PAPER_VARIABLE_H,
    ROOT,
    T_END_S,
    full_scale_minutes,
    paper_scale_minutes,
    read_records,
    session_workers,
    wall_seconds_per_run,
)
from tools.reproduce.paper_figures import (  # noqa: F401 - tests and tools use them from here
    FIGURE_RUNS,
    PAPER_CODECS,
    PAPER_FIGURES,
    TITLES,
    FigureRuns,
    _cells,
    _paper_figures,
    cdf_cells,
    figure_traces,
    insert_paper_figures,
    make_figures,
    markdown_rows,
)

PAPER_SCALE = {"table-h20": "200 scenarios per N", "table-horizons": "the H = 20 test scenarios (N = 2..4) per H",
               "cdf-y": "60 scenarios of N = 2..4", "table-channel": "3 to 5 repetitions per case on Raspberry Pis"}


def _mean(records: list[dict], key: str = "final_cost", **where) -> float:
    vs = [r[key] for r in records if all(r[k] == v for k, v in where.items())]
    return float(np.mean(vs)) if vs else float("nan")


def _manifest_losses(models: Path) -> dict[str, float]:
    out = {}
    for path in sorted(models.glob("*/manifest.json")):
        m = json.loads(path.read_text())
        if m.get("validation_loss") is not None:
            out[m["name"]] = float(m["validation_loss"])
    return out


def findings(records: dict[str, list[dict]]) -> list[str]:
    """Returns one Markdown bullet per finding the records support or contradict."""
    out = []
    h20 = records.get("table-h20", [])
    if h20:
        codecs = sorted({r["codec"] for r in h20}, key=lambda c: _mean(h20, codec=c))
        ranking = " < ".join(f"{c} ({_mean(h20, codec=c):.1e})" for c in codecs)
        out.append(f"**H = 20, mean value function at T_end over all N** (ours): {ranking}.")
        paper = " < ".join(f"{c} ({v[0]:.1e})" for c, v in sorted(PAPER_H20.items(), key=lambda kv: kv[1][0]))
        out.append(f"The paper's order: {paper}.")
        if "shred" in codecs and all(c in codecs for c in PAPER_VARIABLE_H):
            shred = _mean(h20, codec="shred")
            best = min(PAPER_VARIABLE_H, key=lambda c: _mean(h20, codec=c))
            verdict = "holds" if shred < _mean(h20, codec=best) else "does NOT hold"
            out.append(f"SHRED beats every variable-horizon codec at H = 20 ({verdict}, as in the paper): SHRED "
                       f"{shred:.1e}, best variable-H codec {best} {_mean(h20, codec=best):.1e} "
                       f"({_mean(h20, codec=best) / shred:.0f}x).")
        linear = [c for c in ("dct10", "pca10") if c in codecs]
        for family, learned in (("paper-faithful", [c for c in ("shred", "ae", *PAPER_VARIABLE_H) if c in codecs]),
                                ("scale-equivariant (issue 14)", [c for c in codecs if c.endswith(SCALED_SUFFIX)])):
            if not (learned and linear):
                continue
            best_learned = min(learned, key=lambda c: _mean(h20, codec=c))
            beat = [c for c in linear if _mean(h20, codec=c) < _mean(h20, codec=best_learned)]
            against = f"the best {family} learned one, {best_learned} {_mean(h20, codec=best_learned):.1e}"
            if beat:
                out.append(f"Linear baselines with the same 10 numbers beat every {family} learned codec: "
                           + ", ".join(f"{c} {_mean(h20, codec=c):.1e}" for c in beat) + f" against {against}.")
            else:
                out.append(f"No linear baseline beats {against}: "
                           + ", ".join(f"{c} {_mean(h20, codec=c):.1e}" for c in linear) + ".")
    hor = records.get("table-horizons", [])
    if hor:
        ours, paper = [], []
        for h in sorted({r["horizon"] for r in hor}):
            present = [c for c in PAPER_VARIABLE_H if any(r["codec"] == c and r["horizon"] == h for r in hor)]
            if present:
                ours.append(f"H={h}: {min(present, key=lambda c: _mean(hor, codec=c, horizon=h))}")
            cells = {c: PAPER_HORIZONS[(c, h)][0] for c in PAPER_VARIABLE_H if (c, h) in PAPER_HORIZONS}
            if cells:
                paper.append(f"H={h}: {min(cells, key=cells.get)}")
        if ours:
            out.append("Best variable-horizon codec by mean value function per H, ours: " + ", ".join(ours)
                       + "; the paper's: " + ", ".join(paper) + ".")
    cdf = [r for r in records.get("cdf-y", []) if r["horizon"] == 20]
    if cdf:
        codecs = sorted({r["codec"] for r in cdf})
        median = {c: float(np.median([r["final_y_error"] for r in cdf if r["codec"] == c])) for c in codecs}
        below = {c: float(np.mean([r["final_y_error"] < 1e-9 for r in cdf if r["codec"] == c])) for c in codecs}
        mm = {c: float(np.mean([r["final_y_error"] < 1e-3 for r in cdf if r["codec"] == c])) for c in codecs}
        out.append("Lateral error at 300 s, H = 20, median (share below 1e-9 m, share below 1 mm): "
                   + ", ".join(f"{c} {median[c]:.0e} m ({100 * below[c]:.0f} %, {100 * mm[c]:.0f} %)"
                               for c in sorted(codecs, key=median.get)) + ".")
    ch = records.get("table-channel", [])
    if ch:
        parts = []
        for n, h, p in sorted({(r["agents"], r["horizon"], r["iterations"]) for r in ch}):
            cell = ", ".join(f"{c} {100 * _mean(ch, 'info_received', agents=n, horizon=h, iterations=p, codec=c):.1f} %"
                             f" (paper {PAPER_CHANNEL.get((n, h, p, c), float('nan')):.2f})"
                             for c in ("none", "shred", "lstm-fflh")
                             if any(r["codec"] == c and (r["agents"], r["horizon"], r["iterations"]) == (n, h, p) for r in ch))
            parts.append(f"N = {n} / H = {h} / p_bar = {p}: {cell}")
        out.append("Info received on the channel model: " + "; ".join(parts) + ".")
    return out


def discussion(records: dict[str, list[dict]], models: Path, out_root: Path | None = None) -> list[str]:
    """Returns paragraphs on where and why our numbers differ from the paper's."""
    h20 = records.get("table-h20", [])
    losses = _manifest_losses(models)
    learned = {c: v for c, v in losses.items() if c != "pca10"}
    paras = []
    if learned:
        lo, hi = min(learned.values()), max(learned.values())
        paras.append(
            f"**The learned codecs floor higher than the paper's.** Their validation MSE (normalised plans, from the shipped "
            f"manifests) is {lo:.1e} to {hi:.1e}; the paper reports about 4e-4 to 1.3e-3. Our training was scaled down to fit "
            "about an hour on 2 CPU cores (800 + 5 x 100 recorded scenarios instead of 2000 + 5 x 200, short Optuna trials, "
            "15 to 25 epochs for the LSTM-decoded codecs; docs/CODECS.md has the table). A learned codec rebuilds the all-zero "
            "plan of a converged robot with a fixed error (decode(encode(0)) is not 0), and that error sets the floor of the "
            "value function; docs/CODECS.md shows that subtracting each codec's reconstruction of the zero plan moves the same "
            "networks down to about 1e-22. So the order of the learned codecs is the paper's question we can answer only "
            "roughly here, while the gap to no reduction is mostly training scale.")
    if h20:
        none = _mean(h20, codec="none")
        paras.append(
            f"**No reduction converges further than in the paper** (mean {none:.1e} against 1.7e-15): our own-block solver is "
            "a projected Newton step with an exact Hessian and a convex step that tries w = 1, 1/2 and 1/N under the paper's "
            "safeguard (docs/CONVERGENCE.md), which goes down to rounding level; the paper's numbers suggest a solver "
            "tolerance near 1e-15. The lossless and near-lossless baselines (f32, f16, dct10) share that floor.")
        ae = [r["final_cost"] for r in h20 if r["codec"] == "ae"]
        if ae and max(ae) > 1e-3:
            bad = sum(v > 1e-6 for v in ae)
            paras.append(
                f"**The autoencoder is the least reliable codec here**: {bad} of {len(ae)} runs end above 1e-6 (max "
                f"{max(ae):.1e}), while its median is {np.median(ae):.1e}; the paper's AE is steady at 3e-10. Its mean is "
                "dominated by those runs; the max/min columns show the spread.")
    ch = records.get("table-channel", [])
    if ch:
        full = {h: next((r["plan_bytes"] for r in ch if r["codec"] == "none" and r["horizon"] == h), 0) for h in (20, 25)}
        learned = max((r["plan_bytes"] for r in ch if r["codec"] != "none"), default=0)
        none = [r for r in ch if r["codec"] == "none" and r["info_received"] < 0.5]
        if none:
            worst = min(none, key=lambda r: r["info_received"])
            paper = PAPER_CHANNEL.get((worst["agents"], worst["horizon"], worst["iterations"], "none"), float("nan"))
            paras.append(
                f"**Starved full communication still converges in our model**: with {100 * worst['info_received']:.0f} % "
                f"info received (N = {worst['agents']} / p_bar = {worst['iterations']}) `none` ends at a value function of "
                f"{worst['final_cost']:.1e}. The model delivers what misses its iteration in the next one, and an agent "
                "keeps its last view of a peer's plan, so stale but exact plans still drive the team to the goal; the "
                f"paper's Pis received {paper:.2f} % there. The paper's two N = 8 cases with nearly the same traffic (H = 20 / "
                f"p_bar = 12: 8 x {full[20]} B x 12 = {8 * full[20] * 12 / 1000:.1f} kB per step; H = 25 / p_bar = 10: 8 x "
                f"{full[25]} B x 10 = {8 * full[25] * 10 / 1000:.1f} kB) received 0.02 % and 31 %, a difference the traffic "
                "alone does not explain (the CPU time per iteration on the Pis is the likely other half); a channel model "
                "gives both about the same share.")
        paras.append(
            f"**The channel is a model, not the paper's Wi-Fi.** `table-channel` uses a shared medium ({CHANNEL}: rate in "
            f"bit/s, per-packet airtime overhead in s, loss probability, jitter), chosen so that full plans ({full[20]} bytes "
            "per message) need more airtime per iteration than the iteration lasts at N = 4 / p_bar = 27 and N = 8 / p_bar = "
            f"12, as on the paper's Wi-Fi, while 10-number latents (about {learned} bytes) fit. Full communication then "
            "collapses as in the paper; where our numbers differ in size, the model's rate and overhead decide it, not the "
            "Pis' CPUs. The experiment on real processes below (network namespaces, tbf-shaped links) adds CPU time and TCP "
            "behaviour.")
        if any(r.get("family") == "parking" for r in ch):
            paras.append(
                "**The channel table runs on parallel-parking tasks**, as the paper's embedded experiments did. The paper "
                "shows one such task (its four-robot figure) but does not define the family; `dmpc.scenarios.parking_scenario` "
                "(`--family parking` in `dmpc simulate` and `dmpc swarm`) is our choice: the robots stand in a column along "
                "their common heading (the formation line, 1 m apart), the start centre uniform in [-20, 20)^2 x [-pi, pi), "
                "and the goal is the same column shifted sideways by a uniform 1.5 to 3 m to a random side and by -1 to 1 m "
                "along the heading, with the start's heading: each robot parks parallel to where it stood, in a row of "
                "slots as far apart as the robots. A sideways shift is the manoeuvre a unicycle cannot drive directly. "
                "Seed k of a case is parking task k with channel seed k.")
    if h20:
        workers = min(2, os.cpu_count() or 1)
        full_h = sum(full_scale_minutes(h20, workers).values()) / 60
        runs = min(Counter((r["codec"], r["agents"]) for r in h20).values())
        full = read_records(out_root / "paper-scale" / "table-h20" / "runs.jsonl") if out_root else []
        if full:
            hours = sum(r.get("wall_seconds", 0.0) for r in full) / 3600
            projected = sum(v[2] for v in paper_scale_minutes(full, h20, workers).values()) / 60
            n_all = len({r["codec"] for r in h20})
            means = "; ".join(f"{c} {_mean(full, codec=c):.1e} over {sum(r['codec'] == c for r in full)} runs against "
                              f"{_mean(h20, codec=c):.1e} over {sum(r['codec'] == c for r in h20)}"
                              for c in sorted({r["codec"] for r in full}))
            paras.append(
                f"**Scale.** The tables above cap each cell with `--scenarios` ({runs} scenarios per N in table-h20 "
                f"against the paper's {PAPER_SCENARIOS}). The paper's scale of table-h20 is a run of its own (the "
                f"section above), at {_scale_words(full)}: {len(full)} runs, {hours:.1f} worker-hours "
                f"({hours / workers:.1f} hours on {workers} workers); every codec of the table above at that scale "
                f"(the {n_all} of table-h20) would take about {projected:.1f} hours on this {os.cpu_count()}-core "
                f"machine with {workers} workers (BENCHMARKS.md; the target was 1 hour, and BENCHMARKS.md shows that "
                f"the compiled CasADi kernels alone take longer than that). Pooled means at {PAPER_SCENARIOS} against "
                f"{runs} scenarios per N: {means}. "
                "Means over few runs are noisy where the spread is wide (AE, and every codec's max).")
        else:
            paras.append(
                f"**Scale.** These tables were run with `--scenarios` capping each cell ({runs} scenarios per N in "
                f"table-h20 against the paper's 200). From this run's wall time per run, the paper's scale of table-h20 "
                f"alone would take about {full_h:.1f} hours on this {os.cpu_count()}-core machine with {workers} workers "
                "(BENCHMARKS.md; the target was 1 hour). Means over few runs are noisy where the spread is wide (AE, and "
                "every codec's max).")
    return paras


def _figure(out_root: Path, docs: Path, name: str) -> str:
    src = out_root / name / f"{name}.png"
    if not src.exists():
        return ""
    dest = docs.parent / "figures" / "results" / f"{name}.png"
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dest)
    return f"![{name}]({os.path.relpath(dest, docs.parent)})\n"


def _netns(out_root: Path) -> str:
    table = out_root / "netns" / "netns.md"
    if not table.exists():
        return ("Not run: `sudo .venv/bin/python -m tools.netns_swarm --agents 4 --iterations 27 --codecs none shred "
                "lstm-fflh --rate 4mbit 3mbit off --duration-s 30 --out results/netns` (root, realtime, about 6 minutes).\n")
    text = table.read_text()
    lead = ("Run separately, as root and in realtime (`all` includes its latest table; docs/NETNS.md has the command and "
            "earlier repetitions): `sudo .venv/bin/python -m tools.netns_swarm --agents 4 --iterations 27 --codecs none "
            "shred lstm-fflh --rate 4mbit 3mbit off --duration-s 30 --out results/netns`. Runs last 30 s (the robots are "
            "still on their way: compare info received, not the value function).\n")
    return lead + (text.split("\n", 1)[1] if text.startswith("# ") else text)


PAPER_SCENARIOS = 200  # per N in the paper's table-h20 (section 5)


def full_scale(runs: list[dict]) -> tuple[list[str], dict[str, int]]:
    """Returns the codecs with the paper's 200 scenarios at every N = 2..6 in `runs`, and {codec: runs} of the rest."""
    per_cell = Counter((r["codec"], r["agents"]) for r in runs)
    codecs = sorted({r["codec"] for r in runs})
    complete = [c for c in codecs if all(per_cell[(c, n)] >= PAPER_SCENARIOS for n in T_END_S)]
    return complete, {c: sum(per_cell[(c, n)] for n in T_END_S) for c in codecs if c not in complete}


def _scale_words(runs: list[dict]) -> str:
    complete, partial = full_scale(runs)
    words = [f"full scale ({PAPER_SCENARIOS} scenarios at every N = 2..6): {', '.join(complete) or 'none yet'}"]
    if partial:
        words.append("still partial: " + ", ".join(f"{c} ({n} of {PAPER_SCENARIOS * len(T_END_S)} runs)"
                                                    for c, n in partial.items()))
    return "; ".join(words)


def _paper_scale(out_root: Path) -> str:
    """Returns the table of the separate paper-scale run of table-h20 (its command below), if there is one; its
    tables are made again from every record of the run, whichever codecs its last invocation had."""
    folder = out_root / "paper-scale" / "table-h20"
    runs = read_records(folder / "runs.jsonl")
    if not runs:
        return ""
    cells = {(r["codec"], r["agents"]) for r in runs}
    hours = sum(r.get("wall_seconds", 0.0) for r in runs) / 3600
    text = reproduce.report("table-h20", runs, folder)
    extra = sorted({r["codec"] for r in runs} - set(PAPER_CODECS))
    command = f"dmpc reproduce table-h20 --codecs {' '.join([*PAPER_CODECS, *extra])} --out results/paper-scale"
    whose = "the paper's codecs" + (f" and {', '.join(extra)}" if extra else "")
    return (f"Run separately, at the paper's {PAPER_SCENARIOS} scenarios per N, for {whose}: `{command}` "
            f"({len(runs)} runs in {len(cells)} cells, {hours:.1f} worker-hours, each run's wall time in its record). "
            f"At {_scale_words(runs)}.\n\n"
            + text.split("\n", 1)[1].strip() + "\n\n"
            + "\n".join(wall_table(runs, session_workers(folder))) + "\n")


def wall_table(runs: list[dict], workers: int) -> list[str]:
    """Returns markdown rows of the measured wall time per run: a row per codec, a column per N, and the codec's
    hours on `workers` (its worker seconds summed, over the workers)."""
    per_run = wall_seconds_per_run(runs)
    agents = sorted({n for _, n in per_run})
    rows = [f"Measured wall time per run, seconds (the mean `wall_seconds` of a cell's records: a batch's wall time "
            f"over its size, {workers} workers sharing the machine), and each codec's hours on {workers} workers:", "",
            "| codec | " + " | ".join(f"N = {n}" for n in agents) + f" | hours on {workers} workers |",
            "|---|" + "---|" * (len(agents) + 1)]
    for codec in sorted({c for c, _ in per_run}):
        secs = sum(r.get("wall_seconds", 0.0) for r in runs if r["codec"] == codec)
        rows.append(f"| {codec} | " + " | ".join(f"{per_run[(codec, n)]:.2f}" if (codec, n) in per_run else ""
                                                    for n in agents) + f" | {secs / 3600 / workers:.2f} |")
    secs = sum(r.get("wall_seconds", 0.0) for r in runs)
    rows.append("| all | " + " | ".join(f"{sum(v for (_, m), v in per_run.items() if m == n):.2f}" for n in agents)
                + f" | {secs / 3600 / workers:.2f} |")
    return rows


def write(sections: dict[str, tuple[list[dict], str]], command: str, out_root: Path, docs: Path,
          models: Path = ROOT / "models") -> str:
    """Returns the text written to docs: findings, every experiment's table and figure, netns, discussion."""
    records = {name: recs for name, (recs, _) in sections.items()}
    lines = ["# Results", "",
             f"Generated by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"{os.cpu_count()} cores, Python {platform.python_version()}. Every table below is also a CSV and every figure "
             f"a PNG in `{os.path.relpath(out_root, ROOT)}/<experiment>/`; rerunning the command continues where it stopped.", "",
             "| experiment | runs | the paper's scale | worker seconds (sum over runs) |", "|---|---|---|---|"]
    for name, recs in records.items():
        secs = sum(r.get("wall_seconds", 0.0) for r in recs)
        lines.append(f"| {name} | {len(recs)} | {PAPER_SCALE.get(name, '')} | {secs:.0f} |")
    lines += ["", "## Findings", ""] + [f"- {f}" for f in findings(records)] + [""]
    for name, (_, table) in sections.items():
        lines += [f"## {TITLES.get(name, name)}", "", _figure(out_root, docs, name), *_paper_figures(name, docs),
                  table.split("\n", 1)[1].strip(), ""]
        if name == "table-h20":
            lines += [f"T_end per N: {', '.join(f'{n}: {t:.0f} s' for n, t in T_END_S.items())}; H = 20, p_bar = 3; "
                      "mean/max/min over the runs of each cell; the `all` rows pool N as the paper's table does.", ""]
            if full_scale_text := _paper_scale(out_root):
                lines += ["## Table-h20 at the paper's scale", "", full_scale_text, ""]
        if name == "table-horizons":
            lines += [f"H in {HORIZONS}; the paper's numbers beside ours (`<1e-16` as the paper prints it).", ""]
        if name == "cdf-y":
            lines += ["The paper: no reduction reaches a y-error below 1e-9 m in 100 % of the runs, closely followed by "
                      "SHRED; SHRED's y-error is almost two orders of magnitude below the AE's; Cell LSTM and LSTMP barely "
                      "reach 1 mm.", ""]
    lines += improved_section(records.get("table-h20", []), records.get("table-horizons", []),
                              stitched=stitched_horizons(models))
    if "table-channel" in sections:
        lines += ["## The channel experiment on real processes (network namespaces, veth, tc tbf)", "", _netns(out_root), ""]
    lines += ["## Where and why we differ", ""] + [p + "\n" for p in discussion(records, models, out_root)]
    text = "\n".join(lines)
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text(text)
    return text


def _exit_on_sigterm(signum: int, _frame) -> None:
    raise SystemExit(128 + signum)


def cli(argv: list[str]) -> int:
    """`dmpc reproduce NAME|figures|all ...`: runs the experiments (tools.reproduce.main.run) or the figures' runs;
    `all` does both and writes docs/RESULTS.md."""
    try:
        args = reproduce.parser().parse_args(argv)
    except SystemExit as err:
        return int(err.code or 0) and 2
    if args.name == "figures":
        make_figures(Path(args.out), Path(args.docs), args.workers)
        insert_paper_figures(Path(args.docs))
        return 0
    if args.name == "improved":  # from the records only: nothing is run
        docs = Path(args.docs)
        lines = improved_section(reproduce.read_records(Path(args.out) / "table-h20" / "runs.jsonl"),
                                 reproduce.read_records(Path(args.out) / "table-horizons" / "runs.jsonl"),
                                 docs.read_text() if docs.exists() else "",
                                 stitched=stitched_horizons(ROOT / "models"))
        if not lines:
            print("dmpc reproduce improved: no records of a scale-equivariant codec (<name>-s) in "
                  f"{args.out}/table-h20 or table-horizons", file=sys.stderr)
            return 2
        insert_section(docs, IMPROVED_TITLE, lines)
        print(f"improved: section in {docs}", file=sys.stderr)
        return 0
    # A kill ends a long run as Ctrl-C does: the finished batches are on disk already, and run_jobs then stops its
    # workers and writes the session's line (its wall time) to sessions.jsonl.
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        sections = reproduce.run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.name == "all":
        make_figures(Path(args.out), Path(args.docs), args.workers, {n: recs for n, (recs, _) in sections.items()})
        command = "dmpc reproduce all" + (f" --scenarios {args.scenarios}" if args.scenarios else "")
        write(sections, command, Path(args.out), Path(args.docs))
        print(f"all: report in {args.docs}", file=sys.stderr)
    return 0


IMPROVED_TITLE = "Paper-faithful and scale-equivariant codecs side by side (issue 14)"
IMPROVED_TARGET = 1e-14  # issue 14: every scale-equivariant codec's mean final value at H = 20 at most this
FFLH_H30_TARGET = 1e-10  # and lstm-fflh-s at H = 30 below this (the paper: 1.45e-5)


def improved_section(h20: list[dict], horizons: list[dict], docs_text: str = "", scenarios: int = 20,
                     stitched: dict[str, list[int]] | None = None) -> list[str]:
    """Returns the Markdown lines comparing each paper codec with its scale-equivariant variant (`<name>-s`): mean
    final value per N at H = 20 (seeds below `scenarios`) and per H over N = 2..4, the paper's beside them, and the
    issue's targets checked. A paper codec's cell without records comes from the table-h20 table in docs_text
    (marked *). stitched: {codec: H trained on stitched sequences} (`stitched_horizons`), said under the H table."""
    improved = sorted({r["codec"] for r in h20 + horizons if r["codec"].endswith(SCALED_SUFFIX)})
    if not improved:
        return []
    h20 = [r for r in h20 if r["seed"] < scenarios]
    documented = {(r[0], r[2]): r[4] for r in markdown_rows(docs_text, TITLES["table-h20"]) if len(r) > 4
                  and isinstance(r[4], float)}
    ns = list(T_END_S)
    lines = [f"## {IMPROVED_TITLE}", "",
             "Each paper codec and its variant that sends the plan's scale as an 11th number and rebuilds the zero plan "
             f"as zero (docs/CODECS.md). Mean final value function at T_end, H = 20, {scenarios} scenarios per N (seeds "
             f"0..{scenarios - 1}); the `all` column pools N as the paper's table does. `dmpc reproduce table-h20 "
             f"--scenarios {scenarios}` and `dmpc reproduce table-horizons --scenarios {scenarios}`; this section: "
             "`dmpc reproduce improved`.", "",
             "| codec | " + " | ".join(f"N = {n}" for n in ns) + " | all N | paper, all N |",
             "|---|" + "---|" * (len(ns) + 2)]
    unmet, worse, missing, starred = [], [], [], False
    for variant in (c for c in improved if any(r["codec"] == c for r in h20)):
        base = variant.removesuffix(SCALED_SUFFIX)
        means: dict[str, dict[int, float]] = {}
        for codec in (base, variant):
            cells, pooled, means[codec] = [], [], {}
            for n in ns:
                vs = [r["final_cost"] for r in h20 if r["codec"] == codec and r["agents"] == n]
                if vs:
                    means[codec][n] = float(np.mean(vs))
                    cells.append(f"{means[codec][n]:.2e}")
                    pooled += vs
                elif (codec, n) in documented:
                    means[codec][n] = documented[(codec, n)]
                    cells.append(f"{documented[(codec, n)]:.2e}*")
                    starred = True
                else:
                    cells.append("-")
            if len(pooled) == scenarios * len(ns):
                mean = f"{np.mean(pooled):.2e}"
            elif (codec, "all") in documented and not pooled:
                mean, starred = f"{documented[(codec, 'all')]:.2e}*", True
            else:
                mean = "-"
            paper = f"{PAPER_H20[codec][0]:.2e}" if codec in PAPER_H20 else "-"
            lines.append(f"| {codec} | " + " | ".join(cells) + f" | {mean} | {paper} |")
            if codec == variant:
                if len(pooled) < scenarios * len(ns):
                    missing.append(variant)
                elif np.mean(pooled) > IMPROVED_TARGET:
                    unmet.append(variant)
        worse += [f"{variant} at N = {n}" for n, v in means[variant].items() if v > means[base].get(n, np.inf)]
    if starred:
        lines += ["", "\\* from the table-h20 table above (its records are not in this run)."]
    lines += ["", f"Targets of issue 14 at H = 20: every scale-equivariant codec's mean at most {IMPROVED_TARGET:.0e}: "
              + ("NOT met by " + ", ".join(unmet) if unmet else "met" if not missing else "so far met")
              + (f" (not every N measured yet for {', '.join(missing)})" if missing else "")
              + "; none worse than its paper-faithful counterpart at any N measured: "
              + ("met" if not worse else "NOT met: " + ", ".join(worse)) + "."]
    variable = [c for c in improved if any(r["codec"] == c for r in horizons)]
    if variable:
        hs = sorted({r["horizon"] for r in horizons})
        trained = [f"{c} on H = {min(hs_)}..{max(hs_)}" for c, hs_ in sorted((stitched or {}).items())
                   if c in variable and hs_]
        lines += ["", "Variable-horizon codecs over H (mean over N = 2..4, the scenarios of table-horizons). Every codec "
                  "was trained on the recorded H = 20..25" + ("; also on stitched sequences (two recorded plans of one "
                  "scenario, docs/CODECS.md): " + ", ".join(trained) if trained else "") + ":", "",
                  "| codec | " + " | ".join(f"H = {h}" for h in hs) + " |", "|---|" + "---|" * len(hs)]
        for variant in variable:
            base = variant.removesuffix(SCALED_SUFFIX)
            lines.append(f"| {base} (paper) | " + " | ".join(
                f"{PAPER_HORIZONS[(base, h)][0]:.2e}" if PAPER_HORIZONS.get((base, h), (None,))[0] else "-" for h in hs)
                + " |")
            for codec in (base, variant):
                lines.append(f"| {codec} | " + " | ".join(
                    f"{_mean(horizons, codec=codec, horizon=h):.2e}"
                    if any(r["codec"] == codec and r["horizon"] == h for r in horizons) else "-" for h in hs) + " |")
        if "lstm-fflh-s" in variable and any(r["codec"] == "lstm-fflh-s" and r["horizon"] == 30 for r in horizons):
            at30 = _mean(horizons, codec="lstm-fflh-s", horizon=30)
            lines += ["", f"Target of issue 14: lstm-fflh-s below {FFLH_H30_TARGET:.0e} at H = 30: {at30:.2e}, "
                      + ("met" if at30 < FFLH_H30_TARGET else "NOT met") + " (the paper's LSTM+FFLH: 1.45e-05)."]
    return lines + [""]


def stitched_horizons(models: Path) -> dict[str, list[int]]:
    """Returns {codec: the horizons it was trained on as stitched sequences} from the bundles' manifests in models."""
    out = {}
    for manifest in sorted(models.glob("*/manifest.json")):
        try:
            horizons = (json.loads(manifest.read_text()).get("training") or {}).get("stitched_horizons") or []
        except (OSError, ValueError):
            continue
        if horizons:
            out[manifest.parent.name] = [int(h) for h in horizons]
    return out


def insert_section(docs: Path, title: str, lines: list[str], before: str = "## Where and why we differ") -> None:
    """Puts a section (lines starting with `## title`) into docs in place of an earlier one, else before `before`."""
    text = docs.read_text().splitlines() if docs.exists() else []
    head = f"## {title}"
    if head in text:
        start = text.index(head)
        end = next((k for k in range(start + 1, len(text)) if text[k].startswith("## ")), len(text))
        text[start:end] = lines
    else:
        at = text.index(before) if before in text else len(text)
        text[at:at] = lines
    docs.write_text("\n".join(text) + "\n")
