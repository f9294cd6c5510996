"""docs/RESULTS.md from the records of `dmpc reproduce all`: our tables beside the paper's, figures, findings.

    dmpc reproduce all --scenarios 10       # runs what is missing, then writes docs/RESULTS.md

The findings are computed from the records (so they change when the numbers do); the discussion of
why we differ states what is known about our set-up (training scale, solver, channel model) and
quotes the numbers it rests on from the records and the shipped manifests.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from tools.reproduce import main as reproduce
from tools.reproduce.main import (
    CHANNEL,
    HORIZONS,
    PAPER_CHANNEL,
    PAPER_H20,
    PAPER_HORIZONS,
    ROOT,
    T_END_S,
    VARIABLE_H,
    full_scale_minutes,
    paper_scale_minutes,
    read_records,
)

PAPER_SCALE = {"table-h20": "200 scenarios per N", "table-horizons": "the H = 20 test scenarios (N = 2..4) per H",
               "cdf-y": "60 scenarios of N = 2..4", "table-channel": "3 to 5 repetitions per case on Raspberry Pis"}
TITLES = {"table-h20": "Value function at T_end for H = 20 (the paper's Table \"Overview of cost at T_end for H = 20\")",
          "table-horizons": "Value function at T_end for H = 18..30, variable-horizon codecs (the paper's Table for H = 18..30)",
          "cdf-y": "Lateral (y) error at 300 s (the paper's CDF figures)",
          "table-channel": "Info received on a constrained shared medium (the paper's Table of embedded results)"}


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
        if "shred" in codecs and all(c in codecs for c in VARIABLE_H):
            shred = _mean(h20, codec="shred")
            best = min(VARIABLE_H, key=lambda c: _mean(h20, codec=c))
            verdict = "holds" if shred < _mean(h20, codec=best) else "does NOT hold"
            out.append(f"SHRED beats every variable-horizon codec at H = 20 ({verdict}, as in the paper): SHRED "
                       f"{shred:.1e}, best variable-H codec {best} {_mean(h20, codec=best):.1e} "
                       f"({_mean(h20, codec=best) / shred:.0f}x).")
        learned = [c for c in ("shred", "ae", *VARIABLE_H) if c in codecs]
        linear = [c for c in ("dct10", "pca10") if c in codecs]
        if learned and linear:
            best_learned = min(learned, key=lambda c: _mean(h20, codec=c))
            beat = [c for c in linear if _mean(h20, codec=c) < _mean(h20, codec=best_learned)]
            if beat:
                out.append("Linear baselines with the same 10 numbers beat every learned codec: "
                           + ", ".join(f"{c} {_mean(h20, codec=c):.1e}" for c in beat)
                           + f" against the best learned one, {best_learned} {_mean(h20, codec=best_learned):.1e}.")
    hor = records.get("table-horizons", [])
    if hor:
        ours, paper = [], []
        for h in sorted({r["horizon"] for r in hor}):
            present = [c for c in VARIABLE_H if any(r["codec"] == c and r["horizon"] == h for r in hor)]
            if present:
                ours.append(f"H={h}: {min(present, key=lambda c: _mean(hor, codec=c, horizon=h))}")
            cells = {c: PAPER_HORIZONS[(c, h)][0] for c in VARIABLE_H if (c, h) in PAPER_HORIZONS}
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
                "p_bar = 12: 8 x 349 B x 12 = 33.5 kB per step; H = 25 / p_bar = 10: 8 x 429 B x 10 = 34.3 kB) received "
                "0.02 % and 31 %, a difference the traffic alone does not explain (the CPU time per iteration on the Pis "
                "is the likely other half); a channel model gives both about the same share.")
        paras.append(
            f"**The channel is a model, not the paper's Wi-Fi.** `table-channel` uses a shared medium ({CHANNEL}: rate in "
            "bit/s, per-packet airtime overhead in s, loss probability, jitter), chosen so that full plans (349 bytes per "
            "message) need more airtime per iteration than the iteration lasts at N = 4 / p_bar = 27 and N = 8 / p_bar = 12, "
            "as on the paper's Wi-Fi, while 10-number latents (about 70 bytes) fit. Full communication then collapses as in "
            "the paper; where our numbers differ in size, the model's rate and overhead decide it, not the Pis' CPUs. The "
            "experiment on real processes below (network namespaces, tbf-shaped links) adds CPU time and TCP behaviour.")
    if h20:
        workers = min(2, os.cpu_count() or 1)
        full_h = sum(full_scale_minutes(h20, workers).values()) / 60
        runs = min(Counter((r["codec"], r["agents"]) for r in h20).values())
        full = read_records(out_root / "paper-scale" / "table-h20" / "runs.jsonl") if out_root else []
        if full:
            sessions = read_records(out_root / "paper-scale" / "table-h20" / "sessions.jsonl")
            elapsed = sum(s["elapsed_s"] for s in sessions) / 60
            projected = sum(v[2] for v in paper_scale_minutes(full, h20, workers).values()) / 60
            means = "; ".join(f"{c} {_mean(full, codec=c):.1e} over {sum(r['codec'] == c for r in full)} runs against "
                              f"{_mean(h20, codec=c):.1e} over {sum(r['codec'] == c for r in h20)}"
                              for c in sorted({r["codec"] for r in full}))
            paras.append(
                f"**Scale.** The tables above cap each cell with `--scenarios` ({runs} scenarios per N in table-h20 "
                f"against the paper's 200). The paper's scale was run for {', '.join(sorted({r['codec'] for r in full}))} "
                f"(the section above): {len(full)} runs in {elapsed:.0f} minutes on {workers} workers, which puts the "
                f"whole table-h20 at about {projected:.1f} hours on this {os.cpu_count()}-core machine (BENCHMARKS.md; the "
                "target was 1 hour, and BENCHMARKS.md shows that the compiled CasADi kernels alone take longer than "
                f"that). Pooled means at 200 against 20 scenarios per N: {means}. Means over few runs are noisy where "
                "the spread is wide (AE, and every codec's max).")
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


# The paper's headline comparison at its scale: no reduction, SHRED and a variable-horizon codec (the best one at
# H = 20 in the 20-scenario table when this was chosen).
PAPER_SCALE_CODECS = ("none", "shred", "cell-lstm")
PAPER_SCALE_COMMAND = f"dmpc reproduce table-h20 --codecs {' '.join(PAPER_SCALE_CODECS)} --out results/paper-scale"


def _paper_scale(out_root: Path) -> str:
    """Returns the table of the separate paper-scale run of table-h20 (PAPER_SCALE_COMMAND), if there is one."""
    folder = out_root / "paper-scale" / "table-h20"
    table, log = folder / "table-h20.md", folder / "runs.jsonl"
    if not table.exists() or not log.exists():
        return ""
    runs = read_records(log)
    cells = {(r["codec"], r["agents"]) for r in runs}
    hours = sum(r.get("wall_seconds", 0.0) for r in runs) / 3600
    text = table.read_text()
    return (f"Run separately, at the paper's 200 scenarios per N, for the codecs of the paper's headline comparison (no "
            "reduction, SHRED, and Cell LSTM for the variable-horizon codecs): "
            f"`{PAPER_SCALE_COMMAND}` ({len(runs)} runs in {len(cells)} cells, {hours:.1f} worker-hours; "
            "BENCHMARKS.md has its wall time).\n\n" + (text.split("\n", 1)[1].strip() if text.startswith("#") else text)
            + "\n")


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
        lines += [f"## {TITLES.get(name, name)}", "", _figure(out_root, docs, name), table.split("\n", 1)[1].strip(), ""]
        if name == "table-h20":
            lines += [f"T_end per N: {', '.join(f'{n}: {t:.0f} s' for n, t in T_END_S.items())}; H = 20, p_bar = 3; "
                      "mean/max/min over the runs of each cell; the `all` rows pool N as the paper's table does.", ""]
            if _paper_scale(out_root):
                lines += ["## Table-h20 at the paper's scale", "", _paper_scale(out_root), ""]
        if name == "table-horizons":
            lines += [f"H in {HORIZONS}; the paper's numbers beside ours (`<1e-16` as the paper prints it).", ""]
        if name == "cdf-y":
            lines += ["The paper: no reduction reaches a y-error below 1e-9 m in 100 % of the runs, closely followed by "
                      "SHRED; SHRED's y-error is almost two orders of magnitude below the AE's; Cell LSTM and LSTMP barely "
                      "reach 1 mm.", ""]
    if "table-channel" in sections:
        lines += ["## The channel experiment on real processes (network namespaces, veth, tc tbf)", "", _netns(out_root), ""]
    lines += ["## Where and why we differ", ""] + [p + "\n" for p in discussion(records, models, out_root)]
    text = "\n".join(lines)
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text(text)
    return text


def cli(argv: list[str]) -> int:
    """`dmpc reproduce NAME|all ...`: runs the experiments (tools.reproduce.main.run); `all` also writes docs/RESULTS.md."""
    try:
        args = reproduce.parser().parse_args(argv)
    except SystemExit as err:
        return int(err.code or 0) and 2
    sections = reproduce.run(args)
    if args.name == "all":
        command = "dmpc reproduce all" + (f" --scenarios {args.scenarios}" if args.scenarios else "")
        write(sections, command, Path(args.out), Path(args.docs))
        print(f"all: report in {args.docs}", file=sys.stderr)
    return 0
