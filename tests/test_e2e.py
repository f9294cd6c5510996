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
    proc = subprocess.run([sys.executable, "-m", "services.e2e"], cwd=REPO, capture_output=True, text=True, timeout=3600)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0, result.get("error") or proc.stderr[-3000:]
    assert result["agents"] == 4 and result["steps"] > 0 and result["info_received"] > 0.5
    assert result["panels_with_data"] == result["panels"] > 0
    assert result["alert"]["agent"] == "2"
    assert result["arm64"]["agent_3_plans_sent"] > 0
    assert result["images"]["dmpc-agent:local"] <= 450e6
    assert result["down_clean"]
