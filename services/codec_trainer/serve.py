"""The codec server: a Zenoh queryable on `dmpc/<swarm>/codec/<name>` that answers with the bundle.

    dmpc codec-server --swarm lab --mode peer --listen tcp/127.0.0.1:7448 --no-multicast-scouting

Every installed bundle (models/<name>/ with a manifest) is packed once at start (schemas.codec);
a query for `codec/<name>` gets that bundle, a query for `codec/*` gets one reply per codec, an
unknown name gets an error reply. The agents fetch their codec from here at start.
"""

from __future__ import annotations

import threading
from pathlib import Path

import zenoh

from schemas import keys
from schemas.codec import pack_bundle
from services.codec_trainer.config import ServeConfig
from services.settings import setup_logging, zenoh_config


def bundles(models: Path) -> dict[str, bytes]:
    """Returns {name: wire bytes} for every bundle folder with a manifest.json under `models`."""
    return {m.parent.name: pack_bundle(m.parent) for m in sorted(Path(models).glob("*/manifest.json"))}


class CodecServer:
    """Answers codec queries on one session from a fixed set of packed bundles."""

    def __init__(self, session: zenoh.Session, swarm: str, packed: dict[str, bytes], log=None):
        self.swarm, self.packed, self.log = swarm, packed, log
        self.queryable = session.declare_queryable(keys.codec_key(swarm, "*"), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        asked = query.key_expr
        hits = [n for n in self.packed if zenoh.KeyExpr(keys.codec_key(self.swarm, n)).intersects(asked)]
        if not hits:
            query.reply_err(zenoh.ZBytes(f"no codec matches {asked}".encode()))
            return
        for name in hits:
            query.reply(keys.codec_key(self.swarm, name), zenoh.ZBytes(self.packed[name]))
        if self.log:
            self.log.info("served %s to %s", ",".join(hits), asked)

    def close(self) -> None:
        """Returns nothing; undeclares the queryable."""
        self.queryable.undeclare()


def main(config: ServeConfig, stop: threading.Event | None = None) -> int:
    """Returns 0 after serving the installed bundles until `stop` is set (or Ctrl-C)."""
    from dmpc.onnx_codec import default_models_dir

    log = setup_logging(config, "codec-server")
    packed = bundles(config.models or default_models_dir())
    log.info("serving %s", ", ".join(f"{n} ({len(b)} B)" for n, b in packed.items()) or "nothing")
    with zenoh.open(zenoh_config(config)) as session:
        token = session.liveliness().declare_token(keys.alive_key(config.swarm, "codec-server", 0))
        server = CodecServer(session, config.swarm, packed, log)
        try:
            (stop or threading.Event()).wait()
        finally:
            server.close()
            token.undeclare()
    return 0
