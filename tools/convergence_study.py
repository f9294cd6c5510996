"""Convergence of the distributed iteration: final value function per solver variant and N.

    python -m tools.convergence_study --agents 2 3 4 --seeds 20 --variants bold safeguarded plain

Prints a Markdown table (count of scenarios below 1e-10, median, max final value function) per
(variant, N): the data behind the step rule documented in docs/CONVERGENCE.md. A variant is
`<combination>` or `<combination>/<direction>`, e.g. `bold/gradient`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys

import numpy as np

from dmpc.agent import SolverConfig
from dmpc.closed_loop import simulate
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core

T_END_S = {2: 200.0, 3: 200.0, 4: 200.0, 5: 300.0, 6: 450.0}  # the paper's durations


def _run(job: tuple[str, int, int, int, float, float]) -> tuple[str, int, int, float, dict[str, int]]:
    variant, agents, seed, horizon, floor, margin = job
    combination, _, direction = variant.partition("/")
    solver = SolverConfig(combination=combination, direction=direction or "newton", shift_floor=floor, shift_margin=margin)
    res = simulate(test_scenario(agents, seed), horizon, T_END_S.get(agents, 450.0), solver)
    return variant, agents, seed, res.final_cost, res.weight_counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--variants", nargs="+", default=["bold", "safeguarded", "plain"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shift-floor", type=float, default=SolverConfig.shift_floor)
    ap.add_argument("--shift-margin", type=float, default=SolverConfig.shift_margin)
    args = ap.parse_args(argv)
    jobs = [(v, n, s, args.horizon, args.shift_floor, args.shift_margin)
            for v in args.variants for n in args.agents for s in range(args.seeds)]
    finals: dict[tuple[str, int], list[float]] = {}
    weights: dict[tuple[str, int], dict[str, int]] = {}
    with mp.get_context("spawn").Pool(args.workers, initializer=configure_core) as pool:
        for k, (variant, agents, seed, final, counts) in enumerate(pool.imap_unordered(_run, jobs)):
            finals.setdefault((variant, agents), []).append(final)
            total = weights.setdefault((variant, agents), {})
            for w, c in counts.items():
                total[w] = total.get(w, 0) + c
            sys.stderr.write(f"\r{k + 1}/{len(jobs)} {variant} N={agents} seed={seed}: {final:.2e}   ")
    sys.stderr.write("\n")
    print(f"T_end per N: {T_END_S}, seeds 0..{args.seeds - 1}, Hessian shift floor {args.shift_floor:g} margin "
          f"{args.shift_margin:g}; weights: the convex-step weight agent 0 took\n")
    print("| variant | N | H | below 1e-10 | median | max | weights taken |")
    print("|---|---|---|---|---|---|---|")
    for (variant, agents), values in sorted(finals.items()):
        v = np.array(values)
        counts = weights[(variant, agents)]
        total = max(sum(counts.values()), 1)
        taken = ", ".join(f"{w}: {c / total:.0%}" for w, c in sorted(counts.items()))
        print(f"| {variant} | {agents} | {args.horizon} | {int(np.sum(v < 1e-10))}/{len(v)} | {np.median(v):.2e} "
              f"| {v.max():.2e} | {taken} |")
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
