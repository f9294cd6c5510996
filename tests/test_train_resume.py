"""A training goes on from its checkpoints in git after its recording is made again (issue 26): on a fresh clone,
another kind of machine or a faster core the same settings give other bits, so the work folder knows its data by the
first recording of those settings (training.main.data_id), and `make models-paper` says how far each codec is."""

import json

import numpy as np

from training import main as trainer
from training.config import BuildConfig


def _fake_record(fingerprints):
    """A stand-in for training.record.record (the real one takes minutes): writes a file, returns the next fingerprint."""
    made = iter(fingerprints)

    def record(_config, out):
        out.write_bytes(b"plans")
        return {"path": str(out), "fingerprint": next(made), "counts": {"h20": 1}}

    return record


def test_a_recording_made_again_of_the_same_settings_is_known_by_the_first(tmp_path, monkeypatch):
    import training.record

    monkeypatch.setattr(training.record, "record", _fake_record(["first", "second", "third"]))
    config = BuildConfig(work=tmp_path)
    settings = config.record.settings()
    path = trainer._recording(config)
    assert trainer.data_id(tmp_path, "first", settings) == "first"
    assert trainer._recording(config) == path  # present and of these settings: reused, not made again
    path.unlink()  # a fresh clone: the recording is not in git, plans.json is
    trainer._recording(config)
    meta = json.loads((tmp_path / "plans.json").read_text())
    assert meta["fingerprint"] == "second" and [e["fingerprint"] for e in meta["earlier"]] == ["first"]
    assert trainer.data_id(tmp_path, "second", settings) == "first"
    path.unlink()
    trainer._recording(config)
    assert [e["fingerprint"] for e in json.loads((tmp_path / "plans.json").read_text())["earlier"]] == ["second", "first"]
    assert trainer.data_id(tmp_path, "third", settings) == "first"


def test_other_settings_or_an_unlisted_recording_are_new_data(tmp_path):
    settings = BuildConfig().record.settings()
    other = {**settings, "seed": settings["seed"] + 1}
    (tmp_path / "plans.json").write_text(json.dumps({"settings": settings, "fingerprint": "now",
                                                     "earlier": [{"settings": other, "fingerprint": "before"}]}))
    assert trainer.data_id(tmp_path, "now", settings) == "now"  # the earlier one had other settings
    assert trainer.data_id(tmp_path, "stranger", settings) == "stranger"  # not a recording of this folder
    (tmp_path / "plans.json").write_text("[1, 2]")
    assert trainer.data_id(tmp_path, "now", settings) == "now"  # a damaged plans.json loses nothing but the link
    assert trainer.data_id(tmp_path / "missing", "now", settings) == "now"


def test_progress_says_how_far_each_codec_is(tmp_path):
    ck = tmp_path / "checkpoints"
    ck.mkdir()
    (ck / "shred.json").write_text(json.dumps({"validation_loss": 6.028e-3, "training": {
        "epochs": 200, "max_epochs": 200, "stopped": "max_epochs"}}))
    (ck / "lstmp.json").write_text(json.dumps({"validation_loss": 1.5e-2, "training": {
        "epochs": 24, "max_epochs": 200, "stopped": "time_box"}}))
    (ck / "lstmp.partial.pt").write_bytes(b"")
    (ck / "cell-lstm.partial.pt").write_bytes(b"")
    lines = trainer.progress(tmp_path, ["shred", "lstmp", "cell-lstm", "ae"], 200)
    assert lines == ["shred: 200 of 200 epochs, validation MSE 6.028e-03, done (max_epochs)",
                     "lstmp: 24 of 200 epochs, validation MSE 1.500e-02, goes on next sitting",
                     "cell-lstm: started, no sitting finished yet", "ae: not started"]


def test_the_committed_paper_table_work_folder_knows_its_recording():
    """results/paper-table in git: SHRED's record names the recording plans.json names, so a fresh clone's new
    recording of the same settings continues it."""
    from pathlib import Path

    work = Path(__file__).resolve().parents[1] / "results" / "paper-table"
    meta = json.loads((work / "plans.json").read_text())
    shred = json.loads((work / "checkpoints" / "shred.json").read_text())
    first = ([e["fingerprint"] for e in reversed(meta.get("earlier", []))] + [meta["fingerprint"]])[0]
    assert shred["data_fingerprint"] == first
    assert trainer.data_id(work, meta["fingerprint"], meta["settings"]) == first
    assert np.isfinite(shred["validation_loss"])
