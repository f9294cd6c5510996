"""The codec trainer: models as the paper describes them, recording, training, search, export, CLI.

    .venv/bin/pytest tests/test_codec_trainer.py
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from commands import codecs as codecs_command  # noqa: E402
from training import main as trainer_main  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.export import decoder_model, encoder_model, export, parity  # noqa: E402
from training.models import NAMES, Arch, Codec  # noqa: E402
from training.record import fingerprint, load, record_scenario  # noqa: E402
from training.train import Data, fit, search  # noqa: E402

# torch's first optimizer step sets TORCHINDUCTOR_CACHE_DIR in os.environ; do it at import, before
# the fixture that checks tests leave the environment unchanged.
_w = torch.zeros(1, requires_grad=True)
torch.optim.Adam([_w]).step()


def plans(batch: int, horizon: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    return (rng.uniform(0.2, 0.8, (batch, 1, 2)) * np.cos(np.pi * t + rng.uniform(0, 3, (batch, 1, 2)))).astype(np.float32)


@pytest.mark.parametrize("name", NAMES)
def test_latent_is_ten_numbers_and_only_the_first_decoder_layer_starts_from_it(name):
    torch.manual_seed(0)
    model = Codec(Arch(name, layers=3))
    x = torch.from_numpy(plans(4, 20))
    z = model.encode(x)
    assert z.shape == (4, 10)
    assert model(x).shape == (4, 20, 2)
    if name in ("shred", "ae"):
        return
    _, h, c = model.initial(z)
    assert all(torch.count_nonzero(s) == 0 for s in h[1:] + c[1:])  # upper layers start at zero
    assert torch.count_nonzero(h[0]) + torch.count_nonzero(c[0]) > 0


def test_the_latent_is_the_last_encoder_layer_state():
    torch.manual_seed(0)
    x = torch.from_numpy(plans(3, 20))
    for name, pick in (("shred", lambda h, c: h), ("cell-lstm", lambda h, c: c)):
        model = Codec(Arch(name))
        _, (h, c) = model.encoder(x)
        assert torch.allclose(model.encode(x), pick(h[-1], c[-1]))


def test_lstm_decoder_reconstructs_in_reverse_order():
    torch.manual_seed(0)
    model = Codec(Arch("lstm-fflh"))
    z = model.encode(torch.from_numpy(plans(2, 22)))
    # the first decoder step emits u(H-1): the plan for H = 20 is the tail of the plan for H = 24
    assert torch.allclose(model.decode(z, 24)[:, 4:], model.decode(z, 20), atol=1e-6)


def test_unknown_architecture_rejected():
    with pytest.raises(ValueError, match="unknown codec"):
        Arch("transformer")
    with pytest.raises(ValueError, match="layers"):
        Arch("shred", layers=4)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("layers", [1, 2])
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_onnx_export_matches_torch(name, layers, activation):
    # covers both decoder graphs (one autonomous LSTM node; unrolled nodes) and both head-bias paths
    # (relu: the bias unit adds it; tanh: an Add), on freshly initialised weights
    torch.manual_seed(layers)
    model = Codec(Arch(name, layers=layers, activation=activation))
    horizons = [20] if name in ("shred", "ae") else [18, 20, 25]
    data = {h: plans(32, h, h) * 1.2 for h in horizons}
    assert parity(model, encoder_model(model), decoder_model(model, 25), data) < 1e-5


def test_export_refuses_a_graph_that_differs_from_torch(tmp_path, monkeypatch):
    from training import export as export_module

    model = Codec(Arch("shred"))
    monkeypatch.setattr(export_module, "parity_report",
                        lambda *a, **k: {"scaled": 1e-3, "torch_float32_noise": 1e-7, "latent_max_abs": 1e-3,
                                         "plan_max_abs": 1e-3})
    with pytest.raises(RuntimeError, match="differs from torch"):
        export(model, tmp_path / "shred", {}, {20: plans(4, 20)})
    assert not (tmp_path / "shred" / "manifest.json").exists()


def test_parity_admits_a_kernel_within_float32_rounding_of_the_exact_model_and_nothing_more():
    from training.export import float32_budget, parity_passes

    one_layer = float32_budget(Arch("lstmp", layers=1), 25)
    assert float32_budget(Arch("lstmp", layers=2), 25) == 2 * one_layer  # per cell and layer
    assert float32_budget(Arch("shred", layers=1), 20) < float32_budget(Arch("cell-lstm", layers=1), 20)  # no decoder recurrence
    assert float32_budget(Arch("ae"), 20) == 0.0  # no LSTM: the tolerance alone
    # the shipped one-layer lstmp-s: onnxruntime 1.9e-5 from torch float32 (noise 2.6e-6), 2.2e-5 from float64
    kernel = {"scaled": 1.9e-5, "torch_float32_noise": 2.6e-6, "ort_float64_error": 2.2e-5}
    assert parity_passes(kernel, 1e-5, one_layer)
    assert not parity_passes({**kernel, "ort_float64_error": 1e-3}, 1e-5, one_layer)  # a graph bug stays refused
    assert not parity_passes({"scaled": 1.9e-5, "torch_float32_noise": 2.6e-6}, 1e-5, one_layer)  # no float64 check
    assert parity_passes({"scaled": 4e-6, "torch_float32_noise": 1e-7, "ort_float64_error": 1.0}, 1e-5, one_layer)


def test_manifest_records_what_rebuilds_the_codec(tmp_path):
    model = Codec(Arch("lstmp"))
    m = export(model, tmp_path / "lstmp", {"horizons": [20, 21], "validation_loss": 0.5, "data_fingerprint": "abc"},
               {20: plans(8, 20)})
    assert m["constructor"]["name"] == "lstmp" and m["latent_size"] == 10 and m["horizon_range"] == [18, 25]
    assert m["data_fingerprint"] == "abc" and m["validation_loss"] == 0.5 and "onnxruntime" in m["versions"]
    assert set(m["files"]) == {"encoder.onnx", "decoder.onnx", "weights.npz"}  # weights: a later warm start
    rebuilt = Codec(Arch(**json.loads((tmp_path / "lstmp" / "manifest.json").read_text())["constructor"]))
    assert rebuilt.arch == model.arch
    with np.load(tmp_path / "lstmp" / "weights.npz", allow_pickle=False) as f:
        rebuilt.load_state_dict({k: torch.from_numpy(f[k]) for k in f.files}, strict=True)
    assert all(torch.equal(a, b) for a, b in zip(rebuilt.state_dict().values(), model.state_dict().values(), strict=True))


def test_recording_one_short_scenario_and_its_fingerprint(tmp_path):
    seed, horizon, arr = record_scenario((0, 20, 1.0, 3))
    assert arr.shape == (4 * 4, 20, 2) and arr.dtype == np.float32  # 4 steps x (p_bar + 1) candidates
    assert np.all(np.abs(arr) <= 1.0 + 1e-6)
    arrays = {"h20": arr, "seeds_h20": np.zeros(len(arr), np.int64)}
    fp = fingerprint(arrays, {"duration_s": 1.0})
    assert fp != fingerprint(arrays, {"duration_s": 2.0})
    np.savez_compressed(tmp_path / "p.npz", fingerprint=np.array(fp), settings=np.array(json.dumps({"duration_s": 1.0})),
                        **arrays)
    got, fp2, _ = load(tmp_path / "p.npz")
    assert fp2 == fp and np.array_equal(got[20], arr)
    arrays["h20"] = arr + 1e-3
    np.savez_compressed(tmp_path / "q.npz", fingerprint=np.array(fp), settings=np.array(json.dumps({"duration_s": 1.0})),
                        **arrays)
    with pytest.raises(ValueError, match="fingerprint"):
        load(tmp_path / "q.npz")


def test_the_batched_recording_gives_the_plans_of_one_simulate_per_scenario_bit_for_bit():
    """The recording runs its scenarios in lockstep (dmpc.batch); the plans are those of one `simulate` each, as the
    recordings before it were made, so their fingerprints do not change."""
    from dmpc.agent import SolverConfig
    from dmpc.closed_loop import simulate
    from dmpc.scenarios import training_scenario
    from training.record import batches, record_batch

    jobs = [(seed, 20, 2.0, 3) for seed in (0, 3, 11)] + [(seed, 22, 2.0, 3) for seed in (5, 8)]
    groups = batches(jobs, size=2)
    assert [[j[0] for j in g] for g in groups] == [[0, 3], [11], [5, 8]]
    for group in groups:
        for (seed, horizon, plans), job in zip(record_batch(group), group, strict=True):
            alone: list[np.ndarray] = []
            simulate(training_scenario(seed), horizon=horizon, duration_s=2.0, solver=SolverConfig(iterations_per_step=3),
                     record=lambda t, p, plan, alone=alone: alone.append(plan))
            assert (seed, horizon) == job[:2]
            assert np.array_equal(plans, np.asarray(alone, dtype=np.float32)), (seed, horizon)
    with pytest.raises(ValueError, match="seed only"):
        record_batch([(0, 20, 2.0, 3), (1, 21, 2.0, 3)])


def test_a_recording_stopped_part_way_goes_on_with_the_scenarios_it_has_not_got(tmp_path):
    from training.config import RecordConfig
    from training.record import record

    config = RecordConfig(scenarios_main=2, scenarios_per_extra_horizon=0, extra_horizons=(), duration_s=1.0, workers=1)
    parts = tmp_path / "plans.parts"
    parts.mkdir()
    (parts / "settings.json").write_text(json.dumps(config.settings()))
    kept = np.full((16, 20, 2), 0.25, np.float32)  # a scenario of an earlier sitting, told apart by its values
    np.save(parts / "h20_s1.npy", kept)
    log = io.StringIO()
    record(config, tmp_path / "plans.npz", log=log)
    plans, _, _ = load(tmp_path / "plans.npz")
    assert "resuming with 1 of 2" in log.getvalue() and "1/1 scenarios" in log.getvalue()
    assert np.array_equal(plans[20][16:], kept) and not np.array_equal(plans[20][:16], kept[:16])
    assert not parts.exists()  # done: the parts are gone
    parts.mkdir()
    (parts / "settings.json").write_text(json.dumps({**config.settings(), "duration_s": 2.0}))
    np.save(parts / "h20_s1.npy", kept)  # recorded with other settings: not used
    log = io.StringIO()
    record(config, tmp_path / "plans.npz", log=log)
    assert "resuming" not in log.getvalue() and not np.array_equal(load(tmp_path / "plans.npz")[0][20][16:], kept)


def test_stitched_sequences_join_two_plans_of_one_scenario_k_steps_apart():
    from training.train import stitch, stitch_pairs

    seeds = np.repeat([7, 9], 8)  # two scenarios of 4 steps x 2 candidates
    pairs = stitch_pairs(seeds, candidates=2, steps=1)
    assert len(pairs) == 2 * 3 * 2  # steps 0..2 of each scenario, both candidates; step 3 has no later plan
    assert np.all(seeds[pairs[:, 0]] == seeds[pairs[:, 1]]) and np.all(pairs[:, 1] % 2 == 1)  # the kept candidate
    assert np.all(pairs[:, 1] // 2 == pairs[:, 0] // 2 + 1)
    plans = np.repeat(np.arange(16, dtype=np.float32)[:, None, None], 25, axis=1).repeat(2, axis=2)  # row r: all r
    plans[:, -1] += 0.5  # the last step of each plan is told apart
    x = stitch(plans, pairs, 27)
    assert x.shape == (len(pairs), 27, 2)
    assert np.all(x[:, :25, 0] == plans[pairs[:, 0], :, 0]) and np.all(x[:, 25:, 0] == plans[pairs[:, 1], 23:, 0])


def test_stitched_training_sequences_use_no_row_of_their_sources_validation_split():
    from training.train import split_data, stitch_pairs

    seeds = np.repeat(np.arange(20), 40)  # 20 scenarios x 10 steps x 4 candidates
    plans = {25: np.repeat(np.arange(800, dtype=np.float32)[:, None, None], 25, axis=1).repeat(2, axis=2)}
    data = split_data(plans, np.ones(2, np.float32), [25], {25: 400, 28: 10_000}, 0,
                      {28: (25, stitch_pairs(seeds, 4, 3))})
    held = set(data.val[25][:, 0, 0].astype(int))
    used = set(data.train[28][:, 0, 0].astype(int)) | set(data.train[28][:, -1, 0].astype(int))
    assert held and used and not held & used
    assert set(data.train) == {25, 28} and len(data.train[28]) > 100


def test_fit_lowers_the_loss_and_restores_the_best_weights():
    torch.manual_seed(0)
    x = plans(256, 20)
    data = Data({20: x[:230]}, {20: x[230:]})
    model = Codec(Arch("shred"))
    with torch.no_grad():
        before = float(torch.mean((model(torch.from_numpy(x[230:])) - torch.from_numpy(x[230:])) ** 2))
    res = fit(model, data, 1e-2, 64, 8, 3, 60, 0, "test", log=open("/dev/null", "w"))
    with torch.no_grad():
        after = float(torch.mean((model(torch.from_numpy(x[230:])) - torch.from_numpy(x[230:])) ** 2))
    assert after < before
    assert after == pytest.approx(res["validation_loss"], rel=1e-4)  # the weights in the model are the best ones


def test_a_training_in_two_sittings_gives_the_weights_of_one(tmp_path):
    x = plans(256, 20)
    data = Data({20: x[:230]}, {20: x[230:]})
    log = open("/dev/null", "w")

    def model():
        torch.manual_seed(0)
        return Codec(Arch("shred", layers=1))

    whole = model()
    one = fit(whole, data, 1e-2, 64, 4, 10, 600, 0, "test", log=log)
    parted, ck = model(), tmp_path / "shred.partial.pt"
    first = fit(parted, data, 1e-2, 64, 4, 10, 0.0, 0, "test", log=log, checkpoint=ck, key="k")
    assert first["stopped"] == "time_box" and first["epochs"] == 1 and ck.exists()
    again = model()  # a new process: fresh weights, the checkpoint on disk
    second = fit(again, data, 1e-2, 64, 4, 10, 600, 0, "test", log=log, checkpoint=ck, key="k")
    assert second["resumed_at_epoch"] == 1 and second["epochs"] == 4 and second["stopped"] == "max_epochs"
    assert second["validation_loss"] == one["validation_loss"]
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), whole.state_dict().values(), strict=True))
    other = fit(model(), data, 1e-2, 64, 1, 10, 600, 0, "test", log=log, checkpoint=ck, key="another data set")
    assert other["resumed_at_epoch"] is None and other["epochs"] == 1  # not someone else's checkpoint


def test_a_time_boxed_codec_goes_on_in_the_next_sitting_with_the_same_settings(tmp_path):
    from training.train import train_codec

    recorded = {20: plans(300, 20, 1)}
    config = TrainConfig(codecs=("shred-s",), samples_main=300, search_samples=100, trials=1, trial_epochs=1,
                         search_seconds=30, max_epochs=3, train_seconds=1e-6)
    first = train_codec("shred-s", recorded, "fp", [1.0, 1.0], config, tmp_path)
    assert first["training"]["stopped"] == "time_box" and first["training"]["epochs"] == 1
    assert first["arch"]["scaled"] and first["training"]["objective"] == "relative"
    again = train_codec("shred-s", recorded, "fp", [1.0, 1.0], config.model_copy(update={"train_seconds": 600.0}),
                        tmp_path)
    assert again["training"]["resumed_at_epoch"] == 1 and again["training"]["epochs"] == 3
    assert again["arch"] == first["arch"] and again["training"]["lr"] == first["training"]["lr"]  # no new search
    fresh = train_codec("shred-s", recorded, "other data", [1.0, 1.0], config, tmp_path)
    assert fresh["training"]["resumed_at_epoch"] is None


def test_search_is_resumable_from_sqlite(tmp_path):
    x = plans(64, 20)
    data = Data({20: x[:56]}, {20: x[56:]})
    config = TrainConfig(trials=1, trial_epochs=1, search_samples=56, search_seconds=30)
    log = open("/dev/null", "w")
    first = search("ae", data, config, tmp_path, log)
    assert first["search_trials"] == 1 and (tmp_path / "optuna" / "ae.db").exists()
    again = search("ae", data, config.model_copy(update={"trials": 2}), tmp_path, log)
    assert again["search_trials"] == 2  # one more trial, the first one kept


def test_cli_bad_input_is_one_line_and_exit_2(capsys):
    assert trainer_main.train_cli(["fly"]) == 2
    assert trainer_main.train_cli(["build", "--codecs", "shred,gpt"]) == 2
    assert codecs_command.main(["--colour"]) == 2
    assert trainer_main.train_cli(["build", "--quick", "--signing-key", "/nonexistent/codec-signing.key"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all("Traceback" not in line for line in err) and "signing-key" in err[-1]
    assert trainer_main.train_cli(["record", "--horizons", "26,thirty", "--out", "/nonexistent/p.npz"]) == 2
    assert "--horizons" in capsys.readouterr().err


def test_a_recording_of_longer_horizons_is_a_test_set_of_its_own(tmp_path):
    from training.evaluate import validation_mse

    rng = np.random.default_rng(0)
    arrays = {"h20": rng.uniform(-1, 1, (8, 20, 2)).astype(np.float32), "seeds_h20": np.arange(8),
              "h26": rng.uniform(-1, 1, (8, 26, 2)).astype(np.float32), "seeds_h26": np.arange(8)}
    settings = {"main_horizon": 20, "extra_horizons": [26]}
    np.savez_compressed(tmp_path / "long.npz", fingerprint=np.array(fingerprint(arrays, settings)),
                        settings=np.array(json.dumps(settings)), **arrays)
    table = validation_mse(tmp_path, ["none", "dct10"], relative=True, plans_file=tmp_path / "long.npz")
    header, _, none, dct = table.splitlines()
    assert header == "| codec | MSE H=26 |"  # the extra horizons only: H = 20 is the training's
    assert none == "| none | 0.00e+00 |"
    assert float(dct.split("|")[2]) > 1e-3  # ten coefficients of white noise lose most of it
    first = validation_mse(tmp_path, ["dct10"], relative=True, plans_file=tmp_path / "long.npz", first_steps=1)
    assert float(first.splitlines()[-1].split("|")[2]) != float(dct.split("|")[2])  # u(0) alone


def test_dmpc_codecs_lists_json(capsys, tmp_path):
    assert codecs_command.main(["--json", "--models", str(tmp_path)]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["f16"]["wire_bytes_h20"] == 80 and rows["dct10"]["wire_bytes_h20"] == 40
    assert rows["shred"]["status"] == "unavailable"  # nothing in the empty folder


def test_the_paper_scale_build_records_and_uses_what_the_paper_did():
    from training.main import _build_config

    config = _build_config(_args(paper_scale=True, train_seconds=900.0, stitch_to=30))
    assert (config.record.scenarios_main, config.record.scenarios_per_extra_horizon) == (2000, 200)
    assert config.record.extra_horizons == (21, 22, 23, 24, 25) and config.train.max_epochs == 200
    assert config.train.samples_main == 2000 * 800 and config.train.train_seconds == 900.0  # every sequence; a sitting
    assert config.train.stitch_to == 30 and config.work.name == "codec_trainer-paper"
    assert trainer_main.train_cli(["build", "--quick", "--paper-scale"]) == 2


def _args(**given):
    import argparse

    names = ("out", "work", "quick", "paper_scale", "codecs", "max_horizon", "long_horizon", "search_seconds",
             "train_seconds", "trials", "arch_from", "stitch_to")
    return argparse.Namespace(**{"out": "models", **{n: None for n in names if n != "out"}, "quick": False,
                                 "paper_scale": False, **given})


def test_quick_build_config_is_small():
    q = trainer_main.BuildConfig.quick_config(Path("o"), Path("w"))
    assert q.quick and q.record.scenarios_main <= 8 and q.train.max_epochs <= 5


def test_a_scaled_variant_can_take_its_paper_codecs_settings_instead_of_a_search(tmp_path):
    from training.train import paper_codec_params, train_codec

    (tmp_path / "models" / "lstmp").mkdir(parents=True)
    (tmp_path / "models" / "lstmp" / "manifest.json").write_text(json.dumps(
        {"constructor": {"name": "lstmp", "layers": 1, "activation": "tanh", "inner": 25, "outer": 35, "horizon": 20},
         "training": {"lr": 0.01, "batch": 64}}))
    params = paper_codec_params(tmp_path / "models", "lstmp-s")
    assert params["layers"] == 1 and params["lr"] == 0.01 and params["batch"] == 64
    with pytest.raises(ValueError, match="no settings of ae"):
        paper_codec_params(tmp_path / "models", "ae-s")
    config = TrainConfig(codecs=("lstmp-s",), samples_main=100, samples_per_extra_horizon=0, max_epochs=1,
                         arch_from=tmp_path / "models")
    record = train_codec("lstmp-s", {20: plans(100, 20)}, "fp", [1.0, 1.0], config, tmp_path / "work")
    assert record["arch"]["layers"] == 1 and record["arch"]["scaled"] and record["training"]["batch"] == 64
    assert record["training"]["search_trials"] == 0 and not (tmp_path / "work" / "optuna").exists()


def test_the_manifest_records_the_builds_own_time_boxes_not_the_exports_flags():
    config = trainer_main.BuildConfig()  # the export's flags: the default 420 s box
    training = {"train_seconds": 600.0, "max_epochs": 200, "search_seconds": 180.0, "trial_epochs": 4}
    assert trainer_main.scaled(config, training)["final"]["seconds"] == 600.0
    assert trainer_main.scaled(config)["final"]["seconds"] == config.train.train_seconds == 420.0


def test_the_papers_table_settings_replace_the_search():
    from training.config import PAPER_TABLE, TrainConfig
    from training.train import arch_from, paper_table_params

    params = paper_table_params("shred")
    arch = arch_from("shred", params)
    assert (arch.layers, arch.activation, arch.inner, arch.outer) == (2, "tanh", 25, 35)
    assert params["batch"] == 1024 and params["lr"] == 1e-3 and "lr" in params["paper_leaves_open"]
    for name in PAPER_TABLE:
        assert arch_from(name, paper_table_params(name)).layers == 2 and paper_table_params(name)["batch"] in (256, 1024)
    assert "activation" in paper_table_params("lstmp")["paper_leaves_open"]
    assert "activation" not in paper_table_params("lstm-fflh")["paper_leaves_open"]  # the Table gives tanh
    with pytest.raises(ValueError, match="Table has no settings of"):
        TrainConfig(paper_settings=True, codecs=("shred", "ae"))
