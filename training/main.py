"""The offline training's command: `dmpc train ...` (record, train, export ONNX, parity).

    dmpc train build --quick --out build/models-quick     # record, train, export, parity: about a minute
    dmpc train build --out models                         # the shipped codecs (about an hour on 2 cores)
    dmpc train export --out models                        # re-export ONNX from the last build's checkpoints
    dmpc train weights --models models                    # weights.npz of shipped SHRED and AE, read from their ONNX

Bad input prints one line on stderr and returns 2.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from services.common.environment import configure_core
from training.config import PAPER, SCALED_SUFFIX, BuildConfig, RecordConfig, TrainConfig, paper_scale_config


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of argparse's usage + exit
        raise _UsageError(f"{self.prog}: {message}")


def _train_one(job: tuple) -> dict:
    from training.record import load, load_seeds
    from training.train import train_codec

    name, data_path, box_upper, train_config, work, known_as = job
    plans, fp, settings = load(Path(data_path))
    seeds = load_seeds(Path(data_path)) if train_config.stitch_to else None  # only stitching reads them
    return train_codec(name, plans, known_as, box_upper, train_config, Path(work), seeds,
                       int(settings.get("iterations", 3)) + 1, recording=fp)


def _recording(config: BuildConfig) -> Path:
    """Returns the work folder's recording, made when missing or of other settings. plans.json names it and keeps
    the recordings made for this folder before (`earlier`, newest first), so that `data_id` can tell a recording
    made again of the same settings."""
    from training.record import record

    path = config.work / "plans.npz"
    meta = config.work / "plans.json"
    old = _read_json(meta)
    if path.exists() and old.get("settings") == config.record.settings():
        print(f"record: reusing {path}", file=sys.stderr)
        return path
    info = record(config.record, path)
    earlier = ([{k: old[k] for k in ("settings", "fingerprint") if k in old}] + old.get("earlier", [])) if old else []
    meta.write_text(json.dumps({"settings": config.record.settings(), **info, "earlier": earlier}, indent=2))
    return path


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def data_id(work: Path, fingerprint: str, settings: dict) -> str:
    """Returns what the trainings of `work` know its recording by: the fingerprint of the first recording of the same
    settings made for this folder (plans.json), else `fingerprint`. A recording made again on a fresh clone, on
    another kind of machine or by a faster core rounds differently: the same settings and the same kind of data, other
    bits. Its trainings go on from their checkpoints in git instead of starting again (issue 26); each training record
    also names the recording it last trained on (`recording_fingerprint`)."""
    meta = _read_json(work / "plans.json")
    entries = [*reversed(meta.get("earlier", [])), meta] if isinstance(meta.get("earlier", []), list) else [meta]
    same = [e["fingerprint"] for e in entries if isinstance(e, dict) and e.get("settings") == settings
            and isinstance(e.get("fingerprint"), str)]
    return same[0] if same and fingerprint in same else fingerprint


def progress(work: Path, codecs: list[str], max_epochs: int) -> list[str]:
    """Returns one line per codec: how far its training in `work` is (from its training record)."""
    lines = []
    for name in codecs:
        record = _read_json(work / "checkpoints" / f"{name}.json")
        training = record.get("training", {}) if isinstance(record.get("training"), dict) else {}
        partial = (work / "checkpoints" / f"{name}.partial.pt").exists()
        if not training:
            lines.append(f"{name}: {'started, no sitting finished yet' if partial else 'not started'}")
            continue
        stopped = training.get("stopped")
        state = "goes on next sitting" if stopped == "time_box" and partial else f"done ({stopped})"
        lines.append(f"{name}: {training.get('epochs')} of {training.get('max_epochs', max_epochs)} epochs, validation "
                     f"MSE {record.get('validation_loss', float('nan')):.3e}, {state}")
    return lines


def build(config: BuildConfig, cluster: str | None = None) -> dict:
    """Returns {codec: manifest} after recording, training, exporting and parity-checking every codec (the trainings
    as tasks of the Dask cluster `cluster` names, local:N or a scheduler's address, when one is given)."""
    from training.record import load

    started = time.perf_counter()
    config.work.mkdir(parents=True, exist_ok=True)
    data_path = _recording(config)
    plans, fp, settings = load(data_path)
    known_as = data_id(config.work, fp, settings)
    if known_as != fp:
        print(f"record: {fp[:12]} is a recording made again of {known_as[:12]}'s settings: its trainings go on",
              file=sys.stderr)
    for line in progress(config.work, list(config.train.codecs), config.train.max_epochs):
        print(f"progress: {line}", file=sys.stderr)
    box_upper = [1.0, 1.0]  # the default input box; learned codecs see plans / box (dmpc.codec.normalise)
    todo = []
    for name in config.train.codecs:
        done = config.work / "checkpoints" / f"{name}.json"
        record = json.loads(done.read_text()) if done.exists() else {}
        unfinished = (record.get("training", {}).get("stopped") == "time_box"
                      and (config.work / "checkpoints" / f"{name}.partial.pt").exists())
        if record.get("data_fingerprint") == known_as and not config.quick and not unfinished:
            print(f"{name}: reusing checkpoint {done}", file=sys.stderr)
            continue
        if unfinished:  # its last sitting hit the time box: go on after its last epoch
            print(f"{name}: resuming its training (stopped by the time box after {record['training']['epochs']} "
                  "epochs)", file=sys.stderr)
        todo.append((name, str(data_path), box_upper, config.train, str(config.work), known_as))
    # The slow LSTM-decoded codecs first, so the two workers finish together.
    todo.sort(key=lambda j: j[0].removesuffix(SCALED_SUFFIX) in ("shred", "ae"))
    if todo and cluster is not None:  # each codec's training one task; the work folder must be one they all see
        from services.common import cluster as engine

        with engine.connect(cluster) as client:
            print(f"train: {len(todo)} trainings on {engine.describe(cluster, client)}", file=sys.stderr, flush=True)
            for rec in engine.results(client, _train_one, todo, name="train"):
                print(f"train: {rec['arch']['name']} finished ({rec['validation_loss']:.3e})", file=sys.stderr, flush=True)
    elif todo:
        with multiprocessing.get_context("spawn").Pool(min(config.train.workers, len(todo)), initializer=configure_core) as pool:
            for rec in pool.imap_unordered(_train_one, todo):
                print(f"train: {rec['arch']['name']} finished ({rec['validation_loss']:.3e})", file=sys.stderr, flush=True)
    manifests = export_all(config, plans, fp, box_upper)
    print(f"build: done in {time.perf_counter() - started:.0f} s -> {config.out}", file=sys.stderr)
    return manifests


def scaled(config: BuildConfig, training: dict | None = None) -> dict:
    """Returns what this build scaled down from the paper (stored in every manifest). `training` is a codec's
    training record: its own time boxes and epochs win over the config's, so that `dmpc train export` with other
    flags than the build's records what the build did."""
    r, t, done = config.record, config.train, training or {}
    return {"paper": PAPER, "quick": config.quick, "recording": r.settings(),
            "samples_main": t.samples_main, "samples_per_extra_horizon": t.samples_per_extra_horizon,
            "search": {"trials": t.trials, "trial_epochs": done.get("trial_epochs", t.trial_epochs),
                       "search_samples": t.search_samples, "seconds": done.get("search_seconds", t.search_seconds)},
            "final": {"max_epochs": done.get("max_epochs", t.max_epochs), "patience": t.patience,
                      "seconds": done.get("train_seconds", t.train_seconds)}}


def export_all(config: BuildConfig, plans: dict, fp: str, box_upper: list[float]) -> dict:
    """Returns {codec: manifest} exported from <work>/checkpoints into config.out, plus pca10."""
    import torch

    from training.export import export, export_pca
    from training.models import Arch, Codec
    from training.train import codec_data, held_out

    manifests = {}
    for name in config.train.codecs:
        ck = config.work / "checkpoints"
        if not (ck / f"{name}.json").exists():
            print(f"export: {name} has no checkpoint, skipped", file=sys.stderr)
            continue
        rec = json.loads((ck / f"{name}.json").read_text())
        model = Codec(Arch(**rec["arch"]))
        model.load_state_dict(torch.load(ck / f"{name}.pt", weights_only=True))
        rec["training"] = {**rec["training"], "scaled": scaled(config, rec["training"])}
        try:
            m = export(model, config.out / name, rec, held_out(name, plans, box_upper, config.train),
                       config.train.max_horizon, config.train.min_horizon, config.train.long_horizon)
        except RuntimeError as err:  # a parity failure: report it, keep the other codecs
            print(f"export: {name} FAILED: {err}", file=sys.stderr)
            continue
        print(f"export: {name} val {m['validation_loss']:.3e} parity {m['parity']['scaled']:.1e} "
              f"(abs latent {m['parity']['latent_max_abs']:.1e}, plan {m['parity']['plan_max_abs']:.1e})", file=sys.stderr)
        manifests[name] = m
    data = codec_data("shred", plans, box_upper, config.train)
    m = export_pca(data.train[20], config.out / "pca10",
                   {"box_upper": box_upper, "data_fingerprint": fp, "val_plans": data.val[20].astype(np.float64)})
    print(f"export: pca10 val {m['validation_loss']:.3e}", file=sys.stderr)
    manifests["pca10"] = m
    return manifests


def _build_config(args) -> BuildConfig:
    out, work = Path(args.out), Path(args.work) if args.work else None
    if args.quick and args.paper_scale:
        raise _UsageError("dmpc train: --quick and --paper-scale exclude each other")
    if args.quick:
        config = BuildConfig.quick_config(out, work or Path("build/codec_trainer-quick"))
    elif args.paper_scale:
        config = paper_scale_config(out, work or Path("build/codec_trainer-paper"))
    else:
        config = BuildConfig(out=out, work=work or Path("build/codec_trainer"))
    changes: dict = {}
    if args.codecs:
        changes["codecs"] = tuple(args.codecs.split(","))
    for flag in ("max_horizon", "long_horizon", "search_seconds", "train_seconds", "trials", "arch_from", "stitch_to",
                 "paper_settings"):
        if getattr(args, flag, None) is not None:
            changes[flag] = getattr(args, flag)
    if changes:
        config = config.model_copy(update={"train": TrainConfig(**{**config.train.model_dump(), **changes})})
    return config


def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise _UsageError(f"dmpc train: {flag} {text!r}: expected comma-separated integers") from None


def train_parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc train build|export|weights|record`."""
    p = _Parser(allow_abbrev=False, prog="dmpc train", description="record data, train and export codecs")
    sub = p.add_subparsers(dest="action", required=True, parser_class=_Parser)
    for action, text in (("build", "the whole pipeline"), ("export", "re-export ONNX from checkpoints")):
        s = sub.add_parser(action, allow_abbrev=False, help=text)
        s.add_argument("--out", default="models", help="folder for the bundles")
        s.add_argument("--work", default=None, help="recording, checkpoints, optuna (default build/codec_trainer[-quick])")
        s.add_argument("--quick", action="store_true", help="the CI variant: a few scenarios and epochs")
        s.add_argument("--paper-scale", action="store_true", help="the paper's 2000 + 5 x 200 scenarios, every sequence, "
                       "up to 200 epochs in resumable sittings of --train-seconds (default 3600; work "
                       "build/codec_trainer-paper)")
        s.add_argument("--codecs", default=None, help="comma-separated subset of the learned codecs "
                       "(the paper's six and their scaled variants, e.g. shred-s)")
        s.add_argument("--max-horizon", type=int, default=None, help="unroll the LSTM decoders to this H (default 25)")
        s.add_argument("--long-horizon", type=int, default=None,
                       help="add a second LSTM decoder for H up to this (default 30; 0: none)")
        s.add_argument("--stitch-to", type=int, default=None, help="variable-horizon codecs also train on stitched "
                       "sequences up to this H (two plans of one scenario, k steps apart; default 0: none)")
        s.add_argument("--search-seconds", type=float, default=None, help="Optuna time box per codec")
        s.add_argument("--train-seconds", type=float, default=None, help="final training time box per codec")
        s.add_argument("--trials", type=int, default=None, help="Optuna trials per codec at most")
        s.add_argument("--paper-settings", action="store_true", default=None,
                       help="the paper's Table settings for each paper codec (layers, activation, sizes, batch; "
                            "lr 1e-3) instead of an Optuna search; the manifest says what the paper leaves open")
        s.add_argument("--arch-from", type=Path, default=None,
                       help="models folder: each <name>-s takes the settings of <name>'s bundle there (no search)")
        s.add_argument("--cluster", default=None, metavar="local:N|ADDRESS",
                       help="train the codecs as tasks of a Dask cluster (the extra `cluster`; its workers must see "
                            "--work at the same path: docs/CLUSTER.md)")
        s.add_argument("--signing-key", type=Path, default=None,
                       help="codec-signing.key of `dmpc secure init`: sign every exported bundle (manifest.sig)")
    w = sub.add_parser("weights", allow_abbrev=False,
                       help="write weights.npz (a live version's warm start) read back from the ONNX graphs")
    w.add_argument("--models", type=Path, default=Path("models"), help="folder of codec bundles (default models)")
    w.add_argument("--codecs", default="shred,ae", help="comma-separated; only SHRED and AE can be recovered")
    r = sub.add_parser("record", allow_abbrev=False, help="only record the training data (or, with --horizons, a set of longer "
                       "horizons to test generalisation on: `evaluate --val-mse --plans`)")
    r.add_argument("--scenarios", type=int, default=RecordConfig().scenarios_main, help="H = 20 scenarios")
    r.add_argument("--extra", type=int, default=RecordConfig().scenarios_per_extra_horizon,
                   help="scenarios per extra horizon (a random subset of the H = 20 ones)")
    r.add_argument("--horizons", default=None, help="comma-separated extra horizons (default 21..25)")
    r.add_argument("--seed", type=int, default=0, help="seed of the extra horizons' subset")
    r.add_argument("--workers", type=int, default=RecordConfig().workers, help="processes")
    r.add_argument("--out", default="build/codec_trainer/plans.npz")
    r.add_argument("--paper-scale", action="store_true", help="the recording of `build --paper-scale` (2000 + 5 x 200 "
                   "scenarios, to build/codec_trainer-paper/plans.npz; resumable), the other flags ignored")
    return p


def train_cli(argv: list[str]) -> int:
    """Returns the exit code of `dmpc train build|export|weights|record`."""
    try:
        args = train_parser().parse_args(argv)
        if args.action == "weights":
            return _weights(args.models, args.codecs.split(","))
        if args.action == "record" and args.paper_scale:
            _recording(paper_scale_config(Path("build/models-paper"), Path("build/codec_trainer-paper")))
            return 0
        if args.action == "record":
            from training.record import record

            horizons = {} if args.horizons is None else {"extra_horizons": _ints(args.horizons, "--horizons")}
            record(RecordConfig(scenarios_main=args.scenarios, scenarios_per_extra_horizon=args.extra, seed=args.seed,
                                workers=args.workers, **horizons), Path(args.out))
            return 0
        config = _build_config(args)
        if getattr(args, "cluster", None) is not None:
            from services.common.cluster import parse

            parse(args.cluster)  # a bad spec fails before any work
        if args.signing_key is not None and not args.signing_key.is_file():
            raise _UsageError(f"dmpc train: --signing-key {args.signing_key}: no such file")
    except ValidationError as err:
        first = err.errors()[0]
        print(f"dmpc train: {'.'.join(map(str, first['loc'])) or 'settings'}: {first['msg']}", file=sys.stderr)
        return 2
    except (_UsageError, ValueError) as err:
        print(str(err).splitlines()[0], file=sys.stderr)
        return 2
    if args.action == "build":
        build(config, args.cluster)
    else:
        from training.record import load

        path = config.work / "plans.npz"
        if not path.exists():
            print(f"dmpc train export: no recording at {path}; run `dmpc train build` first", file=sys.stderr)
            return 2
        plans, fp, _ = load(path)
        export_all(config, plans, fp, [1.0, 1.0])
    if args.signing_key is not None:
        from schemas.codec import sign_bundles

        signed = sign_bundles(config.out, args.signing_key.read_bytes())
        print(f"dmpc train: signed {', '.join(signed)} in {config.out}", file=sys.stderr)
    return 0


def _weights(models: Path, names: list[str]) -> int:
    from dmpc.onnx_codec import CodecError
    from training.recover import recover_into

    failed = 0
    for name in names:
        try:
            manifest = recover_into(models / name)
        except (CodecError, OSError, ValueError) as err:
            print(f"dmpc train weights: {name}: {str(err).splitlines()[0]}", file=sys.stderr)
            failed += 1
            continue
        print(f"dmpc train weights: {models / name / 'weights.npz'} "
              f"({manifest['files']['weights.npz']['bytes']} bytes; exports to the shipped graphs bit for bit)",
              file=sys.stderr)
    return 2 if failed else 0


if __name__ == "__main__":
    configure_core()
    raise SystemExit(train_cli(sys.argv[1:]))
