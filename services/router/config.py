"""Settings of the router process: its flags (or DMPC_ZENOH_CONFIG) and the Zenoh configuration they give.

    dmpc router --help

The router is no `ConnectionSettings` service: it opens no session as an identity of the policy, and any Zenoh
option comes from Zenoh's own config file (`--zenoh-config`), as zenohd reads it.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import zenoh

from services.common.settings import SettingsError, load_zenoh_config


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
