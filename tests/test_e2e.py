"""The deployment end to end (`make e2e`): real images, real `docker compose up`, checks from outside.

Runs only with `pytest -m e2e` (root, a Docker engine or the Debian packages to install one, and
about 15 minutes); `make test` leaves it out.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.e2e
@pytest.mark.skipif(os.geteuid() != 0, reason="installs and starts Docker: needs root")
def test_compose_swarm_end_to_end():
    proc = subprocess.run([sys.executable, "-m", "tools.e2e"], cwd=REPO, capture_output=True, text=True, timeout=3600)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0, result.get("error") or proc.stderr[-3000:]
    assert result["agents"] == 4 and result["steps"] > 0 and result["info_received"] > 0.5
    assert result["panels_with_data"] == result["panels"] > 0
    assert result["alert"]["agent"] == "2"
    assert result["arm64"]["agent_3_plans_sent"] > 0
    assert result["images"]["dmpc-agent:local"] <= 450e6
    assert result["down_clean"]
    assert result["error_lines"] == 0 and result["alerts_firing_at_end"] == [] and result["alerts_fired_during_run"] == []
    assert result["side_door"]["received"] == 0 and result["side_door"]["control_received"] >= 1


# check_record: the e2e's reading of a run record (pure; runs in `make test`).

def _record(steps=50, drop=None, missing=None):
    lines = [{"type": "start", "run_id": "r", "steps": steps, "mode": "realtime", "codec": "shred", "iterations": 3}]
    for t in range(steps):
        agents = {str(i): {"sent": 3 * (t + 1), "iteration_s": 0.01, "solve_s": 0.003} for i in range(4)}
        if drop and t == drop[0]:
            del agents[drop[1]]
        lines.append({"type": "step", "t": t, "agents": agents, "missing": [int(drop[1])] if missing and t == drop[0] else []})
    lines.append({"type": "summary", "final_cost": 1e-3, "info_received": 0.99})
    return lines


def test_check_record_reads_a_complete_run():
    from tools.e2e import check_record

    run = check_record(_record(), 4)
    assert run["steps"] == 50 and run["skipped"] == 0 and run["per_agent"]["3"]["sent"] == 150
    assert run["per_agent"]["0"]["mean_solve_s"] == pytest.approx(0.001)


def test_check_record_refuses_lost_statistics_but_counts_a_skipped_step():
    from tools.e2e import E2EError, check_record

    with pytest.raises(E2EError, match="without an agent's statistics"):
        check_record(_record(drop=(7, "2")), 4)
    assert check_record(_record(drop=(7, "2"), missing=True), 4)["skipped"] == 1
    lines = _record()
    del lines[10]
    with pytest.raises(E2EError, match="step lines"):
        check_record(lines, 4)


# The log check: a line at ERROR level or above, in each format that runs in the containers (pure).

@pytest.mark.parametrize("line", [
    "2026-12-18 14:40:01,123 agent ERROR codec bundle refused",  # our services (logging's format)
    "2026-12-18T14:40:01.123456Z ERROR ThreadId(03) zenoh_transport::unicast: link closed",  # Zenoh's Rust log
    'ts=2026-12-18T14:40:01.123Z caller=manager.go:1 level=error component="discovery" msg="DNS lookup failed"',
    'time=2026-12-18T14:40:01.123Z level=ERROR source=manager.go:1 msg="scrape failed"',  # Prometheus 3
    'logger=provisioning.plugins t=2026-12-18T14:40:01Z level=error msg="Failed to read plugin provisioning files"',
    't=2026-12-18T14:40:01+0000 lvl=eror msg="Failed to read plugin provisioning files" logger=provisioning',
    "Traceback (most recent call last):",
    "2026-12-18 14:40:01,123 simulator CRITICAL out of memory",
])
def test_an_error_line_of_every_format_is_seen(line):
    from tools.e2e import ERROR_LINE

    assert ERROR_LINE.search(line)


@pytest.mark.parametrize("line", [
    "2026-12-18 14:40:01,123 agent INFO run r1: realtime, 120 steps, p_bar=3, policy sender-exact",
    "2026-12-18 14:40:01,123 agent WARNING insecure Zenoh session (no --zenoh-config: plain TCP)",
    'ts=2026-12-18T14:40:01.123Z caller=main.go:1 level=info msg="Server is ready to receive web requests."',
    "2026-12-18 14:40:01,123 metrics INFO errors: 0 invalid plans dropped",
])
def test_a_line_below_error_level_is_not_counted(line):
    from tools.e2e import ERROR_LINE

    assert not ERROR_LINE.search(line)
