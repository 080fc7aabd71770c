from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass

import pytest

from moedrive import registry
from moedrive.models.routers import Router
from moedrive.registry import ROUTERS, PluginLoadError, Registry, RegistryError


@dataclass
class _Cfg:
    width: int = 3


def test_unknown_name_lists_known_and_hints():
    with pytest.raises(RegistryError) as err:
        ROUTERS.get("dual_awar")
    message = str(err.value)
    assert "Did you mean 'dual_aware'?" in message
    for name in ("single", "topk", "scenario_aware", "dual_aware"):
        assert name in message


def test_duplicate_name_names_both_modules():
    reg = Registry("widget")

    @reg.register("w", config=_Cfg)
    class First:  # noqa: B903
        def __init__(self, config):
            self.config = config

    with pytest.raises(RegistryError) as err:

        @reg.register("w", config=_Cfg)
        class Second:
            pass

    message = str(err.value)
    assert f"{__name__}.test_duplicate_name_names_both_modules.<locals>.First" in message
    assert f"{__name__}.test_duplicate_name_names_both_modules.<locals>.Second" in message


def test_list_with_pattern_and_build_with_config():
    assert ROUTERS.list("*aware") == ["dual_aware", "scenario_aware"]
    router = ROUTERS.build({"name": "topk", "num_experts": 3}, input_dim=8)
    assert router.expert_names == ["expert_0", "expert_1", "expert_2"]
    with pytest.raises(RegistryError, match="has no option"):
        ROUTERS.build({"name": "topk", "num_expert": 3}, input_dim=8)
    with pytest.raises(RegistryError, match="needs a 'name'"):
        ROUTERS.build({"num_experts": 3}, input_dim=8)


def test_registration_requires_a_dataclass_config_and_base_class():
    reg = Registry("widget", base=Router)
    with pytest.raises(TypeError, match="dataclass config"):
        reg.register("x")(type("NoConfig", (Router,), {}))
    with pytest.raises(TypeError, match="must subclass Router"):
        reg.register("y", config=_Cfg)(type("NotARouter", (), {}))


def test_example_plugin_is_found_through_its_entry_point():
    entry = ROUTERS.get("random_routing")
    assert entry.plugin == "moedrive-example-plugin"
    assert entry.module == "moedrive_example_plugin.parts"


def test_broken_plugin_fails_loudly_with_its_name(monkeypatch):
    class BrokenEntryPoint:
        name = "broken"
        value = "not_a_module_anywhere:parts"
        dist = None

        def load(self):
            raise ImportError("No module named 'not_a_module_anywhere'")

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [BrokenEntryPoint()])
    with pytest.raises(PluginLoadError) as err:
        registry.load_plugins(force=True)
    assert "'broken'" in str(err.value) and "not_a_module_anywhere" in str(err.value)
    monkeypatch.undo()
    registry.load_plugins(force=True)  # restore the real plugins
