"""The shared base of the long-running services: Zenoh callbacks queue typed events, one wait loop handles them.

    python -m services.agent --help      # the agent is a Node; so are the simulator and metrics services

Zenoh calls subscriber callbacks on its own threads. A callback here does one thing: it copies the
sample's key and payload into an event and puts it on a queue (a C-level `SimpleQueue`, bounded by a
count, so a flood is dropped at the door and counted). Everything else (decoding, validation, the
service's state) happens on the main thread, in `wait`, which handles events until the caller's
condition holds or a deadline passes. No handler runs inside another one.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from schemas import keys
from schemas.wire import MAX_MESSAGE_BYTES

MAX_QUEUED = 10_000  # events waiting for the main thread; beyond that a flood is dropped at the door


class TooLarge(bytes):
    """The payload of a sample over its subscription's limit: empty, but as long as the sample was, so that the
    decoder's size check (schemas.wire, schemas.codec) refuses it with its usual error."""

    def __new__(cls, size: int):
        obj = super().__new__(cls)
        obj.size = size
        return obj

    def __len__(self) -> int:
        return self.size


@dataclass(frozen=True, slots=True)
class Received:
    """A sample on a subscribed key expression; `topic` is the name it was subscribed under."""

    topic: str
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Presence:
    """A liveliness token of `role` (agent, simulator, ...) number `ident` appeared (alive) or went away."""

    role: str
    ident: str
    alive: bool


Event = Received | Presence


class Node:
    """Subscriptions whose samples become events, and the one loop that handles them on the main thread.

    Subclasses implement `handle(event)`; `overflow(topic)` is called (on a Zenoh thread) for each
    event dropped because MAX_QUEUED are waiting.
    """

    def __init__(self, session: zenoh.Session, max_queued: int = MAX_QUEUED):
        self.session = session
        self.events: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self.max_queued = max_queued
        self.subscribers: list = []

    def subscribe(self, topic: str, key_expr: str, remote_only: bool = False, max_bytes: int = MAX_MESSAGE_BYTES) -> None:
        """Queues every sample on key_expr as Received(topic, ...); remote_only: not this session's own puts. A sample
        over max_bytes (default: the wire's limit, which decoding refuses anyway) is queued as its size alone
        (`TooLarge`), never copied, so its handler counts and drops it as before (issue 28: bursts of 1 MB puts from a
        valid identity left lasting RSS steps of 17 to 47 MB in every service)."""
        def callback(sample: zenoh.Sample) -> None:
            size = len(sample.payload)
            payload = TooLarge(size) if size > max_bytes else sample.payload.to_bytes()
            self._put(Received(topic, str(sample.key_expr), payload), topic)

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self.subscribers.append(self.session.declare_subscriber(key_expr, callback, allowed_origin=origin))

    def watch_alive(self, key_expr: str) -> None:
        """Queues Presence events of the liveliness tokens on key_expr (those alive now first); never dropped."""
        def callback(sample: zenoh.Sample) -> None:
            role_id = keys.alive_of(str(sample.key_expr))
            if role_id:
                self.events.put(Presence(role_id[0], role_id[1], sample.kind == zenoh.SampleKind.PUT))

        self.subscribers.append(self.session.liveliness().declare_subscriber(key_expr, callback, history=True))

    def _put(self, event: Event, topic: str) -> None:
        if self.events.qsize() >= self.max_queued:
            self.overflow(topic)
            return
        self.events.put(event)

    def overflow(self, topic: str) -> None:
        """Called for an event dropped at the door (override to count it)."""

    def handle(self, event: Event) -> None:
        raise NotImplementedError

    def wait(self, until: float, done: Callable[[], bool] = lambda: False) -> bool:
        """Handles events until done() holds (returns True) or the monotonic time `until` passes (returns done())."""
        while not done():
            timeout = until - time.monotonic()
            if timeout <= 0:
                return done()
            try:
                event = self.events.get(timeout=timeout)
            except queue.Empty:
                return done()
            self.handle(event)
            self.drain()
        return True

    def drain(self) -> None:
        """Handles every event already queued, without waiting."""
        events = self.events
        while not events.empty():  # only this thread takes events: one seen here is still there to get
            self.handle(events.get_nowait())
