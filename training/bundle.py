"""A trained version of the live codec trainer, checked and written as a codec bundle.

    dmpc codec-trainer --codec shred --codec-signing-key secrets/codec-signing.key --max-loss-ratio 2

`check_trained` refuses non-finite weights or losses (and, with `--max-loss-ratio`, a version worse than its parent
on the same plans); `write_bundle` exports to ONNX with the parity check of training/export.py, adds weights.npz and
the manifest fields version, parent, provenance and validation_loss, signs the manifest with the swarm's key, then
loads and probes the bundle. A refusal is a `Rejected` with its reason, the label of
dmpc_trainer_bundles_rejected_total in services/codec_trainer/main.py, which publishes the bundles that pass.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from dmpc.codec import CodecError
from schemas.codec import SIGNATURE_FILE, sign_manifest
from training.live import Parent, Trained

PARITY_SEQUENCES = 256  # held-out plans per horizon for the ONNX parity check
REJECT_REASONS = ("nonfinite_loss", "nonfinite_weights", "parity", "unloadable", "worse_than_parent", "too_large")


class Rejected(Exception):
    """A trained bundle that must not be published; `reason` is its label in dmpc_trainer_bundles_rejected_total."""

    def __init__(self, reason: str, detail: str):
        assert reason in REJECT_REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_trained(trained: Trained, max_loss_ratio: float = 0.0) -> None:
    """Returns nothing when the losses and every weight are finite (and, with max_loss_ratio, the validation loss at
    most that multiple of the parent's); raises Rejected otherwise."""
    import torch

    bad = [k for k, v in trained.model.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:  # first: NaN weights also make the losses NaN
        raise Rejected("nonfinite_weights", f"{len(bad)} tensors not finite ({', '.join(bad[:3])})")
    losses = {k: trained.losses.get(k) for k in ("validation_loss", "training_loss")}
    if not all(isinstance(v, float | int) and math.isfinite(v) for v in losses.values()):
        raise Rejected("nonfinite_loss", f"losses {losses}")
    before = trained.training.get("parent_validation_loss")
    if max_loss_ratio and before is not None and losses["validation_loss"] > max_loss_ratio * before:
        raise Rejected("worse_than_parent", f"validation loss {losses['validation_loss']:.3e} > {max_loss_ratio:g} x "
                       f"the parent's {before:.3e}")


def write_bundle(trained: Trained, folder: Path, version: int, parent: Parent | None,
                 signing_key: bytes | None) -> dict:
    """Returns the manifest of the bundle written to folder (ONNX with parity, weights.npz, version, parent, provenance,
    manifest.sig given the key) after loading and probing it; raises Rejected for a bad bundle."""
    from dmpc.onnx_codec import OnnxCodec
    from training.export import export

    held_out = {h: v[:PARITY_SEQUENCES] for h, v in trained.data.val.items()}
    info = {"horizons": sorted(trained.data.train), "box_upper": trained.box_upper,
            "validation_loss": trained.losses["validation_loss"], "data_fingerprint": trained.fingerprint,
            "training": trained.training}
    shutil.rmtree(folder, ignore_errors=True)
    try:
        manifest = export(trained.model, folder, info, held_out, **trained.horizons)
    except RuntimeError as err:  # onnxruntime differs from torch
        raise Rejected("parity", str(err)) from None
    manifest["version"] = version
    manifest["parent"] = {"version": parent.version, "sha256": parent.sha256} if parent else None
    manifest["provenance"] = trained.provenance
    text = json.dumps(manifest, indent=2) + "\n"
    (folder / "manifest.json").write_text(text)
    if signing_key is not None:
        (folder / SIGNATURE_FILE).write_bytes(sign_manifest(text, signing_key))
    try:
        codec = OnnxCodec(folder)
        for h, v in held_out.items():
            if not np.isfinite(codec.decode(codec.encode(v * trained.box_upper), h)).all():
                raise CodecError(f"non-finite plans at H = {h}")
    except CodecError as err:
        raise Rejected("unloadable", str(err)) from None
    return manifest
