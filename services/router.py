"""A Zenoh router in a Python process (what `dmpc swarm` starts when no zenohd is around).

    python -m services.router --listen tcp/127.0.0.1:7447

Runs until SIGTERM or Ctrl-C. Multicast scouting is off unless --multicast-scouting is given.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh


def main(argv: list[str] | None = None) -> int:
    """Runs the router; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m services.router", description="Zenoh router for a local swarm")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoints, comma-separated")
    p.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting")
    args = p.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([e for e in args.listen.split(",") if e]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(args.multicast_scouting))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(conf):
        print(f"router listening on {args.listen}", file=sys.stderr, flush=True)
        try:
            stop.wait()
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
