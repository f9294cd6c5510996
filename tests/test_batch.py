"""The batched engine gives each scenario the run `simulate` gives it alone.

    .venv/bin/python -m pytest tests/test_batch.py -q

The first run compiles the mapped CasADi functions (a few minutes; cached in ~/.cache/dmpc).
"""


import numpy as np
import pytest

from dmpc.agent import SolverConfig, newton_directions, positive_definite
from dmpc.batch import simulate_batch
from dmpc.channel import IdealChannel, parse_channel
from dmpc.closed_loop import simulate
from dmpc.codec import CodecError, IdentityCodec, make_codec
from dmpc.scenarios import test_scenario

MEDIUM = "medium:rate=1e6,overhead=4e-4,loss=0.05"


def _alone(scenarios, duration_s, solver=None, codec=None, channel=None):
    return [simulate(sc, 20, duration_s, solver, codec, parse_channel(channel, seed=k) if channel else None)
            for k, sc in enumerate(scenarios)]


def _together(scenarios, duration_s, solver=None, codec=None, channel=None):
    channels = [parse_channel(channel, seed=k) for k in range(len(scenarios))] if channel else None
    return simulate_batch(scenarios, 20, duration_s, solver, codec, channels)


def _same_decisions(a, b):
    assert a.weight_counts == b.weight_counts
    for name in ("expected", "in_time", "late", "invalid"):
        assert np.array_equal(getattr(a.outcomes, name), getattr(b.outcomes, name)), name
    assert (a.outcomes.republished, a.outcomes.dropped) == (b.outcomes.republished, b.outcomes.dropped)


def _assert_identical(a, b):
    """Bit for bit: poses, inputs, value function and final poses."""
    for name in ("poses", "inputs", "values", "final_poses"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.array_equal(x.view(np.int64), y.view(np.int64)), name
    _same_decisions(a, b)


def _assert_close(a, b, tol=1e-9):
    for name in ("poses", "inputs", "final_poses"):
        assert np.max(np.abs(getattr(a, name) - getattr(b, name))) <= tol, name
    assert np.allclose(a.values, b.values, rtol=1e-9, atol=1e-12)
    _same_decisions(a, b)


@pytest.mark.parametrize(("agents", "count"), [(2, 3), (4, 2)])
def test_none_codec_on_the_ideal_channel_equals_simulate_bit_for_bit(agents, count):
    scenarios = [test_scenario(agents, seed) for seed in range(count)]
    for a, b in zip(_alone(scenarios, 15.0), _together(scenarios, 15.0), strict=True):
        _assert_identical(a, b)


def test_lossy_codec_with_sender_exact_views_equals_simulate():
    # Each agent keeps its exact own candidate but f16 copies of the others': the views differ.
    scenarios = [test_scenario(3, seed) for seed in range(2)]
    codec = make_codec("f16")
    for a, b in zip(_alone(scenarios, 10.0, codec=codec), _together(scenarios, 10.0, codec=codec), strict=True):
        _assert_close(a, b)


def test_consistent_policy_with_a_lossy_codec_equals_simulate():
    scenarios = [test_scenario(2, seed) for seed in (3, 4)]
    solver, codec = SolverConfig(policy="consistent"), make_codec("dct10")
    for a, b in zip(_alone(scenarios, 10.0, solver, codec), _together(scenarios, 10.0, solver, codec), strict=True):
        _assert_close(a, b)


@pytest.mark.parametrize(("direction", "combination", "agents"), [("newton", "safeguarded", 3), ("gradient", "plain", 2)])
def test_other_directions_and_convex_step_rules_equal_simulate(direction, combination, agents):
    # `safeguarded` drops directions often early on, so the drop-the-worst loop is exercised too.
    scenarios = [test_scenario(agents, seed) for seed in range(2)]
    solver = SolverConfig(direction=direction, combination=combination)
    alone = _alone(scenarios, 6.0, solver)
    for a, b in zip(alone, _together(scenarios, 6.0, solver), strict=True):
        _assert_identical(a, b)
    if combination == "safeguarded":
        assert all(a.weight_counts.get("dropped", 0) > 0 for a in alone)


def test_a_larger_hessian_shift_is_mirrored():
    scenarios = [test_scenario(3, seed) for seed in range(2)]
    solver = SolverConfig(shift_floor=1e-6, shift_margin=0.5)
    for a, b in zip(_alone(scenarios, 8.0, solver), _together(scenarios, 8.0, solver), strict=True):
        _assert_identical(a, b)


def test_medium_channel_with_losses_and_late_plans_equals_simulate():
    scenarios = [test_scenario(4, seed) for seed in range(2)]
    codec = make_codec("dct10")
    alone = _alone(scenarios, 10.0, codec=codec, channel=MEDIUM)
    for a, b in zip(alone, _together(scenarios, 10.0, codec=codec, channel=MEDIUM), strict=True):
        _assert_close(a, b)
    assert all(0 < float(a.outcomes.info_received().mean()) < 1 for a in alone)  # the channel did lose plans


class _Flaky(IdentityCodec):
    """Sends NaN for plans whose first speed is above 0.5 m/s, so receivers count them invalid."""

    name = "flaky"

    def encode(self, plans):
        lat = super().encode(plans).copy()
        lat[plans[:, 0, 0] > 0.5] = np.nan
        return lat


def test_invalid_latents_are_counted_and_handled_as_simulate_does():
    scenarios = [test_scenario(2, seed) for seed in range(3)]
    alone = _alone(scenarios, 8.0, codec=_Flaky())
    together = _together(scenarios, 8.0, codec=_Flaky())
    assert sum(int(a.outcomes.invalid.sum()) for a in alone) > 0
    for a, b in zip(alone, together, strict=True):
        _assert_identical(a, b)


class _BatchSensitive(IdentityCodec):
    """Rounds differently when decoding more than one latent, as float32 kernels may."""

    name = "batch-sensitive"

    def decode(self, latents, horizon):
        plans = super().decode(latents, horizon)
        return plans * (1 + 1e-12) if len(plans) > 1 else plans


def test_auto_codec_batching_falls_back_when_batched_decoding_rounds_differently():
    scenarios = [test_scenario(2, seed) for seed in range(2)]
    alone = _alone(scenarios, 5.0, codec=_BatchSensitive())
    for a, b in zip(alone, simulate_batch(scenarios, 20, 5.0, codec=_BatchSensitive()), strict=True):
        _assert_identical(a, b)
    forced = simulate_batch(scenarios, 20, 5.0, codec=_BatchSensitive(), codec_batch=True)
    assert not np.array_equal(alone[0].poses, forced[0].poses)  # the fake codec does make a difference


def test_results_do_not_depend_on_the_batch_composition():
    a, b, c = (test_scenario(3, seed) for seed in (5, 6, 7))
    first = simulate_batch([a, b, c], 20, 8.0)
    again = simulate_batch([c, a], 20, 8.0)
    alone = simulate_batch([b], 20, 8.0)
    _assert_identical(first[0], again[1])
    _assert_identical(first[2], again[0])
    _assert_identical(first[1], alone[0])


def _symmetric(rng, m, kind):
    a = rng.normal(size=(m, m))
    a = a @ a.T + 0.1 * np.eye(m) if kind == "pd" else a + a.T
    if kind == "singular":  # like the own-block Hessian: the last input enters only its own cost
        a = a @ a.T
        a[-2:], a[:, -2:] = 0.0, 0.0
    return a


def test_a_stack_factorises_each_member_as_it_would_alone():
    # Members take different paths (plain, floor shift, eigenvalue shift); grouping must not change a bit.
    rng = np.random.default_rng(0)
    for m in (1, 7, 40):
        stack = np.stack([_symmetric(rng, m, kind) for kind in ("pd", "indefinite", "singular", "pd") * 3])
        for floor, margin in ((1e-10, 0.0), (1e-6, 0.5)):
            got = positive_definite(stack, floor, margin)
            for k, member in enumerate(stack):
                assert np.array_equal(positive_definite(member[None], floor, margin)[0], got[k])
                shift = got[k] @ got[k].T - member
                assert np.all(np.linalg.eigvalsh(got[k] @ got[k].T) > 0)
                assert np.allclose(shift, shift[0, 0] * np.eye(m), atol=1e-9 * max(1, abs(shift[0, 0])))


def test_newton_directions_of_a_stack_equal_those_of_each_row_alone():
    rng = np.random.default_rng(1)
    k, m = 12, 40
    hess = np.stack([_symmetric(rng, m, ("pd", "indefinite", "singular")[j % 3]) for j in range(k)])
    grad = rng.normal(size=(k, m))
    upper = np.ones(m)
    u = np.clip(rng.normal(size=(k, m)), -1, 1)  # many entries on the bounds: free sets of different sizes
    got = newton_directions(grad, hess, -upper, upper, u)
    for row in range(k):
        alone = newton_directions(grad[row : row + 1], hess[row : row + 1], -upper, upper, u[row : row + 1])[0]
        assert np.array_equal(alone, got[row])


def test_bad_batches_are_rejected():
    with pytest.raises(ValueError, match="same number of agents"):
        simulate_batch([test_scenario(2, 0), test_scenario(3, 0)], 20, 1.0)
    shared = parse_channel(MEDIUM)
    with pytest.raises(ValueError, match="share"):
        simulate_batch([test_scenario(2, 0), test_scenario(2, 1)], 20, 1.0, channels=[shared, shared])
    with pytest.raises(ValueError, match="channels"):
        simulate_batch([test_scenario(2, 0)], 20, 1.0, channels=[IdealChannel(), IdealChannel()])
    with pytest.raises(CodecError):
        simulate_batch([test_scenario(2, 0)], 30, 1.0, codec=_Short())
    assert simulate_batch([], 20, 1.0) == []


class _Short(IdentityCodec):
    def supports(self, horizon):
        return horizon <= 20
