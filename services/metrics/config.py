"""Settings of the metrics service (flags or DMPC_* environment variables).

    dmpc metrics --out runs/swarm --metrics-port 9100 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.common.settings import ConnectionSettings


class MetricsConfig(ConnectionSettings):
    """Swarm-wide Prometheus metrics and the run record (record.jsonl, trajectory.csv) of every run."""

    out: Path = Field(Path("runs/swarm"), description="run folder; each run goes to <out>/<run_id>/ unless --flat")
    flat: bool = Field(False, description="write the run record directly into --out")
    runs: int = Field(0, ge=0, description="exit after this many runs (0: serve forever)")
