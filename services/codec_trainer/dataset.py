"""The live trainer's dataset: the newest plans in memory, every plan in size-capped shards on disk.

    dmpc codec-trainer --data build/codec-trainer --max-sequences 50000 --max-data-bytes 268435456

A shard is shard-<k>.npz (`h<H>` float32 (S, H, 2), no pickle) with shard-<k>.jsonl (one `Provenance` line per
plan, in order; the k-th line of horizon H is row k of `h<H>`). It is written whole (renamed into place) once its
plans and index reach `--shard-bytes`; the oldest shards go beyond `--max-data-bytes`, and at start the newest
shards refill the memory (a malformed one is skipped). No torch: the training round is training/live.py.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections import Counter as Tally
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

SHARD_PREFIX = "shard-"


@dataclass(frozen=True, slots=True)
class Provenance:
    """Where one recorded plan came from: swarm, run, N, H, the codec in use (name@version) and the plant."""

    swarm: str
    run: str
    agents: int
    horizon: int
    codec: str
    plant: str
    agent: int
    t: int
    p: int


Recorded = tuple[np.ndarray, Provenance]  # (plan (H, 2) float32 in physical units, provenance)


def read_shard(folder: Path, stem: str) -> list[Recorded]:
    """Returns the plans of one shard in recording order; raises ValueError (or OSError) if it is malformed."""
    lines = (folder / f"{stem}.jsonl").read_text().splitlines()
    try:
        index = [Provenance(**json.loads(line)) for line in lines]
        with np.load(folder / f"{stem}.npz", allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (TypeError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ValueError(f"{stem}: {type(err).__name__}: {err}") from None
    rows: Tally[int] = Tally()
    out = []
    for prov in index:
        plans = arrays.get(f"h{prov.horizon}")
        if plans is None or plans.shape[1:] != (prov.horizon, 2) or rows[prov.horizon] >= len(plans):
            raise ValueError(f"{stem}: the index does not match the plans (H = {prov.horizon})")
        out.append((plans[rows[prov.horizon]], prov))
        rows[prov.horizon] += 1
    if sum(len(a) for a in arrays.values()) != len(out) or not all(np.isfinite(a).all() for a in arrays.values()):
        raise ValueError(f"{stem}: plans without an index line, or not finite")
    return out


class Dataset:
    """The recorded plans: the newest `max_sequences` in memory, all of them in size-capped shards on disk."""

    def __init__(self, folder: Path, max_sequences: int, max_bytes: int, shard_bytes: int):
        self.folder, self.max_bytes, self.shard_bytes = Path(folder), max_bytes, shard_bytes
        self.folder.mkdir(parents=True, exist_ok=True)
        self.held: deque[Recorded] = deque(maxlen=max_sequences)
        self.pending: list[tuple[np.ndarray, str]] = []  # (plan, provenance line) not yet in a shard
        self.pending_bytes = 0
        stems = self.shards()
        self.next_shard = int(stems[-1][len(SHARD_PREFIX):]) + 1 if stems else 1

    def shards(self) -> list[str]:
        """Returns the shard names on disk, oldest first."""
        stems = {p.name.split(".")[0] for p in self.folder.glob(f"{SHARD_PREFIX}*")}
        return sorted(s for s in stems if s[len(SHARD_PREFIX):].isdigit())

    def bytes(self) -> int:
        """Returns the bytes of every shard file on disk."""
        return sum(p.stat().st_size for p in self.folder.glob(f"{SHARD_PREFIX}*") if p.is_file())

    def load(self, log) -> int:
        """Returns how many plans the newest shards put back into memory (a malformed shard is skipped)."""
        chunks, total = [], 0
        for stem in reversed(self.shards()):
            if total >= self.held.maxlen:
                break
            try:
                chunk = read_shard(self.folder, stem)
            except (OSError, ValueError) as err:
                log.warning("dataset: shard %s skipped (%s)", stem, err)
                continue
            chunks.append(chunk)
            total += len(chunk)
        for chunk in reversed(chunks):
            self.held.extend(chunk)
        return len(self.held)

    def add(self, plan: np.ndarray, prov: Provenance) -> bool:
        """Returns True if adding this plan wrote a shard."""
        plan = np.asarray(plan, dtype=np.float32)
        self.held.append((plan, prov))
        line = json.dumps(asdict(prov))
        self.pending.append((plan, line))
        self.pending_bytes += plan.nbytes + len(line) + 1
        if self.pending_bytes < self.shard_bytes:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Writes the pending plans as one shard (files renamed into place whole), then drops the oldest shards
        beyond max_bytes."""
        if not self.pending:
            return
        stem = f"{SHARD_PREFIX}{self.next_shard:08d}"
        self.next_shard += 1
        by_horizon: dict[int, list[np.ndarray]] = {}
        for plan, _ in self.pending:
            by_horizon.setdefault(len(plan), []).append(plan)
        index, plans = self.folder / f"{stem}.jsonl", self.folder / f"{stem}.npz"
        index.with_suffix(".jsonl.tmp").write_text("".join(line + "\n" for _, line in self.pending))
        with open(plans.with_suffix(".npz.tmp"), "wb") as f:
            np.savez_compressed(f, **{f"h{h}": np.stack(v) for h, v in by_horizon.items()})
        os.replace(index.with_suffix(".jsonl.tmp"), index)
        os.replace(plans.with_suffix(".npz.tmp"), plans)
        self.pending, self.pending_bytes = [], 0
        self.prune()

    def prune(self) -> list[str]:
        """Returns the shards dropped, oldest first, until the shards fit in max_bytes."""
        dropped = []
        stems = self.shards()
        while stems and self.bytes() > self.max_bytes:
            stem = stems.pop(0)
            for path in self.folder.glob(f"{stem}.*"):
                path.unlink(missing_ok=True)
            dropped.append(stem)
        return dropped
