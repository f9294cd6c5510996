"""Export a trained torch codec as two ONNX files plus manifest.json, and check parity with torch.

    dmpc train build --quick --out build/models-quick   # runs this

The graphs are written by hand with `onnx.helper` from the torch weights rather than traced: the
encoder uses the native ONNX LSTM op (one kernel per layer for the whole sequence). The decoder's
cost at batch 1 is onnxruntime's per-node overhead, not arithmetic (measured on the 2-core dev box,
medians of chained nodes): a session run costs about 4.3 us, an elementwise node 0.25..0.3 us, a Gemm
0.35 us, a native LSTM node of sequence length 1 about 2.6 us with its bias input B and 2.0 us
without it, while each further step inside one LSTM node costs only about 0.2 us. Hence:
  * with one layer and a linear output map (cell-lstm, LSTMP) the decoder is an autonomous
    recurrence, h_tau = LSTM(h_tau-1; R = W_hh + W_ih W_head): all steps are one LSTM node;
  * otherwise (a relu/tanh FFL in the feedback, or two layers) every layer of every step is one native
    LSTM node, the feedback phi(top) its input, with the output map folded into layer 0's weights
    (W_ih W_head); no per-step output layer is computed. A cell built from elementwise nodes (Gemm,
    Sigmoid, Split, 3 Mul, Add, Tanh, Relu: 9 nodes) is slower (3.5 us per step vs 2.85 us for
    LSTM + Relu), and no ONNX activation is tanh(relu(.)), which a one-node recurrence with the relu
    in the loop would need, so these decoders stay unrolled;
  * no LSTM node gets a bias input: each layer has one extra "bias unit" whose output is 1 (its gates
    get +SATURATE = 40 from itself, and sigmoid(40) = tanh(C_BIAS = 20) = 1.0 in float32; its cell input
    is tanh(0) = 0), and the biases are R's column for it. That saves 0.6 us per node, 25 % of
    lstm-ffl's and lstm-fflh's decode (15 and 30 us at H = 25);
  * initial states and the first input come from the latent by one MatMul with a 0/1 selection
    (exact), one Add of the constants and one Split; LSTMP's projections are folded into the next
    matrices (W_hh W_hr, W_ih W_hr); the per-step outputs are mapped to input pairs once at the end by
    one MatMul over all steps (the bias unit's row adds head_b when phi(1) = 1).
What remains is the floor of this design: lstm-ffl runs 50 LSTM nodes (2 layers x 25 steps, strictly
sequential because every step's input is the previous step's top output), about 100 us on their own.
A variable-horizon decoder is unrolled for `max_horizon` steps; decoding H <= max_horizon takes the
first H steps (the recurrence emits u(H-1), u(H-2), ... and does not depend on H otherwise).

A scaled variant (`Arch.scaled`) is the same graphs wrapped: the encoder divides the plan by
s = max(max |u|, SCALE_FLOOR) first (Abs, ReduceMax, Max, Div) and appends s to the code (Reshape,
Concat); the decoder splits s off the 11 numbers and multiplies the output by it (Split and one Mul;
Unsqueeze too for the LSTM decoders' steps), so its decode pays two or three nodes more.

Why one module of about 590 lines: every graph here is written by hand from the torch weights of models.py, and
the parity check at the end holds each one to torch; an encoder, its decoders and the check that they agree with
torch are read together, and a tenth of the module is this docstring.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import platform
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

from dmpc.onnx_codec import session
from schemas.codec import WEIGHTS_FILE
from training.models import FIXED_HORIZON, LATENT, SCALE_FLOOR, Arch, Codec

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
    if a.scaled:
        _scale_encoder(g)
    inputs = [helper.make_tensor_value_info("plans", TensorProto.FLOAT, ["B", h_dim, 2])]
    outputs = [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", a.latent_size])]
    return g.model(inputs, outputs, f"dmpc {a.codec_name} encoder")


def _rename(g: _Graph, old: str, new: str) -> None:
    for node in g.nodes:
        for names in (node.input, node.output):
            for k, name in enumerate(names):
                if name == old:
                    names[k] = new


def _scale_encoder(g: _Graph) -> None:
    """Wraps an encoder graph (plans -> latent): plans / max(s, SCALE_FLOOR) go in, s = max |plans| is appended."""
    _rename(g, "plans", "scale/unit_plans")
    _rename(g, "latent", "scale/code")
    body, g.nodes = g.nodes, []
    s = g.one("ReduceMax", [g.one("Abs", ["plans"])], axes=[1, 2], keepdims=1)  # (B, 1, 1)
    g.nodes.append(helper.make_node("Div", ["plans", g.one("Max", [s, g.const(np.array(SCALE_FLOOR))])],
                                    ["scale/unit_plans"]))
    g.nodes.extend(body)
    g.nodes.append(helper.make_node("Concat", ["scale/code", g.one("Reshape", [s, g.const(np.array([-1, 1]))])],
                                    ["latent"], axis=1))


def _scale_decoder(g: _Graph, output: str) -> None:
    """Wraps a decoder graph (latent -> output): the code is latent[:, :10], the output is multiplied by latent[:, 10]."""
    _rename(g, "latent", "scale/code")
    body, g.nodes = g.nodes, []
    g.nodes.append(helper.make_node("Split", ["latent", g.const(np.array([LATENT, 1]))], ["scale/code", "scale/s"],
                                    axis=1))
    g.nodes.extend(body)
    last = g.nodes[-1]
    if last.op_type == "Reshape":  # fixed horizon: scale the (B, 2H) rows before they become (B, H, 2)
        last.input[0] = g.one("Mul", [last.input[0], "scale/s"])
        g.nodes.append(g.nodes.pop(-2))  # the Mul was appended after the Reshape that consumes it
        return
    _rename(g, output, "scale/unit_out")
    s = g.one("Unsqueeze", ["scale/s", g.const(np.array([2]))])  # (B, 1, 1)
    g.nodes.append(helper.make_node("Mul", ["scale/unit_out", s], [output]))


# The bias unit (see the module docstring): its i, f, o gates get this pre-activation from its own output
# 1 and saturate to exactly 1.0 in float32; its cell state stays C_BIAS, and tanh(C_BIAS) is 1.0 too.
SATURATE = 40.0
C_BIAS = 20.0


def _with_bias_unit(w_in: np.ndarray, w_hh: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (W, R), both (1, 4m, m) in ONNX gate order, for a layer of n units plus the bias unit (m = n + 1).

    w_in (4n, k <= m) maps the first k columns of the input, w_hh (4n, n) the state, bias (4n,) is carried
    by R's last column: R @ [h, 1] = W_hh h + b. The bias unit's own rows hold only SATURATE (i, f, o).
    """
    n = w_hh.shape[1]
    m = n + 1
    w, r = np.zeros((4 * m, m)), np.zeros((4 * m, m))
    for gate in range(4):  # torch order i, f, g, o
        rows, src = slice(gate * m, gate * m + n), slice(gate * n, (gate + 1) * n)
        w[rows, :w_in.shape[1]] = w_in[src]
        r[rows, :n] = w_hh[src]
        r[rows, n] = bias[src]
        if gate != 2:
            r[gate * m + n, n] = SATURATE
    return _onnx_gates(w)[None], _onnx_gates(r)[None]


def _from_latent(g: _Graph, blocks: list[tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """Returns one tensor (r, B, m) per block (select (r, 10, m), offset (r, 1, m)): latent @ select + offset.

    All blocks come from one MatMul (a 0/1 selection: exact), one Add and one Split.
    """
    select = np.concatenate([b[0] for b in blocks])
    offset = np.concatenate([b[1] for b in blocks])
    y = g.one("Add", [g.one("MatMul", ["latent", g.const(select)]), g.const(offset)])
    if len(blocks) == 1:
        return [y]
    return g.op("Split", [y, g.const(np.array([len(b[0]) for b in blocks]))], len(blocks), axis=0)


def _block(m: int, rows: int = 1, first: int = 0, count: int = 0, last: float = 0.0):
    """Returns a (select, offset) block: row 0 gets latent[first:first + count] in its first columns, every
    row `last` in column m - 1 (the bias unit's value)."""
    select, offset = np.zeros((rows, LATENT, m)), np.zeros((rows, 1, m))
    select[0, first + np.arange(count), np.arange(count)] = 1.0
    offset[:, 0, m - 1] = last
    return select, offset


def _decoder_weights(model: Codec) -> dict:
    """Returns the decoder's float64 weights with LSTMP's projections and the output feedback folded in."""
    a, dec = model.arch, model.decoder
    w_ih = [_np(p) for p in dec.w_ih]
    w_hh = [_np(p) for p in dec.w_hh]
    bias = [_np(p) for p in dec.b]
    if a.proj:  # fold every projection into the matrices that consume it
        w_hr = [_np(p) for p in dec.w_hr]
        w_hh = [w_hh[k] @ w_hr[k] for k in range(a.layers)]
        w_ih = [w_ih[0]] + [w_ih[k] @ w_hr[k - 1] for k in range(1, a.layers)]
        head_w, head_b, phi = w_hr[-1], np.zeros(2), "identity"
    else:
        head_w, head_b = _np(model.head.weight), _np(model.head.bias)
        phi = "identity" if a.name == "cell-lstm" else a.activation
    # Feedback: u = head_w phi(top) + head_b enters layer 0 as W_ih0 u: fold it into layer 0.
    return {"w_ih": w_ih, "w_hh": w_hh, "bias": bias, "head_w": head_w, "head_b": head_b, "phi": phi,
            "fold_w": w_ih[0] @ head_w, "fold_b": bias[0] + w_ih[0] @ head_b}


def _initial_blocks(a, m: int) -> tuple[list, tuple | None, bool]:
    """Returns the (h, c) blocks of every layer, the first input's block and whether the first input is phi(h0).

    The first input block holds u0 in its first columns (cell-lstm: u0 = 0). lstm-fflh starts as if the
    latent were the previous top output, u0 = FFL(latent), so its first input is phi(h0) like every later one.
    """
    n = m - 1
    if a.name == "cell-lstm":  # h0 = 0, c0 = latent, u0 = 0
        h0, c0, u0 = _block(m, last=1.0), _block(m, count=n, last=C_BIAS), _block(m)
    elif a.name in ("lstmp", "lstm-ffl"):  # h0 = 0, c0 = latent[:n], u0 = latent[n:]
        h0, c0 = _block(m, last=1.0), _block(m, count=n, last=C_BIAS)
        u0 = _block(m, first=n, count=LATENT - n)
    else:  # lstm-fflh: h0 = latent, c0 = 0
        h0, c0, u0 = _block(m, count=n, last=1.0), _block(m, last=C_BIAS), None
    upper = [_block(m, last=1.0), _block(m, last=C_BIAS)] * (a.layers - 1)  # upper layers start at zero
    states = [h0, c0] + upper
    return states, u0, u0 is None


def _emit_steps(g: _Graph, seq: str, wt: dict, m: int) -> None:
    """Maps the per-step outputs phi([h, 1]) (Hmax, B, m) to steps (B, Hmax, 2) with one MatMul."""
    head = np.concatenate([wt["head_w"].T, np.zeros((1, 2))])
    one_stays_one = wt["phi"] in ("identity", "relu", "leaky_relu")  # phi(1) = 1: the bias unit adds head_b
    if one_stays_one:
        head[-1] = wt["head_b"]
    out = g.one("MatMul", [seq, g.const(head)])
    if not one_stays_one:
        out = g.one("Add", [out, g.const(wt["head_b"])])
    g.one("Transpose", [out], perm=[1, 0, 2])
    g.nodes[-1].output[0] = "steps"


def _lstm(g: _Graph, x: str, w: str, r: str, h: str, c: str, m: int, y: bool = False) -> tuple[str, str, str]:
    """Returns (Y, h, c) of one native LSTM node without a bias input (the bias unit carries it)."""
    g.op("LSTM", [x, w, r, "", "", h, c], 3, hidden_size=m)
    if not y:
        g.nodes[-1].output[0] = ""
    return tuple(g.nodes[-1].output)


def _autonomous_decoder(g: _Graph, a, wt: dict, m: int, max_horizon: int) -> None:
    """One LSTM node for all steps: with one layer and a linear output the fed-back input is linear in h.

    R = [W_hh + W_ih W_head | b_fold]; the first step's own input u0 and bias come in through X_1 = [u0, 1]
    (weights [W_ih | b - b_fold]), every later X_t is 0. X is built with the initial states.
    """
    states, u0, from_top = _initial_blocks(a, m)
    n = m - 1
    k0 = LATENT - n if a.name in ("lstmp", "lstm-ffl") else 0  # the width of u0 (cell-lstm: u0 = 0)
    w_in = np.zeros((4 * n, m))
    if not from_top:
        w_in[:, :k0] = wt["w_ih"][0][:, :k0]
        w_in[:, k0] = wt["bias"][0] - wt["fold_b"]
        select, offset = _block(m, rows=max_horizon, first=n, count=k0)
        offset[0, 0, k0] = 1.0  # the first step's indicator
    else:
        select, offset = _block(m, rows=max_horizon)
    x, h0, c0 = _from_latent(g, [(select, offset)] + states)
    w, r = _with_bias_unit(w_in, wt["w_hh"][0] + wt["fold_w"], wt["fold_b"])
    y, _, _ = _lstm(g, x, g.const(w), g.const(r), h0, c0, m, y=True)
    g.nodes[-1].output[1] = g.nodes[-1].output[2] = ""
    _emit_steps(g, g.one("Squeeze", [y, g.const(np.array([1]))]), wt, m)


def _unrolled_decoder(g: _Graph, a, wt: dict, m: int, max_horizon: int) -> None:
    """One LSTM node per layer and step; the top output phi([h, 1]) is the next step's input."""
    states, u0, from_top = _initial_blocks(a, m)
    pad = np.zeros((4 * (m - 1), 1))
    fold = [g.const(t) for t in _with_bias_unit(np.hstack([wt["fold_w"], pad]), wt["w_hh"][0], wt["fold_b"])]
    upper = [[g.const(t) for t in _with_bias_unit(np.hstack([wt["w_ih"][k], pad]), wt["w_hh"][k], wt["bias"][k])]
             for k in range(1, a.layers)]
    tensors = _from_latent(g, states + ([] if from_top else [u0]))
    h, c = tensors[0:2 * a.layers:2], tensors[1:2 * a.layers:2]
    if from_top:
        x, layer0 = g.act(h[0], wt["phi"]), fold
    else:
        x = tensors[-1]
        layer0 = [g.const(t) for t in _with_bias_unit(wt["w_ih"][0], wt["w_hh"][0], wt["bias"][0])]
    tops = []
    for _ in range(max_horizon):
        _, h[0], c[0] = _lstm(g, x, *layer0, h[0], c[0], m)
        for k in range(1, a.layers):
            _, h[k], c[k] = _lstm(g, h[k - 1], *upper[k - 1], h[k], c[k], m)
        x, layer0 = g.act(h[-1], wt["phi"]), fold
        tops.append(x)
    _emit_steps(g, g.one("Concat", tops, axis=0), wt, m)


def decoder_model(model: Codec, max_horizon: int = 25) -> onnx.ModelProto:
    """Returns the decoder graph: latent (B, 10) -> plans (B, H, 2) (fixed H) or steps (B, max_horizon, 2).

    For the LSTM decoders, steps[:, tau - 1] is the output of decoder step tau = u(H - tau); the runtime
    takes the first H steps and reverses them.
    """
    a, g = model.arch, _Graph()
    latent = [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["B", a.latent_size])]
    if a.name in FIXED_HORIZON:
        out = _emit_fnn(g, "latent", _fnn_layers(model.dec_fnn), a.activation)
        g.one("Reshape", [out, g.const(np.array([-1, a.horizon, 2]))])
        g.nodes[-1].output[0] = "plans"
        if a.scaled:
            _scale_decoder(g, "plans")
        return g.model(latent, [helper.make_tensor_value_info("plans", TensorProto.FLOAT, ["B", a.horizon, 2])],
                       f"dmpc {a.codec_name} decoder")
    wt, m = _decoder_weights(model), a.hidden + 1
    autonomous = a.layers == 1 and wt["phi"] == "identity"
    (_autonomous_decoder if autonomous else _unrolled_decoder)(g, a, wt, m, max_horizon)
    if a.scaled:
        _scale_decoder(g, "steps")
    kind = "one LSTM node for all" if autonomous else "one LSTM node per layer and step,"
    return g.model(latent, [helper.make_tensor_value_info("steps", TensorProto.FLOAT, ["B", max_horizon, 2])],
                   f"dmpc {a.codec_name} decoder, {kind} {max_horizon} steps")


def parity_report(model: Codec, encoder: onnx.ModelProto, decoder: onnx.ModelProto,
                  data: dict[int, np.ndarray], decode_horizon: int | None = None) -> dict[str, float]:
    """Returns the largest onnxruntime-vs-torch differences on held-out data: absolute and scaled.

    `scaled` is max |ort - torch| / max(1, |torch|): absolute for plans (normalised, |u| <= 1) and
    relative for large latents (an LSTM cell state of 20 has a float32 spacing of 2e-6).
    `torch_float32_noise` is how far torch's own float32 result is from the same model in float64, and
    `ort_float64_error` how far onnxruntime's is (scaled alike): the exact model is the reference of both.
    decode_horizon: decode every latent to this H instead of its plan's (the long decoder, H beyond the data).
    """
    enc, dec = session(encoder.SerializeToString()), session(decoder.SerializeToString())
    out = {"latent_max_abs": 0.0, "plan_max_abs": 0.0, "scaled": 0.0, "torch_float32_noise": 0.0,
           "ort_float64_error": 0.0}
    model.eval()
    exact = copy.deepcopy(model).double()  # the same model in float64: its float32 rounding floor
    for plan_horizon, plans in data.items():
        horizon = decode_horizon or plan_horizon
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
        out["scaled"] = max(out["scaled"], _scaled_gap(z_o, z_t), _scaled_gap(y_o, y_t))
        out["ort_float64_error"] = max(out["ort_float64_error"], _scaled_gap(z_o, z_64), _scaled_gap(y_o, y_64))
    return out


def _scaled_gap(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))))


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


def _parity_limit(report: dict, tolerance: float) -> float:
    # 1e-5, unless torch's own float32 rounding is already of that size (a trained LSTM decoder with
    # cell states of 20 over 25 steps): then twice that floor. An export bug is orders larger. Shipped
    # lstm-ffl (cell states up to 24.9, whose float32 spacing is 1.9e-6, carried through 50 cells):
    # onnxruntime is 8.6e-6 from the float64 model, torch float32 9.9e-6, so the two float32 results,
    # rounding differently (MLAS vs torch kernels, folded weights), are 1.15e-5 apart.
    return max(tolerance, 2.0 * report["torch_float32_noise"])


def float32_budget(arch: Arch, steps: int) -> float:
    """Returns the first-order float32 rounding budget of `steps` encoder plus decoder LSTM cells per layer.

    Each rounded operation adds at most u = 2^-24 relative error, a dot product of k terms at most gamma_k ~ k u
    (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., 2002, sections 2.2 and 3.1). One cell rounds
    its gates' pre-activations (k = input + recurrent state + the two bias vectors of ONNX's LSTM), the cell update
    f c + i g, tanh (c) and o tanh (c) (4 more), and LSTMP's projection (k = hidden); a contracting recurrence
    passes each cell's error on at most once. Not counted: the error of the kernels' tanh and sigmoid
    approximations. SHRED's FNN decoder has no recurrence: its budget is the encoder's; the AE has no LSTM at all
    (0: only the tolerance applies). An export bug (a transposed weight, a gate out of order) is 1e-3 and more.
    """
    if arch.name == "ae":
        return 0.0
    rec = arch.proj or arch.hidden
    per_cell = (2 + rec + 2) + 4 + (arch.hidden if arch.proj else 0)
    cells = arch.layers * (steps if arch.name in FIXED_HORIZON else 2 * steps)
    return cells * per_cell * 2.0 ** -24


def parity_passes(report: dict, tolerance: float, budget: float) -> bool:
    """True when onnxruntime computes the trained model: within `tolerance` (or twice torch's own float32 noise) of
    torch float32, or within the float32 rounding budget of the exact (float64) model. The second rule admits a
    kernel that rounds differently from torch's (onnxruntime's LSTM on a one-layer LSTMP: 2.2e-5 from float64
    where torch float32 is 2.6e-6) without loosening the check of the graph itself."""
    return (report["scaled"] <= _parity_limit(report, tolerance)
            or report.get("ort_float64_error", math.inf) <= max(tolerance, budget))


def export(model: Codec, out_dir: Path, info: dict, held_out: dict[int, np.ndarray], max_horizon: int = 25,
           min_horizon: int = 18, long_horizon: int = 0, tolerance: float = 1e-5) -> dict:
    """Returns the manifest written to out_dir with encoder.onnx and decoder.onnx; raises if parity fails.

    long_horizon > max_horizon adds decoder_h<long>.onnx for H = max_horizon + 1 .. long_horizon, so the
    common horizons keep the shorter (faster) graph; its parity decodes the held-out latents to long_horizon.
    """
    a = model.arch
    fixed = a.name in FIXED_HORIZON
    encoder, decoder = encoder_model(model), decoder_model(model, max_horizon)
    report = parity_report(model, encoder, decoder, held_out)
    decoders = {"decoder.onnx": max_horizon}
    long = None
    if not fixed and long_horizon > max_horizon:
        long = decoder_model(model, long_horizon)
        long_report = parity_report(model, encoder, long, held_out, decode_horizon=long_horizon)
        long_report["float32_budget"] = float32_budget(a, long_horizon)
        if not parity_passes(long_report, tolerance, long_report["float32_budget"]):
            raise RuntimeError(f"{a.codec_name}: the H = {long_horizon} decoder differs from torch by {long_report['scaled']:.2e}")
        decoders[f"decoder_h{long_horizon}.onnx"] = long_horizon
        report = {**report, "long_decoder": long_report}
    limit = _parity_limit(report, tolerance)
    report["float32_budget"] = float32_budget(a, max(held_out))
    if not parity_passes(report, tolerance, report["float32_budget"]):
        raise RuntimeError(f"{a.codec_name}: onnxruntime differs from torch by {report['scaled']:.2e} > {limit:.1e} "
                           f"and from the float64 model by {report.get('ort_float64_error', math.nan):.2e} > "
                           f"{max(tolerance, report['float32_budget']):.1e}")
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx.save(encoder, out_dir / "encoder.onnx")
    onnx.save(decoder, out_dir / "decoder.onnx")
    stale = [f for f in out_dir.glob("decoder_h*.onnx") if f.name not in decoders]
    for f in stale:  # a long decoder of an earlier export with another long_horizon
        f.unlink()
    if long is not None:
        onnx.save(long, out_dir / f"decoder_h{long_horizon}.onnx")
    manifest = {
        "format": "dmpc-codec/1",
        "kind": "onnx",
        "name": a.codec_name,
        "architecture": a.name,
        "constructor": a.to_dict(),
        "latent_size": a.latent_size,
        "latent_dtype": "<f4",
        "horizons_trained": sorted(int(h) for h in info.get("horizons", [a.horizon])),
        "horizon_range": [a.horizon, a.horizon] if fixed else [min_horizon, max(decoders.values())],
        "decoder_output": "plans" if fixed else "reverse_steps",
        "decoders": [{"file": f, "steps": a.horizon if fixed else k} for f, k in decoders.items()],
        "normalisation": {"kind": "input_box", "divide_by": info.get("box_upper", [1.0, 1.0]),
                          **({"scale": {"kind": "max_abs", "latent_index": LATENT, "floor": SCALE_FLOOR}}
                             if a.scaled else {})},
        "validation_loss": info.get("validation_loss"),
        "parity_max_abs": max(report["latent_max_abs"], report["plan_max_abs"]),
        "parity": {**report, "tolerance": limit, "held_out_sequences": {str(h): len(v) for h, v in held_out.items()},
                   "criterion": "max |onnxruntime - torch| / max(1, |torch|) over latents and plans <= tolerance, "
                                "or onnxruntime's distance from the float64 model <= max(1e-5, float32_budget)"},
        "data_fingerprint": info.get("data_fingerprint"),
        "training": info.get("training", {}),
        "versions": versions(),
        "files": {f: {"sha256": sha256(out_dir / f), "bytes": (out_dir / f).stat().st_size}
                  for f in ("encoder.onnx", *decoders)},
    }
    write_weights(model, out_dir, manifest)
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def write_weights(model: Codec, out_dir: Path, manifest: dict) -> None:
    """Writes the model's state dict to out_dir/weights.npz and lists the file in manifest["files"]."""
    path = out_dir / WEIGHTS_FILE
    np.savez(path, **{k: v.detach().cpu().numpy() for k, v in model.state_dict().items()})
    manifest["files"][WEIGHTS_FILE] = {"sha256": sha256(path), "bytes": path.stat().st_size}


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
