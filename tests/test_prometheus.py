"""A real Prometheus server scrapes a running swarm; info received is read back through its query API.

    .venv/bin/python -m pytest tests/test_prometheus.py

Needs /usr/bin/prometheus (Debian package `prometheus`; `make test` installs it). The server runs
on a free loopback port with a generated config and a temporary TSDB, and is stopped at the end.
"""

import json
import shutil
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from commands.swarm import Swarm, SwarmOptions, free_port, terminate, wait_for_port

PROMETHEUS = shutil.which("prometheus") or "/usr/bin/prometheus"


def _query(port: int, expr: str) -> list[dict]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=5) as reply:
        body = json.load(reply)
    assert body["status"] == "success"
    return body["data"]["result"]


def _config(swarm: Swarm) -> str:
    agents = ", ".join(f"'127.0.0.1:{p}'" for p in swarm.agent_ports)
    return (
        "global:\n  scrape_interval: 500ms\n  scrape_timeout: 400ms\n"
        "scrape_configs:\n"
        f"  - job_name: dmpc-agents\n    static_configs:\n      - targets: [{agents}]\n"
        f"  - job_name: dmpc-metrics\n    static_configs:\n      - targets: ['127.0.0.1:{swarm.metrics_port}']\n"
    )


@pytest.mark.skipif(not Path(PROMETHEUS).exists(), reason="the Debian package prometheus is not installed")
def test_prometheus_scrapes_info_received(tmp_path):
    opts = SwarmOptions(agents=3, duration_s=10.0, mode="realtime", out=tmp_path / "run", metrics=True)
    swarm = Swarm(opts)
    port = free_port()
    (tmp_path / "prometheus.yml").write_text(_config(swarm))
    log = open(tmp_path / "prometheus.log", "w")
    server = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                               f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}"],
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        assert wait_for_port(port, 30.0), "prometheus did not start; see prometheus.log"
        with swarm:
            deadline = time.monotonic() + 90.0
            agents, swarm_ratio = [], []
            while time.monotonic() < deadline and not (len(agents) == 3 and swarm_ratio):
                assert swarm.procs["simulator"].poll() is None or agents, "the run ended before a scrape"
                time.sleep(0.5)
                agents = _query(port, 'dmpc_info_received_ratio{job="dmpc-agents"}')
                swarm_ratio = _query(port, "dmpc_swarm_info_received_ratio")
            summary = swarm.wait(timeout_s=120)
        assert sorted(r["metric"]["agent"] for r in agents) == ["0", "1", "2"]
        assert all(0.0 <= float(r["value"][1]) <= 1.0 for r in agents + swarm_ratio)
        # After the run the targets are gone (stale series), so look back over the range.
        sent = _query(port, "max by (agent) (max_over_time(dmpc_plans_sent_total[5m]))")
        last = _query(port, "last_over_time(dmpc_info_received_ratio[5m])")
        assert len(last) == 3 and all(0.0 <= float(r["value"][1]) <= 1.0 for r in last)
        assert len(sent) == 3 and all(float(r["value"][1]) > 0 for r in sent)
        in_time = _query(port, 'max by (agent) (max_over_time(dmpc_plans_received_total{outcome="in_time"}[5m]))')
        assert len(in_time) == 3 and all(float(r["value"][1]) > 0 for r in in_time)
        assert summary["steps"] == 40
    finally:
        terminate([server], grace_s=10.0)
        log.close()
