"""The learned codecs at run time: an ONNX encoder/decoder pair run by onnxruntime (DESIGN section 5).

    python -c "from dmpc.codec import make_codec; c = make_codec('lstm-fflh'); print(c.supports(25))"

A bundle is models/<name>/{encoder.onnx, decoder.onnx, manifest.json}, written by
`dmpc train build`. Loading checks the manifest against the files (sha256) and the graphs'
inputs and outputs; any mismatch is a `CodecError` at load time, never a crash later. Sessions run
on one thread with spinning off, so a codec never competes with the solver for the CPU.

Horizons: shred and ae decode the H they were trained for (20). The LSTM decoders rebuild the plan
backwards (step tau emits u(H - tau)), so the first H steps of one recurrence serve every H; the
graph is unrolled for 25 steps (the trained 20..25) and accepts H from 18 (the paper's shortest test
horizon) up to that; a second graph unrolled for 30 steps (manifest `decoders`) serves 26..30, the
paper's longest test horizon, so the common horizons do not pay for the longer unroll. Other ranges
need only a re-export (`dmpc train export --max-horizon/--long-horizon`), no retraining.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from dmpc.codec import CodecError, check_latents, normalise, register
from dmpc.formation import InputBox

LEARNED = ("shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh", "ae")
# Their scale-equivariant variants (issue 14): the same graphs wrapped so that the plan's scale is the 11th
# number; to the runtime just bundles with latent_size 11 (docs/CODECS.md).
SCALED_SUFFIX = "-s"
SCALED = tuple(name + SCALED_SUFFIX for name in LEARNED)
FORMAT = "dmpc-codec/1"
DEFAULT_POLICY = "sender-exact"


def default_models_dir() -> Path:
    """Returns the models/ folder shipped beside the package (callers pass their own folder as `models_dir`)."""
    return Path(__file__).resolve().parents[1] / "models"


def read_manifest(bundle: Path, kind: str) -> dict:
    """Returns the manifest of a bundle after checking every listed file's sha256; raises CodecError."""
    path = bundle / "manifest.json"
    if not path.is_file():
        raise CodecError(f"codec bundle {bundle}: no manifest.json (run `dmpc train build`)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:  # RecursionError: nested too deep
        raise CodecError(f"codec bundle {bundle}: manifest.json is not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("kind") != kind:
        raise CodecError(f"codec bundle {bundle}: manifest is not a {FORMAT} {kind!r} manifest")
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise CodecError(f"codec bundle {bundle}: manifest lists no files")
    for name, meta in files.items():
        file = bundle / name
        if not file.is_file():
            raise CodecError(f"codec bundle {bundle}: {name} is missing")
        digest = hashlib.sha256(file.read_bytes()).hexdigest()
        if not isinstance(meta, dict) or digest != meta.get("sha256"):
            raise CodecError(f"codec bundle {bundle}: {name} does not match the manifest (sha256 {digest[:12]})")
    return manifest


def session(model: bytes | str):
    """Returns an onnxruntime session with the runtime's settings (one thread, no spinning, no arena)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # The arena's bookkeeping costs more than plain malloc for these tiny tensors: without it the
    # unrolled LSTM decoders run about 20 % faster (measured in training/bench.py).
    so.enable_cpu_mem_arena = False
    so.log_severity_level = 3
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


class OnnxCodec:
    """A learned codec from a bundle: float32 latents of the manifest's size (10; 11 for a scaled variant), plans
    normalised by the input box."""

    latent_dtype = np.dtype("<f4")
    # What an agent uses for its own candidate (DESIGN section 4); docs/CODECS.md has the measurement.
    default_policy = DEFAULT_POLICY

    def __init__(self, bundle: Path, box: InputBox | None = None):
        self.bundle, self.box = Path(bundle), box or InputBox()
        self.manifest = read_manifest(self.bundle, "onnx")
        m = self.manifest
        try:
            self.name = str(m["name"])
            self.size = int(m["latent_size"])
            lo, hi = (int(v) for v in m["horizon_range"])
            self.reverse = m["decoder_output"] == "reverse_steps"
        except (KeyError, TypeError, ValueError, OverflowError) as err:  # OverflowError: int(Infinity)
            raise CodecError(f"codec bundle {bundle}: manifest field missing or malformed ({err})") from None
        if not (1 <= lo <= hi and self.size >= 1):
            raise CodecError(f"codec bundle {bundle}: bad horizon range or latent size in manifest")
        self.horizons = (lo, hi)
        self._upper = self.box.upper  # float64 (2,): the denormalisation factor
        try:  # decoders: the shortest graph that covers H runs (fewer unrolled steps)
            listed = m.get("decoders") or [{"file": "decoder.onnx", "steps": hi}]
            files = sorted((int(d["steps"]), str(d["file"])) for d in listed)
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise CodecError(f"codec bundle {bundle}: manifest `decoders` malformed ({err})") from None
        if files[-1][0] != hi or any(f not in m["files"] for _, f in files):
            raise CodecError(f"codec bundle {bundle}: manifest `decoders` do not match horizon_range and files")
        try:
            self._enc = session(str(self.bundle / "encoder.onnx"))
            self._decoders = [(steps, session(str(self.bundle / f))) for steps, f in files]
        except Exception as err:  # onnxruntime raises its own types for unreadable or invalid graphs
            raise CodecError(f"codec bundle {bundle}: cannot load ONNX ({type(err).__name__}: {err})") from None
        self._check_graphs()

    def _check_graphs(self) -> None:
        enc_in, enc_out = self._enc.get_inputs(), self._enc.get_outputs()
        want_out = "steps" if self.reverse else "plans"
        ok = ([i.name for i in enc_in] == ["plans"] and [o.name for o in enc_out] == ["latent"]
              and enc_out[0].shape[-1] == self.size)
        for want_steps, dec in self._decoders:
            dec_in, dec_out = dec.get_inputs(), dec.get_outputs()
            steps = dec_out[0].shape[1] if len(dec_out) == 1 and len(dec_out[0].shape) == 3 else None
            ok = ok and ([i.name for i in dec_in] == ["latent"] and [o.name for o in dec_out] == [want_out]
                         and dec_in[0].shape[-1] == self.size and steps == want_steps)
        if not ok:
            raise CodecError(f"codec bundle {self.bundle}: ONNX inputs/outputs do not match the manifest")

    def supports(self, horizon: int) -> bool:
        return self.horizons[0] <= horizon <= self.horizons[1]

    def latent_size(self, horizon: int) -> int:
        return self.size

    def _check_horizon(self, horizon: int) -> None:
        if not self.supports(horizon):
            raise CodecError(f"{self.name}: horizon {horizon} outside {self.horizons[0]}..{self.horizons[1]}")

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns float32 latents (B, L) for plans (B, H, 2) in physical units."""
        plans = np.asarray(plans, dtype=np.float64)
        if plans.ndim != 3 or plans.shape[2] != 2:
            raise CodecError(f"{self.name}: expected plans (B, H, 2), got {plans.shape}")
        self._check_horizon(plans.shape[1])
        x = normalise(plans, self.box).astype(np.float32)
        return self._enc.run(None, {"plans": x})[0]

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns plans (B, H, 2) in physical units; raises CodecError for a bad latent or horizon."""
        self._check_horizon(horizon)
        z = self._latents32(latents)
        dec = next(d for steps, d in self._decoders if steps >= horizon)  # the longest covers horizons[1]
        out = dec.run(None, {"latent": z})[0]
        if self.reverse:
            out = out[:, :horizon][:, ::-1]
        if not np.isfinite(out).all():
            raise CodecError(f"{self.name}: decoded plan is not finite")
        return out * self._upper  # float32 * float64: the same as denormalise(out.astype(float64))

    def _latents32(self, latents: np.ndarray) -> np.ndarray:
        """Returns latents as float32 (B, size); raises CodecError as check_latents does, or on overflow.

        The checks cost more than a small decoder's graph, so the common case (finite float32 off the
        wire) takes one isfinite pass; anything else goes through check_latents for its message.
        """
        z = np.asarray(latents)
        if z.ndim != 2 or z.shape[1] != self.size or not np.isfinite(z).all():
            check_latents(z, self.size, self.name)  # raises with the precise reason
        if z.dtype != np.float32:
            if np.max(np.abs(z), initial=0.0) > np.finfo(np.float32).max:
                raise CodecError(f"{self.name}: latent overflows float32")
            z = z.astype(np.float32)
        return z


def _factory(name: str):
    def make(box: InputBox, models_dir: Path | None) -> OnnxCodec:
        return OnnxCodec(Path(models_dir or default_models_dir()) / name, box)

    return make


def installed(models_dir: Path | None = None) -> list[str]:
    """Returns the names of the ONNX bundles present (manifest kind onnx) in a models folder."""
    root = Path(models_dir or default_models_dir())
    names = []
    for manifest in sorted(root.glob("*/manifest.json")):
        try:
            if json.loads(manifest.read_text()).get("kind") == "onnx":
                names.append(manifest.parent.name)
        except (OSError, ValueError, AttributeError, RecursionError):
            continue
    return names


for _name in sorted(set(LEARNED) | set(SCALED) | set(installed())):
    register(_name, _factory(_name))
