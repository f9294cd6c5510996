"""Export a trained torch codec as two ONNX files plus manifest.json, and check parity with torch.

    python -m services.codec_trainer.main train build --quick --out build/models-quick   # runs this

The graphs are written by hand with `onnx.helper` from the torch weights rather than traced: the
encoder uses the native ONNX LSTM op (one kernel per layer for the whole sequence), and the
autoregressive decoder is unrolled into one native LSTM node (sequence length 1) per layer and
step, which beats an unrolled cell of elementwise nodes (Concat, Gemm, Split, Sigmoid, Tanh, Mul,
Add: about 11 nodes of 0.25..0.5 us each) by a third. What makes it small:
  * the feedback of the decoder's output into its first layer is linear after the FFL activation, so
    it is folded into that layer's weights (W_ih @ W_head); no per-step output layer is computed;
  * LSTMP's projections are folded into the next matrices (W_hh @ W_hr, W_ih @ W_hr), so the graph
    never projects inside the loop;
  * the per-step outputs are mapped to input pairs once at the end by one MatMul over all steps;
  * with one layer and a linear output map (cell-lstm, LSTMP) the decoder is an autonomous
    recurrence, h_tau = LSTM(h_tau-1; R = W_hh + W_ih W_head), so steps 2..H are one LSTM node.
A variable-horizon decoder is unrolled for `max_horizon` steps; decoding H <= max_horizon takes the
first H steps (the recurrence emits u(H-1), u(H-2), ... and does not depend on H otherwise).
"""

from __future__ import annotations

import copy
import hashlib
import json
import platform
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

from dmpc.onnx_codec import session
from services.codec_trainer.models import FIXED_HORIZON, LATENT, Codec

OPSET = 17
_ONNX_ACT = {"tanh": "Tanh", "relu": "Relu", "leaky_relu": "LeakyRelu", "identity": None}


class _Graph:
    """A tiny builder: nodes and initializers with generated names."""

    def __init__(self):
        self.nodes: list = []
        self.inits: list = []
        self._k = 0

    def name(self, stem: str) -> str:
        self._k += 1
        return f"{stem}_{self._k}"

    def const(self, array: np.ndarray, stem: str = "w") -> str:
        name = self.name(stem)
        dtype = np.int64 if np.asarray(array).dtype.kind in "iu" else np.float32
        self.inits.append(numpy_helper.from_array(np.asarray(array, dtype=dtype), name))
        return name

    def op(self, op_type: str, inputs: list[str], outputs: int = 1, **attrs) -> list[str]:
        outs = [self.name(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs

    def one(self, op_type: str, inputs: list[str], **attrs) -> str:
        return self.op(op_type, inputs, 1, **attrs)[0]

    def act(self, x: str, activation: str) -> str:
        op = _ONNX_ACT[activation]
        if op is None:
            return x
        return self.one(op, [x], alpha=0.01) if op == "LeakyRelu" else self.one(op, [x])

    def model(self, inputs: list, outputs: list, doc: str) -> onnx.ModelProto:
        graph = helper.make_graph(self.nodes, "dmpc_codec", inputs, outputs, initializer=self.inits, doc_string=doc)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dmpc")
        model.ir_version = 8
        onnx.checker.check_model(model)
        return model


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _fnn_layers(seq: torch.nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(_np(m.weight), _np(m.bias)) for m in seq if isinstance(m, torch.nn.Linear)]


def _emit_fnn(g: _Graph, x: str, layers: list[tuple[np.ndarray, np.ndarray]], activation: str) -> str:
    for k, (w, b) in enumerate(layers):
        x = g.one("Gemm", [x, g.const(w.T), g.const(b)])
        if k < len(layers) - 1:
            x = g.act(x, activation)
    return x


def _onnx_gates(w: np.ndarray) -> np.ndarray:
    """Returns torch's (i, f, g, o) gate blocks reordered to ONNX LSTM's (i, o, f, c)."""
    i, f, gg, o = np.split(w, 4, axis=0)
    return np.concatenate([i, o, f, gg], axis=0)


def encoder_model(model: Codec) -> onnx.ModelProto:
    """Returns the encoder graph: plans (B, H, 2) normalised -> latent (B, 10)."""
    a, g = model.arch, _Graph()
    if a.name == "ae":
        flat = g.one("Reshape", ["plans", g.const(np.array([-1, 2 * a.horizon]))])
        latent = _emit_fnn(g, flat, _fnn_layers(model.enc_fnn), a.activation)
    else:
        lstm, n = model.encoder, a.hidden
        x = g.one("Transpose", ["plans"], perm=[1, 0, 2])  # (H, B, 2)
        w_proj_prev = None
        for layer in range(a.layers):
            w_ih = _np(getattr(lstm, f"weight_ih_l{layer}"))
            w_hh = _np(getattr(lstm, f"weight_hh_l{layer}"))
            bias = _np(getattr(lstm, f"bias_ih_l{layer}")) + _np(getattr(lstm, f"bias_hh_l{layer}"))
            if a.proj:  # projected recurrence: W_hh h_proj = (W_hh W_hr) h
                w_hr = _np(getattr(lstm, f"weight_hr_l{layer}"))
                w_hh = w_hh @ w_hr
                if w_proj_prev is not None:
                    w_ih = w_ih @ w_proj_prev
                w_proj_prev = w_hr
            b = np.concatenate([_onnx_gates(bias), np.zeros(4 * n)])[None]
            y, h, c = g.op("LSTM", [x, g.const(_onnx_gates(w_ih)[None]), g.const(_onnx_gates(w_hh)[None]), g.const(b)],
                           3, hidden_size=n)
            x = g.one("Squeeze", [y, g.const(np.array([1]))])  # (H, B, n)
        axis0 = g.const(np.array([0]))
        h = g.one("Squeeze", [h, axis0])  # (B, n)
        c = g.one("Squeeze", [c, axis0])
        if a.name in ("shred", "lstm-fflh"):
            latent = g.one("Identity", [h])
        elif a.name == "cell-lstm":
            latent = g.one("Identity", [c])
        elif a.name == "lstmp":
            latent = g.one("Concat", [c, g.one("MatMul", [h, g.const(w_proj_prev.T)])], axis=1)
        else:
            ffl = g.one("Gemm", [g.act(h, a.activation), g.const(_np(model.enc_ffl.weight).T), g.const(_np(model.enc_ffl.bias))])
            latent = g.one("Concat", [c, ffl], axis=1)
    assert g.nodes[-1].output[0] == latent  # the last node computes the latent: give it its interface name
    g.nodes[-1].output[0] = "latent"
    h_dim: str | int = a.horizon if a.name in FIXED_HORIZON else "H"
    inputs = [helper.make_tensor_value_info("plans", TensorProto.FLOAT, ["B", h_dim, 2])]
    outputs = [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", LATENT])]
    return g.model(inputs, outputs, f"dmpc {a.name} encoder")


def decoder_model(model: Codec, max_horizon: int = 25, fold: bool = True) -> onnx.ModelProto:
    """Returns the decoder graph: latent (B, 10) -> plans (B, H, 2) (fixed H) or steps (B, max_horizon, 2).

    For the LSTM decoders, steps[:, tau - 1] is the output of decoder step tau = u(H - tau); the runtime
    takes the first H steps and reverses them. Each layer of each step is one native ONNX LSTM node
    with sequence length 1, whose state outputs (1, B, n) feed the next node directly.
    """
    a, g = model.arch, _Graph()
    if a.name in FIXED_HORIZON:
        out = _emit_fnn(g, "latent", _fnn_layers(model.dec_fnn), a.activation)
        g.one("Reshape", [out, g.const(np.array([-1, a.horizon, 2]))])
        g.nodes[-1].output[0] = "plans"
        return g.model([helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", LATENT])],
                       [helper.make_tensor_value_info("plans", TensorProto.FLOAT, ["B", a.horizon, 2])],
                       f"dmpc {a.name} decoder")
    dec, n, layers = model.decoder, a.hidden, a.layers
    w_ih = [_np(p) for p in dec.w_ih]
    w_hh = [_np(p) for p in dec.w_hh]
    bias = [_np(p) for p in dec.b]
    if a.proj:  # fold every projection into the matrices that consume it
        w_hr = [_np(p) for p in dec.w_hr]
        w_hh = [w_hh[k] @ w_hr[k] for k in range(layers)]
        w_ih = [w_ih[0]] + [w_ih[k] @ w_hr[k - 1] for k in range(1, layers)]
        head_w, head_b, phi = w_hr[-1], np.zeros(2), "identity"
    else:
        head_w, head_b = _np(model.head.weight), _np(model.head.bias)
        phi = "identity" if a.name == "cell-lstm" else a.activation
    # Feedback: u_tau = head_w phi(top_tau) + head_b enters layer 0 as W_ih0 u: fold it into layer 0.
    fold_w, fold_b = w_ih[0] @ head_w, bias[0] + w_ih[0] @ head_b

    def weights(w: np.ndarray) -> str:  # (4n, k) torch order -> (1, 4n, k) ONNX order
        return g.const(_onnx_gates(w)[None])

    def biases(b: np.ndarray) -> str:
        return g.const(np.concatenate([_onnx_gates(b[:, None])[:, 0], np.zeros(4 * n)])[None])

    def lstm(x: str, w: str, r: str, b: str, h: str | None = None, c: str | None = None) -> tuple[str, str]:
        _, h_new, c_new = g.op("LSTM", [x, w, r, b] + (["", h, c] if h else []), 3, hidden_size=n)
        g.nodes[-1].output[0] = ""  # Y is not needed, only the states (1, B, n)
        return h_new, c_new

    zl = g.one("Unsqueeze", ["latent", g.const(np.array([0]))])  # (1, B, 10)
    r = [weights(w) for w in w_hh]
    if a.name == "cell-lstm":  # u0 = 0, h0 = 0, c0 = latent
        zeros = g.one("Mul", [zl, g.const(np.zeros(1))])
        state = [lstm(zeros, g.const(np.zeros((1, 4 * n, LATENT))), r[0], biases(bias[0]), zeros, zl)]
    elif a.name in ("lstmp", "lstm-ffl"):  # h0 = 0, c0 = latent[:n], u0 = latent[n:]
        c_in, u0 = g.op("Split", [zl, g.const(np.array([n, LATENT - n]))], 2, axis=2)
        zeros = g.one("Mul", [c_in, g.const(np.zeros(1))])
        state = [lstm(u0, weights(w_ih[0]), r[0], biases(bias[0]), zeros, c_in)]
    else:  # lstm-fflh: h0 = latent, c0 = 0, u0 = FFL(latent): as if the latent were the previous top output
        zeros = g.one("Mul", [zl, g.const(np.zeros(1))])
        state = [lstm(g.act(zl, phi), weights(fold_w), r[0], biases(fold_b), zl, zeros)]
    w_up = [""] + [weights(w_ih[k]) for k in range(1, layers)]
    b_up = [""] + [biases(bias[k]) for k in range(1, layers)]
    for k in range(1, layers):  # upper layers start from zero states
        state.append(lstm(state[k - 1][0], w_up[k], r[k], b_up[k]))
    if layers == 1 and phi == "identity" and fold:
        # Autonomous recurrence: with one layer and a linear output map, the fed-back input is linear in
        # h, so steps 2..H are one LSTM with R = W_hh + W_ih W_head and no input: one node for all steps.
        h1, c1 = state[0]
        xz = g.one("Expand", [g.one("Mul", [h1, g.const(np.zeros(1))]), g.const(np.array([max_horizon - 1, 1, 1]))])
        y, _, _ = g.op("LSTM", [xz, g.const(np.zeros((1, 4 * n, n))), weights(w_hh[0] + fold_w), biases(fold_b), "",
                                h1, c1], 3, hidden_size=n)
        g.nodes[-1].output[1] = g.nodes[-1].output[2] = ""
        rest = g.one("Squeeze", [y, g.const(np.array([1]))])  # (Hmax - 1, B, n)
        seq = g.one("Transpose", [g.one("Concat", [h1, rest], axis=0)], perm=[1, 0, 2])
        g.one("Add", [g.one("MatMul", [seq, g.const(head_w.T)]), g.const(head_b)])
        g.nodes[-1].output[0] = "steps"
        return g.model([helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", LATENT])],
                       [helper.make_tensor_value_info("steps", TensorProto.FLOAT, ["B", max_horizon, 2])],
                       f"dmpc {a.name} decoder, one LSTM node for steps 2..{max_horizon}")
    tops = [g.act(state[-1][0], phi)]
    w0, b0 = weights(fold_w), biases(fold_b)
    if not fold:  # compute u = head(phi(top)) each step, as torch does (2 more nodes per step)
        w0, b0, head_wt, head_bt = weights(w_ih[0]), biases(bias[0]), g.const(head_w.T), g.const(head_b)
    for _ in range(1, max_horizon):
        x = tops[-1] if fold else g.one("Add", [g.one("MatMul", [tops[-1], head_wt]), head_bt])
        new = [lstm(x, w0, r[0], b0, *state[0])]
        for k in range(1, layers):
            new.append(lstm(new[k - 1][0], w_up[k], r[k], b_up[k], *state[k]))
        state = new
        tops.append(g.act(state[-1][0], phi))
    seq = g.one("Transpose", [g.one("Concat", tops, axis=0)], perm=[1, 0, 2])  # (B, Hmax, n)
    g.one("Add", [g.one("MatMul", [seq, g.const(head_w.T)]), g.const(head_b)])  # all outputs at once
    g.nodes[-1].output[0] = "steps"
    return g.model([helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", LATENT])],
                   [helper.make_tensor_value_info("steps", TensorProto.FLOAT, ["B", max_horizon, 2])],
                   f"dmpc {a.name} decoder, unrolled for {max_horizon} steps")


def parity_report(model: Codec, encoder: onnx.ModelProto, decoder: onnx.ModelProto,
                  data: dict[int, np.ndarray]) -> dict[str, float]:
    """Returns the largest onnxruntime-vs-torch differences on held-out data: absolute and scaled.

    `scaled` is max |ort - torch| / max(1, |torch|): absolute for plans (normalised, |u| <= 1) and
    relative for large latents (an LSTM cell state of 20 has a float32 spacing of 2e-6).
    `torch_float32_noise` is how far torch's own float32 result is from the same model in float64.
    """
    enc, dec = session(encoder.SerializeToString()), session(decoder.SerializeToString())
    out = {"latent_max_abs": 0.0, "plan_max_abs": 0.0, "scaled": 0.0, "torch_float32_noise": 0.0}
    model.eval()
    exact = copy.deepcopy(model).double()  # the same model in float64: its float32 rounding floor
    for horizon, plans in data.items():
        x = plans.astype(np.float32)
        with torch.no_grad():
            z_t = model.encode(torch.from_numpy(x))
            y_t = model.decode(z_t, horizon).numpy()
            z_64 = exact.encode(torch.from_numpy(x).double()).numpy()
            y_64 = exact.decode(z_t.double(), horizon).numpy()
        z_t = z_t.numpy()
        out["torch_float32_noise"] = max(out["torch_float32_noise"], float(np.max(np.abs(y_t - y_64))),
                                         float(np.max(np.abs(z_t - z_64) / np.maximum(1.0, np.abs(z_64)))))
        z_o = enc.run(None, {"plans": x})[0]
        y_o = dec.run(None, {"latent": z_t})[0]
        y_o = y_o if model.arch.name in FIXED_HORIZON else y_o[:, :horizon][:, ::-1]
        out["latent_max_abs"] = max(out["latent_max_abs"], float(np.max(np.abs(z_o - z_t))))
        out["plan_max_abs"] = max(out["plan_max_abs"], float(np.max(np.abs(y_o - y_t))))
        for got, ref in ((z_o, z_t), (y_o, y_t)):
            out["scaled"] = max(out["scaled"], float(np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref)))))
    return out


def parity(model: Codec, encoder: onnx.ModelProto, decoder: onnx.ModelProto, data: dict[int, np.ndarray]) -> float:
    """Returns max |ort - torch| / max(1, |torch|) over latents and decoded plans on held-out data."""
    return parity_report(model, encoder, decoder, data)["scaled"]


def sha256(path: Path) -> str:
    """Returns the hex sha256 of a file."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def versions() -> dict[str, str]:
    """Returns the library versions that made a bundle."""
    return {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
            "onnx": onnx.__version__, "onnxruntime": ort.__version__}


def export(model: Codec, out_dir: Path, info: dict, held_out: dict[int, np.ndarray], max_horizon: int = 25,
           min_horizon: int = 18, tolerance: float = 1e-5) -> dict:
    """Returns the manifest written to out_dir with encoder.onnx and decoder.onnx; raises if parity fails."""
    a = model.arch
    fixed = a.name in FIXED_HORIZON
    encoder, decoder = encoder_model(model), decoder_model(model, max_horizon)
    report = parity_report(model, encoder, decoder, held_out)
    # 1e-5, unless torch's own float32 rounding is already of that size (a trained LSTM decoder with
    # cell states of 20 over 25 steps): then twice that floor. An export bug is orders larger.
    limit = max(tolerance, 2.0 * report["torch_float32_noise"])
    if not report["scaled"] <= limit:
        raise RuntimeError(f"{a.name}: onnxruntime differs from torch by {report['scaled']:.2e} > {limit:.1e}")
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx.save(encoder, out_dir / "encoder.onnx")
    onnx.save(decoder, out_dir / "decoder.onnx")
    manifest = {
        "format": "dmpc-codec/1",
        "kind": "onnx",
        "name": a.name,
        "architecture": a.name,
        "constructor": a.to_dict(),
        "latent_size": LATENT,
        "latent_dtype": "<f4",
        "horizons_trained": sorted(int(h) for h in info.get("horizons", [a.horizon])),
        "horizon_range": [a.horizon, a.horizon] if fixed else [min_horizon, max_horizon],
        "decoder_output": "plans" if fixed else "reverse_steps",
        "normalisation": {"kind": "input_box", "divide_by": info.get("box_upper", [1.0, 1.0])},
        "validation_loss": info.get("validation_loss"),
        "parity_max_abs": max(report["latent_max_abs"], report["plan_max_abs"]),
        "parity": {**report, "tolerance": limit, "held_out_sequences": {str(h): len(v) for h, v in held_out.items()},
                   "criterion": "max |onnxruntime - torch| / max(1, |torch|) over latents and plans"},
        "data_fingerprint": info.get("data_fingerprint"),
        "training": info.get("training", {}),
        "versions": versions(),
        "files": {f: {"sha256": sha256(out_dir / f), "bytes": (out_dir / f).stat().st_size}
                  for f in ("encoder.onnx", "decoder.onnx")},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def export_pca(train_plans: np.ndarray, out_dir: Path, info: dict, components: int = 10) -> dict:
    """Returns the manifest of the pca10 bundle fitted on normalised H = 20 training plans (S, H, 2)."""
    from dmpc.baselines import PcaCodec, fit_pca

    mean, comps = fit_pca(train_plans, components)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.save(out_dir / "mean.npy", mean.astype("<f8"), allow_pickle=False)
    np.save(out_dir / "components.npy", comps.astype("<f8"), allow_pickle=False)
    codec = PcaCodec(mean, comps)
    val = info.get("val_plans")
    mse = None
    if val is not None:
        mse = float(np.mean((codec.decode(codec.encode(val), val.shape[1]) - val) ** 2))
    manifest = {
        "format": "dmpc-codec/1", "kind": "pca", "name": "pca10", "architecture": "pca",
        "latent_size": components, "latent_dtype": "<f4", "horizons_trained": [int(train_plans.shape[1])],
        "horizon_range": [int(train_plans.shape[1])] * 2,
        "normalisation": {"kind": "input_box", "divide_by": info.get("box_upper", [1.0, 1.0])},
        "validation_loss": mse, "data_fingerprint": info.get("data_fingerprint"),
        "training": {"fitted_sequences": int(len(train_plans)), "method": "SVD of the centred training split"},
        "versions": versions(),
        "files": {f: {"sha256": sha256(out_dir / f), "bytes": (out_dir / f).stat().st_size}
                  for f in ("mean.npy", "components.npy")},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
