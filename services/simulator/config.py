"""Settings of the plant simulator process (flags or DMPC_* environment variables).

    dmpc simulator --agents 3 --duration-s 10 --timing sync --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from services.common.settings import ConnectionSettings


class SimulatorConfig(ConnectionSettings):
    """The plant: waits for the agents, publishes the scenario and the poses, applies their inputs."""

    agents: int = Field(..., ge=2, le=64, description="number of robots N")
    horizon: int = Field(20, ge=1, le=128, description="prediction horizon H (announced to the agents)")
    iterations: int = Field(3, ge=1, le=999, description="iterations per time step p_bar")
    duration_s: float = Field(200.0, gt=0, description="simulated time T_end in seconds")
    seed: int = Field(0, ge=0, description="scenario seed (dmpc.scenarios.make_scenario)")
    family: Literal["random", "parking"] = Field("random", description="scenario family: random (the paper's test "
                                                 "tasks) or parking (its parallel-parking tasks)")
    plant: Literal["kinematic", "dynamic"] = Field("kinematic", description="plant model")
    codec: str = Field("none", description="codec the agents must run (checked by them)")
    timing: Literal["sync", "realtime"] = Field("sync", description="barrier steps, or a tick every dt")
    run_id: str | None = Field(None, description="run name (default: time-based)")
    start_timeout_s: float = Field(120.0, gt=0, description="longest wait for all agents to be alive")
    wait_for_metrics: bool = Field(False, description="also wait for the metrics service before starting")
    sync_timeout_s: float = Field(30.0, gt=0, description="sync mode: longest wait for the inputs of a step")
    runs: int = Field(1, ge=0, description="exit after this many runs (0: run again forever)")
    metrics_port: int = Field(0, ge=0, le=65535, description="Prometheus HTTP port (0: none)")
