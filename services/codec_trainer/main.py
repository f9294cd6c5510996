"""The live codec trainer: records the swarm's plans, trains its codec on them, publishes the new versions.

    dmpc codec-trainer --codec shred --train-every 10 --data build/codec-trainer --connect tcp/127.0.0.1:7447
    python -m services.codec_trainer.service --help

Records: `sample/<agent>` (PlanSample: a raw plan with its provenance) and, during runs whose codec is
`none`, `plan/<agent>` (the payload is the raw plan), with `run` telling which run that is. A plan
heard twice (a republished plan, or one heard as a sample and as a plan) is recorded once. The newest
`--max-sequences` plans stay in memory; every plan also goes to a shard of `--data`: shard-<k>.npz
(`h<H>` float32 (S, H, 2), no pickle) with shard-<k>.jsonl (one provenance line per plan, in order;
the k-th line of horizon H is row k of `h<H>`). The oldest shards go beyond `--max-data-bytes`; at
start the newest shards refill the memory.

Trains after `--train-every` run stop messages, or on a TrainRequest on `train`: the parent is the
codec server's latest bundle of `--codec` (else the local `--models` one); its weights.npz (written by
this service) is the warm start, else the codec trains from scratch with the parent manifest's
constructor. The new bundle is exported to ONNX with the parity check of export.py, gets weights.npz
and the manifest fields version (the latest announced on `codec-version/<name>` or served, plus 1),
parent, provenance and validation_loss, is signed with `--codec-signing-key`, loaded and probed, and
put on `codec-upload/<name>` for the codec server. A bad one (non-finite losses or weights, failed
parity, unloadable; with `--max-loss-ratio`, worse than its parent on the same plans) is counted in
dmpc_trainer_bundles_rejected_total{reason} and not published.

Zenoh callbacks only queue (services.node); decoding, validation and training run on the main thread.
A malformed message is counted (dmpc_trainer_invalid_messages_total) and dropped. Messages that come
while it trains wait in the queue (bounded: a flood is dropped at the door and counted).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
import zipfile
from collections import Counter as Tally
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from dmpc.codec import CodecError
from dmpc.formation import InputBox
from schemas import keys, wire
from schemas.codec import (
    MAX_BUNDLE_BYTES,
    SIGNATURE_FILE,
    WEIGHTS_FILE,
    BundleError,
    CodecVersion,
    PlanSample,
    TrainRequest,
    manifest_version,
    pack_bundle,
    sign_manifest,
    unpack_bundle,
)
from schemas.messages import Plan, RunControl
from services.codec_trainer.config import CodecTrainerConfig, TrainConfig
from services.node import MAX_QUEUED, Event, Node, Received
from services.settings import SettingsError, log_dropped, run_cli, service_session

BOX_SLACK = 2.0  # a plan beyond twice the input box is hostile, not a plan (as the agents judge decoded plans)
STOP_POLL_S = 0.1  # serve looks at the stop flag at least this often
MAX_RUNS = 256  # runs remembered (started or stopped), oldest forgotten
MAX_SEEN = 20_000  # (swarm, run, agent, t, p) of recent plans, to record each plan once (duplicates come within a step)
MAX_LISTED_RUNS = 100  # run ids listed in a manifest's provenance (all are counted)
PARITY_SEQUENCES = 256  # held-out plans per horizon for the ONNX parity check
VAL_FRACTION = 0.1  # of the recorded plans, in whole runs, held out for the validation loss
SHARD_PREFIX = "shard-"

# Every metric has the labels `swarm` and `codec` (the trained codec's name).
IDS = ["swarm", "codec"]
RECORDED = Counter("dmpc_trainer_sequences_recorded_total", "Plans recorded, by source (sample, plan)", [*IDS, "source"])
HELD = Gauge("dmpc_trainer_sequences_held", "Plans held in memory for training", IDS)
DATA_BYTES = Gauge("dmpc_trainer_dataset_bytes", "Bytes of the dataset's shards on disk", IDS)
TRAINING_LOSS = Gauge("dmpc_trainer_training_loss", "MSE on the training split after the last training (normalised)",
                      IDS)
VALIDATION_LOSS = Gauge("dmpc_trainer_validation_loss", "MSE on the validation split after the last training "
                        "(normalised)", IDS)
TRAINING_SECONDS = Histogram("dmpc_trainer_training_seconds", "Seconds per training (data, fit)", IDS,
                             buckets=(1, 5, 15, 60, 180, 600, 1800, 3600))
TRAININGS = Counter("dmpc_trainer_trainings_total", "Training rounds, by outcome (published, rejected, skipped, "
                    "stopped)", [*IDS, "outcome"])
PUBLISHED = Counter("dmpc_trainer_versions_published_total", "Codec versions put on codec-upload/<name>", IDS)
PUBLISHED_VERSION = Gauge("dmpc_trainer_published_version", "Version of the last published bundle", IDS)
ANNOUNCED_VERSION = Gauge("dmpc_trainer_announced_version", "Latest version the codec server announced", IDS)
REJECTED = Counter("dmpc_trainer_bundles_rejected_total", "Trained bundles not published, by reason", [*IDS, "reason"])
REJECT_REASONS = ("nonfinite_loss", "nonfinite_weights", "parity", "unloadable", "worse_than_parent", "too_large")
RUN_MESSAGES = Counter("dmpc_trainer_run_messages_total", "Run start and stop messages taken (once per run)",
                       [*IDS, "command"])
INVALID = Counter("dmpc_trainer_invalid_messages_total", "Malformed messages dropped, by key", [*IDS, "key"])


class Rejected(Exception):
    """A trained bundle that must not be published; `reason` is its label in dmpc_trainer_bundles_rejected_total."""

    def __init__(self, reason: str, detail: str):
        assert reason in REJECT_REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Skipped(Exception):
    """Nothing to train (too few plans, no architecture)."""


class Stopped(Exception):
    """The service is stopping: the training ends after its current epoch."""


# --- the dataset -------------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Provenance:
    """Where one recorded plan came from: swarm, run, N, H, the codec in use (name@version) and the plant."""

    swarm: str
    run: str
    agents: int
    horizon: int
    codec: str
    plant: str
    agent: int
    t: int
    p: int


Recorded = tuple[np.ndarray, Provenance]  # (plan (H, 2) float32 in physical units, provenance)


def read_shard(folder: Path, stem: str) -> list[Recorded]:
    """Returns the plans of one shard in recording order; raises ValueError (or OSError) if it is malformed."""
    lines = (folder / f"{stem}.jsonl").read_text().splitlines()
    try:
        index = [Provenance(**json.loads(line)) for line in lines]
        with np.load(folder / f"{stem}.npz", allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (TypeError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ValueError(f"{stem}: {type(err).__name__}: {err}") from None
    rows: Tally[int] = Tally()
    out = []
    for prov in index:
        plans = arrays.get(f"h{prov.horizon}")
        if plans is None or plans.shape[1:] != (prov.horizon, 2) or rows[prov.horizon] >= len(plans):
            raise ValueError(f"{stem}: the index does not match the plans (H = {prov.horizon})")
        out.append((plans[rows[prov.horizon]], prov))
        rows[prov.horizon] += 1
    if sum(len(a) for a in arrays.values()) != len(out) or not all(np.isfinite(a).all() for a in arrays.values()):
        raise ValueError(f"{stem}: plans without an index line, or not finite")
    return out


class Dataset:
    """The recorded plans: the newest `max_sequences` in memory, all of them in size-capped shards on disk."""

    def __init__(self, folder: Path, max_sequences: int, max_bytes: int, shard_bytes: int):
        self.folder, self.max_bytes, self.shard_bytes = Path(folder), max_bytes, shard_bytes
        self.folder.mkdir(parents=True, exist_ok=True)
        self.held: deque[Recorded] = deque(maxlen=max_sequences)
        self.pending: list[tuple[np.ndarray, str]] = []  # (plan, provenance line) not yet in a shard
        self.pending_bytes = 0
        stems = self.shards()
        self.next_shard = int(stems[-1][len(SHARD_PREFIX):]) + 1 if stems else 1

    def shards(self) -> list[str]:
        """Returns the shard names on disk, oldest first."""
        stems = {p.name.split(".")[0] for p in self.folder.glob(f"{SHARD_PREFIX}*")}
        return sorted(s for s in stems if s[len(SHARD_PREFIX):].isdigit())

    def bytes(self) -> int:
        """Returns the bytes of every shard file on disk."""
        return sum(p.stat().st_size for p in self.folder.glob(f"{SHARD_PREFIX}*") if p.is_file())

    def load(self, log) -> int:
        """Returns how many plans the newest shards put back into memory (a malformed shard is skipped)."""
        chunks, total = [], 0
        for stem in reversed(self.shards()):
            if total >= self.held.maxlen:
                break
            try:
                chunk = read_shard(self.folder, stem)
            except (OSError, ValueError) as err:
                log.warning("dataset: shard %s skipped (%s)", stem, err)
                continue
            chunks.append(chunk)
            total += len(chunk)
        for chunk in reversed(chunks):
            self.held.extend(chunk)
        return len(self.held)

    def add(self, plan: np.ndarray, prov: Provenance) -> bool:
        """Returns True if adding this plan wrote a shard."""
        plan = np.asarray(plan, dtype=np.float32)
        self.held.append((plan, prov))
        line = json.dumps(asdict(prov))
        self.pending.append((plan, line))
        self.pending_bytes += plan.nbytes + len(line) + 1
        if self.pending_bytes < self.shard_bytes:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Writes the pending plans as one shard (files renamed into place whole), then drops the oldest shards
        beyond max_bytes."""
        if not self.pending:
            return
        stem = f"{SHARD_PREFIX}{self.next_shard:08d}"
        self.next_shard += 1
        by_horizon: dict[int, list[np.ndarray]] = {}
        for plan, _ in self.pending:
            by_horizon.setdefault(len(plan), []).append(plan)
        index, plans = self.folder / f"{stem}.jsonl", self.folder / f"{stem}.npz"
        index.with_suffix(".jsonl.tmp").write_text("".join(line + "\n" for _, line in self.pending))
        with open(plans.with_suffix(".npz.tmp"), "wb") as f:
            np.savez_compressed(f, **{f"h{h}": np.stack(v) for h, v in by_horizon.items()})
        os.replace(index.with_suffix(".jsonl.tmp"), index)
        os.replace(plans.with_suffix(".npz.tmp"), plans)
        self.pending, self.pending_bytes = [], 0
        self.prune()

    def prune(self) -> list[str]:
        """Returns the shards dropped, oldest first, until the shards fit in max_bytes."""
        dropped = []
        stems = self.shards()
        while stems and self.bytes() > self.max_bytes:
            stem = stems.pop(0)
            for path in self.folder.glob(f"{stem}.*"):
                path.unlink(missing_ok=True)
            dropped.append(stem)
        return dropped


def provenance_summary(index: list[Provenance]) -> dict:
    """Returns what a manifest says about its training data: sequences, runs, and counts per swarm, N, H, plant,
    codec."""
    runs = sorted({p.run for p in index})

    def count(name: str) -> dict[str, int]:
        return {str(k): v for k, v in sorted(Tally(getattr(p, name) for p in index).items())}

    return {"sequences": len(index), "runs": len(runs), "run_ids": runs[:MAX_LISTED_RUNS], "swarms": count("swarm"),
            "agents": count("agents"), "horizons": count("horizon"), "plants": count("plant"), "codecs": count("codec")}


# --- one training: parent -> fit -> checks -> bundle --------------------------------------------------------------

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

    model: object  # services.codec_trainer.models.Codec (torch is imported only to train)
    data: object  # services.codec_trainer.train.Data: normalised (S, H, 2) float32 per H
    losses: dict  # validation_loss, training_loss, epochs, stopped
    horizons: dict  # min_horizon, max_horizon, long_horizon of the export
    box_upper: list[float]
    provenance: dict
    fingerprint: str
    training: dict = field(default_factory=dict)


def architecture(name: str, manifest: dict | None):
    """Returns (Arch, export horizons) of the parent: its manifest's constructor and the horizons its decoders serve
    (without a parent: the paper's best settings and TrainConfig's horizons); raises Skipped for a foreign one."""
    from services.codec_trainer.models import FIXED_HORIZON, Arch
    from services.codec_trainer.train import PAPER_BEST, arch_from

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


def fit_codec(model, data, config: CodecTrainerConfig, stop: Callable[[], bool], log=sys.stderr) -> dict:
    """Returns {"validation_loss", "training_loss", "epochs", "stopped"}; trains model in place (its best weights kept).

    Raises Stopped after the epoch in which stop() became true."""
    from services.codec_trainer.train import evaluate, fit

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
    from services.codec_trainer.train import Data, split_data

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


def fit_new_version(config: CodecTrainerConfig, records: list[Recorded], parent: Parent | None, from_scratch: bool,
                    stop: Callable[[], bool], log) -> Trained:
    """Returns the model fitted on the recorded plans of the codec's horizons (warm from the parent's weights.npz when
    it has them); raises Skipped with too few plans, Stopped when the service stops."""
    import torch

    from services.codec_trainer.models import FIXED_HORIZON, Codec, anchor_zero
    from services.codec_trainer.record import fingerprint
    from services.codec_trainer.train import evaluate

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
    from services.codec_trainer.export import export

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


# --- the service --------------------------------------------------------------------------------------------------

class TrainerNode(Node):
    """One swarm's codec trainer on a Zenoh session; `serve()` records and trains until stopped."""

    def __init__(self, config: CodecTrainerConfig, session: zenoh.Session, log, stop: threading.Event | None = None,
                 max_queued: int = MAX_QUEUED):
        super().__init__(session, max_queued)
        self.config, self.log = config, log
        self.stopping = stop or threading.Event()
        self.ids = (config.swarm, config.codec)
        for reason in REJECT_REASONS:  # every reason at 0 from the start: Prometheus sees the refusals that did not happen
            REJECTED.labels(*self.ids, reason)
        self.plan_bound = BOX_SLACK * InputBox().upper  # (2,)
        self.signing_key = config.codec_signing_key.read_bytes() if config.codec_signing_key else None
        self.dataset = Dataset(config.data, config.max_sequences, config.max_data_bytes, config.shard_bytes)
        loaded = self.dataset.load(log)
        self.runs: OrderedDict[str, bool] = OrderedDict()  # run id -> stopped, the newest MAX_RUNS
        self.none_run: RunControl | None = None  # the running run whose plans travel raw (codec none)
        self.seen: OrderedDict[tuple, None] = OrderedDict()
        self.stops_since_training = 0
        self.trigger: tuple[str, bool] | None = None  # (why, from_scratch) of the next training
        self.announced = 0  # the latest version the codec server announced
        for source in ("sample", "plan"):
            RECORDED.labels(*self.ids, source)
        for outcome in ("published", "rejected", "skipped", "stopped"):
            TRAININGS.labels(*self.ids, outcome)
        for command in ("start", "stop"):
            RUN_MESSAGES.labels(*self.ids, command)
        PUBLISHED.labels(*self.ids)
        self._gauges(shards_changed=True)
        log.info("dataset %s: %d plans loaded from %d shards", config.data, loaded, len(self.dataset.shards()))
        swarm = config.swarm
        self.subscribe("sample", keys.sample_key(swarm))
        self.subscribe("plan", keys.plan_key(swarm))
        self.subscribe("run", keys.run_key(swarm))
        self.subscribe("train", keys.train_key(swarm))
        self.subscribe("version", keys.codec_version_key(swarm, config.codec))

    # --- events, on the main thread (services.node.Node.wait) ---
    def overflow(self, topic: str) -> None:
        INVALID.labels(*self.ids, "overflow").inc()

    def handle(self, event: Event) -> None:
        if not isinstance(event, Received):
            return
        try:
            match event.topic:
                case "sample":
                    self._on_sample(event)
                case "plan":
                    self._on_plan(event)
                case "run":
                    self._on_run(wire.decode(event.payload, RunControl))
                case "train":
                    self._on_train(wire.decode(event.payload, TrainRequest))
                case "version":
                    self._on_version(wire.decode(event.payload, CodecVersion))
        except (wire.WireError, ValueError) as err:  # PlanSample.array raises ValueError
            INVALID.labels(*self.ids, event.topic).inc()
            log_dropped(self.log, event.topic, err)

    def _checked(self, plan: np.ndarray) -> np.ndarray:
        """Returns a finite plan (H, 2) within twice the input box; raises ValueError otherwise."""
        if plan.ndim != 2 or plan.shape[1] != 2 or not 1 <= len(plan) <= 128 or not np.isfinite(plan).all():
            raise ValueError(f"plan of shape {plan.shape} is not a finite (H, 2) plan")
        if np.any(np.abs(plan) > self.plan_bound):
            raise ValueError("plan beyond twice the input box")
        return plan

    def _on_sample(self, event: Received) -> None:
        msg = wire.decode(event.payload, PlanSample)
        if msg.agent != keys.agent_of(event.key) or msg.agent >= msg.agents:
            raise wire.WireError(f"agent {msg.agent} of {msg.agents} does not match key {event.key}")
        plan = self._checked(msg.array())
        run, codec, plant = (sys.intern(x) for x in (msg.run_id, msg.codec, msg.plant))  # shared by the held plans
        self._record(plan, Provenance(self.config.swarm, run, msg.agents, len(plan), codec, plant, msg.agent, msg.t,
                                      msg.p), "sample")

    def _on_plan(self, event: Received) -> None:
        run = self.none_run
        if run is None:
            return  # no run with raw plans: payloads are latents of a learned codec
        msg = wire.decode(event.payload, Plan)
        agents = len(run.scenario.initial)
        if msg.agent != keys.agent_of(event.key) or msg.agent >= agents:
            raise wire.WireError(f"agent {msg.agent} does not match key {event.key} or the run's {agents} agents")
        if msg.codec != "none":
            raise wire.WireError(f"codec {msg.codec!r} during run {run.run_id} of codec none")
        if len(msg.payload) != 16 * run.horizon:
            raise wire.WireError(f"payload of {len(msg.payload)} bytes is not a (H = {run.horizon}, 2) float64 plan")
        plan = self._checked(np.frombuffer(msg.payload, dtype="<f8").reshape(-1, 2))
        self._record(plan, Provenance(self.config.swarm, run.run_id, agents, run.horizon, "none", run.plant,
                                      msg.agent, msg.t, msg.p), "plan")

    def _record(self, plan: np.ndarray, prov: Provenance, source: str) -> None:
        key = (prov.swarm, prov.run, prov.agent, prov.t, prov.p)
        if key in self.seen:
            return  # republished, or heard as a sample and as a plan
        self.seen[key] = None
        if len(self.seen) > MAX_SEEN:
            self.seen.popitem(last=False)
        wrote = self.dataset.add(plan, prov)
        RECORDED.labels(*self.ids, source).inc()
        self._gauges(shards_changed=wrote)

    def _gauges(self, shards_changed: bool) -> None:
        HELD.labels(*self.ids).set(len(self.dataset.held))
        if shards_changed:
            DATA_BYTES.labels(*self.ids).set(self.dataset.bytes())

    def _on_run(self, msg: RunControl) -> None:
        stopped = self.runs.get(msg.run_id)
        if msg.command == "start":
            if stopped is None:
                self._remember_run(msg.run_id, False)
                self.none_run = msg if msg.codec == "none" else None
                RUN_MESSAGES.labels(*self.ids, "start").inc()
            return
        if stopped:
            return  # this run's stop was counted already
        self._remember_run(msg.run_id, True)
        RUN_MESSAGES.labels(*self.ids, "stop").inc()
        if self.none_run is not None and self.none_run.run_id == msg.run_id:
            self.none_run = None
        self.stops_since_training += 1
        if self.config.train_every and self.stops_since_training >= self.config.train_every:
            self._want_training("runs", False)

    def _remember_run(self, run_id: str, stopped: bool) -> None:
        self.runs[run_id] = stopped
        self.runs.move_to_end(run_id)
        while len(self.runs) > MAX_RUNS:
            self.runs.popitem(last=False)

    def _on_train(self, msg: TrainRequest) -> None:
        if msg.codec != self.config.codec:
            raise wire.WireError(f"a request to train {msg.codec!r}; this trainer trains {self.config.codec!r}")
        self._want_training("request", msg.from_scratch)

    def _want_training(self, why: str, from_scratch: bool) -> None:
        """Returns nothing; asks for one training (requests that come before it starts join it)."""
        earlier = self.trigger[1] if self.trigger else False
        self.trigger = (why, from_scratch or earlier)

    def _on_version(self, msg: CodecVersion) -> None:
        if msg.name != self.config.codec:
            raise wire.WireError(f"version announcement of {msg.name!r} on codec-version/{self.config.codec}")
        self.announced = max(self.announced, msg.version)
        ANNOUNCED_VERSION.labels(*self.ids).set(self.announced)

    # --- training, on the main thread between waits ---
    def parent(self) -> Parent | None:
        """Returns the latest version of the codec: the codec server's bundle, else the local one, else None."""
        name = self.config.codec
        if self.config.codec_query_timeout_s > 0:
            for reply in self.session.get(keys.codec_key(self.config.swarm, name),
                                          timeout=self.config.codec_query_timeout_s):
                if reply.ok is None:
                    continue
                folder = self.config.data / "parent" / name
                shutil.rmtree(folder, ignore_errors=True)
                try:
                    unpack_bundle(reply.ok.payload.to_bytes(), folder)
                    return Parent.read(folder, "codec-server")
                except (BundleError, CodecError) as err:
                    INVALID.labels(*self.ids, "codec").inc()
                    self.log.warning("the codec server's %s bundle is unusable (%s)", name, err)
        from dmpc.onnx_codec import default_models_dir

        local = (self.config.models or default_models_dir()) / name
        try:
            return Parent.read(local, "local")
        except CodecError as err:
            self.log.warning("no parent bundle of %s (%s): training from scratch, version 1", name, err)
            return None

    def train_round(self, why: str, from_scratch: bool) -> str:
        """Returns the outcome of one training: published, rejected, skipped or stopped."""
        run_stops, self.stops_since_training = self.stops_since_training, 0
        parent = self.parent()
        started = time.monotonic()
        try:
            trained = fit_new_version(self.config, list(self.dataset.held), parent, from_scratch,
                                      self.stopping.is_set, self.log)
        except (Skipped, Stopped) as err:
            outcome = "stopped" if isinstance(err, Stopped) else "skipped"
            self.log.info("training (%s) %s%s", why, outcome, f": {err}" if str(err) else "")
            TRAININGS.labels(*self.ids, outcome).inc()
            return outcome
        TRAINING_SECONDS.labels(*self.ids).observe(time.monotonic() - started)
        trained.training.update(trigger=why, run_stops=run_stops)  # why it trained: a request, or runs that stopped
        for gauge, key in ((TRAINING_LOSS, "training_loss"), (VALIDATION_LOSS, "validation_loss")):
            value = trained.losses.get(key)
            if isinstance(value, float | int) and math.isfinite(value):
                gauge.labels(*self.ids).set(value)
        version = max(self.announced, parent.version if parent else 0) + 1
        folder = self.config.data / "bundles" / str(version) / self.config.codec
        try:
            check_trained(trained, self.config.max_loss_ratio)
            manifest = write_bundle(trained, folder, version, parent, self.signing_key)
            data = pack_bundle(folder)
            if len(data) > MAX_BUNDLE_BYTES:
                raise Rejected("too_large", f"{len(data)} bytes > {MAX_BUNDLE_BYTES}")
        except Rejected as err:
            REJECTED.labels(*self.ids, err.reason).inc()
            TRAININGS.labels(*self.ids, "rejected").inc()
            self.log.warning("trained %s not published: %s", self.config.codec, err)
            shutil.rmtree(folder.parent, ignore_errors=True)
            return "rejected"
        self.session.put(keys.codec_upload_key(self.config.swarm, self.config.codec), data,
                         congestion_control=zenoh.CongestionControl.BLOCK)
        PUBLISHED.labels(*self.ids).inc()
        PUBLISHED_VERSION.labels(*self.ids).set(version)
        TRAININGS.labels(*self.ids, "published").inc()
        self.log.info("published %s@%d (%s, %d plans of %d runs, validation MSE %.3e, parent %s)", self.config.codec,
                      version, why, manifest["provenance"]["sequences"], manifest["provenance"]["runs"],
                      manifest["validation_loss"], manifest["parent"])
        self._prune_bundles()
        return "published"

    def _prune_bundles(self) -> None:
        root = self.config.data / "bundles"
        versions = sorted((int(p.name) for p in root.iterdir() if p.name.isdigit()), reverse=True)
        for v in versions[self.config.keep_bundles:]:
            shutil.rmtree(root / str(v), ignore_errors=True)

    def serve(self) -> int:
        """Records plans and trains when asked until stopped; returns the exit code."""
        while not self.stopping.is_set():
            self.wait(time.monotonic() + STOP_POLL_S, lambda: self.trigger is not None or self.stopping.is_set())
            if self.trigger is not None and not self.stopping.is_set():
                (why, from_scratch), self.trigger = self.trigger, None
                self.train_round(why, from_scratch)
        return 0

    def close(self) -> None:
        """Returns nothing; writes the pending plans as a shard and undeclares the subscriptions."""
        self.dataset.flush()
        self._gauges(shards_changed=True)
        for s in self.subscribers:
            s.undeclare()


def main(config: CodecTrainerConfig, stop: threading.Event | None = None) -> int:
    """Runs the codec trainer until `stop` is set, SIGTERM or Ctrl-C; returns the exit code."""
    if config.codec_signing_key is not None:  # checked here, not in the settings: compose files name it in advance
        if not config.codec_signing_key.is_file():
            raise SettingsError(f"dmpc codec-trainer: --codec-signing-key {config.codec_signing_key}: no such file")
        try:
            sign_manifest("probe", config.codec_signing_key.read_bytes())
        except (BundleError, ValueError, TypeError, OSError) as err:
            raise SettingsError(f"dmpc codec-trainer: --codec-signing-key {config.codec_signing_key}: {err}") from None
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with service_session(config, "codec-trainer") as (session, log):
        node = TrainerNode(config, session, log, stop)
        token = session.liveliness().declare_token(keys.alive_key(config.swarm, "codec-trainer", 0))
        try:
            return node.serve()
        except KeyboardInterrupt:
            return 130
        finally:
            node.close()
            token.undeclare()


def cli(argv: list[str] | None = None) -> int:
    """`dmpc codec-trainer ...`: returns the exit code."""
    return run_cli(CodecTrainerConfig, main, argv, "dmpc codec-trainer")


if __name__ == "__main__":
    sys.exit(cli())
