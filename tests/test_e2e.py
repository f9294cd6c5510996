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
