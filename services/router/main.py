"""A Zenoh router in a Python process: what `dmpc swarm` starts, and the router of the offline compose swarm.

    dmpc router --listen tcp/127.0.0.1:7447
    dmpc router --zenoh-config deploy/zenoh/router.json5   # any Zenoh option, from Zenoh's own config format

Runs until SIGTERM or Ctrl-C. Multicast scouting is off unless --multicast-scouting is given or the
config file turns it on. zenohd's plugins (REST, storage) do not exist in a Python router; a
`plugins` section in the file is ignored.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh

from services.router.config import parser, router_config


def main(conf: zenoh.Config) -> int:
    """Runs the router with this configuration until SIGTERM or Ctrl-C; returns the exit code."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(conf):
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        print(f"router listening on {','.join(endpoints) if isinstance(endpoints, list) else endpoints}",
              file=sys.stderr, flush=True)
        try:
            stop.wait()
        except KeyboardInterrupt:
            pass
    return 0


def cli(argv: list[str] | None = None) -> int:
    """`dmpc router ...`: returns the exit code."""
    args = parser().parse_args(argv)
    zenoh.init_log_from_env_or("error")
    return main(router_config(args.config, [e for e in args.listen.split(",") if e], args.multicast_scouting))


if __name__ == "__main__":
    sys.exit(cli())
