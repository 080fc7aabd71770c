"""``runtime.bf16`` / ``runtime.channels_last`` = null: on when training on CUDA, off otherwise."""

from __future__ import annotations

import torch

from moedrive.cli.running import resolve_runtime


def test_auto_switches_follow_the_accelerator(monkeypatch):
    auto = {"channels_last": None, "bf16": None, "compile": False}
    assert resolve_runtime(auto, "cpu") == {"channels_last": False, "bf16": False, "compile": False}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_runtime(auto, "gpu") == {"channels_last": True, "bf16": True, "compile": False}
    assert resolve_runtime(auto, "cpu")["bf16"] is False
    explicit = {"channels_last": False, "bf16": True, "compile": False}
    assert resolve_runtime(explicit, "gpu") == explicit  # a value the user set is kept
