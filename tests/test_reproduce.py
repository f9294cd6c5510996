"""`dmpc reproduce`: the experiment design, resuming, the report, and the paper's qualitative findings on small runs.

    .venv/bin/python -m pytest tests/test_reproduce.py -q

The findings are checked on the shipped codecs (models/) with real onnxruntime sessions, on a few seeded
scenarios: SHRED ends closer to the formation than every variable-horizon codec at H = 20 (the paper's
Table for H = 20), and on the constrained shared medium full plans collapse while SHRED gets through
(the paper's Table of embedded results, N = 4 / p_bar = 27).
"""

import argparse
import json
from dataclasses import asdict

import numpy as np
import pytest

from tools.reproduce import main as reproduce
from tools.reproduce import report as results_doc
from tools.reproduce.main import (
    CHANNEL,
    PAPER_VARIABLE_H,
    T_END_S,
    VARIABLE_H,
    Job,
    jobs_for,
    report,
    run_batch,
    run_jobs,
)


def _mean(records, codec, key="final_cost"):
    return float(np.mean([r[key] for r in records if r["codec"] == codec]))


def test_table_h20_at_full_scale_is_the_papers_design():
    jobs = jobs_for("table-h20", None, None)
    codecs = sorted({j.codec for j in jobs})
    assert {"none", "shred", "ae", *VARIABLE_H, "f32", "f16", "pca10", "dct10"} <= set(codecs)
    assert len(jobs) == 200 * 5 * len(codecs)
    assert {(j.agents, j.duration_s) for j in jobs} == set(T_END_S.items())
    assert all(j.horizon == 20 and j.iterations == 3 and j.channel == "ideal" for j in jobs)


def test_scenarios_and_codecs_cap_the_runs():
    jobs = jobs_for("table-h20", 2, ["none", "shred"])
    assert len(jobs) == 2 * 5 * 2
    assert {j.seed for j in jobs} == {0, 1}
    horizons = jobs_for("table-horizons", 3, None)
    assert {j.horizon for j in horizons} == set(reproduce.HORIZONS)
    assert {j.codec for j in horizons} <= {"none", *VARIABLE_H}
    channel = jobs_for("table-channel", 1, None)
    assert {(j.agents, j.iterations) for j in channel} == {(8, 3), (4, 27), (8, 12), (8, 10)}
    assert all(j.channel == CHANNEL for j in channel)
    assert all(j.family == "parking" for j in channel) and all(j.family == "random" for j in jobs)  # as in the paper


def test_a_record_from_before_the_family_field_resumes_as_a_random_task():
    job = jobs_for("table-h20", 1, ["none"])[0]
    old = {k: v for k, v in asdict(job).items() if k != "family"}  # a runs.jsonl line written before families
    assert Job.from_record({**old, "final_cost": 1.0}).key == job.key
    assert Job.from_record({**asdict(job), "family": "parking"}).key != job.key


def test_unknown_experiment_is_a_usage_error():
    from services.common.errors import UsageError

    with pytest.raises(UsageError, match="unknown experiment"):
        jobs_for("table-h99", 1, None)
    with pytest.raises(UsageError, match="--scenarios"):
        results_doc.cli(["table-h20", "--scenarios", "0"])


def test_a_rerun_continues_where_the_last_one_stopped(tmp_path, capsys):
    log = tmp_path / "runs.jsonl"
    jobs = [Job("table-h20", "none", 2, 20, seed, 2.0) for seed in range(2)]
    first = run_jobs(jobs[:1], log, 1, "test")
    assert len(first) == 1 and log.read_text().count("\n") == 1
    # Mark the finished run and add a line cut by a crash: the rerun keeps the one and skips the other.
    rec = {**first[0], "final_cost": -1.0}
    log.write_text(json.dumps(rec) + "\n" + '{"experiment": "table-h2')
    both = run_jobs(jobs, log, 1, "test")
    assert "1 already done, 1 to go" in capsys.readouterr().err
    assert both[0]["final_cost"] == -1.0  # not recomputed
    assert both[1]["seed"] == 1 and both[1]["final_cost"] > 0
    again = run_jobs(jobs, log, 1, "test")
    assert [r["final_cost"] for r in again] == [r["final_cost"] for r in both]
    assert "0 to go" in capsys.readouterr().err
    # One line per invocation that ran something: the experiment's wall time is their sum.
    sessions = [json.loads(line) for line in (tmp_path / "sessions.jsonl").read_text().splitlines()]
    assert [s["runs"] for s in sessions] == [1, 1] and all(s["elapsed_s"] > 0 for s in sessions)
    assert [s["runs_total"] for s in sessions] == [1, 2]


def test_batched_jobs_equal_one_job_at_a_time():
    jobs = [Job("table-h20", "f16", 3, 20, seed, 3.0) for seed in range(3)]
    together = run_batch(jobs)
    alone = [reproduce.run_job(j) for j in jobs]
    for a, b in zip(together, alone, strict=True):
        assert a["final_cost"] == b["final_cost"] and a["info_received"] == b["info_received"]


def test_report_writes_csv_markdown_and_a_figure(tmp_path):
    records = [{"codec": c, "horizon": 20, "agents": n, "final_cost": scale * (1 + s), "seed": s}
               for c, scale in (("none", 1e-20), ("shred", 1e-7)) for n in (2, 3) for s in range(2)]
    text = report("table-h20", records, tmp_path)
    rows = (tmp_path / "table-h20.csv").read_text().splitlines()
    assert rows[0].startswith("codec,H,N,runs,mean,max,min,paper mean")
    assert "| shred | 20 | all | 4 | 1.50e-07 | 2.00e-07 | 1.00e-07 | 5.76e-14 |" in text
    assert (tmp_path / "table-h20.md").read_text() == text
    assert (tmp_path / "table-h20.png").stat().st_size > 10_000


def test_shred_beats_the_variable_horizon_codecs_at_h20():
    """The paper's Table for H = 20: SHRED's value function at the end is below every variable-H codec's."""
    records = []
    for codec in ("shred", *PAPER_VARIABLE_H):
        records += run_batch([Job("table-h20", codec, 2, 20, seed, T_END_S[2]) for seed in range(3)])
    shred = _mean(records, "shred")
    for codec in PAPER_VARIABLE_H:
        assert shred < _mean(records, codec), f"shred {shred:.2e} vs {codec} {_mean(records, codec):.2e}"


@pytest.mark.parametrize("codec", ["shred", "lstm-fflh"])
def test_the_scale_equivariant_variant_converges_where_its_paper_codec_floors(codec):
    """Issue 14 on the shipped bundles: <name>-s ends below 1e-14 and below <name> on the same tasks."""
    jobs = [Job("table-h20", c, 2, 20, seed, T_END_S[2]) for c in (codec, f"{codec}-s") for seed in range(2)]
    records = run_batch(jobs[:2]) + run_batch(jobs[2:])
    paper, scaled = _mean(records, codec), _mean(records, f"{codec}-s")
    assert scaled < 1e-14 and scaled < paper / 1e6, f"{codec} {paper:.2e} vs {codec}-s {scaled:.2e}"


def test_on_the_constrained_channel_full_plans_collapse_and_shred_gets_through():
    """The paper's embedded results, N = 4 / p_bar = 27: no reduction about 0 %, SHRED about 98 %."""
    jobs = {c: Job("table-channel", c, 4, 20, 0, 10.0, 27, CHANNEL) for c in ("none", "shred")}
    got = {c: run_batch([j])[0]["info_received"] for c, j in jobs.items()}
    assert got["shred"] > 0.95
    assert got["none"] < 0.5 * got["shred"]


def _h20_records(shred_value):
    values = {"none": 1e-22, "shred": shred_value, "dct10": 1e-21, **{c: 1e-5 for c in VARIABLE_H}}
    return [{"codec": c, "horizon": 20, "agents": 2, "seed": s, "final_cost": v * (1 + s), "wall_seconds": 1.0}
            for c, v in values.items() for s in range(2)]


def test_results_findings_follow_the_numbers():
    from tools.reproduce.report import findings

    good = " ".join(findings({"table-h20": _h20_records(1e-8)}))
    assert "(holds, as in the paper)" in good and "dct10" in good
    bad = " ".join(findings({"table-h20": _h20_records(1e-3)}))
    assert "does NOT hold" in bad


def test_results_document_has_every_section_and_its_figure(tmp_path):
    from tools.reproduce.report import write

    out_root, docs = tmp_path / "results", tmp_path / "docs" / "RESULTS.md"
    recs = _h20_records(1e-8)
    sections = {"table-h20": (recs, report("table-h20", recs, out_root / "table-h20"))}
    text = write(sections, "dmpc reproduce all --scenarios 2", out_root, docs, models=tmp_path)
    assert docs.read_text() == text
    assert text.startswith("# Results") and "`dmpc reproduce all --scenarios 2`" in text
    assert "## Findings" in text and "## Where and why we differ" in text
    assert "![table-h20](figures/results/table-h20.png)" in text
    assert (docs.parent / "figures" / "results" / "table-h20.png").exists()
    assert "| shred | 20 | all | 2 |" in text


def test_results_document_includes_the_paper_scale_run_only_when_there_is_one(tmp_path):
    from tools.reproduce.report import write

    out_root, docs = tmp_path / "results", tmp_path / "docs" / "RESULTS.md"
    recs = _h20_records(1e-8)
    sections = {"table-h20": (recs, report("table-h20", recs, out_root / "table-h20"))}
    assert "## Table-h20 at the paper's scale" not in write(sections, "dmpc reproduce all", out_root, docs, models=tmp_path)
    full = out_root / "paper-scale" / "table-h20"
    report("table-h20", recs, full)
    with open(full / "runs.jsonl", "w") as f:
        for r in recs:
            f.write(json.dumps({**r, "wall_seconds": 3600.0}) + "\n")
    text = write(sections, "dmpc reproduce all", out_root, docs, models=tmp_path)
    assert "## Table-h20 at the paper's scale" in text
    cells = len({(r["codec"], r["agents"]) for r in recs})
    assert f"({len(recs)} runs in {cells} cells, {len(recs):.1f} worker-hours," in text
    assert "At full scale (200 scenarios at every N = 2..6): none yet; still partial: " in text
    assert "shred (2 of 1000 runs)" in text
    assert text.count("| shred | 20 | all | 2 |") == 2  # the main table and the paper-scale one
    extra = sorted({r["codec"] for r in recs} - set(results_doc.PAPER_CODECS))  # dct10 and the -s variants
    assert "dct10" in extra
    assert (f"for the paper's codecs and {', '.join(extra)}: `dmpc reproduce table-h20 --codecs "
            f"{' '.join([*results_doc.PAPER_CODECS, *extra])} --out results/paper-scale`") in text  # all are named
    assert "Pooled means at 200 against 2 scenarios per N: " in text
    assert "; shred 1.5e-08 over 2 runs against 1.5e-08 over 2" in text
    assert "| shred | 3600.00 | 1.00 |" in text  # the wall time per run (N = 2 only), hours on 2 workers


def test_the_paper_scale_section_measures_wall_time_per_run_from_the_records():
    runs = [{"codec": c, "agents": n, "wall_seconds": w} for c, n, w in
            [("none", 2, 1800.0), ("none", 2, 5400.0), ("none", 6, 7200.0), ("shred", 2, 3600.0)]]
    rows = results_doc.wall_table(runs, workers=2)
    cells = {r.split(" | ")[0].lstrip("| "): r.strip("| ").split(" | ")[1:] for r in rows[4:]}
    assert rows[2] == "| codec | N = 2 | N = 6 | hours on 2 workers |"
    assert cells["none"] == ["3600.00", "7200.00", "2.00"]  # the mean of a cell; its seconds over 2 workers
    assert cells["shred"] == ["3600.00", "", "0.50"]  # no N = 6 runs: an empty cell, not a zero
    assert cells["all"] == ["7200.00", "7200.00", "2.50"]  # a scenario's cost over every codec


def test_full_scale_is_200_scenarios_at_every_n():
    runs = _records("none", lambda n, s: 0.0, seeds=200) + _records("shred", lambda n, s: 0.0, seeds=200)[:-1]
    assert results_doc.full_scale(runs) == (["none"], {"shred": 999})


def _records(codec, value, horizon=20, agents=tuple(T_END_S), seeds=20):
    return [{"codec": codec, "agents": n, "horizon": horizon, "seed": s, "final_cost": value(n, s)}
            for n in agents for s in range(seeds)]


def test_the_improved_section_puts_each_variant_beside_its_paper_codec_and_checks_the_targets(tmp_path):
    h20 = _records("shred", lambda n, s: 1e-7) + _records("shred-s", lambda n, s: 1e-22 * (s + 1))
    h20 += _records("shred", lambda n, s: 5.0, seeds=40)[-20:]  # seeds 20..39 of a paper-scale run: left out
    lines = results_doc.improved_section(h20, [])
    rows = {r[0]: r for r in results_doc.markdown_rows("\n".join(lines), results_doc.IMPROVED_TITLE)}
    assert rows["shred"][1:6] == [1e-7] * 5 and rows["shred"][7] == 5.76e-14  # the paper's beside ours
    assert rows["shred-s"][6] == pytest.approx(1.05e-21, rel=1e-2)
    text = "\n".join(lines)
    assert "at most 1e-14: met;" in text and "at any N measured: met." in text
    bad = h20 + _records("ae", lambda n, s: 1e-8) + _records("ae-s", lambda n, s: 1e-6 if n == 4 else 1e-20)
    text = "\n".join(results_doc.improved_section(bad, []))
    assert "NOT met by ae-s" in text and "NOT met: ae-s at N = 4" in text


def test_the_improved_section_takes_missing_paper_cells_from_the_document_and_says_so():
    documented = "\n".join([f"## {results_doc.TITLES['table-h20']}", "", "| codec | H | N | runs | mean | max | min |",
                            "|---|---|---|---|---|---|---|", "| lstmp | 20 | 2 | 20 | 5.81e-06 | 6.89e-06 | 4.91e-06 |"])
    h20 = _records("lstmp-s", lambda n, s: 1e-21, agents=(2, 3))
    horizons = (_records("lstm-fflh", lambda n, s: 1e-5, horizon=30, agents=(2, 3, 4), seeds=6)
                + _records("lstm-fflh-s", lambda n, s: 1e-20, horizon=30, agents=(2, 3, 4), seeds=6))
    text = "\n".join(results_doc.improved_section(h20, horizons, documented, stitched={"lstm-fflh-s": [26, 27, 30]}))
    assert "| lstmp | 5.81e-06* | - |" in text and "from the table-h20 table above" in text
    assert "also on stitched sequences" in text and "lstm-fflh-s on H = 26..30" in text
    assert "so far met (not every N measured yet for lstmp-s)" in text
    assert "lstm-fflh-s below 1e-10 at H = 30: 1.00e-20, met" in text and "| lstm-fflh (paper) | 1.45e-05 |" in text


def test_the_stitched_horizons_are_read_from_the_manifests(tmp_path):
    for name, training in (("lstmp-s", {"stitched_horizons": [26, 30]}), ("shred", {}), ("ae", None)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(json.dumps({"training": training} if training is not None else {}))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "manifest.json").write_text("{")
    assert results_doc.stitched_horizons(tmp_path) == {"lstmp-s": [26, 30]}


def test_insert_section_replaces_an_earlier_one(tmp_path):
    docs = tmp_path / "R.md"
    docs.write_text("# R\n\n## A\n\nold\n\n## Where and why we differ\n\nend\n")
    results_doc.insert_section(docs, "B", ["## B", "", "new", ""])
    results_doc.insert_section(docs, "A", ["## A", "", "newer", ""])
    assert docs.read_text() == "# R\n\n## A\n\nnewer\n\n## B\n\nnew\n\n## Where and why we differ\n\nend\n"


def test_a_killed_reproduce_writes_its_session_and_exits_as_killed(tmp_path):
    """SIGTERM (how a long background run is stopped) ends `dmpc reproduce` as Ctrl-C does: the session's line is
    written to sessions.jsonl, with the exit status of a SIGTERM (a real subprocess, one worker; the batch it was
    in is lost, the finished ones are on disk: resuming: test_a_rerun_continues_where_the_last_one_stopped).

    No race against the clock: the signal goes as soon as the handler is in place (the "to go" line is printed
    after it, inside the part that writes the session line), and 200 scenarios (a cell's most) take minutes, so
    whenever it lands the run is unfinished; how many batches were done by then does not matter, only that the
    session line and the records agree. (With a sleep before the signal, a loaded machine once let 3 scenarios
    finish first, and a signal before the `try` of run_jobs lost the session line.)"""
    import signal
    import subprocess
    import sys

    argv = [sys.executable, "-m", "commands.cli", "reproduce", "table-h20", "--codecs", "none", "--agents", "2",
            "--scenarios", "200", "--workers", "1", "--out", str(tmp_path)]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()  # "table-h20: 200 runs, 0 already done, 200 to go (1 workers)": in run_jobs now
    assert "200 to go" in line, line
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    proc.stderr.close()
    sessions = reproduce.read_records(tmp_path / "table-h20" / "sessions.jsonl")
    assert len(sessions) == 1 and sessions[0]["runs_total"] == 200
    records = reproduce.read_records(tmp_path / "table-h20" / "runs.jsonl")
    assert sessions[0]["runs"] < 200 and len(records) >= sessions[0]["runs"]


def test_the_dynamic_plant_is_a_field_of_the_job_its_own_records_and_its_own_folder(tmp_path):
    """Issue 26's like-for-like tables: `--plant dynamic` runs the same scenarios on wheel-speed limits and actuator
    lag, records the plant, resumes apart from the kinematic runs and writes to <name>-dynamic."""
    from dataclasses import replace

    from tools.reproduce.main import run, run_batch, run_job

    kinematic = jobs_for("table-h20", 1, ["none"])[0]
    dynamic = jobs_for("table-h20", 1, ["none"], plant="dynamic")[0]
    assert dynamic == replace(kinematic, plant="dynamic") and dynamic.key != kinematic.key
    assert Job.from_record({k: v for k, v in run_job(kinematic).items() if k != "plant"}) == kinematic  # old records
    ran = run_job(dynamic)
    assert ran["plant"] == "dynamic" and ran["final_cost"] != run_job(kinematic)["final_cost"]
    assert run_batch([dynamic])[0]["final_cost"] == ran["final_cost"]  # the batched engine on the same plant
    args = argparse.Namespace(name="table-h20", scenarios=1, codecs=["none"], agents=[2], workers=1, cluster=None,
                              out=str(tmp_path), plant="dynamic")
    records, _ = run(args)["table-h20"]
    assert [r["plant"] for r in records] == ["dynamic"] and (tmp_path / "table-h20-dynamic" / "runs.jsonl").exists()
