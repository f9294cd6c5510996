"""Codec runtime and baselines: round trips, horizons, bad input, bundle validation.

    .venv/bin/pytest tests/test_codecs.py
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dmpc.baselines import DctCodec, PcaCodec, QuantisedCodec, fit_pca
from dmpc.codec import CodecError, codec_names, make_codec
from dmpc.formation import InputBox
from dmpc.onnx_codec import LEARNED, SCALED, OnnxCodec

torch = pytest.importorskip("torch")
from training.export import parity_passes  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "models"


def smooth_plans(batch: int, horizon: int, seed: int = 0) -> np.ndarray:
    """Returns (B, H, 2) plans that look like the controller's: slow cosines inside the box."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    amp, freq, phase = rng.uniform(0.2, 0.8, (batch, 1, 2)), rng.uniform(0.2, 1.0, (batch, 1, 2)), rng.uniform(0, 3, (batch, 1, 2))
    return amp * np.cos(np.pi * freq * t + phase)


def controller_plans() -> np.ndarray:
    """Returns agent 0's candidates of the first 10 s of an unseen training-distribution scenario."""
    from training.record import record_scenario

    return record_scenario((100_000, 20, 10.0, 3))[2].astype(np.float64)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> Path:
    """Returns a folder with untrained bundles of all six codecs and pca10 (export and parity are real)."""
    from training.export import export, export_pca
    from training.models import FIXED_HORIZON, Arch, Codec

    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    for name in LEARNED:
        model = Codec(Arch(name))
        horizons = [20] if name in FIXED_HORIZON else [20, 25]
        held = {h: smooth_plans(16, h, h).astype(np.float32) for h in horizons}
        export(model, root / name, {"horizons": horizons, "validation_loss": 0.1, "data_fingerprint": "test"}, held,
               long_horizon=30)
    export_pca(smooth_plans(200, 20), root / "pca10", {"data_fingerprint": "test"})
    return root


def test_registry_lists_every_codec():
    assert {"none", "f32", "f16", "dct10", "pca10", *LEARNED} <= set(codec_names())


def test_f32_is_exact_to_float32_and_f16_to_half_precision():
    plans = smooth_plans(4, 20)
    f32, f16 = QuantisedCodec("<f4"), QuantisedCodec("<f2")
    assert np.max(np.abs(f32.decode(f32.encode(plans), 20) - plans)) < 1e-6
    err16 = np.max(np.abs(f16.decode(f16.encode(plans), 20) - plans))
    assert 1e-6 < err16 < 1e-3
    assert f32.encode(plans).dtype == np.dtype("<f4") and f16.encode(plans).dtype == np.dtype("<f2")
    assert f16.latent_size(20) * f16.latent_dtype.itemsize == 80


def test_quantised_codec_respects_the_box():
    box = InputBox(v_max=0.5, omega_max=2.0)
    plans = smooth_plans(2, 20) * box.upper
    codec = QuantisedCodec("<f2", box)
    assert np.all(np.abs(codec.encode(plans).astype(float)) <= 1.0)
    assert np.allclose(codec.decode(codec.encode(plans), 20), plans, atol=2e-3)


def test_dct10_rebuilds_smooth_plans_better_than_noisy_ones():
    codec = DctCodec()
    smooth = smooth_plans(8, 20)
    noisy = np.random.default_rng(1).uniform(-0.8, 0.8, smooth.shape)
    err = {k: np.mean((codec.decode(codec.encode(p), 20) - p) ** 2) for k, p in (("smooth", smooth), ("noisy", noisy))}
    assert err["smooth"] < 1e-3 < err["noisy"]
    assert codec.latent_size(25) == 10 and codec.encode(smooth_plans(1, 25)).shape == (1, 10)


def test_dct_with_every_coefficient_is_lossless():
    codec = DctCodec(per_channel=20)
    plans = smooth_plans(3, 20)
    assert np.max(np.abs(codec.decode(codec.encode(plans), 20) - plans)) < 1e-6


def test_pca_is_exact_on_its_own_subspace():
    plans = smooth_plans(300, 20)
    mean, comps = fit_pca(plans, 10)
    codec = PcaCodec(mean, comps)
    inside = (mean + codec.encode(plans[:5]).astype(np.float64) @ comps).reshape(5, 20, 2)
    assert np.max(np.abs(codec.decode(codec.encode(inside), 20) - inside)) < 1e-5
    with pytest.raises(CodecError):
        codec.decode(np.zeros((1, 10)), 25)


@pytest.mark.parametrize("name", LEARNED)
def test_onnx_codec_round_trip_shapes_and_dtype(bundles, name):
    codec = make_codec(name, models_dir=bundles)
    plans = smooth_plans(7, 20)
    z = codec.encode(plans)
    assert z.shape == (7, 10) and z.dtype == np.dtype("<f4")
    out = codec.decode(z, 20)
    assert out.shape == (7, 20, 2) and np.all(np.isfinite(out))
    # batch of one message equals the same message inside a batch
    assert np.allclose(codec.decode(z[:1], 20), out[:1], atol=1e-6)


@pytest.mark.parametrize("name", ["cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh"])
def test_variable_horizon_decoders_share_one_recurrence(bundles, name):
    codec = make_codec(name, models_dir=bundles)
    z = codec.encode(smooth_plans(2, 23))
    # Reverse order: the decoder emits u(H-1), u(H-2), ...; H = 20 is the tail of H = 25, and of H = 30,
    # which the second (30-step) graph decodes.
    assert np.allclose(codec.decode(z, 25)[:, 5:], codec.decode(z, 20), atol=1e-6)
    assert np.allclose(codec.decode(z, 30)[:, 10:], codec.decode(z, 20), atol=1e-6)
    assert codec.decode(z, 26).shape == (2, 26, 2)
    assert codec.supports(18) and codec.supports(30) and not codec.supports(31) and not codec.supports(17)
    with pytest.raises(CodecError, match="horizon"):
        codec.decode(z, 31)


@pytest.mark.parametrize("name", ["shred", "ae"])
def test_fixed_horizon_codecs_reject_other_horizons(bundles, name):
    codec = make_codec(name, models_dir=bundles)
    assert codec.supports(20) and not codec.supports(21)
    with pytest.raises(CodecError):
        codec.encode(smooth_plans(1, 21))
    with pytest.raises(CodecError):
        codec.decode(np.zeros((1, 10)), 19)


@pytest.mark.parametrize("bad", [np.full((1, 10), np.nan), np.full((1, 10), np.inf), np.zeros((1, 9)), np.zeros(10),
                                 np.full((1, 10), 1e300)])
def test_bad_latents_raise_codec_error(bundles, bad):
    codec = make_codec("lstm-fflh", models_dir=bundles)
    with pytest.raises(CodecError):
        codec.decode(bad, 20)


def _copy(bundles: Path, name: str, tmp_path: Path) -> Path:
    target = tmp_path / name
    shutil.copytree(bundles / name, target)
    return target


def test_missing_onnx_file_is_a_load_error(bundles, tmp_path):
    (_copy(bundles, "shred", tmp_path) / "decoder.onnx").unlink()
    with pytest.raises(CodecError, match="missing"):
        make_codec("shred", models_dir=tmp_path)


def test_corrupt_onnx_file_is_a_load_error(bundles, tmp_path):
    folder = _copy(bundles, "lstmp", tmp_path)
    (folder / "encoder.onnx").write_bytes(b"not an onnx graph")
    with pytest.raises(CodecError, match="does not match"):
        OnnxCodec(folder)
    # even with a manifest updated to the corrupt file's hash, onnxruntime's refusal is a CodecError
    import hashlib

    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"]["encoder.onnx"]["sha256"] = hashlib.sha256(b"not an onnx graph").hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CodecError, match="cannot load ONNX"):
        OnnxCodec(folder)


def test_manifest_that_does_not_match_the_graphs_is_a_load_error(bundles, tmp_path):
    folder = _copy(bundles, "cell-lstm", tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["horizon_range"] = [18, 35]  # the longest decoder is unrolled for 30 steps only
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CodecError, match="do not match"):
        OnnxCodec(folder)
    manifest["horizon_range"] = [18, 30]
    manifest["decoders"] = [{"file": "decoder.onnx", "steps": 30}]  # claims 30 steps of the 25-step graph
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CodecError, match="do not match the manifest"):
        OnnxCodec(folder)
    manifest["decoders"] = [{"file": "decoder_h40.onnx", "steps": 30}]  # a file the manifest does not list
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CodecError, match="do not match horizon_range and files"):
        OnnxCodec(folder)
    (folder / "manifest.json").write_text("{broken")
    with pytest.raises(CodecError, match="not valid JSON"):
        OnnxCodec(folder)


def test_swapped_files_are_detected(bundles, tmp_path):
    folder = _copy(bundles, "ae", tmp_path)
    shutil.copy(bundles / "shred" / "decoder.onnx", folder / "decoder.onnx")
    with pytest.raises(CodecError, match="decoder.onnx does not match"):
        OnnxCodec(folder)


def test_pca10_bundle_loads_and_detects_tampering(bundles, tmp_path):
    codec = make_codec("pca10", models_dir=bundles)
    plans = smooth_plans(3, 20)
    assert codec.decode(codec.encode(plans), 20).shape == (3, 20, 2)
    folder = _copy(bundles, "pca10", tmp_path)
    np.save(folder / "components.npy", np.zeros((10, 40)))
    with pytest.raises(CodecError):
        make_codec("pca10", models_dir=tmp_path)


def test_unknown_bundle_folder_is_a_codec_error(tmp_path):
    with pytest.raises(CodecError, match="no manifest"):
        make_codec("lstm-ffl", models_dir=tmp_path)


@pytest.mark.skipif(not (SHIPPED / "shred" / "manifest.json").exists(), reason="shipped models not built yet")
@pytest.mark.parametrize("name", [n for n in LEARNED if (SHIPPED / n / "manifest.json").exists()])
def test_shipped_codecs_reconstruct_controller_like_plans(name):
    codec = make_codec(name, models_dir=SHIPPED)
    manifest = json.loads((SHIPPED / name / "manifest.json").read_text())
    assert parity_passes(manifest["parity"], 1e-5, manifest["parity"].get("float32_budget", 0.0))
    assert manifest["latent_size"] == 10
    plans = controller_plans()
    mse = np.mean((codec.decode(codec.encode(plans), 20) - plans) ** 2)
    assert mse < 0.6 * np.mean(plans ** 2)  # better than sending nothing, on the hard first 10 s


@pytest.mark.parametrize("name", [n for n in SCALED if (SHIPPED / n / "manifest.json").exists()])
def test_shipped_scaled_codecs_are_scale_equivariant_and_rebuild_zero(name):
    codec = make_codec(name, models_dir=SHIPPED)
    manifest = json.loads((SHIPPED / name / "manifest.json").read_text())
    assert manifest["latent_size"] == 11 == codec.latent_size(20) and manifest["name"] == name
    assert parity_passes(manifest["parity"], 1e-5, manifest["parity"].get("float32_budget", 0.0))
    plans = controller_plans()
    big = plans[np.abs(plans).max(axis=(1, 2)) > 0.1]
    rebuilt = codec.decode(codec.encode(big), 20)
    assert np.mean((rebuilt - big) ** 2) < 0.6 * np.mean(big ** 2)
    for c in (1e-6, 1e-12):  # near the goal: the same shapes, c times smaller, come back c times as close
        small = codec.decode(codec.encode(c * big), 20)
        assert np.max(np.abs(small - c * rebuilt)) <= 1e-4 * c
    assert np.array_equal(codec.decode(codec.encode(np.zeros((2, 20, 2))), 20), np.zeros((2, 20, 2)))
