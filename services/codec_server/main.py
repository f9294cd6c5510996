"""The codec server: Zenoh queryables that answer with codec bundles, every version of them.

    dmpc codec-server --swarm lab --mode peer --listen tcp/127.0.0.1:7448 --no-multicast-scouting
    python -m services.codec_server --help

`codec/<name>` is answered with the latest version of the bundle, `codec/<name>@<v>` with version v
(services/codec_server/store.py: the shipped models/ are version 1), `codec/*` with one reply per
codec (its latest), an unknown name with an error reply. `codec-version/<name>` answers (and, when a
version is added, and once at start, announces) the latest version as a CodecVersion message; agents
fetch a newer one at their next run boundary. With `--versions DIR` the server stores uploads on `codec-upload/<name>`
(the live trainer's new versions) once checked: the next version number, files matching the manifest,
the swarm's signature when `--codec-public-key` is set, finite output on probe plans. A refused upload
is counted (`dmpc_codec_uploads_total{result}`) and logged, and nothing is stored.
"""

from __future__ import annotations

import signal
import threading
import time

import zenoh
from prometheus_client import Counter, Gauge

from schemas import keys, wire
from schemas.codec import MAX_BUNDLE_BYTES, BundleError
from services.codec_server.config import CodecServerConfig
from services.codec_server.store import CodecStore
from services.common.node import Event, Node, Received
from services.common.settings import run_cli, service_session

UPLOADS = Counter("dmpc_codec_uploads_total", "Codec versions uploaded to the codec server, by result",
                  ["swarm", "codec", "result"])
LATEST = Gauge("dmpc_codec_latest_version", "Latest version of each codec the server answers with", ["swarm", "codec"])
MAX_UPLOADS_QUEUED = 8  # bundles are up to 16 MB each: a flood is dropped at the door


class CodecServer(Node):
    """Answers codec queries on one session from a CodecStore, and stores checked uploads when it may."""

    def __init__(self, session: zenoh.Session, swarm: str, store: CodecStore, log=None,
                 public_key: bytes | None = None):
        super().__init__(session, max_queued=MAX_UPLOADS_QUEUED)
        self.swarm, self.store, self.log, self.public_key = swarm, store, log, public_key
        if store.versions_dir is not None:  # first: once a queryable answers, uploads are heard too
            self.subscribe("upload", keys.codec_upload_key(swarm, "*"), max_bytes=MAX_BUNDLE_BYTES)
        self.queryables = [session.declare_queryable(keys.codec_version_key(swarm, "*"), self._on_version_query),
                           session.declare_queryable(keys.codec_key(swarm, "*"), self._on_bundle_query)]
        for name in store.names():
            LATEST.labels(swarm, name).set(store.latest(name))

    def announce_all(self) -> None:
        """Returns nothing; announces the latest version of every codec (at start: a trainer whose upload came while
        no server listened learns that this one lacks it and puts it again)."""
        for name in self.store.names():
            self.session.put(keys.codec_version_key(self.swarm, name), wire.encode(self.store.announcement(name)))

    def _hits(self, asked: zenoh.KeyExpr) -> list[tuple[str, int | None]]:
        """Returns (name, version or None for the latest) of every bundle a query asks for."""
        hits: list[tuple[str, int | None]] = [(n, None) for n in self.store.names()
                                              if zenoh.KeyExpr(keys.codec_key(self.swarm, n)).intersects(asked)]
        if "@" in str(asked):  # versions only when asked for by number: `codec/*` means the latest of each
            hits += [(n, v) for n in self.store.names() for v in self.store.versions(n)
                     if zenoh.KeyExpr(keys.codec_key(self.swarm, n, v)).intersects(asked)]
        return hits

    def _on_bundle_query(self, query: zenoh.Query) -> None:
        asked = query.key_expr
        hits = self._hits(asked)
        if not hits:
            query.reply_err(zenoh.ZBytes(f"no codec matches {asked}".encode()))
            return
        for name, version in hits:
            query.reply(keys.codec_key(self.swarm, name, version), zenoh.ZBytes(self.store.packed(name, version)))
        if self.log:
            self.log.info("served %s to %s", ",".join(n if v is None else f"{n}@{v}" for n, v in hits), asked)

    def _on_version_query(self, query: zenoh.Query) -> None:
        for name in self.store.names():
            key = keys.codec_version_key(self.swarm, name)
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, wire.encode(self.store.announcement(name)))

    def overflow(self, topic: str) -> None:
        UPLOADS.labels(self.swarm, "?", "dropped").inc()

    def handle(self, event: Event) -> None:
        if not isinstance(event, Received) or event.topic != "upload":
            return
        name = keys.last_segment(event.key)
        try:
            announced = self.store.add(event.payload, self.public_key)
        except BundleError as err:
            UPLOADS.labels(self.swarm, name if name in self.store.names() else "?", "refused").inc()
            if self.log:
                self.log.warning("upload on %s refused: %s", event.key, err)
            return
        UPLOADS.labels(self.swarm, announced.name, "stored").inc()
        LATEST.labels(self.swarm, announced.name).set(announced.version)
        self.session.put(keys.codec_version_key(self.swarm, announced.name), wire.encode(announced))
        if self.log:
            self.log.info("stored and announced %s@%d", announced.name, announced.version)

    def close(self) -> None:
        """Returns nothing; undeclares the queryables and subscriptions."""
        for q in self.queryables:
            q.undeclare()
        for s in self.subscribers:
            s.undeclare()


def main(config: CodecServerConfig, stop: threading.Event | None = None) -> int:
    """Returns 0 after serving the codec versions until `stop` is set (or Ctrl-C)."""
    from dmpc.onnx_codec import default_models_dir

    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with service_session(config, "codec-server") as (session, log):
        store = CodecStore(config.models or default_models_dir(), config.versions)
        log.info("serving %s", ", ".join(f"{r['name']} v{r['versions']}" for r in store.table()) or "nothing")
        public_key = config.codec_public_key.read_bytes() if config.codec_public_key else None
        if store.versions_dir is not None and public_key is None:
            log.warning("uploads are stored without a signature check (no --codec-public-key)")
        token = session.liveliness().declare_token(keys.alive_key(config.swarm, "codec-server", 0))
        server = CodecServer(session, config.swarm, store, log, public_key)
        server.announce_all()
        try:
            while not stop.is_set():
                server.wait(time.monotonic() + 0.2, stop.is_set)
        finally:
            server.close()
            token.undeclare()
    return 0


def cli(argv: list[str] | None = None) -> int:
    """`dmpc codec-server ...`: serves bundles until interrupted; returns the exit code."""
    return run_cli(CodecServerConfig, main, argv, "dmpc codec-server")
