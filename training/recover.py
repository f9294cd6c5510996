"""The torch weights of a shipped fixed-horizon codec (SHRED, AE), read back from its ONNX graphs.

    dmpc train weights --models models            # writes weights.npz into models/shred and models/ae

The live codec trainer warm-starts a new version from its parent's weights.npz. The bundles shipped before
weights.npz existed carry only ONNX, and for SHRED and AE the export (export.py) is invertible: each encoder
layer is one ONNX LSTM node (torch's gate blocks i, f, g, o reordered to i, o, f, c; one bias b_ih + b_hh, which
comes back as b_ih with b_hh = 0, the same function), and every other layer is a Gemm with W^T and b. The LSTM
decoders of the other four codecs are not: their export folds the output map, the projections and a bias unit into
the recurrence, so those bundles get weights.npz only from a training (`dmpc train build` writes it).

A recovery is accepted only if exporting the recovered model again gives the shipped graphs: the same operators
and bit-identical initializers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from dmpc.onnx_codec import CodecError
from training.export import decoder_model, encoder_model, write_weights
from training.models import FIXED_HORIZON, Arch, Codec

RECOVERABLE = FIXED_HORIZON


def _torch_gates(w: np.ndarray) -> np.ndarray:
    """Returns ONNX LSTM's (i, o, f, c) gate blocks in torch's order (i, f, g, o): export._onnx_gates undone."""
    i, o, f, c = np.split(w, 4, axis=0)
    return np.concatenate([i, f, c, o], axis=0)


def _layers(graph: onnx.GraphProto, op_type: str) -> list[list[np.ndarray]]:
    """Returns the constant inputs (after the first) of every node of op_type, in graph order."""
    consts = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    return [[consts[name] for name in node.input[1:]] for node in graph.node if node.op_type == op_type]


def _linear_state(prefix: str, seq: torch.nn.Sequential, gemms: list[list[np.ndarray]]) -> dict[str, np.ndarray]:
    linears = [k for k, m in enumerate(seq) if isinstance(m, torch.nn.Linear)]
    if len(linears) != len(gemms):
        raise CodecError(f"{prefix}: {len(gemms)} Gemm nodes for {len(linears)} linear layers")
    return {name: value for k, (w_t, b) in zip(linears, gemms, strict=True)
            for name, value in ((f"{prefix}.{k}.weight", w_t.T), (f"{prefix}.{k}.bias", b))}


def recover(folder: Path) -> Codec:
    """Returns the torch model whose export is the bundle in folder; raises CodecError if it cannot be recovered."""
    manifest = json.loads((folder / "manifest.json").read_text())
    try:
        arch = Arch(**manifest["constructor"])
    except (KeyError, TypeError, ValueError) as err:
        raise CodecError(f"{folder}: the manifest has no usable constructor ({err})") from None
    if arch.name not in RECOVERABLE:
        raise CodecError(f"{folder}: the {arch.name} export folds its decoder's weights, which cannot be recovered; "
                         "retrain it (`dmpc train build` writes weights.npz)")
    encoder, decoder = (onnx.load(str(folder / f)).graph for f in ("encoder.onnx", "decoder.onnx"))
    model = Codec(arch)
    state = _linear_state("dec_fnn", model.dec_fnn, _layers(decoder, "Gemm"))
    if arch.name == "ae":
        state |= _linear_state("enc_fnn", model.enc_fnn, _layers(encoder, "Gemm"))
    else:
        lstms = _layers(encoder, "LSTM")
        if arch.proj or len(lstms) != arch.layers:
            raise CodecError(f"{folder}: {len(lstms)} LSTM nodes for {arch.layers} layers (proj {arch.proj})")
        n = arch.hidden
        for layer, (w, r, b) in enumerate(lstms):
            state[f"encoder.weight_ih_l{layer}"] = _torch_gates(w[0])
            state[f"encoder.weight_hh_l{layer}"] = _torch_gates(r[0])
            state[f"encoder.bias_ih_l{layer}"] = _torch_gates(b[0, :4 * n])
            state[f"encoder.bias_hh_l{layer}"] = np.zeros(4 * n, dtype=b.dtype)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()}, strict=True)
    _check_round_trip(folder, model, encoder, decoder)
    return model


def _check_round_trip(folder: Path, model: Codec, encoder: onnx.GraphProto, decoder: onnx.GraphProto) -> None:
    for shipped, made in ((encoder, encoder_model(model).graph), (decoder, decoder_model(model).graph)):
        ops = [n.op_type for n in shipped.node], [n.op_type for n in made.node]
        arrays = [numpy_helper.to_array(t) for t in shipped.initializer], [numpy_helper.to_array(t) for t in made.initializer]
        same = ops[0] == ops[1] and len(arrays[0]) == len(arrays[1]) and all(
            a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() for a, b in zip(*arrays, strict=True))
        if not same:
            raise CodecError(f"{folder}: the recovered weights do not export to the shipped graphs")


def recover_into(folder: Path) -> dict:
    """Returns the bundle's manifest after writing weights.npz recovered from its graphs into folder (and listing it)."""
    model = recover(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    write_weights(model, folder, manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
