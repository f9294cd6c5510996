"""Container health checks: exit 0 when a service is up, 1 otherwise (compose.yaml's `healthcheck`).

    dmpc health metrics                                   # the Prometheus endpoint on DMPC_METRICS_PORT answers
    dmpc health zenoh --connect tcp/127.0.0.1:7447        # a Zenoh router accepts a client session there
    dmpc health zenoh --connect tcp/router:7447 --alive codec-server   # ... and a codec server's token is visible

One line on stderr says what failed. The images have no curl or wget, and the Python router has no
REST plugin, so every check is this command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.request
from pathlib import Path


def metrics_up(port: int, timeout_s: float) -> str | None:
    """Returns None when http://127.0.0.1:<port>/metrics answers 200, else why not."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=timeout_s) as reply:
            return None if reply.status == 200 else f"HTTP {reply.status}"
    except OSError as err:
        return f"metrics endpoint on port {port}: {err}"


def zenoh_up(connect: list[str], swarm: str, alive: str | None, timeout_s: float, zenoh_config: str | None = None) -> str | None:
    """Returns None when a client session opens on `connect` (and, with `alive`, a token alive/<alive>/* of
    the swarm is visible), else why not."""
    import zenoh

    from schemas import keys
    from services.common.settings import client_config

    if zenoh_config:  # the service's own credentials (secured swarm)
        from services.common.settings import SettingsError, load_zenoh_config

        try:
            conf = load_zenoh_config(Path(zenoh_config))
        except SettingsError as err:
            return str(err)
    else:
        conf = client_config(connect[0])
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    try:
        with zenoh.open(conf) as session:
            if alive is None:
                return None
            key = keys.alive_key(swarm, alive, "*")
            replies = session.liveliness().get(key, timeout=timeout_s)
            return None if any(reply.ok is not None for reply in replies) else f"no liveliness token on {key}"
    except zenoh.ZError as err:
        return f"zenoh: {err}".splitlines()[0]


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc health`."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="dmpc health", description="exit 0 when a service is up")
    sub = p.add_subparsers(dest="what", required=True)
    m = sub.add_parser("metrics", allow_abbrev=False, help="the service's Prometheus endpoint answers")
    m.add_argument("--port", type=int, default=int(os.environ.get("DMPC_METRICS_PORT", "9100")),
                   help="the service's Prometheus port (default DMPC_METRICS_PORT, else 9100)")
    z = sub.add_parser("zenoh", allow_abbrev=False, help="a Zenoh router answers (and, with --alive, a service is alive on it)")
    z.add_argument("--connect", default=os.environ.get("DMPC_CONNECT", "tcp/127.0.0.1:7447"),
                   help="endpoints, comma-separated (default DMPC_CONNECT)")
    z.add_argument("--swarm", default=os.environ.get("DMPC_SWARM", "default"), help="swarm name (default DMPC_SWARM)")
    z.add_argument("--alive", default=None, help="role whose liveliness token must be visible, e.g. codec-server")
    z.add_argument("--zenoh-config", default=os.environ.get("DMPC_ZENOH_CONFIG"),
                   help="Zenoh client config with credentials (default DMPC_ZENOH_CONFIG)")
    for q in (m, z):
        q.add_argument("--timeout-s", type=float, default=2.0, help="seconds to wait for an answer")
    return p


def main(argv: list[str] | None = None) -> int:
    """Returns the exit code of `dmpc health`."""
    args = parser().parse_args(argv)
    if args.what == "metrics":
        problem = metrics_up(args.port, args.timeout_s)
    else:
        problem = zenoh_up([e for e in args.connect.split(",") if e], args.swarm, args.alive, args.timeout_s,
                           args.zenoh_config)
    if problem:
        print(f"dmpc health: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
