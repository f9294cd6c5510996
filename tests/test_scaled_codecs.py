"""The scale-equivariant codecs (`<name>-s`, issue 14): the scale as an 11th number, its graphs, its bundles.

    .venv/bin/pytest tests/test_scaled_codecs.py
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dmpc.onnx_codec import OnnxCodec  # noqa: E402
from training.export import decoder_model, encoder_model, export, parity  # noqa: E402
from training.models import NAMES, Arch, Codec, anchor_zero, parse_name  # noqa: E402
from training.train import Data, evaluate, fit  # noqa: E402

_w = torch.zeros(1, requires_grad=True)
torch.optim.Adam([_w]).step()  # torch sets TORCHINDUCTOR_CACHE_DIR on its first step: before the env fixture


def plans(batch: int, horizon: int, seed: int = 0) -> np.ndarray:
    """Returns smooth plans (B, H, 2) whose scales spread over 12 orders of magnitude, as near the goal."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    shape = rng.uniform(0.2, 0.8, (batch, 1, 2)) * np.cos(np.pi * t + rng.uniform(0, 3, (batch, 1, 2)))
    return (shape * 10.0 ** rng.uniform(-12, 0, (batch, 1, 1))).astype(np.float32)


def horizons(name: str) -> list[int]:
    return [20] if name in ("shred", "ae") else [18, 20, 25]


def test_names_map_to_an_architecture_and_a_flag():
    assert parse_name("lstm-fflh-s") == ("lstm-fflh", True)
    assert parse_name("lstm-fflh") == ("lstm-fflh", False)
    assert parse_name("dct10-s") == ("dct10-s", False)  # not a learned architecture: left alone
    arch = Arch("shred", scaled=True)
    assert arch.codec_name == "shred-s" and arch.latent_size == 11 and Arch("shred").latent_size == 10
    assert arch.to_dict()["scaled"] and "scaled" not in Arch("shred").to_dict()  # paper codecs' manifests unchanged


@pytest.mark.parametrize("name", NAMES)
def test_the_error_scales_with_the_plan_and_the_zero_plan_comes_back_zero(name):
    torch.manual_seed(0)
    model = Codec(Arch(name, scaled=True)).eval()
    x = torch.from_numpy(plans(6, 20) / np.abs(plans(6, 20)).max(axis=(1, 2), keepdims=True))
    with torch.no_grad():
        z = model.encode(x)
        assert z.shape == (6, 11) and torch.allclose(z[:, 10], x.abs().amax(dim=(1, 2)))
        err = model(x) - x
        for c in (1e-3, 1e-9, 1e-20):
            # the same shape c times smaller: the same code, an error c times smaller (up to float32 rounding)
            assert torch.allclose(model.encode(c * x)[:, :10], z[:, :10], atol=1e-5)
            assert torch.allclose(model(c * x) - c * x, c * err, rtol=1e-3, atol=c * 1e-5)
        zero = torch.zeros(2, 20, 2)
        assert torch.equal(model(zero), zero)
        plain = Codec(Arch(name)).eval()
        assert float(plain(zero).abs().max()) > 1e-4  # what the scaled variant fixes: a fixed error at zero


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("layers", [1, 2])
def test_onnx_export_of_the_scaled_variant_matches_torch(name, layers):
    torch.manual_seed(layers)
    model = Codec(Arch(name, layers=layers, activation="relu", scaled=True))
    data = {h: plans(32, h, h) for h in horizons(name)}
    data[horizons(name)[0]][:2] = 0.0  # the zero plan goes through the graph's floor, not a division by zero
    assert parity(model, encoder_model(model), decoder_model(model, 25), data) < 1e-5


def test_a_scaled_bundle_at_run_time(tmp_path):
    torch.manual_seed(0)
    model = Codec(Arch("lstm-ffl", scaled=True))
    manifest = export(model, tmp_path / "lstm-ffl-s", {"horizons": [20], "validation_loss": 0.1},
                      {20: plans(16, 20)}, long_horizon=30)
    assert manifest["name"] == "lstm-ffl-s" and manifest["architecture"] == "lstm-ffl"
    assert manifest["latent_size"] == 11 and manifest["normalisation"]["scale"]["kind"] == "max_abs"
    codec = OnnxCodec(tmp_path / "lstm-ffl-s")
    assert codec.name == "lstm-ffl-s" and codec.latent_size(20) == 11
    for horizon in (18, 20, 30):
        x = plans(5, horizon, horizon).astype(np.float64)
        z = codec.encode(x)
        assert z.shape == (5, 11) and z.dtype == np.float32
        np.testing.assert_allclose(z[:, 10], np.abs(x).max(axis=(1, 2)), rtol=1e-6)
        with torch.no_grad():
            want = model(torch.from_numpy(x.astype(np.float32))).numpy()
        got = codec.decode(z, horizon)
        scale = np.abs(x).max(axis=(1, 2))
        assert np.all(np.abs(got - want).max(axis=(1, 2)) <= 1e-5 * scale)  # relative to each plan's own scale
    assert np.array_equal(codec.decode(codec.encode(np.zeros((3, 20, 2))), 20), np.zeros((3, 20, 2)))
    rebuilt = Codec(Arch(**json.loads((tmp_path / "lstm-ffl-s" / "manifest.json").read_text())["constructor"]))
    assert rebuilt.arch == model.arch


def test_training_minimises_the_relative_error():
    # Plans of every scale: the scaled codec's objective weighs a plan of 1e-9 like one of 1; the plain MSE of the
    # same fit is dominated by the large plans.
    torch.manual_seed(0)
    x = plans(512, 20, 3)
    data = Data({20: x[:460]}, {20: x[460:]})
    model = Codec(Arch("shred", scaled=True))
    before = evaluate(model, data.val)
    res = fit(model, data, 1e-2, 64, 6, 3, 60, 0, "test", log=open("/dev/null", "w"))
    assert res["validation_loss"] == pytest.approx(evaluate(model, data.val)) and res["validation_loss"] < before
    unit = x[460:] / np.abs(x[460:]).max(axis=(1, 2), keepdims=True)
    assert evaluate(model, {20: unit}, objective=False) == pytest.approx(res["validation_loss"], rel=1e-4)


def test_the_zero_anchor_is_refused_for_a_scaled_codec():
    with pytest.raises(ValueError, match="no anchor needed"):
        anchor_zero(Codec(Arch("shred", scaled=True)))


def test_the_bench_compares_each_variant_with_its_paper_codec_at_the_same_horizon():
    from training.bench import variant_ratios

    lines = variant_ratios({("shred", 20): 10.0, ("shred-s", 20): 11.0, ("lstmp", 25): 20.0, ("lstmp-s", 25): 50.0,
                            ("ae-s", 20): 9.0})
    assert lines[1].startswith("Decode at batch 1 of the scale-equivariant variants")
    assert "- lstmp-s: 50.0 us at H = 25 = 2.50x lstmp's 20.0 us; target 1.2x NOT met" in lines
    assert "- shred-s: 11.0 us at H = 20 = 1.10x shred's 10.0 us; target 1.2x met" in lines
    assert not any("ae-s" in line for line in lines)  # no paper codec measured beside it
    assert variant_ratios({("shred", 20): 10.0}) == []
