"""A Zenoh router in a Python process: what `dmpc swarm` starts, and the router of the offline compose swarm.

    dmpc router --listen tcp/127.0.0.1:7447
    dmpc router --zenoh-config deploy/zenoh/router.json5   # any Zenoh option, from Zenoh's own config format

Runs until SIGTERM or Ctrl-C. Multicast scouting is off unless --multicast-scouting is given or the
config file turns it on. zenohd's plugins (REST, storage) do not exist in a Python router; a
`plugins` section in the file is ignored.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

import zenoh

from services.settings import SettingsError, load_zenoh_config


def router_config(config: Path | None, listen: list[str], multicast_scouting: bool) -> zenoh.Config:
    """Returns the router's Zenoh configuration: the file's (if any), in router mode, with the given listen endpoints."""
    if config is not None:
        try:
            conf = load_zenoh_config(config)
        except SettingsError as err:
            raise SystemExit(f"dmpc router: {err}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    conf.insert_json5("mode", '"router"')
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif config is None:
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:7447"]')
    if multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "true")
    return conf


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc router`."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="dmpc router", description="Zenoh router for a swarm")
    env = os.environ.get("DMPC_ZENOH_CONFIG")
    p.add_argument("-c", "--zenoh-config", "--config", dest="config", type=Path, default=Path(env) if env else None,
                   help="Zenoh config file (JSON5), e.g. deploy/zenoh/router.json5 or the router.json5 of "
                        "`dmpc secure init` (default DMPC_ZENOH_CONFIG; -c as zenohd spells it)")
    p.add_argument("--listen", default="", help="endpoints, comma-separated (default: the file's, else tcp/127.0.0.1:7447)")
    p.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting")
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the router; returns the exit code."""
    args = parser().parse_args(argv)
    zenoh.init_log_from_env_or("error")
    conf = router_config(args.config, [e for e in args.listen.split(",") if e], args.multicast_scouting)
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


if __name__ == "__main__":
    sys.exit(main())
