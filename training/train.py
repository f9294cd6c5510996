"""Train one codec: Adam, MSE, ReduceLROnPlateau(0.1, 5), early stopping, 90/10 split, Optuna search.

    dmpc train build --quick --out build/models-quick     # runs record -> this -> export

Data are normalised by the input box (the one definition in `dmpc.codec.normalise`). Variable-horizon
codecs train on H = 20 and H = 21..25 together, one horizon per batch; fixed-horizon ones (shred, ae)
on H = 20 only. The Optuna study lives in SQLite (`<work>/optuna/<codec>.db`), so an interrupted
search resumes where it stopped; the search and the final training are both time-boxed.
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import optuna
import torch

from training.config import TrainConfig
from training.models import FIXED_HORIZON, Arch, Codec, parse_name

Split = dict[int, np.ndarray]

# The paper's best settings (Table "Hyperparameter settings"), tried first in every search.
PAPER_BEST = {
    "shred": {"layers": 2, "activation": "tanh", "inner": 25, "outer": 35, "batch": 1024, "lr": 1e-3},
    "cell-lstm": {"layers": 2, "batch": 256, "lr": 1e-3},
    "lstmp": {"layers": 2, "batch": 256, "lr": 1e-3},
    "lstm-ffl": {"layers": 2, "activation": "tanh", "batch": 256, "lr": 1e-3},
    "lstm-fflh": {"layers": 2, "activation": "tanh", "batch": 256, "lr": 1e-3},
    "ae": {"activation": "tanh", "inner": 25, "outer": 35, "batch": 256, "lr": 1e-3},
}


@dataclass
class Data:
    """Normalised plans split 90/10: {H: (S, H, 2) float32}."""

    train: Split
    val: Split

    def size(self) -> int:
        """Returns the number of training sequences."""
        return sum(len(v) for v in self.train.values())


def split_data(plans: dict[int, np.ndarray], box_upper: np.ndarray, horizons: list[int], per_horizon: dict[int, int],
               seed: int, stitched: dict[int, tuple[int, np.ndarray]] | None = None) -> Data:
    """Returns the subsampled, normalised 90/10 split of the recorded plans for these horizons, and of the stitched
    ones ({H: (source H, stitch_pairs rows)}), which use no row of their source's validation split."""
    rng = np.random.default_rng(seed)
    train, val, held = {}, {}, {}
    for h in horizons:
        x = plans[h]
        idx = rng.permutation(len(x))[: per_horizon[h]]
        cut = max(1, int(round(0.9 * len(idx))))
        x = (x[idx] / box_upper).astype(np.float32)
        train[h], val[h] = x[:cut], x[cut:] if len(x) > cut else x[-1:]
        held[h] = np.zeros(len(plans[h]), bool)
        held[h][idx[cut:]] = True
    for h, (source, pairs) in sorted((stitched or {}).items()):
        pairs = pairs[~held[source][pairs[:, 0]] & ~held[source][pairs[:, 1]]]
        pairs = pairs[rng.permutation(len(pairs))[: per_horizon[h]]]
        x = (stitch(plans[source], pairs, h) / box_upper).astype(np.float32)
        cut = max(1, int(round(0.9 * len(x))))
        train[h], val[h] = x[:cut], x[cut:] if len(x) > cut else x[-1:]
    return Data(train, val)


def stitch_pairs(seeds: np.ndarray, candidates: int, steps: int) -> np.ndarray:
    """Returns the (M, 2) row pairs (r, r') of a recording of one H whose rows are each scenario's time steps times
    `candidates` (p_bar + 1) in order: r any candidate at step t, r' the last candidate (the plan the agent kept) at
    step t + steps of the same scenario."""
    rows = np.arange(len(seeds))
    later = (rows // candidates + steps) * candidates + candidates - 1
    ok = later < len(seeds)
    rows, later = rows[ok], later[ok]
    ok = seeds[rows] == seeds[later]
    return np.stack([rows[ok], later[ok]], axis=1)


def stitch(plans: np.ndarray, pairs: np.ndarray, horizon: int) -> np.ndarray:
    """Returns sequences (M, horizon, 2): the plan u(t..t+H-1 | t) of each pair's first row followed by the last
    horizon - H steps, u(t+H..t+horizon-1 | t+k), of the plan k = horizon - H steps later (its second row)."""
    h = plans.shape[1]
    return np.concatenate([plans[pairs[:, 0]], plans[pairs[:, 1], 2 * h - horizon:]], axis=1)


def subsample(split: Split, total: int, seed: int) -> Split:
    """Returns at most `total` sequences, keeping the horizons' proportions."""
    n = sum(len(v) for v in split.values())
    if n <= total:
        return split
    rng = np.random.default_rng(seed)
    return {h: v[rng.permutation(len(v))[: max(1, total * len(v) // n)]] for h, v in split.items()}


def _batches(split: Split, batch: int, rng: np.random.Generator) -> list[torch.Tensor]:
    out = []
    for v in split.values():
        t = torch.from_numpy(v[rng.permutation(len(v))])
        out.extend(t[k:k + batch] for k in range(0, len(t), batch))
    return [out[k] for k in rng.permutation(len(out))]


def evaluate(model: Codec, split: Split, batch: int = 4096, objective: bool = True) -> float:
    """Returns the mean of the training objective (`Codec.error`: relative for a scaled codec) over all sequences
    of a split, or with objective=False the plain mean squared error (normalised units, the paper's measure)."""
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for v in split.values():
            t = torch.from_numpy(v)
            for k in range(0, len(t), batch):
                x = t[k:k + batch]
                total += float(torch.sum(model.error(x) if objective else (model(x) - x) ** 2))
                count += x.numel()
    return total / max(count, 1)


def fit(model: Codec, data: Data, lr: float, batch: int, max_epochs: int, patience: int, seconds: float, seed: int,
        label: str, log=sys.stderr, report=None, checkpoint: Path | None = None, key: str = "") -> dict:
    """Returns {"validation_loss", "epochs", "stopped", "resumed_at_epoch"}; trains `model` in place and restores its
    best weights.

    With `checkpoint`, every epoch ends by writing the whole state there (weights, best weights, Adam, the plateau
    schedule, the shuffling generator), and a fit that finds a checkpoint of the same `key` goes on after its epoch,
    so a long training runs in sittings of `seconds` each and gives the same epochs as one sitting would.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.1, patience=5)
    best, best_state, since, started = math.inf, copy.deepcopy(model.state_dict()), 0, time.perf_counter()
    stopped, epoch, first = "max_epochs", 0, 1
    saved = _load_checkpoint(checkpoint, key, label, log)
    if saved is not None:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        rng.bit_generator.state = json.loads(saved["rng"])
        best, best_state, since, first = saved["best"], saved["best_state"], saved["since"], saved["epoch"] + 1
        epoch = saved["epoch"]
        if since >= patience:  # the last sitting ended with the training (max_epochs: the range below is empty)
            stopped, first = "early_stopping", max_epochs + 1
    for epoch in range(first, max_epochs + 1):
        model.train()
        for x in _batches(data.train, batch, rng):
            opt.zero_grad()
            loss = torch.mean(model.error(x))
            loss.backward()
            opt.step()
        val = evaluate(model, data.val)
        sched.step(val)
        if val < best:
            best, best_state, since = val, copy.deepcopy(model.state_dict()), 0
        else:
            since += 1
        if checkpoint is not None:
            _save_checkpoint(checkpoint, {"key": key, "epoch": epoch, "model": model.state_dict(),
                                          "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                          "rng": json.dumps(rng.bit_generator.state), "best": best,
                                          "best_state": best_state, "since": since})
        elapsed = time.perf_counter() - started
        print(f"{label}: epoch {epoch} val {val:.3e} best {best:.3e} lr {opt.param_groups[0]['lr']:.0e} {elapsed:.0f} s",
              file=log, flush=True)
        if report is not None:
            report(val, epoch)
        if since >= patience:
            stopped = "early_stopping"
            break
        if elapsed > seconds:
            stopped = "time_box"
            break
    model.load_state_dict(best_state)
    return {"validation_loss": best, "epochs": epoch, "stopped": stopped,
            "resumed_at_epoch": saved["epoch"] if saved is not None else None}


def _save_checkpoint(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # a sitting killed mid-write leaves the previous epoch's checkpoint


def _load_checkpoint(path: Path | None, key: str, label: str, log) -> dict | None:
    """Returns the checkpoint at path if it belongs to this fit (same key), else None (and says why)."""
    if path is None or not path.exists():
        return None
    try:
        saved = torch.load(path, weights_only=True)
    except Exception as err:  # torch raises several types for a truncated or foreign file
        print(f"{label}: checkpoint {path} unreadable ({type(err).__name__}), starting afresh", file=log, flush=True)
        return None
    if saved.get("key") != key:
        print(f"{label}: checkpoint {path} is of another training, starting afresh", file=log, flush=True)
        return None
    print(f"{label}: resuming after epoch {saved['epoch']} (best {saved['best']:.3e})", file=log, flush=True)
    return saved


def arch_from(name: str, params: dict) -> Arch:
    """Returns the architecture of a codec name (`shred`, `shred-s`) and a parameter set (fixed-horizon codecs are
    trained for H = 20)."""
    keys = {"layers", "activation", "inner", "outer"}
    base, scaled = parse_name(name)
    return Arch(base, scaled=scaled, **{k: v for k, v in params.items() if k in keys})


def suggest(trial: optuna.Trial, name: str) -> dict:
    """Returns one point of the paper's grid for this codec."""
    p: dict = {"lr": trial.suggest_categorical("lr", [1e-3, 1e-2]),
               "batch": trial.suggest_categorical("batch", [256, 512, 1024])}
    if name not in ("ae",):
        p["layers"] = trial.suggest_int("layers", 1, 3)
    if name in ("shred", "ae"):
        p["activation"] = trial.suggest_categorical("activation", ["tanh", "relu", "leaky_relu"])
        p["inner"] = trial.suggest_categorical("inner", [25, 23, 20, 18, 15])
        p["outer"] = trial.suggest_categorical("outer", [35, 33, 30, 28, 26])
    elif name in ("lstm-ffl", "lstm-fflh"):
        p["activation"] = trial.suggest_categorical("activation", ["tanh", "relu"])
    return p


def search(name: str, data: Data, config: TrainConfig, work: Path, log=sys.stderr, tag: str = "") -> dict:
    """Returns the best parameters of a time-boxed, resumable Optuna search (the paper's best tried first).

    The study is named after the codec and `tag` (the data fingerprint), so new data start a new study. A scaled
    variant searches the grid of its architecture, in a study of its own.
    """
    base, _ = parse_name(name)
    (work / "optuna").mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{(work / 'optuna' / f'{name}.db').resolve()}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=f"{name}-{tag}" if tag else name, storage=storage, direction="minimize",
                                load_if_exists=True,
                                sampler=optuna.samplers.TPESampler(seed=config.seed),
                                pruner=optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=1))
    small = Data(subsample(data.train, config.search_samples, config.seed), subsample(data.val, config.search_samples // 9,
                                                                                       config.seed))
    if not study.trials:
        study.enqueue_trial(PAPER_BEST[base])
    done = len([t for t in study.trials if t.state.is_finished()])

    def objective(trial: optuna.Trial) -> float:
        params = suggest(trial, base)
        model = Codec(arch_from(name, params))

        def report(val: float, epoch: int) -> None:
            trial.report(val, epoch)
            if trial.should_prune():
                raise optuna.TrialPruned()

        res = fit(model, small, params["lr"], params["batch"], config.trial_epochs, config.patience,
                  config.search_seconds / 3, config.seed, f"{name} trial {trial.number}", log, report)
        return res["validation_loss"]

    remaining = max(0, config.trials - done)
    if remaining:
        study.optimize(objective, n_trials=remaining, timeout=config.search_seconds, catch=(RuntimeError,))
    finished = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not finished:
        return dict(PAPER_BEST[base])
    best = study.best_trial
    print(f"{name}: search best {best.value:.3e} with {best.params} after {len(study.trials)} trials", file=log, flush=True)
    return {**best.params, "search_trials": len(study.trials), "search_best": best.value}


def train_codec(name: str, plans: dict[int, np.ndarray], fingerprint: str, box_upper: list[float], config: TrainConfig,
                work: Path, seeds: dict[int, np.ndarray] | None = None, candidates: int = 4,
                recording: str | None = None) -> dict:
    """Returns the training record of one codec; its best weights go to <work>/checkpoints/<name>.pt. `fingerprint`
    is what the work folder knows the data by (training.main.data_id), `recording` the recording's own fingerprint
    when it was made again (default: the same)."""
    torch.set_num_threads(1)
    log = sys.stderr
    data = codec_data(name, plans, box_upper, config, seeds, candidates)
    horizons = sorted(data.train)
    stitched = [h for h in horizons if h not in plans]
    started = time.perf_counter()
    partial = work / "checkpoints" / f"{name}.partial.pt"
    params = _resumed_params(partial, fingerprint)
    if params is None:  # a new training: its settings are kept beside its checkpoint, for the next sitting
        if config.arch_from is not None and parse_name(name)[1]:
            params = paper_codec_params(config.arch_from, name)
        elif config.paper_settings:
            params = paper_table_params(name)
        else:
            params = search(name, data, config, work, log, tag=fingerprint[:12])
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.with_suffix(".json").write_text(json.dumps({"data_fingerprint": fingerprint, "params": params}))
    arch = arch_from(name, params)
    model = Codec(arch)
    key = json.dumps({"data": fingerprint, "arch": arch.to_dict(), "lr": params["lr"], "batch": params["batch"],
                      "seed": config.seed, **({"stitched": stitched} if stitched else {})}, sort_keys=True)
    res = fit(model, data, params["lr"], params["batch"], config.max_epochs, config.patience, config.train_seconds,
              config.seed, f"{name} final", log, checkpoint=partial, key=key)
    torch.save(model.state_dict(), work / "checkpoints" / f"{name}.pt")  # intermediate artefact, never shipped
    # The manifest's validation_loss is the plain MSE for every codec, comparable with the paper's; a scaled codec
    # trains on, and stops early by, its relative error (training.validation_loss).
    record = {
        "arch": arch.to_dict(), "validation_loss": evaluate(model, data.val, objective=False), "horizons": horizons,
        "data_fingerprint": fingerprint, "recording_fingerprint": recording or fingerprint, "box_upper": list(box_upper),
        "training": {**res, "objective": "relative" if arch.scaled else "mse", "lr": params["lr"], "batch": params["batch"],
                     "search_trials": params.get("search_trials", 0), "search_best": params.get("search_best"),
                     "settings_from": params.get("settings_from", "search"), "stitched_horizons": stitched,
                     **({"paper_leaves_open": params["paper_leaves_open"]} if "paper_leaves_open" in params else {}),
                     "train_sequences": {str(h): len(v) for h, v in data.train.items()},
                     "val_sequences": {str(h): len(v) for h, v in data.val.items()},
                     "max_epochs": config.max_epochs, "trial_epochs": config.trial_epochs,
                     "search_seconds": config.search_seconds, "train_seconds": config.train_seconds,
                     "seconds": round(time.perf_counter() - started, 1)},
    }
    (work / "checkpoints" / f"{name}.json").write_text(json.dumps(record, indent=2))
    print(f"{name}: done, validation MSE {record['validation_loss']:.3e} ({res['stopped']} after {res['epochs']} epochs)",
          file=log, flush=True)
    return record


def paper_table_params(name: str) -> dict:
    """Returns the paper's Table settings of a paper codec (config.PAPER_TABLE), with what the paper leaves open."""
    from training.config import PAPER_LR, PAPER_TABLE

    table = PAPER_TABLE[name]
    open_ = {"lr": f"{PAPER_LR:g} (the paper's grid: 1e-3, 1e-2)"}
    if name in ("cell-lstm", "lstmp"):
        open_["activation"] = "unused (no FFL or FNN layer)"
    elif name == "lstm-ffl":
        open_["activation"] = "tanh (the Table lists tanh/relu; tanh did better in the paper's testing)"
    return {"inner": 25, "outer": 35, **table, "lr": PAPER_LR, "search_trials": 0,
            "settings_from": "the paper's Table (Hyperparameter settings)", "paper_leaves_open": open_}


def paper_codec_params(models: Path, name: str) -> dict:
    """Returns the settings of a scaled variant's paper codec (constructor, lr, batch) from its bundle in `models`;
    raises ValueError if it has none."""
    base = parse_name(name)[0]
    path = models / base / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
        arch = {k: manifest["constructor"][k] for k in ("layers", "activation", "inner", "outer")}
        return {**arch, "lr": float(manifest["training"]["lr"]), "batch": int(manifest["training"]["batch"]),
                "search_trials": 0, "settings_from": str(path)}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{name}: no settings of {base} in {path} ({err})") from None


def _resumed_params(partial: Path, fingerprint: str) -> dict | None:
    """Returns the searched parameters of an unfinished final training on the same data, or None."""
    meta = partial.with_suffix(".json")
    if not (partial.exists() and meta.exists()):
        return None
    try:
        saved = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    return saved["params"] if saved.get("data_fingerprint") == fingerprint else None


def horizons_for(name: str, plans: dict[int, np.ndarray]) -> list[int]:
    """Returns the horizons a codec trains on: H = 20 for fixed-horizon codecs, all recorded ones otherwise."""
    return [20] if parse_name(name)[0] in FIXED_HORIZON else sorted(plans)


def codec_data(name: str, plans: dict[int, np.ndarray], box_upper: list[float], config: TrainConfig,
               seeds: dict[int, np.ndarray] | None = None, candidates: int = 4) -> Data:
    """Returns the 90/10 split one codec trains on (deterministic in the config's seed); with the recording's row
    seeds and candidates per step (p_bar + 1), a variable-horizon codec also gets config.stitch_to's stitched H."""
    horizons = horizons_for(name, plans)
    stitched = {}
    if seeds is not None and config.stitch_to and parse_name(name)[0] not in FIXED_HORIZON:
        source = max(plans)
        stitched = {h: (source, stitch_pairs(seeds[source], candidates, h - source))
                    for h in range(source + 1, config.stitch_to + 1)}
    per = {h: config.samples_main if h == 20 else config.samples_per_extra_horizon for h in [*horizons, *stitched]}
    return split_data(plans, np.asarray(box_upper, np.float32), horizons, per, config.seed, stitched)


def held_out(name: str, plans: dict[int, np.ndarray], box_upper: list[float], config: TrainConfig,
             count: int = 256) -> dict[int, np.ndarray]:
    """Returns up to `count` normalised validation sequences per horizon (never trained on), for parity."""
    return {h: v[:count] for h, v in codec_data(name, plans, box_upper, config).val.items()}
