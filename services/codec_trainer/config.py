"""Settings of the live codec trainer process (flags or DMPC_* environment variables).

    dmpc codec-trainer --codec shred --train-every 10 --data build/codec-trainer --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator, model_validator

from services.common.settings import ConnectionSettings
from training.config import NAMES


class CodecTrainerConfig(ConnectionSettings):
    """The live codec trainer: records the swarm's plans, trains a codec on them, publishes its new versions."""

    codec: str = Field("shred", description=f"the learned codec to train ({', '.join(NAMES)})")
    data: Path = Field(Path("build/codec-trainer"), description="dataset folder: size-capped shards of recorded plans "
                       "(shard-*.npz + shard-*.jsonl provenance), bundles/ and parent/")
    max_sequences: int = Field(50_000, ge=1, description="recorded plans held in memory (ring buffer: the oldest go)")
    max_data_bytes: int = Field(256 * 1024 * 1024, ge=1, description="disk cap of the shards (the oldest are dropped)")
    shard_bytes: int = Field(4 * 1024 * 1024, ge=1024, description="a shard is written once its plans and index "
                             "reach this size")
    train_every: int = Field(0, ge=0, description="train after this many run stop messages (0: only on a train "
                             "request on `train`)")
    min_sequences: int = Field(256, ge=10, description="train only with at least this many plans of the codec's "
                               "horizons")
    epochs: int = Field(20, ge=1, description="training epochs at most")
    train_seconds: float = Field(300.0, gt=0, description="training time box (checked after every epoch)")
    patience: int = Field(5, ge=1, description="early stopping: epochs without a better validation loss")
    batch: int = Field(256, ge=1, description="sequences per gradient step")
    lr: float = Field(1e-3, gt=0, le=1.0, description="Adam learning rate")
    seed: int = Field(0, ge=0, description="seed of the validation split (whole runs) and the initial weights")
    torch_threads: int = Field(1, ge=1, le=64, description="torch threads while training")
    models: Path | None = Field(None, description="local codec bundles, the parent when the codec server does not "
                                "answer (default: the shipped models/)")
    codec_query_timeout_s: float = Field(2.0, ge=0, description="how long to wait for the codec server's bundle (0: "
                                         "use --models only)")
    codec_signing_key: Path | None = Field(None, description="the swarm's codec-signing.key (dmpc secure init): sign "
                                           "every published manifest (manifest.sig)")
    keep_bundles: int = Field(3, ge=1, description="published bundles kept under <data>/bundles")
    zero_anchor: bool = Field(True, description="shift SHRED's and AE's last decoder bias after training so that the "
                              "zero plan is rebuilt as zero (the plans near the goal); ignored for the LSTM decoders")
    max_loss_ratio: float = Field(0.0, ge=0, description="do not publish a version whose validation loss exceeds this "
                                  "multiple of its parent's on the same plans (0: no such check)")

    @field_validator("codec_signing_key", mode="before")
    @classmethod
    def _no_key(cls, value):
        return None if value == "" else value  # DMPC_CODEC_SIGNING_KEY="": unsigned

    @model_validator(mode="after")
    def _check(self) -> CodecTrainerConfig:
        if self.codec not in NAMES:
            raise ValueError(f"codec must be one of the learned codecs {', '.join(NAMES)}, got {self.codec!r}")
        if self.max_data_bytes < 2 * self.shard_bytes:
            raise ValueError(f"max_data_bytes ({self.max_data_bytes}) must hold two shards of shard_bytes "
                             f"({self.shard_bytes})")
        return self
