"""`dmpc reproduce --cluster`: the records of the process pool, none lost to a killed worker, a killed client resumes.

    .venv/bin/python -m pytest tests/test_cluster.py -q

Real Dask clusters of worker processes on loopback (the extra `cluster`, which `make setup` installs). Each sweep is
a few short closed loops in six batches, so that a worker or the client can be killed while batches are still out;
the kills wait on results coming back, never on time.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.common.cluster import local_cluster, parse
from services.common.errors import UsageError
from tools.reproduce.main import Job, batches, read_records, run_jobs

try:
    import distributed
except ModuleNotFoundError:
    distributed = None
needs_dask = pytest.mark.skipif(distributed is None, reason="the extra `cluster` (dask distributed) is not installed: "
                                                            "pip install -e '.[cluster]' (make setup does)")
ROOT = Path(__file__).resolve().parents[1]
# Six batches of two seeds (the batch key differs by codec and N): more batches than two workers hold at once.
JOBS = [Job("table-h20", c, n, 20, seed, 20.0) for c in ("none", "f16", "f32") for n in (2, 3) for seed in range(2)]


def _without_timing(records: list[dict]) -> list[str]:
    """Returns the records as JSON lines without wall_seconds, the one field that is a measurement of the run."""
    return [json.dumps({k: v for k, v in r.items() if k != "wall_seconds"}, sort_keys=True) for r in records]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[str]:
    """The sweep's records from the plain loop in this process (workers=1)."""
    return _without_timing(run_jobs(JOBS, tmp_path_factory.mktemp("serial") / "runs.jsonl", 1, "serial"))


@pytest.fixture(scope="module")
def cluster():
    """A local cluster of two worker processes (nannies restart a killed one) and a client of the test's own."""
    with local_cluster(2) as lc, distributed.Client(lc, set_as_default=False) as client:
        yield lc.scheduler_address, client


@pytest.mark.parametrize("spec", ["local:0", "local:x", "local:", "local:-1", "", " tcp://h:8786", "scheduler"])
def test_a_bad_cluster_is_a_usage_error(spec):
    with pytest.raises(UsageError, match="--cluster"):
        parse(spec)


def test_dmpc_reproduce_refuses_a_bad_cluster_before_it_runs_anything(tmp_path):
    from tools.reproduce.report import cli

    with pytest.raises(UsageError, match="local:N needs a whole number"):
        cli(["table-h20", "--scenarios", "1", "--codecs", "none", "--cluster", "local:0", "--out", str(tmp_path)])
    assert not list(tmp_path.iterdir())


def test_a_cluster_is_local_n_or_an_address():
    assert parse("local:3") == 3
    assert parse("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786" and parse("scheduler:8786") == "scheduler:8786"


def test_the_sweep_has_more_batches_than_workers(reference):
    assert len(batches(JOBS, 2)) == 6
    assert len(set(reference)) == len(JOBS)  # every run its own record: the seeds make different runs
    assert len({json.loads(r)["final_cost"] for r in reference}) == len(JOBS)


@needs_dask
def test_a_local_cluster_writes_the_records_of_the_process_pool_bit_for_bit(tmp_path, reference, capsys):
    pool = run_jobs(JOBS, tmp_path / "pool" / "runs.jsonl", 2, "pool")
    log = tmp_path / "cluster" / "runs.jsonl"
    on_cluster = run_jobs(JOBS, log, 2, "cluster", "local:2")
    assert "(cluster local:2: 2 workers" in capsys.readouterr().err
    assert _without_timing(on_cluster) == _without_timing(pool) == reference
    assert sorted(_without_timing(read_records(log))) == sorted(reference)  # what is on disk, in the order it came
    session = read_records(tmp_path / "cluster" / "sessions.jsonl")[-1]
    assert session["cluster"] == "local:2" and session["workers"] == 2 and session["runs"] == len(JOBS)


@needs_dask
def test_a_worker_killed_in_the_middle_of_a_sweep_loses_no_record(tmp_path, reference, cluster):
    address, client = cluster
    killed: dict = {}

    def kill_a_busy_worker(records: list[dict]) -> None:  # called once a batch's records are on disk
        if killed:
            return
        busy = {worker: keys for worker, keys in client.processing().items() if keys}
        assert busy, "every batch was done before the kill: the test no longer kills in the middle"
        worker, keys = next(iter(busy.items()))
        killed.update(worker=worker, keys=list(keys), pid=client.run(os.getpid)[worker])
        os.kill(killed["pid"], signal.SIGKILL)

    log = tmp_path / "runs.jsonl"
    records = run_jobs(JOBS, log, 2, "kill", address, on_batch=kill_a_busy_worker)
    assert killed, "no batch came back"
    assert _without_timing(records) == reference
    assert sorted(_without_timing(read_records(log))) == sorted(reference)  # one line per run: none lost, none twice
    # The worker died with its batches assigned (running or next), and the scheduler gave them to another worker.
    stories = client.run_on_scheduler(lambda dask_scheduler, keys=tuple(killed["keys"]):
                                      {k: [(t[1], t[2]) for t in dask_scheduler.story(k)] for k in keys})
    for key, story in stories.items():
        assert ("processing", "released") in story or ("memory", "released") in story, (key, story)
        assert story[-2:] == [("processing", "memory"), ("memory", "forgotten")], (key, story)
    assert killed["worker"] not in client.scheduler_info()["workers"]


CLIENT = """
import sys
from pathlib import Path
from tools.reproduce.main import Job, run_jobs
jobs = [Job(*json) for json in {jobs!r}]
run_jobs(jobs, Path(sys.argv[1]), 2, "client", sys.argv[2], on_batch=lambda records: print(len(records), flush=True))
"""


@needs_dask
def test_a_killed_client_resumes_from_what_is_on_disk(tmp_path, reference, cluster, capsys):
    address, _ = cluster
    log = tmp_path / "runs.jsonl"
    script = CLIENT.format(jobs=[(j.experiment, j.codec, j.agents, j.horizon, j.seed, j.duration_s) for j in JOBS])
    proc = subprocess.Popen([sys.executable, "-c", script, str(log), address], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        first = proc.stdout.readline()  # blocks until the first batch's records are on disk
        proc.send_signal(signal.SIGKILL)  # no finally, no goodbye to the scheduler
        assert proc.wait(timeout=60) == -signal.SIGKILL
    finally:
        proc.kill()
        proc.stdout.close()
    assert first.strip() == "2", f"the client wrote no batch before it was killed: {first!r}"
    on_disk = read_records(log)
    assert 2 <= len(on_disk) < len(JOBS), "the kill came after the whole sweep: nothing left to resume"
    records = run_jobs(JOBS, log, 2, "resume", address)
    assert f"{len(on_disk)} already done, {len(JOBS) - len(on_disk)} to go" in capsys.readouterr().err
    assert _without_timing(records) == reference
    assert sorted(_without_timing(read_records(log))) == sorted(reference)


def test_a_worker_imports_the_batches_module_without_matplotlib():
    """Found by make e2e: the cluster image has no matplotlib, and its workers import tools.reproduce.main for
    run_batch; the figures are imported where the report draws them."""
    code = "import sys; sys.modules['matplotlib'] = None; import tools.reproduce.main as m; print(m.run_batch.__name__)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0 and done.stdout.strip() == "run_batch", done.stderr[-2000:]


def test_the_codec_trainings_of_a_build_run_as_tasks_of_a_local_cluster(tmp_path):
    """`dmpc train build --cluster local:2`: each codec's training is a task; the bundles export and pass their parity
    check as after the process pool (trainings stop on time boxes, so the weights are not compared bit for bit)."""
    pytest.importorskip("torch")
    out, work = tmp_path / "models", tmp_path / "work"
    done = subprocess.run([sys.executable, "-m", "commands.cli", "train", "build", "--quick", "--codecs", "shred,ae",
                           "--cluster", "local:2", "--work", str(work), "--out", str(out)],
                          capture_output=True, text=True, timeout=900, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-3000:]
    assert "train: 2 trainings on cluster local:2: 2 workers" in done.stderr
    assert {"train: shred finished", "train: ae finished"} <= {line.split(" (")[0] for line in done.stderr.splitlines()}
    for name in ("shred", "ae"):
        manifest = json.loads((out / name / "manifest.json").read_text())
        assert manifest["name"] == name and (work / "checkpoints" / f"{name}.json").exists()
