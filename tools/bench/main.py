"""Benchmarks: writes BENCHMARKS.md from measurements on this machine.

    python -m tools.bench.main            # all sections, rewrites BENCHMARKS.md
    python -m tools.bench.main --quick    # fewer repetitions, prints only

Sections: one agent iteration (own step plus convex step) per N and H, closed-loop steps per
second, the operations per agent iteration and their floor (tools/bench/count.py), the
sections of the codec and swarm benchmarks when their scripts are there, and the batched and
cluster engines of `dmpc reproduce` (tools/reproduce/bench.py, tools/bench/cluster.py).
Timings are medians over many calls; the machine is shared, so compare within one run.
"""

from __future__ import annotations

import argparse
import importlib
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dmpc.agent import Agent, SolverConfig
from dmpc.closed_loop import simulate
from dmpc.plant import KinematicPlant
from dmpc.problem import FormationProblem
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core

ROOT = Path(__file__).resolve().parents[2]
COMMAND = "make bench  (python -m tools.bench.main)"


def agent_iteration_us(agents: int, horizon: int, repeats: int) -> tuple[float, float, float]:
    """Returns median microseconds of (own step, convex step, both) for agent 0 mid-manoeuvre."""
    sc = test_scenario(agents, seed=1)
    prob = FormationProblem(agents, horizon)
    team = [Agent(i, prob, sc.goal, sc.formation, SolverConfig()) for i in range(agents)]
    plant = KinematicPlant(sc.initial)
    for _ in range(20):  # warm up into a realistic state: moving, inputs partly on their bounds
        for a in team:
            a.begin_step(plant.poses)
        for _ in range(3):
            cands = {a.index: a.propose() for a in team}
            for a in team:
                a.combine(cands)
        plant.step(np.stack([a.applied_input() for a in team]))
        for a in team:
            a.end_step()
    for a in team:
        a.begin_step(plant.poses)
    cands = {a.index: a.propose() for a in team}
    me = team[0]
    start = me.iterate.copy()
    own, convex = [], []
    for _ in range(repeats):
        me.iterate = start.copy()
        t0 = time.perf_counter()
        cands[0] = me.propose()
        t1 = time.perf_counter()
        me.combine(cands)
        t2 = time.perf_counter()
        own.append(t1 - t0)
        convex.append(t2 - t1)
    own_us, convex_us = np.median(own) * 1e6, np.median(convex) * 1e6
    return own_us, convex_us, float(np.median(np.add(own, convex)) * 1e6)


def closed_loop_steps_per_s(agents: int, horizon: int, duration_s: float) -> float:
    res = simulate(test_scenario(agents, seed=0), horizon, duration_s, SolverConfig())
    return res.steps / res.wall_seconds


def core_section(quick: bool) -> list[str]:
    repeats = 100 if quick else 1000
    rows = ["## Core: one agent iteration", "",
            "Own step (derivatives, projected Newton direction, batched line search) plus convex step",
            "(N + 3 candidate values in one call), agent 0 after 20 steps of a test scenario, p_bar = 3.",
            f"Median of {repeats} iterations. Target: at most 1 ms at N = 8, H = 25.", "",
            "| N | H | own step (us) | convex step (us) | iteration (us) |", "|---|---|---|---|---|"]
    for agents, horizon in [(2, 20), (4, 20), (8, 20), (8, 25)]:
        own, convex, both = agent_iteration_us(agents, horizon, repeats)
        rows.append(f"| {agents} | {horizon} | {own:.0f} | {convex:.0f} | {both:.0f} |")
        print(rows[-1], file=sys.stderr)
    sps = closed_loop_steps_per_s(4, 20, 20.0 if quick else 100.0)
    rows += ["", "## Core: closed loop", "",
             "`dmpc simulate` loop (4 agents in one process, each doing its own and convex step, codec `none`,",
             "ideal channel, kinematic plant), N = 4, H = 20, p_bar = 3.", "",
             "| N | H | p_bar | steps per second |", "|---|---|---|---|", f"| 4 | 20 | 3 | {sps:.1f} |"]
    return rows


SCRIPT_SECTIONS = [  # (heading, explanation, command): scripts that print Markdown rows themselves
    ("Codecs: encode and decode time per message, wire bytes",
     "onnxruntime, one thread, no spinning; medians; B=7 is one call for N - 1 = 7 peers, per message. "
     "Targets: every LSTM decoder at most 2x SHRED's FNN decoder and at most 100 us at H = 25.",
     ["-m", "training.bench", "--calls", "{calls}"]),
    ("Swarm: wire bytes and plan latency through the Zenoh router",
     "Two Zenoh sessions in one process (same clock) through a router process on loopback; latency "
     "includes encode and decode.",
     ["-m", "tools.bench.swarm", "--messages", "{messages}"]),
    ("Security: the secured bus against the plain one",
     "Plan latency through a plain TCP router and through a router with TLS, client certificates, "
     "passwords and the access-control policy of `dmpc secure init`, alternating; then the realtime swarm "
     "of 4 agents at p_bar = 27 with SHRED on loopback (`dmpc swarm`), plain and secured alternating.",
     ["-m", "tools.bench.security", "--messages", "{messages}", "--duration-s", "15", "--runs", "{runs}"]),
    ("Agent process: CPU per iteration in the swarm against in-process",
     "Process CPU per agent iteration: `dmpc simulate` of the scenario in one process (all N agents, after a "
     "warm-up step) against each swarm agent's own `cpu_s` (all its threads, from the run record) over the "
     "iterations it played; local swarm on loopback with Prometheus endpoints on; one run per seed and timing. "
     "Target (issue 12): ratio at most 2, info received at least 0.95 in realtime.",
     ["-m", "tools.bench.agent", "--duration-s", "15", "--seeds", "{seeds}"]),
]


def script_sections(quick: bool) -> list[str]:
    """Returns the sections printed by the codec and swarm benchmark scripts."""
    rows: list[str] = []
    for heading, text, args in SCRIPT_SECTIONS:
        argv = [part for a in args for part in a.format(calls=200 if quick else 2000, messages=100 if quick else 500,
                                                         runs=1 if quick else 3, seeds="6" if quick else "6 7 8").split()]
        proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=ROOT, timeout=1800)
        body = proc.stdout.strip() if proc.returncode == 0 else f"(failed: {proc.stderr.strip().splitlines()[-1:]})"
        rows += ["", f"## {heading}", "", text, f"Command: `python {' '.join(argv)}`", "", body]
        print(f"{heading}: done", file=sys.stderr)
    return rows


def plugin_sections(quick: bool, modules: tuple[str, ...] = ("tools.reproduce.bench", "tools.bench.cluster")) -> list[str]:
    """Returns the rows of benchmark modules with `markdown(quick) -> list[str]` (the batched engine, the cluster
    engine's overhead)."""
    rows: list[str] = []
    for module in modules:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError:
            continue
        rows += ["", *mod.markdown(quick)]
    return rows


def section_cli(markdown, description: str, argv: list[str] | None, quick_help: str = "fewer repetitions") -> int:
    """Returns 0 after printing the rows of a section module's `markdown(quick)` (its `python -m` command)."""
    ap = argparse.ArgumentParser(allow_abbrev=False, description=description)
    ap.add_argument("--quick", action="store_true", help=quick_help)
    print("\n".join(markdown(ap.parse_args(argv).quick)))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    args = ap.parse_args(argv)
    cpu = subprocess.run(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"], capture_output=True, text=True)
    rows = ["# Benchmarks", "", f"Produced by `{COMMAND}` on {time.strftime('%Y-%m-%d')}, "
            f"{cpu.stdout.strip() or platform.processor()}, Python {platform.python_version()}.",
            "These machines are shared and noisy: read the numbers as ratios within one run.", ""]
    rows += core_section(args.quick)
    rows += plugin_sections(args.quick, ("tools.bench.count", "tools.bench.versus"))
    rows += script_sections(args.quick)
    rows += plugin_sections(args.quick)
    text = "\n".join(rows) + "\n"
    if args.quick:
        print(text)
    else:
        Path(args.out).write_text(text)
        print(text)
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
