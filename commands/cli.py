"""The `dmpc` command: one entry point, a subcommand per job.

    dmpc simulate --agents 4 --horizon 20 --duration-s 60 --out runs/demo
    dmpc plot runs/demo

Subcommands that belong to a service live in that service (`services/<name>/main.py` has
`cli(argv) -> int`), the operator commands beside this module (commands/), `dmpc train` in training/ and
`dmpc reproduce` in tools/; this module only dispatches, so `dmpc agent` never imports torch.
Bad input exits with code 2 and one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from services.common.environment import configure_core
from services.common.errors import UsageError

# subcommand -> (module, function, one-line help); the module's function takes argv.
SERVICE_COMMANDS = {
    "agent": ("services.agent.main", "cli", "run one DMPC agent process on Zenoh"),
    "simulator": ("services.simulator.main", "cli", "run the plant simulator process on Zenoh"),
    "metrics": ("services.metrics.main", "cli", "run the metrics service (Prometheus, run records)"),
    "codec-server": ("services.codec_server.main", "cli", "serve codec bundles on Zenoh"),
    "codec-trainer": ("services.codec_trainer.main", "cli", "the live codec trainer: learns from the swarm's plans, publishes new codec versions"),  # noqa: E501
    "ros2-bridge": ("services.ros2_bridge.main", "cli", "mirror the swarm's poses and inputs onto ROS 2 topics (rmw_zenoh)"),
    "codecs": ("commands.codecs", "main", "list installed codecs"),
    "train": ("training.main", "train_cli", "record data, train and export codecs"),
    "router": ("services.router.main", "cli", "run a Zenoh router (a Python process; any Zenoh config file)"),
    "health": ("commands.health", "main", "exit 0 when a service is up (container health checks)"),
    "dashboard": ("commands.dashboard", "main", "check every Grafana dashboard query against a Prometheus"),
    "fleet": ("commands.fleet", "main", "start, check and stop the agents of a fleet file on their Docker hosts (Pis)"),
    "secure": ("commands.secure", "main", "write the credentials of a secured swarm (CA, certificates, Zenoh configs)"),
    "swarm": ("commands.swarm", "cli", "start a local multi-process swarm and run one scenario"),
    "reproduce": ("tools.reproduce.report", "cli", "reproduce the paper's tables and figures"),
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dmpc")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse prints usage + exits 2; we want one line
        raise UsageError(f"{self.prog}: {message}")


def parser() -> argparse.ArgumentParser:
    top = _Parser(allow_abbrev=False,
                  prog="dmpc", description="Distributed MPC of robot formations with learned communication codecs.")
    top.add_argument("--version", action="version", version=f"dmpc {_version()}")
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sim = sub.add_parser("simulate", allow_abbrev=False, help="run the closed loop in one process (agents, codec, channel, plant)")
    add_simulation_arguments(sim)
    sim.add_argument("--out", help="write summary.json and trajectory.csv into this folder")
    sim.add_argument("--plot", action="store_true", help="also draw the plots into --out")
    add_progress_arguments(sim)
    plot = sub.add_parser("plot", allow_abbrev=False, help="draw trajectories and value function of a run folder (PNG)")
    plot.add_argument("run_dir", help="a run folder of dmpc simulate or dmpc swarm")
    for name, (_, _, text) in SERVICE_COMMANDS.items():
        sub.add_parser(name, allow_abbrev=False, help=text, add_help=False)
    return top


def add_progress_arguments(p: argparse.ArgumentParser) -> None:
    """The --quiet / --progress flags (services.common.runs.add_progress_arguments)."""
    from services.common.runs import add_progress_arguments as add

    add(p)


def add_simulation_arguments(p: argparse.ArgumentParser, plants: tuple[str, ...] = ("kinematic", "dynamic")) -> None:
    """The scenario and controller flags shared by `simulate`, `swarm` and `reproduce` (`swarm` adds the ros2 plant)."""
    p.add_argument("--agents", type=int, default=2, help="number of robots N (>= 2)")
    p.add_argument("--horizon", type=int, default=20, help="prediction horizon H (steps of 0.25 s)")
    p.add_argument("--iterations", type=int, default=3, help="iterations per time step p_bar")
    p.add_argument("--duration-s", type=float, default=200.0, help="simulated time T_end in seconds")
    p.add_argument("--codec", default="none", help="codec name (see `dmpc codecs`)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed")
    p.add_argument("--family", default="random", choices=["random", "parking"],
                   help="scenario family: random (the paper's test tasks) or parking (its parallel-parking tasks)")
    p.add_argument("--plant", default="kinematic", choices=list(plants),
                   help="kinematic: the controller's own model; dynamic: wheel-speed limits and actuator lag"
                        + ("; ros2: robots on ROS 2 (DMPC_ROS_* settings, docs/ROS2.md)" if "ros2" in plants else ""))
    p.add_argument("--channel", default="ideal", help="ideal | medium[:rate=BIT_S,overhead=S,loss=P,jitter=S,queue=S]")
    p.add_argument("--policy", default=None, choices=["sender-exact", "consistent"],
                   help="what an agent uses for its own candidate under a lossy codec (default: the codec's)")
    p.add_argument("--direction", default="newton", choices=["newton", "gradient"],
                   help="descent direction of the own step (docs/CONVERGENCE.md)")
    p.add_argument("--combination", default="bold", choices=["bold", "safeguarded", "plain"],
                   help="convex-step rule (docs/CONVERGENCE.md)")
    p.add_argument("--models", default=None, help="folder of codec bundles (default: the shipped models/)")


def plot_into(run_dir: str | Path) -> list[str]:
    """Returns the PNGs drawn into a run folder (tools.plots: the front door is the one runtime module that
    reaches into the offline tools)."""
    from tools.plots import plot_run

    return [str(path) for path in plot_run(run_dir)]


def main(argv: list[str] | None = None) -> int:
    configure_core()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--version"]:
        print(f"dmpc {_version()}")
        return 0
    try:
        if argv and argv[0] in SERVICE_COMMANDS:
            module, function, _ = SERVICE_COMMANDS[argv[0]]
            return int(getattr(importlib.import_module(module), function)(argv[1:]) or 0)
        args = parser().parse_args(argv)
        if args.command == "simulate":
            from services.common.runs import run_simulation

            summary = run_simulation(args)
            if args.out and args.plot:
                summary["plots"] = plot_into(args.out)
            print(json.dumps(summary))
            return 0
        if args.command == "plot":
            for path in plot_into(args.run_dir):
                print(path)
            return 0
    except UsageError as err:
        print(str(err), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dmpc: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
