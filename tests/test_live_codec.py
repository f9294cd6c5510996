"""The live codec loop with real processes on loopback (issue 13): a run is recorded, the trainer publishes
version 2 through the codec server, and the agents use it from the next run on.

    .venv/bin/pytest tests/test_live_codec.py

Router, codec server (with a versions folder), codec trainer, metrics service and two agents run as
`python -m services.<name>` processes; two simulators play one run each, one after the other. The
agents run SHRED (version 1, the shipped bundle) and send every plan to the trainer as a raw sample;
after the first run's stop the trainer trains (a few epochs) and uploads version 2; the codec server
checks, stores and announces it; at the second run's start the agents fetch it, and the run record
says so.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from commands.swarm import free_port, start_process, terminate, wait_for_port
from schemas import keys, wire
from schemas.codec import CodecVersion
from services.common.settings import client_config

pytest.importorskip("torch")
SWARM = "live"


def _spawn(name: str, args: list[str], logs: Path) -> subprocess.Popen:
    return start_process(["-m", *args], logs / f"{name}.log")


def _until(condition, timeout_s: float, what: str, procs: dict) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None and n != "simulator"}
        assert not dead, f"{dead} exited while waiting for {what}"
        assert time.monotonic() < deadline, f"no {what} after {timeout_s:.0f} s"
        time.sleep(0.2)


def test_a_trained_version_reaches_the_agents_at_the_next_run(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    port = free_port()
    bus = ["--swarm", SWARM, "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    procs: dict[str, subprocess.Popen] = {"router": _spawn("router", ["services.router", "--listen",
                                                                      f"tcp/127.0.0.1:{port}"], logs)}
    announced: list[CodecVersion] = []
    session = None
    try:
        assert wait_for_port(port, 20.0), "router did not listen"
        session = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        session.declare_subscriber(keys.codec_version_key(SWARM, "shred"),
                                         lambda s: announced.append(wire.decode(s.payload.to_bytes(), CodecVersion)))
        procs["codec-server"] = _spawn("codec-server", ["services.codec_server", *bus, "--metrics-port", "0",
                                                        "--versions", str(tmp_path / "versions")], logs)
        procs["codec-trainer"] = _spawn("codec-trainer", [
            "services.codec_trainer", *bus, "--metrics-port", "0", "--codec", "shred",
            "--data", str(tmp_path / "trainer"), "--train-every", "1", "--min-sequences", "64", "--epochs", "4",
            "--train-seconds", "60", "--torch-threads", "1"], logs)
        procs["metrics"] = _spawn("metrics", ["services.metrics", *bus, "--metrics-port", "0", "--runs", "2",
                                              "--out", str(tmp_path / "runs")], logs)
        for i in range(2):
            procs[f"agent-{i}"] = _spawn(f"agent-{i}", [
                "services.agent", *bus, "--metrics-port", "0", "--agent-id", str(i), "--agents", "2", "--codec", "shred",
                "--sample-every", "1", "--runs", "2"], logs)
        simulate = ["services.simulator", *bus, "--metrics-port", "0", "--agents", "2", "--codec", "shred",
                    "--timing", "sync", "--seed", "3", "--wait-for-metrics", "--runs", "1"]
        procs["simulator"] = _spawn("simulator", [*simulate, "--run-id", "first", "--duration-s", "20"], logs)
        assert procs["simulator"].wait(timeout=300) == 0, "the first run failed"
        _until(lambda: any(a.version > 1 for a in announced), 240.0, "version 2 announced", procs)
        # new versions (the codec server also announces its latest, version 1, as it starts)
        assert [(a.name, a.version) for a in announced if a.version > 1] == [("shred", 2)]
        procs["simulator"] = _spawn("simulator-2", [*simulate, "--run-id", "second", "--duration-s", "150"], logs)
        assert procs["simulator"].wait(timeout=300) == 0, "the second run failed"
        assert procs["metrics"].wait(timeout=60) == 0
        first = json.loads((tmp_path / "runs" / "first" / "summary.json").read_text())
        second = json.loads((tmp_path / "runs" / "second" / "summary.json").read_text())
        assert first["codec_version_per_agent"] == [1, 1] and second["codec_version_per_agent"] == [2, 2]
        manifest = json.loads((tmp_path / "versions" / "shred" / "2" / "manifest.json").read_text())
        assert manifest["version"] == 2 and manifest["parent"]["version"] == 1
        assert manifest["provenance"]["runs"] >= 1 and manifest["provenance"]["codecs"] == {"shred@1": manifest[
            "provenance"]["sequences"]}
        table = np.loadtxt(tmp_path / "runs" / "second" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
        values = table[table[:, 0].argsort(kind="stable"), -1]  # the value column, in step order
        assert second["steps"] == 600 and second["info_received"] == 1.0
        assert np.isfinite(values).all() and values[-1] < 1e-4 * values[0], "version 2's closed loop must converge"
    finally:
        if session is not None:
            session.close()
        terminate([p for n, p in procs.items() if n != "router"])
        terminate([procs["router"]])
        for log in sorted(logs.glob("*.log")):
            if "Traceback" in log.read_text():
                print(log.read_text()[-3000:])
