"""Typed settings of the codec trainer (`dmpc train build`) and the codec server (`dmpc codec-server`).

    dmpc train build --help
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.settings import ConnectionSettings

# The paper's six learned codecs (torch modules in models.py). Named here, not imported from there, so
# that the codec server in the runtime image (no torch) can read its settings.
NAMES = ("shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh", "ae")

# The paper's numbers (section 4), for the manifests' record of what was scaled down.
PAPER = {"scenarios_main": 2000, "scenarios_per_extra_horizon": 200, "max_epochs": 200}


class RecordConfig(BaseModel):
    """What to record: N = 2 training scenarios (start in [-10, 10) m, goal at the origin)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenarios_main: int = Field(800, ge=1, description="H = 20 scenarios (paper: 2000)")
    scenarios_per_extra_horizon: int = Field(100, ge=0, description="scenarios per H in extra_horizons (paper: 200)")
    main_horizon: int = Field(20, ge=2)
    extra_horizons: tuple[int, ...] = (21, 22, 23, 24, 25)
    duration_s: float = Field(50.0, gt=0, description="T_end of each scenario (paper: 50 s)")
    iterations: int = Field(3, ge=1, description="p_bar")
    workers: int = Field(2, ge=1, le=64, description="processes")
    seed: int = Field(0, ge=0, description="seed of the scenario subset for the extra horizons")

    def settings(self) -> dict:
        """Returns the settings that go into the data fingerprint."""
        return self.model_dump(mode="json", exclude={"workers"})


class TrainConfig(BaseModel):
    """How to train: Adam, MSE, ReduceLROnPlateau(0.1, 5), early stopping, 90/10, Optuna over the paper's grid."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    codecs: tuple[str, ...] = NAMES
    samples_main: int = Field(100_000, ge=10, description="H = 20 sequences used (subsample of the recording)")
    samples_per_extra_horizon: int = Field(15_000, ge=0, description="sequences per extra H used")
    search_samples: int = Field(30_000, ge=10, description="sequences per Optuna trial (from the training split)")
    max_epochs: int = Field(200, ge=1, description="final training epochs cap (paper: 200)")
    trial_epochs: int = Field(4, ge=1, description="epochs per Optuna trial")
    patience: int = Field(12, ge=1, description="early stopping: epochs without a better validation loss")
    trials: int = Field(16, ge=1, description="Optuna trials per codec at most")
    search_seconds: float = Field(180.0, gt=0, description="Optuna time box per codec")
    train_seconds: float = Field(420.0, gt=0, description="final training time box per codec")
    workers: int = Field(2, ge=1, le=64, description="codecs trained in parallel (one torch thread each)")
    seed: int = Field(0, ge=0)
    min_horizon: int = Field(18, ge=2, description="smallest H the variable-horizon decoders accept")
    max_horizon: int = Field(25, ge=2, description="decoder unrolled to this H (the trained range's end)")
    long_horizon: int = Field(30, ge=0, description="a second decoder unrolled to this H serves max_horizon+1.."
                              "long_horizon (the paper tests up to 30); 0: none")

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        unknown = set(self.codecs) - set(NAMES)
        if unknown:
            raise ValueError(f"unknown codecs {sorted(unknown)}; known: {', '.join(NAMES)}")
        if self.min_horizon > self.max_horizon:
            raise ValueError("min_horizon must be <= max_horizon")
        if self.long_horizon and self.long_horizon <= self.max_horizon:
            raise ValueError("long_horizon must be 0 or above max_horizon")
        return self


class BuildConfig(BaseModel):
    """The whole pipeline: record -> train -> export -> parity -> pca10."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out: Path = Path("models")
    work: Path = Path("build/codec_trainer")
    record: RecordConfig = RecordConfig()
    train: TrainConfig = TrainConfig()
    quick: bool = False

    @classmethod
    def quick_config(cls, out: Path, work: Path) -> BuildConfig:
        """Returns the CI variant: a few scenarios (H = 20 and 25 only: each new H compiles the solver
        once, about 20 s), a few epochs, the whole pipeline in about a minute."""
        return cls(out=out, work=work, quick=True,
                   record=RecordConfig(scenarios_main=4, scenarios_per_extra_horizon=2, extra_horizons=(25,), duration_s=20.0),
                   train=TrainConfig(samples_main=2000, samples_per_extra_horizon=200, search_samples=600, max_epochs=3,
                                     trial_epochs=1, patience=2, trials=1, search_seconds=20, train_seconds=30))


class ServeConfig(ConnectionSettings):
    """The codec server: answers `dmpc/<swarm>/codec/<name>` with the bundle of an installed codec."""

    models: Path | None = Field(None, description="folder of codec bundles (default: the shipped models/)")
    metrics_port: int = Field(0, ge=0, le=65535, description="Prometheus HTTP port (0: none)")
