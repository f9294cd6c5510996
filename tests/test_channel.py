import numpy as np
import pytest

from dmpc.channel import IdealChannel, MediumChannel, parse_channel


def test_ideal_delivers_every_peer_plan():
    d = IdealChannel().deliver(0, 0, [320] * 4, 0.08)
    assert d.in_time.sum() == 12 and not d.in_time.diagonal().any()


def test_medium_is_deterministic_under_a_seed():
    runs = []
    for _ in range(2):
        ch = parse_channel("medium:rate=1e6,overhead=2e-4,loss=0.2,jitter=1e-3", seed=4)
        runs.append([ch.deliver(t, 0, [300] * 4, 0.01).in_time for t in range(20)])
    assert all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))


def test_small_latents_fit_where_full_plans_overwhelm_the_medium():
    budget = 0.25 / 27

    def info(size):
        ch = MediumChannel(rate=1e6, overhead_s=2e-4)
        got = [ch.deliver(t, p, [size] * 4, budget).in_time.sum() for t in range(10) for p in range(27)]
        return np.sum(got) / (len(got) * 12)

    assert info(60) == 1.0
    assert info(400) < 0.6


def test_republish_at_half_budget_recovers_losses():
    def info(republish):
        ch = MediumChannel(rate=1e7, overhead_s=1e-5, loss=0.3, seed=1, republish=republish)
        ds = [ch.deliver(t, 0, [60] * 3, 0.08) for t in range(200)]
        return np.mean([d.in_time.sum() / 6 for d in ds]), sum(d.republished for d in ds)

    (with_, count), (without, none) = info(True), info(False)
    assert count > 0 and none == 0
    assert without < 0.75 < with_


@pytest.mark.parametrize("spec", ["wifi", "medium:rate", "medium:rate=abc", "medium:speed=1", "medium:loss=2", "ideal:x=1"])
def test_malformed_channel_specs_are_rejected(spec):
    with pytest.raises(ValueError):
        parse_channel(spec)
