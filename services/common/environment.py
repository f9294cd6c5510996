"""The process environment, read once by each entry point and passed to the pure core.

    DMPC_CACHE_DIR=/var/cache/dmpc DMPC_JIT=1 dmpc simulate --agents 4

dmpc/ reads no environment variable: `dmpc` (commands.cli), every service's `run_cli`, the offline
tools' mains, the reproduction's worker processes and the tests call `configure_core()`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path


def configure_core(environ: Mapping[str, str] = os.environ) -> None:
    """Sets the core's kernel build cache: folder $DMPC_CACHE_DIR (default ~/.cache/dmpc), $DMPC_JIT=0 for
    CasADi's virtual machine instead of compiled kernels, C compiler $CC (default gcc)."""
    from dmpc import compiled

    folder = environ.get("DMPC_CACHE_DIR") or compiled.BuildCache.folder
    compiled.configure(compiled.BuildCache(folder=Path(folder), native=environ.get("DMPC_JIT", "1") != "0",
                                           cc=environ.get("CC") or "gcc"))
