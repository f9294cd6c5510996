"""The agent's fast paths equal the general code they shortcut (services/agent, schemas/wire, dmpc/exchange).

    .venv/bin/pytest tests/test_fast_paths.py

Each fast path exists for speed only (tools/bench/agent.py); these tests hold it to the same
results as the path it replaces, on random and hostile inputs.
"""

from __future__ import annotations

import math
import random

import msgpack
import numpy as np
import pytest

from dmpc.exchange import PlanBook
from schemas import wire
from schemas.messages import MAX_PAYLOAD_BYTES, Plan
from services.agent.inbox import Inbox
from tests.test_schemas import BAD

VALUES = [0, 1, -1, 63, 64, 10_000_000, 10_000_001, 999, 1000, 2, 7, True, False, 1.0, 7.0, -0.0, 2.5, math.nan,
          math.inf, -math.inf, "7", "plan", "none", "shred", "../etc", "a\n", "a" * 64, "a" * 65, "", "é", b"",
          b"\x00" * 40, b"\x00" * MAX_PAYLOAD_BYTES, b"\x00" * (MAX_PAYLOAD_BYTES + 1), None, [1], {"a": 1}, 1e300, 1.7e9]


def _outcome(decode, data: bytes):
    try:
        fields = decode(data)
    except wire.WireError as err:
        return "refused", type(err).__name__
    values = tuple(getattr(fields, name) for name in wire.PlanFields._fields)
    return "accepted", values, tuple(type(v) for v in values)


def _cases(count: int) -> list[bytes]:
    rng = random.Random(0)
    good = [wire.SCHEMA_VERSION, "plan", 1, 7, 2, "shred", b"\x00" * 40, False, 1.7e9]
    cases = [wire.encode(Plan(agent=1, t=7, p=2, codec="none", payload=b"x" * 40, sent_s=1.0)), *BAD.values()]
    for _ in range(count):
        items = list(good)
        for _ in range(rng.randint(1, 3)):
            items[rng.randrange(len(items))] = rng.choice(VALUES)
        if rng.random() < 0.05:
            items = items[: rng.randint(0, 9)]
        if rng.random() < 0.05:
            items.append(rng.choice(VALUES))
        cases.append(msgpack.packb(items, use_bin_type=rng.random() < 0.9))
    return cases


def test_decode_plan_accepts_and_refuses_exactly_what_the_model_does():
    cases = _cases(5000)
    fast = [_outcome(wire.decode_plan, c) for c in cases]
    slow = [_outcome(lambda d: wire.decode(d, Plan), c) for c in cases]
    diffs = [(msgpack.unpackb(c, raw=False) if len(c) < 200 else len(c), a, b)
             for c, a, b in zip(cases, fast, slow, strict=True) if a != b]
    assert not diffs, diffs[:3]
    accepted = sum(a[0] == "accepted" for a in fast)
    assert 50 < accepted < len(cases) - 50, "the cases must exercise both answers"


def test_encode_plan_writes_the_bytes_of_the_model():
    rng = np.random.default_rng(1)
    for _ in range(50):
        plan = Plan(agent=int(rng.integers(64)), t=int(rng.integers(10**6)), p=int(rng.integers(1000)), codec="shred",
                    payload=rng.bytes(int(rng.integers(0, 80))), republish=bool(rng.integers(2)), sent_s=float(rng.random()))
        fields = wire.PlanFields(*(getattr(plan, name) for name in wire.PlanFields._fields))
        assert wire.encode_plan(fields) == wire.encode(plan)
        assert wire.decode_plan(wire.encode_plan(fields)) == fields


def test_put_one_equals_put_with_a_one_entry_mask():
    rng = np.random.default_rng(2)
    a, b = PlanBook((3, 4), 5), PlanBook((3, 4), 5)
    for _ in range(3000):
        index = (int(rng.integers(3)), int(rng.integers(4)))
        plan, t, p = rng.normal(size=(5, 2)), int(rng.integers(0, 6)), int(rng.integers(0, 3))
        mask = np.zeros((3, 4), dtype=bool)
        mask[index] = True
        a.put(mask, plan, t, p)
        b.put_one(index, plan, t, p)
    assert np.array_equal(a.plans, b.plans) and np.array_equal(a.t, b.t) and np.array_equal(a.p, b.p)


@pytest.mark.parametrize("seed", range(20))
def test_inbox_close_returns_the_books_best_information(seed):
    rng = np.random.default_rng(seed)
    inbox = Inbox(1, 4, 6)
    for t in range(int(rng.integers(1, 5))):
        for p in range(3):
            for peer in (0, 2, 3):
                if rng.random() < 0.7:
                    when = (t, p) if rng.random() < 0.8 else (t, min(p + 1, 2))
                    inbox.offer(peer, *when, rng.normal(size=(6, 2)))
            got = inbox.close(t, p)
            want = inbox.book.best(t)
            held = inbox.book.held()
            assert sorted(got) == [j for j in range(4) if held[j]]
            for j, plan in got.items():
                assert np.array_equal(plan, want[j])
