"""Best information: what each agent holds of its peers' plans, and one iteration's exchange of them.

    python -m pytest tests/test_closed_loop.py -k plan_book

`PlanBook` is the receivers' store (the newest plan of each sender and the iteration it was meant
for; a plan made for an earlier step is shifted to now, as every warm start is). `Exchange` is one
iteration of S scenarios' messages: codec round trip, channel, outcome counts, book, and the
candidates each agent's convex step gets. `dmpc simulate` (S = 1) and dmpc.batch (S scenarios)
run it; the swarm's agents fill the same `PlanBook` from Zenoh (services/agent/inbox.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmpc.agent import shift_plans
from dmpc.channel import IdealChannel
from dmpc.codec import Codec, CodecError


class PlanBook:
    """Plans held by receivers of any leading shape (..., senders): plan (H, 2), meant for iteration (t, p)."""

    def __init__(self, shape: tuple[int, ...], horizon: int):
        self.plans = np.zeros((*shape, horizon, 2))
        self.t = np.full(shape, -1)  # -1: nothing held
        self.p = np.zeros(shape, dtype=int)

    def put(self, mask: np.ndarray, plans: np.ndarray, t: int, p: int) -> None:
        """Stores plans (broadcast to (..., H, 2)) of iteration (t, p) where mask holds and nothing newer is held."""
        mask = mask & ((t > self.t) | ((t == self.t) & (p >= self.p)))
        if mask.any():  # in place: only the entries taken are written
            self.plans[mask] = np.broadcast_to(plans, self.plans.shape)[mask]
            self.t[mask] = t
            self.p[mask] = p

    def put_one(self, index: int | tuple[int, ...], plan: np.ndarray, t: int, p: int) -> None:
        """`put` with a mask of the one entry `index` (a receiver's inbox gets one sender's plan at a time):
        the same result without building a mask and indexing the book with it."""
        held_t = self.t[index]
        if t > held_t or (t == held_t and p >= self.p[index]):
            self.plans[index] = plan
            self.t[index] = t
            self.p[index] = p

    def held(self) -> np.ndarray:
        return self.t >= 0

    def best(self, t: int) -> np.ndarray:
        """Returns every held plan for step t: the newest, shifted to t if it was made for an earlier step."""
        return shift_plans(self.plans, np.where(self.held(), t - self.t, 0))


@dataclass
class Outcomes:
    """Counts of plans per receiver, by outcome (the same names as the swarm's metrics)."""

    expected: np.ndarray  # (N,)
    in_time: np.ndarray
    late: np.ndarray
    invalid: np.ndarray
    republished: int = 0
    dropped: int = 0

    @classmethod
    def zeros(cls, n: int) -> Outcomes:
        return cls(*(np.zeros(n, dtype=int) for _ in range(4)))

    def info_received(self) -> np.ndarray:
        return np.where(self.expected > 0, self.in_time / np.maximum(self.expected, 1), 1.0)


class Exchange:
    """Codec, channel and plan books of S scenarios of N agents: one call is one iteration's messages.

    A plan is encoded and decoded as one message (or all of an iteration's in one call, see
    `codec_batch`), offered to every other agent through the scenario's channel, counted in time,
    late (usable from the next iteration on) or invalid, and kept in the receiver's `PlanBook`.
    """

    def __init__(self, s: int, n: int, horizon: int, codec: Codec, channels: list, policy: str, size: int,
                 budget_s: float, codec_batch: bool | None):
        self.s, self.n, self.h = s, n, horizon
        self.codec, self.channels, self.policy, self.size = codec, channels, policy, size
        self.budget_s, self.codec_batch = budget_s, codec_batch
        self.ideal = all(type(c) is IdealChannel for c in channels)
        self.book = PlanBook((s, n, n), horizon)  # [scenario, receiver, sender]
        self.late = np.zeros((s, n, n), dtype=bool)  # arrived after the deadline of the last iteration
        self.late_plans = np.zeros((s, n, horizon, 2))
        self.late_t, self.late_p = 0, 0
        self.offdiag = ~np.eye(n, dtype=bool)
        self.outcomes = [Outcomes.zeros(n) for _ in range(s)]

    def codec_roundtrip(self, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns (rebuilt plans (K, H, 2), valid (K,)) for plans (K, H, 2), as if sent one message each.

        codec_batch: one call for all (True), one message at a time (False), or None: batch if the
        first batched round trip equals the one-at-a-time one bit for bit (it does for the numpy
        codecs and, measured, for SHRED; onnxruntime float32 kernels may round differently with the
        batch size)."""
        if self.codec_batch is False:
            return self._one_by_one(plans)
        try:
            rebuilt = np.array(self.codec.decode(self.codec.encode(plans), self.h), dtype=float)
        except CodecError:  # find which message is invalid, one at a time
            return self._one_by_one(plans)
        if self.codec_batch is None:
            alone = self._one_by_one(plans)
            self.codec_batch = bool(alone[1].all() and np.array_equal(alone[0].view(np.int64), rebuilt.view(np.int64)))
            return alone
        return rebuilt, np.ones(len(plans), dtype=bool)

    def _one_by_one(self, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = len(plans)
        rebuilt, valid = np.zeros((k, self.h, 2)), np.zeros(k, dtype=bool)
        for j, plan in enumerate(plans):
            try:
                rebuilt[j] = self.codec.decode(self.codec.encode(plan[None]), self.h)[0]
                valid[j] = True
            except CodecError:
                pass
        return rebuilt, valid

    def deliver(self, t: int, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Returns in_time, late (S, N, N) [scenario, receiver, sender] of this iteration's plans."""
        s, n = self.s, self.n
        if self.ideal:
            return np.broadcast_to(self.offdiag, (s, n, n)), np.zeros((s, n, n), dtype=bool)
        in_time, late = np.zeros((s, n, n), dtype=bool), np.zeros((s, n, n), dtype=bool)
        for k, channel in enumerate(self.channels):
            d = channel.deliver(t, p, [self.size] * n, self.budget_s)
            in_time[k], late[k] = d.in_time, d.late
            self.outcomes[k].republished += d.republished
            self.outcomes[k].dropped += d.dropped
        return in_time, late

    def __call__(self, t: int, p: int, proposals: np.ndarray, views: np.ndarray) -> np.ndarray:
        """Returns each agent's candidates (S, N, N, H, 2) [scenario, holder, block] for its convex step, given
        the proposals (S, N, H, 2) and the views (S, N, N, H, 2) (a peer never heard of keeps its block)."""
        s, n, h = self.s, self.n, self.h
        rebuilt, valid = self.codec_roundtrip(proposals.reshape(s * n, h, 2))
        rebuilt, valid = rebuilt.reshape(s, n, h, 2), valid.reshape(s, n)
        in_time, late = self.deliver(t, p)
        if self.late.any():  # last iteration's late plans first
            self.book.put(self.late, self.late_plans[:, None], self.late_t, self.late_p)
        arrived = (in_time | late) & self.offdiag
        ok = valid[:, None, :]
        now_in_time = arrived & in_time & ok
        now_late = arrived & ~in_time & ok
        for k, out in enumerate(self.outcomes):
            out.expected += n - 1
            out.invalid += (arrived[k] & ~ok[k]).sum(axis=1)
            out.in_time += now_in_time[k].sum(axis=1)
            out.late += now_late[k].sum(axis=1)
        self.book.put(now_in_time, rebuilt[:, None], t, p)
        self.late = now_late
        if now_late.any():
            self.late_plans, self.late_t, self.late_p = rebuilt.copy(), t, p
        cand = np.where(self.book.held()[..., None, None], self.book.best(t), views)
        ar = np.arange(n)
        own = rebuilt if self.policy == "consistent" else proposals
        cand[:, ar, ar] = np.where(valid[..., None, None], own, proposals)
        return cand
