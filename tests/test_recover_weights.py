"""`dmpc train weights`: the torch weights of shipped SHRED and AE, read back from their ONNX graphs (recover.py).

The shipped weights.npz must be what recovery gives today (so it cannot go stale), the recovered torch model must
compute what onnxruntime computes, and a bundle that cannot be recovered is refused with a reason.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")

from dmpc.onnx_codec import CodecError, OnnxCodec, default_models_dir  # noqa: E402
from training.main import train_cli  # noqa: E402
from training.recover import recover  # noqa: E402

SHIPPED = default_models_dir()


@pytest.mark.parametrize("name", ["shred", "ae"])
def test_shipped_weights_are_the_recovered_ones_and_compute_what_onnx_computes(name):
    model = recover(SHIPPED / name)
    with np.load(SHIPPED / name / "weights.npz", allow_pickle=False) as f:
        shipped = {k: f[k] for k in f.files}
    state = {k: v.numpy() for k, v in model.state_dict().items()}
    assert sorted(shipped) == sorted(state)
    assert all(np.array_equal(shipped[k], state[k]) for k in state)

    plans = np.random.default_rng(3).uniform(-1, 1, (64, 20, 2)).astype(np.float32)
    codec = OnnxCodec(SHIPPED / name)  # the manifest lists weights.npz with its sha256: loading checks it
    with torch.no_grad():
        latent = model.encode(torch.from_numpy(plans)).numpy()
        rebuilt = model.decode(torch.from_numpy(latent), 20).numpy()
    np.testing.assert_allclose(codec.encode(plans), latent, atol=1e-5)
    np.testing.assert_allclose(codec.decode(latent, 20), rebuilt, atol=1e-5)


def test_cli_writes_and_lists_weights_and_refuses_what_it_cannot_recover(tmp_path, capsys):
    for name in ("shred", "lstmp"):
        shutil.copytree(SHIPPED / name, tmp_path / name)
        (tmp_path / name / "weights.npz").unlink(missing_ok=True)
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        manifest["files"].pop("weights.npz", None)
        (tmp_path / name / "manifest.json").write_text(json.dumps(manifest))

    assert train_cli(["weights", "--models", str(tmp_path), "--codecs", "shred"]) == 0
    listed = json.loads((tmp_path / "shred" / "manifest.json").read_text())["files"]["weights.npz"]
    assert listed["bytes"] == (tmp_path / "shred" / "weights.npz").stat().st_size
    OnnxCodec(tmp_path / "shred")  # sha256 of every listed file checked

    assert train_cli(["weights", "--models", str(tmp_path), "--codecs", "lstmp"]) == 2
    assert "cannot be recovered" in capsys.readouterr().err
    assert not (tmp_path / "lstmp" / "weights.npz").exists()


def test_a_graph_that_is_not_the_export_of_its_constructor_is_refused(tmp_path):
    shutil.copytree(SHIPPED / "shred", tmp_path / "shred")
    path = tmp_path / "shred" / "decoder.onnx"
    graph = onnx.load(str(path))
    gemm = next(n for n in graph.graph.node if n.op_type == "Gemm")
    gemm.op_type = "MatMul"  # one layer fewer than the constructor has
    onnx.save(graph, str(path))
    with pytest.raises(CodecError, match="Gemm nodes"):
        recover(tmp_path / "shred")


def test_weights_the_export_never_writes_are_refused_not_dropped(tmp_path):
    """The export writes the LSTM's recurrence bias half as zeros; a graph with it non-zero has no torch twin here."""
    shutil.copytree(SHIPPED / "shred", tmp_path / "shred")
    path = tmp_path / "shred" / "encoder.onnx"
    graph = onnx.load(str(path))
    lstm = next(n for n in graph.graph.node if n.op_type == "LSTM")
    bias = next(t for t in graph.graph.initializer if t.name == lstm.input[3])
    b = onnx.numpy_helper.to_array(bias).copy()
    b[0, b.shape[1] // 2:] = 0.5
    bias.CopyFrom(onnx.numpy_helper.from_array(b, bias.name))
    onnx.save(graph, str(path))
    with pytest.raises(CodecError, match="do not export to the shipped graphs"):
        recover(tmp_path / "shred")


def test_the_zero_anchor_rebuilds_the_zero_plan_as_zero_and_moves_nothing_else():
    from training.models import Arch, Codec, anchor_zero

    model = recover(SHIPPED / "shred")
    zero = torch.zeros(1, 20, 2)
    plans = torch.from_numpy(np.random.default_rng(5).uniform(-1, 1, (32, 20, 2)).astype(np.float32))
    with torch.no_grad():
        before, offset = model(plans), model(zero)
    rms = anchor_zero(model)
    with torch.no_grad():
        after, rebuilt = model(plans), model(zero)
    assert rms == pytest.approx(float(offset.pow(2).mean().sqrt())) and rms > 1e-4
    assert float(rebuilt.abs().max()) < 1e-6
    torch.testing.assert_close(after, before - offset, atol=1e-6, rtol=0)  # one constant shift of every plan
    with pytest.raises(ValueError, match="fixed-horizon"):
        anchor_zero(Codec(Arch(**json.loads((SHIPPED / "lstmp" / "manifest.json").read_text())["constructor"])))
