"""Settings of the codec server (flags or DMPC_* environment variables).

    dmpc codec-server --swarm lab --listen tcp/127.0.0.1:7448
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from services.common.settings import ConnectionSettings


class CodecServerConfig(ConnectionSettings):
    """The codec server: answers `dmpc/<swarm>/codec/<name>` with the bundle of an installed codec."""

    models: Path | None = Field(None, description="folder of codec bundles, version 1 (default: the shipped models/)")
    versions: Path | None = Field(None, description="folder of uploaded versions (<name>/<version>/); none: uploads "
                                                   "are refused")
    codec_public_key: Path | None = Field(None, description="the swarm's codec-signing.pub: uploads must be signed")
    metrics_port: int = Field(0, ge=0, le=65535, description="Prometheus HTTP port (0: none)")

    @field_validator("codec_public_key", "versions", mode="before")
    @classmethod
    def _empty_is_none(cls, value):
        return None if value == "" else value  # DMPC_CODEC_PUBLIC_KEY="" (the insecure override): no check
