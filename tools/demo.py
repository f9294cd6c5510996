"""`make demo`: a 4-robot formation, run as a local swarm of processes, with its plots.

    python -m tools.demo             # realtime swarm, SHRED codec if shipped, else `none`
    python -m tools.demo --in-process

The swarm (router, simulator, 4 agents, metrics) runs on loopback; no Docker, no servers to
install. `--in-process` runs the same agents with `dmpc simulate` instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from commands.cli import main as dmpc
from dmpc.codec import CodecError, make_codec
from services.common.environment import configure_core


def default_codec() -> str:
    try:
        make_codec("shred")
        return "shred"
    except CodecError:
        return "none"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--in-process", action="store_true", help="run `dmpc simulate` instead of the swarm")
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--duration-s", default="60", help="simulated seconds of the run")
    args = ap.parse_args(argv)
    codec = default_codec()
    out = Path(args.out)
    flags = ["--agents", "4", "--horizon", "20", "--duration-s", args.duration_s, "--codec", codec, "--seed", "3",
             "--out", str(out)]
    swarm = not args.in_process
    if swarm:
        try:
            import commands.swarm  # noqa: F401
        except ModuleNotFoundError:
            print("demo: the swarm launcher is not there yet; running in-process", file=sys.stderr)
            swarm = False
    rc = dmpc(["swarm", "--timing", "realtime", *flags] if swarm else ["simulate", "--plot", *flags])
    if rc:
        return rc
    if swarm:
        dmpc(["plot", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    print(f"\ndemo: {summary['agents']} robots, codec {summary['codec']}, final value function "
          f"{summary['final_cost']:.2e}, y-error {summary['final_y_error']:.1e} m, info received "
          f"{summary['info_received']:.1%}", file=sys.stderr)
    print(f"demo: run folder {out}/ (summary.json, trajectory.csv); plot {out / 'run.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
