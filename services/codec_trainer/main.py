"""The live codec trainer: records the swarm's plans, trains its codec on them, publishes the new versions.

    dmpc codec-trainer --codec shred --train-every 10 --data build/codec-trainer --connect tcp/127.0.0.1:7447
    python -m services.codec_trainer --help

Records: `sample/<agent>` (PlanSample: a raw plan with its provenance) and, during runs whose codec is
`none`, `plan/<agent>` (the payload is the raw plan), with `run` telling which run that is. A plan
heard twice (a republished plan, or one heard as a sample and as a plan) is recorded once. The newest
`--max-sequences` plans stay in memory; every plan also goes to a shard of `--data` (dataset.py).

Trains after `--train-every` run stop messages, or on a TrainRequest on `train`: the parent is the
codec server's latest bundle of `--codec` (else the local `--models` one); its weights.npz (written by
this service) is the warm start, else the codec trains from scratch with the parent manifest's
constructor (training/live.py). The new bundle is exported to ONNX with the parity check of
training/export.py, gets weights.npz and the manifest fields version (the latest announced on
`codec-version/<name>` or served, plus 1), parent, provenance and validation_loss, is signed with
`--codec-signing-key`, loaded and probed (training/bundle.py), and put on `codec-upload/<name>` for the
codec server, and put again (after 5 s, backing off to 30 s, and at once when a codec server announces an
older version, as one does when it starts) until the server announces it: a put while the server is
down reaches no one. A bad one (non-finite losses or weights, failed parity, unloadable; with `--max-loss-ratio`,
worse than its parent on the same plans; too large) is counted in dmpc_trainer_bundles_rejected_total{reason}
and not published.

Zenoh callbacks only queue (services.common.node); decoding, validation and training run on the main thread.
A malformed message is counted (dmpc_trainer_invalid_messages_total) and dropped. Messages that come
while it trains wait in the queue (bounded: a flood is dropped at the door and counted).
"""

from __future__ import annotations

import math
import shutil
import signal
import sys
import threading
import time
from collections import OrderedDict

import numpy as np
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from dmpc.codec import CodecError
from dmpc.formation import InputBox
from schemas import keys, wire
from schemas.codec import (
    MAX_BUNDLE_BYTES,
    BundleError,
    CodecVersion,
    PlanSample,
    TrainRequest,
    pack_bundle,
    sign_manifest,
    unpack_bundle,
)
from schemas.messages import Plan, RunControl
from services.codec_trainer.config import CodecTrainerConfig
from services.codec_trainer.dataset import Dataset, Provenance
from services.common.node import MAX_QUEUED, Event, Node, Received
from services.common.settings import SettingsError, log_dropped, run_cli, service_session
from training.bundle import REJECT_REASONS, Rejected, check_trained, write_bundle
from training.live import Parent, Skipped, Stopped, fit_new_version

BOX_SLACK = 2.0  # a plan beyond twice the input box is hostile, not a plan (as the agents judge decoded plans)
STOP_POLL_S = 0.1  # serve looks at the stop flag at least this often
MAX_RUNS = 256  # runs remembered (started or stopped), oldest forgotten
RESEND_FIRST_S, RESEND_MAX_S = 5.0, 30.0  # an upload the codec server has not announced is put again, backing off
MAX_SEEN = 20_000  # (swarm, run, agent, t, p) of recent plans, to record each plan once (duplicates come within a step)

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
UNCONFIRMED_VERSION = Gauge("dmpc_trainer_unconfirmed_version", "Version published that the codec server has not "
                            "announced yet (0: none waits)", IDS)
RESENT = Counter("dmpc_trainer_uploads_resent_total", "Uploads put again because the codec server had not announced "
                 "them (it was down or did not hear them)", IDS)
REJECTED = Counter("dmpc_trainer_bundles_rejected_total", "Trained bundles not published, by reason", [*IDS, "reason"])
RUN_MESSAGES = Counter("dmpc_trainer_run_messages_total", "Run start and stop messages taken (once per run)",
                       [*IDS, "command"])
INVALID = Counter("dmpc_trainer_invalid_messages_total", "Malformed messages dropped, by key", [*IDS, "key"])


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
        # The last upload until the codec server announces it: (version, bundle, monotonic time of the next put, delay).
        # A put while the server is down reaches no one, so the version would be lost (issue 28's soak).
        self.unconfirmed: tuple[int, bytes, float, float] | None = None
        for source in ("sample", "plan"):
            RECORDED.labels(*self.ids, source)
        for outcome in ("published", "rejected", "skipped", "stopped"):
            TRAININGS.labels(*self.ids, outcome)
        for command in ("start", "stop"):
            RUN_MESSAGES.labels(*self.ids, command)
        PUBLISHED.labels(*self.ids)
        RESENT.labels(*self.ids)
        UNCONFIRMED_VERSION.labels(*self.ids).set(0)
        self._gauges(shards_changed=True)
        log.info("dataset %s: %d plans loaded from %d shards", config.data, loaded, len(self.dataset.shards()))
        swarm = config.swarm
        self.subscribe("sample", keys.sample_key(swarm))
        self.subscribe("plan", keys.plan_key(swarm))
        self.subscribe("run", keys.run_key(swarm))
        self.subscribe("train", keys.train_key(swarm))
        self.subscribe("version", keys.codec_version_key(swarm, config.codec))

    # --- events, on the main thread (services.common.node.Node.wait) ---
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
        self._confirm()
        if self.unconfirmed is not None and msg.version < self.unconfirmed[0]:  # a codec server (back) without it
            version, data, _, delay = self.unconfirmed
            self.unconfirmed = (version, data, time.monotonic(), delay)

    def _confirm(self) -> None:
        """Returns nothing; forgets the waiting upload once the codec server announced its version (or a later one)."""
        if self.unconfirmed is not None and self.announced >= self.unconfirmed[0]:
            self.log.info("codec server announced %s@%d", self.config.codec, self.announced)
            self.unconfirmed = None
            UNCONFIRMED_VERSION.labels(*self.ids).set(0)

    def resend_due(self, now: float) -> None:
        """Returns nothing; asks the codec server for its latest version and, if the waiting upload is not announced
        yet, puts it again (the server refuses a version it already has, so a put twice stores once)."""
        if self.unconfirmed is None or now < self.unconfirmed[2]:
            return
        version, data, _, delay = self.unconfirmed
        if self.config.codec_query_timeout_s > 0:
            for reply in self.session.get(keys.codec_version_key(self.config.swarm, self.config.codec),
                                          timeout=self.config.codec_query_timeout_s):
                if reply.ok is not None:
                    try:
                        self._on_version(wire.decode(reply.ok.payload.to_bytes(), CodecVersion))
                    except wire.WireError as err:
                        INVALID.labels(*self.ids, "version").inc()
                        log_dropped(self.log, "version", err)
            if self.unconfirmed is None:
                return
        self.session.put(keys.codec_upload_key(self.config.swarm, self.config.codec), data,
                         congestion_control=zenoh.CongestionControl.BLOCK)
        RESENT.labels(*self.ids).inc()
        delay = min(2 * delay, RESEND_MAX_S)
        self.log.warning("%s@%d not announced yet: put again (next in %.0f s)", self.config.codec, version, delay)
        self.unconfirmed = (version, data, time.monotonic() + delay, delay)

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
        self.unconfirmed = (version, data, time.monotonic() + RESEND_FIRST_S, RESEND_FIRST_S)
        UNCONFIRMED_VERSION.labels(*self.ids).set(version)
        self._confirm()  # announced while it trained (another trainer's): nothing waits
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
            self.resend_due(time.monotonic())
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
