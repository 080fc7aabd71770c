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


def test_registration_requires_a_dataclass_config():
    reg = Registry("widget")
    with pytest.raises(TypeError, match="dataclass config"):
        reg.register("x")(type("NoConfig", (Router,), {}))

    @dataclass
    class Named:
        name: str = "y"

    with pytest.raises(TypeError, match="'name' is reserved in part configs"):
        reg.register("y", config=Named)(Router)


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


def _plugin_registering(kind: str, part_name: str):
    """A fake ``moedrive.plugins`` entry point whose module registers one part (a temporary registration)."""

    class ShadowPart:
        def __init__(self, config):
            self.config = config

    class ShadowEntryPoint:
        name = "shadow"
        value = "shadow_plugin.parts"
        dist = None

        def load(self):
            getattr(registry, f"register_{kind}")(part_name, config=_Cfg)(ShadowPart)
            registry.register_router("shadow_extra", config=_Cfg)(ShadowPart)  # a second, harmless part

    return ShadowEntryPoint()


@pytest.mark.parametrize(
    ("kind", "name", "builtin"),
    [
        ("encoder", "small", "conf/model/image_encoder/small.yaml"),
        ("dataset", "embedded", "conf/data/embedded.yaml"),
        ("router", "dual_aware", "moedrive.models.routers.DualAwareRouter"),
        ("dataset", "synthetic", "moedrive.data.synthetic.SyntheticDrivingDataset"),
    ],
)
def test_a_plugin_part_named_like_a_builtin_preset_or_part_is_refused_naming_both(
    monkeypatch, kind, name, builtin
):
    kinds = {"encoder": registry.ENCODERS, "dataset": registry.DATASETS, "router": registry.ROUTERS}
    builtin_before = kinds[kind]._entries.get(name)
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [_plugin_registering(kind, name)])
    try:
        with pytest.raises(PluginLoadError) as err:
            registry.load_plugins(force=True)
        message = str(err.value)
        assert "\n" not in message
        assert message.startswith("moedrive plugin 'shadow' (from shadow, entry point 'shadow_plugin.parts')")
        assert f"'{name}'" in message and builtin in message  # both: the plugin's part and the built-in
        if builtin.startswith("conf/"):
            assert f"{__name__}._plugin_registering.<locals>.ShadowPart" in message
            assert "rename the part" in message
        else:  # a built-in part's own name: the registry's duplicate check names both classes
            assert "registered again by" in message and "ShadowPart" in message
        # refused at discovery: none of the plugin's parts is selectable, the built-in is untouched
        assert kinds[kind]._entries.get(name) is builtin_before
        assert "shadow_extra" not in registry.ROUTERS._entries
        assert "MOEDRIVE_DISABLE_PLUGINS=shadow" in message
    finally:
        monkeypatch.undo()
        registry.load_plugins(force=True)  # the real plugins again
    assert "random_routing" in registry.ROUTERS.list()


def _field_table(cls: type) -> list[tuple]:
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        rows.append((f.name, hints[f.name], default, f.init))
    return rows


def test_declared_schemas_equal_the_config_classes():
    """moedrive.parts' torch-free schemas type the Hydra nodes: each must equal its config class field for field
    (name, type, default), and the declared class, config and bases must be the ones the module registers."""
    from moedrive.cli.schema import LossWeightsSchema
    from moedrive.models.losses import LossWeights
    from moedrive.parts import BUILTIN_PARTS
    from moedrive.registry import REGISTRIES

    assert len(BUILTIN_PARTS) == 10
    for spec in BUILTIN_PARTS:
        entry = REGISTRIES[spec.kind].get(spec.name)
        assert entry.schema_cls is spec.schema
        real = entry.config_cls  # imports the part's module
        assert _field_table(spec.schema) == _field_table(real), spec.name
        assert entry.config_name == real.__name__
        cls = entry.cls
        assert entry.target == f"{cls.__module__}:{cls.__qualname__}"
        mro = {f"{b.__module__}.{b.__qualname__}" for b in getattr(cls, "__mro__", ())}
        assert set(spec.bases) <= mro, spec.name
    assert _field_table(LossWeightsSchema) == _field_table(LossWeights)


def test_a_declared_part_imports_its_module_only_when_used():
    reg = Registry("gadget")
    reg.declare(
        "g", "moedrive.models.routers:SingleRouter", _Cfg, config="moedrive.models.routers:SingleRouterConfig"
    )
    entry = reg._entries["g"]
    assert entry.module == "moedrive.models.routers" and entry.qualname == "SingleRouter"
    assert entry._cls is None and entry.schema_cls is _Cfg and entry.config_name == "SingleRouterConfig"
    from moedrive.models.routers import SingleRouter, SingleRouterConfig

    assert entry.cls is SingleRouter and entry.config_cls is SingleRouterConfig
    with pytest.raises(RegistryError, match="declared again"):
        reg.declare("g", "moedrive.models.routers:TopKRouter", _Cfg)
