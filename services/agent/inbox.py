"""What one agent holds of its peers' plans in a run, and how each plan arrived (in time, late, stale).

    python -m pytest tests/test_swarm.py -k inbox

Pure bookkeeping, no transport: the agent process offers every valid plan it receives and, at the
end of each iteration, `close` returns the best information available for the convex step: the
plan of this iteration, else one of a later iteration, else the last one it has (shifted to now by
`PlanBook.best`), the book `dmpc simulate` keeps (dmpc.exchange).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from dmpc.agent import shift_plans
from dmpc.exchange import PlanBook

OUTCOMES = ("in_time", "late", "stale", "invalid")
MAX_PENDING = 64  # iterations buffered ahead of the current one


class Inbox:
    """Plans of the peers of agent `index` in a formation of `agents`, with counts per (peer, outcome)."""

    def __init__(self, index: int, agents: int, horizon: int):
        self.index, self.agents = index, agents
        self._peers = [j for j in range(agents) if j != index]
        self.book = PlanBook((agents,), horizon)  # [sender]
        self.pending: dict[tuple[int, int], dict[int, np.ndarray]] = {}  # (t, p) -> peer -> plan
        self.seen: set[tuple[int, int, int]] = set()  # (peer, t, p) already offered
        self.closed = (-1, -1)  # the last iteration (t, p) closed
        self.expected = 0
        self.counts: Counter[tuple[int | str, str]] = Counter()  # (peer, outcome) -> plans

    def peers(self) -> list[int]:
        return list(self._peers)

    def offer(self, peer: int, t: int, p: int, plan: np.ndarray) -> str:
        """Takes a valid plan of `peer`; returns its outcome now: `pending` (counted when used), `late` or `stale`."""
        if (peer, t, p) in self.seen or t < self.closed[0] - 1:
            return self._count(peer, "stale")
        # More than a step ahead: no honest agent is there yet. (Before the first close any step goes:
        # an agent that joins a run late anchors at the first iteration it closes.)
        if (self.closed[0] >= 0 and t > self.closed[0] + 1) or ((t, p) > self.closed and len(self.pending) >= MAX_PENDING):
            return self._count(peer, "invalid")
        self.seen.add((peer, t, p))
        if (t, p) > self.closed:
            self.pending.setdefault((t, p), {})[peer] = plan
            return "pending"
        self._put(peer, t, p, plan)
        return self._count(peer, "late")

    def invalid(self, peer: int | str) -> str:
        """Counts a message that failed validation (peer: its id, or `unknown`)."""
        return self._count(peer, "invalid")

    def _count(self, peer: int | str, outcome: str) -> str:
        self.counts[(peer, outcome)] += 1
        return outcome

    def missing(self, t: int, p: int, peers: list[int] | None = None) -> list[int]:
        """Returns the peers (of `peers`, default all) whose plan of iteration (t, p) has not arrived."""
        have = self.pending.get((t, p), {})
        return [j for j in (self._peers if peers is None else peers) if j not in have]

    def close(self, t: int, p: int) -> dict[int, np.ndarray]:
        """Ends iteration (t, p): returns the best plan of every peer for step t (the own block excluded)."""
        this = self.pending.get((t, p), {})
        later = sorted(k for k in self.pending if k > (t, p))
        for peer in self._peers:
            if peer in this:
                self._count(peer, "in_time")
                self._put(peer, t, p, this[peer])
                continue
            for key in later:
                if peer in self.pending[key]:
                    self._put(peer, *key, self.pending[key][peer])
                    break
        self.expected += len(self._peers)
        new_step, self.closed = t != self.closed[0], (t, p)
        for key in [k for k in self.pending if k <= (t, p)]:
            for peer in self.pending.pop(key):
                if key < (t, p):  # an iteration this agent skipped: it arrived but was never used in time
                    self._count(peer, "late")
        for key in [k for k in self.pending if k[0] > t + 1]:  # offered before anchoring, too far ahead
            for peer in self.pending.pop(key):
                self._count(peer, "invalid")
        if new_step:  # older entries are stale by their step alone (`offer`); forget them once per step
            self.seen = {s for s in self.seen if s[1] >= t - 1}
        # PlanBook.best(t), for the senders held only: plain ints, one shift where a plan is of an older step
        plans = self.book.plans
        return {j: plans[j] if held == t else shift_plans(plans[j], t - held)
                for j, held in enumerate(self.book.t.tolist()) if held >= 0}

    def _put(self, peer: int, t: int, p: int, plan: np.ndarray) -> None:
        self.book.put_one(peer, plan, t, p)

    def total(self, outcome: str) -> int:
        return sum(n for (_, o), n in self.counts.items() if o == outcome)

    def info_received(self) -> float:
        """Returns plans used in time / plans expected (1 before the first iteration)."""
        return self.total("in_time") / self.expected if self.expected else 1.0
