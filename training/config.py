"""Typed settings of the offline training: what to record, how to train, the whole build (`dmpc train build`).

    dmpc train build --help

The live trainer's settings (`dmpc codec-trainer`) are in services/codec_trainer/config.py; they take the codec
names from here. This module imports no torch, so that the runtime image can read them.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

# The paper's six learned codecs (torch modules in models.py). Named here, not imported from there, so
# that the runtime image (no torch) can read these settings.
NAMES = ("shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh", "ae")
# Their scale-equivariant variants (models.Arch.scaled, issue 14): the same networks on the plan divided by its
# largest entry, which is sent as an 11th number.
SCALED_SUFFIX = "-s"  # as dmpc.onnx_codec.SCALED_SUFFIX (not imported here: the core pulls in casadi)
VARIANTS = tuple(name + SCALED_SUFFIX for name in NAMES)
CODECS = NAMES + VARIANTS

# The paper's numbers (section 4), for the manifests' record of what was scaled down.
PAPER = {"scenarios_main": 2000, "scenarios_per_extra_horizon": 200, "max_epochs": 200}
# The paper's Table "Hyperparameter settings" (its best setting per codec). What it leaves open is ours, and each
# manifest says so (`training.settings_from`, `training.paper_leaves_open`): the learning rate (its grid is 1e-3 and
# 1e-2; 1e-3 here), the activation of Cell LSTM and LSTMP (no FFL or FNN layer uses one) and of LSTM+FFL (tanh: it
# "outperformed the ReLU activation function in testing"); AE is the prior work's and not in the Table.
PAPER_TABLE = {
    "shred": {"layers": 2, "activation": "tanh", "inner": 25, "outer": 35, "batch": 1024},
    "cell-lstm": {"layers": 2, "activation": "tanh", "batch": 256},
    "lstmp": {"layers": 2, "activation": "tanh", "batch": 256},
    "lstm-ffl": {"layers": 2, "activation": "tanh", "batch": 256},
    "lstm-fflh": {"layers": 2, "activation": "tanh", "batch": 256},
}
PAPER_LR = 1e-3
PAPER_VALIDATION_MSE = {"shred": 3.9e-4, "cell-lstm": 9.3e-4, "lstmp": 1.3e-3, "lstm-ffl": 5.7e-4, "lstm-fflh": 5.9e-4}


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

    codecs: tuple[str, ...] = CODECS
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
    stitch_to: int = Field(0, ge=0, description="variable-horizon codecs also train on H = the longest recorded + 1 "
                           ".. stitch_to: a recorded plan followed by the tail of the same scenario's plan k steps "
                           "later (train.stitch_pairs; no new recording); 0: the recorded horizons only (the paper)")
    long_horizon: int = Field(30, ge=0, description="a second decoder unrolled to this H serves max_horizon+1.."
                              "long_horizon (the paper tests up to 30); 0: none")
    paper_settings: bool = Field(False, description="train each paper codec with the paper's Table settings (PAPER_TABLE, "
                                 "lr PAPER_LR) instead of a search")
    arch_from: Path | None = Field(None, description="a models folder: each scaled variant (<name>-s) takes its paper "
                                   "codec's settings (layers, activation, sizes, lr, batch) from <name>/manifest.json "
                                   "there instead of a search, so the two differ only in the scaling")

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        unknown = set(self.codecs) - set(CODECS)
        if unknown:
            raise ValueError(f"unknown codecs {sorted(unknown)}; known: {', '.join(CODECS)}")
        if self.paper_settings and set(self.codecs) - set(PAPER_TABLE):
            raise ValueError(f"the paper's Table has no settings of {sorted(set(self.codecs) - set(PAPER_TABLE))} "
                             f"(it has {', '.join(PAPER_TABLE)}): pass --codecs")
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
                   train=TrainConfig(codecs=NAMES + ("shred-s", "lstm-fflh-s"),  # a scaled FNN and LSTM decoder
                                     samples_main=2000, samples_per_extra_horizon=200, search_samples=600, max_epochs=3,
                                     trial_epochs=1, patience=2, trials=1, search_seconds=20, train_seconds=30))


def paper_scale_config(out: Path, work: Path, sitting_seconds: float = 3600.0) -> BuildConfig:
    """Returns the paper's scale (section 4): 2000 H = 20 scenarios and 200 per H = 21..25, every recorded sequence
    used, at most 200 epochs, stopped by the validation loss rather than a time box. Each call trains every codec
    for one sitting of `sitting_seconds` and the next goes on after its last epoch (`make models-paper`)."""
    record = RecordConfig(scenarios_main=PAPER["scenarios_main"],
                          scenarios_per_extra_horizon=PAPER["scenarios_per_extra_horizon"])
    # 200 steps of the paper's 0.25 s (dmpc.formation.DT_S; not imported: casadi) x 4 candidates
    per_scenario = round(record.duration_s / 0.25) * (record.iterations + 1)
    return BuildConfig(out=out, work=work, record=record,
                       train=TrainConfig(samples_main=record.scenarios_main * per_scenario,
                                         samples_per_extra_horizon=record.scenarios_per_extra_horizon * per_scenario,
                                         max_epochs=PAPER["max_epochs"], train_seconds=sitting_seconds))
