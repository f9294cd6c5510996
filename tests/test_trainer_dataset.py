"""The live trainer's dataset store: plans in memory and in size-capped shards, read back as they were written.

    python -m pytest -q tests/test_trainer_dataset.py
"""

import logging

import numpy as np
import pytest

from services.codec_trainer.dataset import Dataset, Provenance, read_shard


def _plans(count: int, horizons=(20, 25)):
    rng = np.random.default_rng(0)
    for k in range(count):
        h = horizons[k % len(horizons)]
        yield rng.uniform(-1, 1, (h, 2)).astype(np.float32), Provenance("lab", f"run-{k // 4}", 4, h, "shred@1",
                                                                         "kinematic", k % 4, k, 0)


def test_shards_give_back_every_plan_and_its_provenance_in_order(tmp_path):
    store = Dataset(tmp_path, max_sequences=1000, max_bytes=10**7, shard_bytes=2048)
    added = list(_plans(30))
    wrote = [store.add(plan, prov) for plan, prov in added]
    store.flush()
    assert any(wrote) and len(store.shards()) >= 2
    back = [r for stem in store.shards() for r in read_shard(tmp_path, stem)]
    assert [prov for _, prov in back] == [prov for _, prov in added]
    assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(back, added, strict=True))
    again = Dataset(tmp_path, max_sequences=10, max_bytes=10**7, shard_bytes=2048)
    assert again.load(logging.getLogger("test")) == 10  # the newest, at most max_sequences
    assert [prov for _, prov in again.held] == [prov for _, prov in added[-10:]]


def test_the_oldest_shards_go_beyond_max_bytes(tmp_path):
    store = Dataset(tmp_path, max_sequences=1000, max_bytes=6000, shard_bytes=2048)
    for plan, prov in _plans(60):
        store.add(plan, prov)
    store.flush()
    assert store.bytes() <= 6000 and store.shards()[0] != "shard-00000001"


def test_a_shard_whose_index_does_not_match_its_plans_is_refused(tmp_path):
    store = Dataset(tmp_path, max_sequences=100, max_bytes=10**7, shard_bytes=10**6)
    for plan, prov in _plans(3):
        store.add(plan, prov)
    store.flush()
    (stem,) = store.shards()
    index = tmp_path / f"{stem}.jsonl"
    index.write_text("".join(index.read_text().splitlines(keepends=True)[:2]))  # one plan without its line
    with pytest.raises(ValueError, match="without an index line"):
        read_shard(tmp_path, stem)
