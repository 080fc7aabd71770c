"""moedrive.plain: the one config -> plain containers conversion every builder and checkpoint uses."""

from __future__ import annotations

import dataclasses

from omegaconf import OmegaConf

from moedrive.plain import plain


@dataclasses.dataclass
class _Part:
    name: str = "topk"
    hidden: tuple[int, ...] = (8, 4)


def test_configs_of_every_kind_become_plain_dicts_and_lists_all_the_way_down():
    cfg = OmegaConf.create({"a": {"b": [1, 2]}, "ref": "${a.b}"})
    out = plain({"model": cfg, "router": _Part(), 3: (1, {"x": OmegaConf.create([5])})})
    assert out == {"model": {"a": {"b": [1, 2]}, "ref": [1, 2]}, "router": {"name": "topk", "hidden": [8, 4]},
                   "3": [1, {"x": [5]}]}  # fmt: skip
    assert type(out["model"]) is dict and type(out["model"]["a"]["b"]) is list and type(out["3"]) is list
    assert plain(_Part) is _Part and plain("text") == "text" and plain(None) is None
