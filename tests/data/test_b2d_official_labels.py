"""``label_rule: duplicate`` on the official clip names: the entries of the GEMINUS release (1213 / 64)."""

from __future__ import annotations

from collections import Counter

import pytest
import torch

from moedrive.data.bench2drive import build_bench2drive_dataset
from moedrive.subsets import SUBSETS

OFFICIAL_COUNTS = {  # GEMINUS' tools/all_scenarios_{train,val}.txt: clips listed per subset
    "train": {"merging": 306, "overtaking": 230, "emergency_brake": 271, "give_way": 30, "traffic_sign": 376},
    "val": {"merging": 16, "overtaking": 11, "emergency_brake": 15, "give_way": 2, "traffic_sign": 20},
}


def _dataset(root, split: str, **cfg):
    config = {"root": str(root), "image_size": [8, 8], "index_workers": 2, "cache": False, **cfg}
    return build_bench2drive_dataset(config, split)


@pytest.mark.slow
def test_duplicate_gives_the_release_entries(official_tree):
    # one sample frame per clip in this tree: 950 training clips, 263 of them in two subsets
    train = _dataset(official_tree, "train")
    assert len(train) == 1213
    per_subset = Counter(SUBSETS[int(label)] for label in train.scenario_labels)
    assert dict(per_subset) == OFFICIAL_COUNTS["train"]  # Merging 306, ..., TrafficSign 376
    assert len({(int(c), int(f)) for c, f in zip(train._clip, train._frame)}) == 950
    two = Counter((int(c), int(f)) for c, f in zip(train._clip, train._frame))
    assert sum(n == 2 for n in two.values()) == 263

    # evaluation: each of the 50 validation frames once; its 64 (frame, label) entries in the multi-hot field
    val = _dataset(official_tree, "val")
    assert len(val) == 50
    multi = torch.stack([val[k]["scenario_multi"] for k in range(len(val))])
    assert int(multi.sum()) == 64 and int((multi.sum(1) == 2).sum()) == 14
    assert {s: int(multi[:, k].sum()) for k, s in enumerate(SUBSETS)} == OFFICIAL_COUNTS["val"]
    assert len(_dataset(official_tree, "train", label_rule="last")) == 950
