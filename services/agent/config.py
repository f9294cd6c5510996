"""Settings of one DMPC agent process (flags or DMPC_* environment variables).

    dmpc agent --agent-id 0 --agents 3 --connect tcp/127.0.0.1:7447 --no-multicast-scouting
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from schemas import keys
from services.common.settings import ConnectionSettings


class AgentConfig(ConnectionSettings):
    """One DMPC agent: solves its block, exchanges plans on Zenoh, applies its input."""

    agent_id: int = Field(..., ge=0, lt=64, description="this agent's index i in the formation")
    agents: int = Field(..., ge=2, le=64, description="number of robots N in the formation")
    horizon: int = Field(20, ge=1, le=128, description="prediction horizon H")
    codec: str = Field("none", description="codec name (name@version pins one version); fetched from "
                                            "dmpc/<swarm>/codec/<name>, else models/; newer versions at run boundaries")
    sample_every: int = Field(0, ge=0, description="publish one raw plan in this many on sample/<i>, for the live "
                                                  "codec trainer (0: none)")
    models: Path | None = Field(None, description="local folder of codec bundles (default: the shipped models/)")
    codec_query_timeout_s: float = Field(2.0, ge=0, description="how long to wait for the codec queryable (0: skip)")
    codec_public_key: Path | None = Field(
        None, description="the swarm's codec-signing.pub (dmpc secure init): refuse every codec bundle it did not sign")
    policy: Literal["sender-exact", "consistent"] | None = Field(
        None, description="own candidate exact or as reconstructed (default: the codec's)")
    direction: Literal["newton", "gradient"] = Field("newton", description="descent direction on the own block")
    combination: Literal["bold", "safeguarded", "plain"] = Field("bold", description="convex-step rule")
    sync_timeout_s: float = Field(10.0, gt=0, description="sync mode: longest wait for a peer's plan")
    input_guard_s: float = Field(0.02, ge=0, description="realtime: time kept free before the next tick for the input")
    runs: int = Field(0, ge=0, description="exit after this many runs (0: serve forever)")

    @field_validator("codec_public_key", mode="before")
    @classmethod
    def _no_key(cls, value):
        return None if value == "" else value  # DMPC_CODEC_PUBLIC_KEY="" (the insecure override): no check

    @field_validator("codec")
    @classmethod
    def _codec_ref(cls, value: str) -> str:
        keys.codec_ref(value)  # raises ValueError: a name, or name@version
        return value

    @model_validator(mode="after")
    def _index_in_formation(self) -> AgentConfig:
        if self.agent_id >= self.agents:
            raise ValueError(f"agent_id {self.agent_id} must be < agents {self.agents}")
        return self
