"""The services' node base on a real Zenoh session: events, the one wait loop, the bound at the door.

    .venv/bin/python -m pytest tests/test_node.py -q
"""

import time

from services.common.node import Node, Presence, Received


class _Recorder(Node):
    def __init__(self, session, max_queued=100):
        super().__init__(session, max_queued)
        self.handled, self.dropped = [], []

    def handle(self, event):
        self.handled.append(event)

    def overflow(self, topic):
        self.dropped.append(topic)


def test_samples_become_events_that_wait_handles_until_done(session):
    node = _Recorder(session)
    node.subscribe("plan", "test/node/plan/*")
    for i in range(3):
        session.put(f"test/node/plan/{i}", bytes([i]))
    assert node.wait(time.monotonic() + 5.0, lambda: len(node.handled) == 3)
    assert node.handled == [Received("plan", f"test/node/plan/{i}", bytes([i])) for i in range(3)]
    started = time.monotonic()
    assert not node.wait(started + 0.2, lambda: False)  # nothing more: the deadline ends the wait
    assert time.monotonic() - started >= 0.19


def test_a_remote_only_subscription_does_not_see_its_own_session(session):
    node = _Recorder(session)
    node.subscribe("own", "test/node/own", remote_only=True)
    node.subscribe("any", "test/node/own")
    session.put("test/node/own", b"x")
    assert node.wait(time.monotonic() + 5.0, lambda: bool(node.handled))
    node.wait(time.monotonic() + 0.2)
    assert [e.topic for e in node.handled] == ["any"]


def test_a_flood_is_dropped_at_the_door_and_counted(session):
    node = _Recorder(session, max_queued=3)
    node.subscribe("plan", "test/node/flood")
    for _ in range(10):  # nobody drains meanwhile
        session.put("test/node/flood", b"x")
    deadline = time.monotonic() + 5.0
    while node.events.qsize() + len(node.dropped) < 10 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node.events.qsize() == 3 and node.dropped == ["plan"] * 7
    node.drain()
    assert len(node.handled) == 3


def test_liveliness_tokens_become_presence_events(session):
    node = _Recorder(session)
    node.watch_alive("dmpc/test-node/alive/**")
    token = session.liveliness().declare_token("dmpc/test-node/alive/agent/2")
    assert node.wait(time.monotonic() + 5.0, lambda: bool(node.handled))
    token.undeclare()
    assert node.wait(time.monotonic() + 5.0, lambda: len(node.handled) == 2)
    assert node.handled == [Presence("agent", "2", True), Presence("agent", "2", False)]
