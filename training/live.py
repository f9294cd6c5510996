"""One training round of the live codec trainer: recorded plans and a parent bundle in, a fitted model out.

    dmpc codec-trainer --codec shred --train-every 10 --epochs 20 --train-seconds 300   # runs one after 10 runs

The parent is the latest version of the codec (`Parent`: the codec server's bundle, else the local one). Its
weights.npz is the warm start, else the codec trains from scratch with the parent manifest's constructor (without a
parent, the paper's best settings). Validation holds out whole runs (`split_by_run`); SHRED's and AE's last decoder
bias is shifted after training so that the zero plan is rebuilt as zero (`--zero-anchor`). training/bundle.py
checks the result and writes its bundle; services/codec_trainer/ records the plans and publishes the bundle.

torch is imported inside the functions that train, so that the service's settings and messages load without it.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
import zipfile
from collections import Counter as Tally
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from dmpc.codec import CodecError
from dmpc.formation import InputBox
from schemas.codec import WEIGHTS_FILE, BundleError, manifest_version
from training.config import TrainConfig

MAX_LISTED_RUNS = 100  # run ids listed in a manifest's provenance (all are counted)
VAL_FRACTION = 0.1  # of the recorded plans, in whole runs, held out for the validation loss


class PlanOrigin(Protocol):
    """What a training reads of a recorded plan's provenance (services.codec_trainer.dataset.Provenance)."""

    swarm: str
    run: str
    agents: int
    horizon: int
    codec: str
    plant: str


class RoundSettings(Protocol):
    """What a training round reads of the live trainer's settings (services.codec_trainer.config.CodecTrainerConfig)."""

    codec: str
    min_sequences: int
    epochs: int
    train_seconds: float
    patience: int
    batch: int
    lr: float
    seed: int
    torch_threads: int
    zero_anchor: bool


Recorded = tuple[np.ndarray, PlanOrigin]  # (plan (H, 2) float32 in physical units, provenance)


class Skipped(Exception):
    """Nothing to train (too few plans, no architecture)."""


class Stopped(Exception):
    """The service is stopping: the training ends after its current epoch."""


def provenance_summary(index: list[PlanOrigin]) -> dict:
    """Returns what a manifest says about its training data: sequences, runs, and counts per swarm, N, H, plant,
    codec."""
    runs = sorted({p.run for p in index})

    def count(name: str) -> dict[str, int]:
        return {str(k): v for k, v in sorted(Tally(getattr(p, name) for p in index).items())}

    return {"sequences": len(index), "runs": len(runs), "run_ids": runs[:MAX_LISTED_RUNS], "swarms": count("swarm"),
            "agents": count("agents"), "horizons": count("horizon"), "plants": count("plant"), "codecs": count("codec")}


@dataclass(frozen=True)
class Parent:
    """The version a training starts from: its bundle folder, manifest and manifest text."""

    folder: Path
    manifest: dict
    text: str
    source: str  # codec-server or local

    @classmethod
    def read(cls, folder: Path, source: str) -> Parent:
        """Returns the parent in folder; raises CodecError if its manifest or files are not a valid ONNX bundle."""
        from dmpc.onnx_codec import read_manifest

        manifest = read_manifest(folder, "onnx")
        try:
            manifest_version(manifest)
        except BundleError as err:
            raise CodecError(f"codec bundle {folder}: {err}") from None
        return cls(folder, manifest, (folder / "manifest.json").read_text(), source)

    @property
    def version(self) -> int:
        return manifest_version(self.manifest)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    @property
    def weights(self) -> Path | None:
        return self.folder / WEIGHTS_FILE if WEIGHTS_FILE in self.manifest.get("files", {}) else None


@dataclass
class Trained:
    """A fitted model with what its bundle needs: data split, losses, horizons, provenance, training record."""

    model: object  # training.models.Codec (torch is imported only to train)
    data: object  # training.train.Data: normalised (S, H, 2) float32 per H
    losses: dict  # validation_loss, training_loss, epochs, stopped
    horizons: dict  # min_horizon, max_horizon, long_horizon of the export
    box_upper: list[float]
    provenance: dict
    fingerprint: str
    training: dict = field(default_factory=dict)


def architecture(name: str, manifest: dict | None):
    """Returns (Arch, export horizons) of the parent: its manifest's constructor and the horizons its decoders serve
    (without a parent: the paper's best settings and TrainConfig's horizons); raises Skipped for a foreign one."""
    from training.models import FIXED_HORIZON, Arch
    from training.train import PAPER_BEST, arch_from

    try:
        arch = Arch(**manifest["constructor"]) if manifest else arch_from(name, PAPER_BEST[name])
    except (KeyError, TypeError, ValueError) as err:
        raise Skipped(f"the parent manifest has no usable constructor ({err})") from None
    if arch.name != name:
        raise Skipped(f"the parent bundle is a {arch.name}, not a {name}")
    if name in FIXED_HORIZON:
        return arch, {"min_horizon": arch.horizon, "max_horizon": arch.horizon, "long_horizon": 0}
    default = TrainConfig()
    steps = {d.get("file"): d.get("steps") for d in (manifest or {}).get("decoders", []) if isinstance(d, dict)}
    lo = (manifest or {}).get("horizon_range", [default.min_horizon])[0]
    main = steps.pop("decoder.onnx", None) or default.max_horizon
    long = max((s for s in steps.values() if isinstance(s, int)), default=0 if manifest else default.long_horizon)
    return arch, {"min_horizon": int(lo), "max_horizon": int(main), "long_horizon": int(long)}


def load_weights(model, parent: Parent | None, log) -> bool:
    """Returns True after loading the parent's weights.npz into model; False if it has none or they do not fit."""
    import torch

    path = parent.weights if parent else None
    if path is None:
        return False
    try:
        with np.load(path, allow_pickle=False) as f:
            state = {k: torch.from_numpy(np.array(f[k])) for k in f.files}
        if not all(torch.isfinite(v).all() for v in state.values()):
            raise ValueError("weights not finite")
        model.load_state_dict(state, strict=True)
    except (OSError, ValueError, KeyError, RuntimeError, zipfile.BadZipFile) as err:
        log.warning("warm start from %s failed (%s): training from scratch", path, str(err).splitlines()[0][:200])
        return False
    return True


class LogLines:
    """A file-like `log` for train.fit: each line it prints becomes one INFO record of the service's logger."""

    def __init__(self, log):
        self.log = log

    def write(self, text: str) -> None:
        for line in text.splitlines():
            if line.strip():
                self.log.info("%s", line)

    def flush(self) -> None:
        pass


def fit_codec(model, data, config: RoundSettings, stop: Callable[[], bool], log=sys.stderr) -> dict:
    """Returns {"validation_loss", "training_loss", "epochs", "stopped"}; trains model in place (its best weights kept).

    Raises Stopped after the epoch in which stop() became true."""
    from training.train import evaluate, fit

    def report(val: float, epoch: int) -> None:
        if stop():
            raise Stopped()

    res = fit(model, data, config.lr, config.batch, config.epochs, config.patience, config.train_seconds, config.seed,
              f"{model.arch.name} live", log, report)
    return {**res, "training_loss": evaluate(model, data.train)}


def parent_loss(parent: Parent | None, data, box_upper: list[float]) -> float | None:
    """Returns the parent's ONNX reconstruction MSE on the validation split (normalised), or None if unusable."""
    from dmpc.onnx_codec import OnnxCodec

    if parent is None:
        return None
    try:
        codec = OnnxCodec(parent.folder)
        errors = [((codec.decode(codec.encode(v * box_upper), h) / box_upper) - v) ** 2
                  for h, v in data.val.items() if codec.supports(h)]
    except CodecError:
        return None
    return float(np.mean(np.concatenate([e.ravel() for e in errors]))) if errors else None


def _by_horizon(records: list[Recorded]) -> dict[int, np.ndarray]:
    plans: dict[int, list[np.ndarray]] = {}
    for plan, prov in records:
        plans.setdefault(prov.horizon, []).append(plan)
    return {h: np.stack(v) for h, v in sorted(plans.items())}


def split_by_run(records: list[Recorded], box_upper: np.ndarray, seed: int, val_fraction: float = VAL_FRACTION):
    """Returns (Data, how it was split): whole runs held out for validation, at least val_fraction of the plans.

    Plans of one run are near copies of each other (consecutive iterations, every agent), so a random split by plan
    validates on the training set; with one run recorded there is nothing else, and the split says so.
    """
    from training.train import Data, split_data

    runs = sorted({(prov.swarm, prov.run) for _, prov in records})
    if len(runs) < 2:
        arrays = _by_horizon(records)
        data = split_data(arrays, box_upper, sorted(arrays), {h: len(v) for h, v in arrays.items()}, seed)
        return data, {"by": "plan", "why": "one run recorded", "val_fraction": 0.1}
    sizes = {run: 0 for run in runs}
    for _, prov in records:
        sizes[(prov.swarm, prov.run)] += 1
    held: set = set()
    for k in np.random.default_rng(seed).permutation(len(runs))[:-1]:  # never every run
        held.add(runs[k])
        if sum(sizes[r] for r in held) >= val_fraction * len(records):
            break
    train = _by_horizon([r for r in records if (r[1].swarm, r[1].run) not in held])
    val = _by_horizon([r for r in records if (r[1].swarm, r[1].run) in held])
    for h in list(val):  # a horizon seen only in validation runs cannot be trained on
        if h not in train:
            del val[h]
    for h in train:  # one training plan stands in for a horizon the validation runs lack (as split_data does)
        val.setdefault(h, train[h][-1:])
    data = Data({h: (v / box_upper).astype(np.float32) for h, v in train.items()},
                {h: (v / box_upper).astype(np.float32) for h, v in val.items()})
    return data, {"by": "run", "validation_runs": sorted(run for _, run in held)[:MAX_LISTED_RUNS],
                  "validation_plans": sum(sizes[r] for r in held), "runs": len(runs)}


def fit_new_version(config: RoundSettings, records: list[Recorded], parent: Parent | None, from_scratch: bool,
                    stop: Callable[[], bool], log) -> Trained:
    """Returns the model fitted on the recorded plans of the codec's horizons (warm from the parent's weights.npz when
    it has them); raises Skipped with too few plans, Stopped when the service stops."""
    import torch

    from training.models import FIXED_HORIZON, Codec, anchor_zero
    from training.record import fingerprint
    from training.train import evaluate

    arch, horizons = architecture(config.codec, parent.manifest if parent else None)
    lo, hi = horizons["min_horizon"], horizons["max_horizon"]
    chosen = [(plan, prov) for plan, prov in records if lo <= prov.horizon <= hi]
    if len(chosen) < config.min_sequences:
        raise Skipped(f"{len(chosen)} plans of H {lo}..{hi} recorded, --min-sequences is {config.min_sequences}")
    arrays = _by_horizon(chosen)  # (S, H, 2) physical units
    box_upper = [float(x) for x in ((parent.manifest if parent else {}).get("normalisation", {})
                                    .get("divide_by", InputBox().upper))]
    data, split = split_by_run(chosen, np.asarray(box_upper, np.float32), config.seed)
    torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    model = Codec(arch)
    warm = not from_scratch and load_weights(model, parent, log)
    initial = evaluate(model, data.val)
    started = time.perf_counter()
    losses = fit_codec(model, data, config, stop, LogLines(log))
    anchor = {"applied": False}
    if config.zero_anchor and arch.name in FIXED_HORIZON and math.isfinite(losses["validation_loss"]):  # else refused
        anchor = {"applied": True, "zero_plan_rms_before": anchor_zero(model),
                  "validation_loss_before": losses["validation_loss"]}
        losses = {**losses, "validation_loss": evaluate(model, data.val), "training_loss": evaluate(model, data.train)}
    provenance = provenance_summary([prov for _, prov in chosen])
    training = {"live": True, "warm_start": warm, "from_scratch_requested": from_scratch,
                "parent_source": parent.source if parent else None, "initial_validation_loss": initial,
                "parent_validation_loss": parent_loss(parent, data, box_upper), **losses,
                "lr": config.lr, "batch": config.batch, "max_epochs": config.epochs, "patience": config.patience,
                "train_seconds": config.train_seconds, "seed": config.seed,
                "train_sequences": {str(h): len(v) for h, v in data.train.items()},
                "val_sequences": {str(h): len(v) for h, v in data.val.items()},
                "validation_split": split, "zero_anchor": anchor,
                "seconds": round(time.perf_counter() - started, 2)}
    fp = fingerprint({f"h{h}": v for h, v in arrays.items()}, provenance)
    return Trained(model, data, losses, horizons, box_upper, provenance, fp, training)
