"""Closed-loop test of the codecs (paper section 5): final value function per codec, N and policy.

    python -m training.evaluate --codecs none,shred,lstm-fflh --agents 2,3,4 --seeds 20
    python -m training.evaluate --table          # Markdown tables from the stored runs
    python -m training.evaluate --val-mse        # reconstruction MSE on the validation split
    python -m training.evaluate --val-mse --relative   # the same, each plan's error / its max |u|
    python -m training.evaluate --val-mse --relative --plans build/generalisation/plans-h26-30.npz

Each run is `dmpc.closed_loop.simulate(test_scenario(N, seed), H = 20, p_bar = 3, 200 s, kinematic
plant, ideal channel)`; results are appended to a JSON-lines file, one line per run, so an
interrupted study resumes and several studies add up.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from services.common.environment import configure_core

RESULTS = Path("build/codec_eval/results.jsonl")


class ZeroAnchored:
    """A codec whose reconstruction of the all-zero plan is subtracted: decode(z) - decode(encode(0)).

    Not the paper's codec; an experiment (`--codecs shred+z0`) on why learned codecs floor.
    """

    def __init__(self, inner, horizon: int):
        self.inner, self.name, self.latent_dtype = inner, inner.name + "+z0", inner.latent_dtype
        self.zero = inner.decode(inner.encode(np.zeros((1, horizon, 2))), horizon)
        self.horizon = horizon

    def supports(self, horizon: int) -> bool:
        return horizon == self.horizon

    def latent_size(self, horizon: int) -> int:
        return self.inner.latent_size(horizon)

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns the inner codec's latents."""
        return self.inner.encode(plans)

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns the inner reconstruction minus that of the zero plan."""
        return self.inner.decode(latents, horizon) - self.zero


def run(job: tuple[str, int, int, str, float, int]) -> dict:
    """Returns the summary of one closed-loop run (codec, N, seed, policy)."""
    from dmpc.agent import SolverConfig
    from dmpc.closed_loop import simulate
    from dmpc.codec import make_codec
    from dmpc.scenarios import test_scenario

    codec_name, agents, seed, policy, duration_s, horizon = job
    if codec_name.endswith("+z0"):
        codec = ZeroAnchored(make_codec(codec_name[:-3]), horizon)
    else:
        codec = make_codec(codec_name)
    res = simulate(test_scenario(agents, seed), horizon=horizon, duration_s=duration_s,
                   solver=SolverConfig(policy=policy), codec=codec)
    return {"codec": codec_name, "agents": agents, "seed": seed, "policy": policy, "duration_s": duration_s,
            "horizon": horizon, "final_value": res.final_cost, "final_y_error_m": res.final_y_error_m,
            "invalid": int(res.outcomes.invalid.sum()), "wall_s": round(res.wall_seconds, 2)}


def _done(path: Path) -> set[tuple]:
    if not path.exists():
        return set()
    keys = set()
    for line in path.read_text().splitlines():
        r = json.loads(line)
        keys.add((r["codec"], r["agents"], r["seed"], r["policy"], r["duration_s"], r["horizon"]))
    return keys


def study(codecs: list[str], agents: list[int], seeds: int, policies: list[str], duration_s: float, horizon: int,
          workers: int, path: Path) -> None:
    """Returns nothing; runs every missing (codec, N, seed, policy) combination, appending to `path`."""
    done = _done(path)
    jobs = [(c, n, s, p, duration_s, horizon) for s in range(seeds) for n in agents for c in codecs for p in policies]
    jobs = [j for j in jobs if j not in done]
    path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(workers) as pool, path.open("a") as out:
        for k, r in enumerate(pool.imap(run, jobs), 1):
            out.write(json.dumps(r) + "\n")
            out.flush()
            print(f"evaluate: {k}/{len(jobs)} {r['codec']} N={r['agents']} seed={r['seed']} {r['policy']} "
                  f"V={r['final_value']:.2e} ({time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)


# The paper's Table for H = 20 (average, max, min of the final cost; N = 2..6, 200 scenarios).
PAPER_H20 = {"none": ("1.66e-15", "9.38e-14", "< 1e-16"), "ae": ("3.12e-10", "9.89e-09", "2.03e-11"),
             "shred": ("5.76e-14", "2.82e-13", "4.20e-15"), "cell-lstm": ("4.14e-07", "7.29e-06", "5.33e-08"),
             "lstmp": ("4.41e-06", "2.13e-05", "2.69e-07"), "lstm-ffl": ("8.89e-09", "4.90e-07", "2.99e-11"),
             "lstm-fflh": ("9.66e-09", "6.74e-07", "6.01e-11")}


def table(path: Path, policy: str = "sender-exact") -> str:
    """Returns Markdown tables: mean / max / min final value function per codec and N, and per policy."""
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        groups.setdefault((r["codec"], r["agents"], r["policy"]), []).append(r["final_value"])
    overall: dict[str, list[float]] = {}
    for (codec, _, pol), vals in groups.items():
        if pol == policy:
            overall.setdefault(codec, []).extend(vals)
    lines = ["| codec | runs (N = 2..4) | mean | median | max | min | paper: avg | max | min |",
             "|---|---|---|---|---|---|---|---|---|"]
    for codec, vals in sorted(overall.items(), key=lambda kv: float(np.mean(kv[1]))):
        v = np.asarray(vals)
        paper = PAPER_H20.get(codec, ("-", "-", "-"))
        lines.append(f"| {codec} | {len(v)} | {v.mean():.2e} | {np.median(v):.2e} | {v.max():.2e} | {v.min():.2e} | "
                     + " | ".join(paper) + " |")
    lines += ["", "| codec | N | runs | mean | max | min |", "|---|---|---|---|---|---|"]
    for (codec, n, pol), vals in sorted(groups.items()):
        if pol != policy:
            continue
        v = np.asarray(vals)
        lines.append(f"| {codec} | {n} | {len(v)} | {v.mean():.2e} | {v.max():.2e} | {v.min():.2e} |")
    lines += ["", "| codec | N | policy | runs | mean | max | min | median |", "|---|---|---|---|---|---|---|---|"]
    codecs_both = {c for (c, _, p) in groups if p == "consistent"}
    for (codec, n, pol), vals in sorted(groups.items()):
        if codec in codecs_both:
            v = np.asarray(vals)
            lines.append(f"| {codec} | {n} | {pol} | {len(v)} | {v.mean():.2e} | {v.max():.2e} | {v.min():.2e} "
                         f"| {np.median(v):.2e} |")
    return "\n".join(lines)


def validation_mse(work: Path, codecs: list[str], count: int = 20_000, relative: bool = False,
                   plans_file: Path | None = None, first_steps: int = 0, models: Path | None = None) -> str:
    """Returns a Markdown table of each codec's MSE (plans / box) on the build's validation split, per H; relative:
    each plan's error divided by its scale max |u| first (the zero plans left out), what decides the closed loop
    near the goal, where the plans shrink. plans_file: every plan of that recording instead (`dmpc train record
    --horizons 26,...,30`: horizons beyond the training range), per H other than the main one. first_steps: the
    error of the plan's first steps only, u(t..t+first_steps-1 | t), which an LSTM decoder rebuilds last."""
    from dmpc.codec import CodecError, make_codec
    from training.config import TrainConfig
    from training.record import load
    from training.train import codec_data

    if plans_file is not None:
        plans, _, settings = load(plans_file)
        val = {h: v for h, v in plans.items() if h != settings.get("main_horizon")}
    else:
        plans, _, _ = load(work / "plans.npz")
        val = codec_data("lstm-fflh", plans, [1.0, 1.0], TrainConfig()).val  # the same split for every codec
    lines = ["| codec | " + " | ".join(f"MSE H={h}" for h in sorted(val)) + " |", "|---|" + "---|" * len(val)]
    for name in codecs:
        cells = []
        try:
            codec = make_codec(name, models_dir=models)
        except CodecError:
            continue
        for h in sorted(val):
            x = val[h][:count].astype(np.float64)
            if not codec.supports(h):
                cells.append("-")
                continue
            rebuilt = np.concatenate([codec.decode(codec.encode(x[k:k + 512]), h) for k in range(0, len(x), 512)])
            err = rebuilt - x
            if relative:
                scale = np.abs(x).max(axis=(1, 2), keepdims=True)
                nonzero = scale[:, 0, 0] > 0
                err = err[nonzero] / scale[nonzero]
            if first_steps:
                err = err[:, :first_steps]
            cells.append(f"{np.mean(err ** 2):.2e}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Returns the exit code after running the study or printing a table."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--codecs", default="none,f32,f16,dct10,pca10,shred,ae,cell-lstm,lstmp,lstm-ffl,lstm-fflh,"
                   "shred-s,ae-s,cell-lstm-s,lstmp-s,lstm-ffl-s,lstm-fflh-s")
    p.add_argument("--agents", default="2,3,4")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--policies", default="sender-exact")
    p.add_argument("--duration-s", type=float, default=200.0, help="simulated time T_end in seconds")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--table", action="store_true", help="print the tables and exit")
    p.add_argument("--val-mse", action="store_true", help="print the validation-split MSE per codec and exit")
    p.add_argument("--relative", action="store_true", help="with --val-mse: the error relative to each plan's scale")
    p.add_argument("--work", type=Path, default=Path("build/codec_trainer"), help="the build's work folder")
    p.add_argument("--models", type=Path, default=None, help="with --val-mse: the bundles of this folder (default: "
                   "the shipped models/)")
    p.add_argument("--first-steps", type=int, default=0, help="with --val-mse: only the plans' first K steps (what "
                   "an LSTM decoder rebuilds last)")
    p.add_argument("--plans", type=Path, default=None, help="with --val-mse: a recording to test on instead of the "
                   "validation split (its extra horizons)")
    args = p.parse_args(argv)
    if args.table:
        print(table(args.results))
        return 0
    if args.val_mse:
        print(validation_mse(args.work, args.codecs.split(","), relative=args.relative, plans_file=args.plans,
                             first_steps=args.first_steps, models=args.models))
        return 0
    study(args.codecs.split(","), [int(n) for n in args.agents.split(",")], args.seeds, args.policies.split(","),
          args.duration_s, args.horizon, args.workers, args.results)
    return 0


if __name__ == "__main__":
    configure_core()
    raise SystemExit(main())
