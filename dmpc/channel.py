"""Channel models for `dmpc simulate`: which plans reach which agent within an iteration.

    python -c "from dmpc.channel import parse_channel; print(parse_channel('medium:rate=1e6,loss=0.01'))"

`ideal`: everything arrives at once. `medium`: one shared wireless medium (Wi-Fi multicast), so a
plan sent by one agent reaches all others with one transmission, and transmissions queue:
airtime = overhead_s + 8 * bytes / rate (overhead: preamble, inter-frame spacing, backoff and
headers). The queue persists across iterations, so an overloaded medium stays behind. Each
receiver loses a packet with probability `loss`; arrivals get a uniform jitter in [0, jitter_s].
A packet that would wait longer than `queue_s` in its sender's queue is dropped there.
The realtime policy of the paper runs per iteration of budget dt/p_bar: an agent that misses a
peer's plan at half the budget republishes its own plan once; what arrives after the deadline
(but before the next one) is still used in the next iteration as the best available information.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Delivery:
    """Outcome of one iteration's exchange; matrices are [receiver, sender]."""

    in_time: np.ndarray  # bool (N, N): arrived before the deadline
    late: np.ndarray  # bool (N, N): arrived after it, usable in the next iteration
    republished: int = 0
    dropped: int = 0  # packets dropped in a sender's queue


class IdealChannel:
    name = "ideal"

    def deliver(self, t: int, p: int, sizes: list[int], budget_s: float) -> Delivery:
        n = len(sizes)
        return Delivery(~np.eye(n, dtype=bool), np.zeros((n, n), dtype=bool))


@dataclass
class MediumChannel:
    rate: float = 1e6  # bit/s, the multicast basic rate
    overhead_s: float = 2e-4
    loss: float = 0.0
    jitter_s: float = 0.0
    queue_s: float | None = None  # default: one iteration budget
    seed: int = 0
    republish: bool = True  # the paper's policy; off only to measure what it wins
    name: str = "medium"
    _busy_s: float = field(default=0.0, init=False)
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        if self.rate <= 0 or self.overhead_s < 0 or self.jitter_s < 0 or not 0 <= self.loss <= 1:
            raise ValueError("medium needs rate > 0, overhead >= 0, jitter >= 0 and loss in [0, 1]")
        self._rng = np.random.default_rng(self.seed)

    def airtime_s(self, size: int) -> float:
        return self.overhead_s + 8.0 * size / self.rate

    def _send(self, sender: int, size: int, at_s: float, queue_s: float, arrivals: np.ndarray) -> bool:
        start = max(self._busy_s, at_s)
        finish = start + self.airtime_s(size)
        if finish - at_s > queue_s + self.airtime_s(size):
            return False
        self._busy_s = finish
        n = arrivals.shape[0]
        got = self._rng.random(n) >= self.loss
        when = finish + self._rng.uniform(0.0, self.jitter_s, n)
        for r in range(n):
            if r != sender and got[r]:
                arrivals[r, sender] = min(arrivals[r, sender], when[r])
        return True

    def deliver(self, t: int, p: int, sizes: list[int], budget_s: float) -> Delivery:
        n = len(sizes)
        queue_s = budget_s if self.queue_s is None else self.queue_s
        start_s = 0.0
        self._busy_s = max(self._busy_s - budget_s, 0.0) if p or t else 0.0  # time relative to this iteration
        arrivals = np.full((n, n), np.inf)
        dropped = 0
        for s in self._rng.permutation(n):
            dropped += not self._send(int(s), sizes[s], start_s, queue_s, arrivals)
        half = budget_s / 2
        missing = [(arrivals[i, np.arange(n) != i] > half).any() for i in range(n)]
        republished = 0
        for s in np.flatnonzero(missing) if self.republish else ():
            republished += 1
            dropped += not self._send(int(s), sizes[s], half, queue_s, arrivals)
        in_time = arrivals <= budget_s
        late = (arrivals > budget_s) & (arrivals <= 2 * budget_s)
        return Delivery(in_time, late, republished, dropped)


def parse_channel(spec: str, seed: int = 0):
    """Returns a channel from `ideal` or `medium[:rate=R,overhead=S,loss=P,jitter=S,queue=S]`."""
    name, _, args = spec.partition(":")
    if name == "ideal" and not args:
        return IdealChannel()
    if name != "medium":
        raise ValueError(f"unknown channel {spec!r}; use 'ideal' or 'medium[:rate=..,overhead=..,loss=..,jitter=..]'")
    keys = {"rate": "rate", "overhead": "overhead_s", "loss": "loss", "jitter": "jitter_s", "queue": "queue_s"}
    kwargs = {}
    for item in filter(None, args.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key not in keys:
            raise ValueError(f"bad channel parameter {item!r}; known: {', '.join(keys)}")
        try:
            kwargs[keys[key]] = float(value)
        except ValueError:
            raise ValueError(f"channel parameter {key} needs a number, got {value!r}") from None
    return MediumChannel(seed=seed, **kwargs)
