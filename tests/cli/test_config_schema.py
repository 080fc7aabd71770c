"""One typed config tree: the registered parts' dataclasses are the schemas of their Hydra nodes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from moedrive.cli.composition import compose
from moedrive.cli.config_groups import PART_GROUPS, _group_parts, config_dir, register_parts_with_hydra
from moedrive.cli.schema import LossWeightsSchema, OptimizerConfig, defaults_of, schema_class
from moedrive.models.losses import LossWeights
from moedrive.registry import DATASETS
from moedrive.testing import run_moedrive
from moedrive.training.module import DEFAULT_OPTIMIZER

MODEL_DIR = config_dir() / "model"


def _part_defaults(group: str) -> dict[str, dict]:
    registry = PART_GROUPS[group][0]
    return {name: defaults_of(registry.get(name)) for name in _group_parts(group)}


def _repeated_defaults(path: Path) -> list[str]:
    """``key = value`` lines of a conf/model YAML equal to the default of the part they configure."""
    data = yaml.safe_load(path.read_text()) or {}
    rel = path.relative_to(MODEL_DIR).parent.as_posix()
    repeated = []

    def check(group: str, node: dict, where: str) -> None:
        parts = _part_defaults(group)
        name = node.get("name")
        candidates = [parts[name]] if name in parts else [d for d in parts.values()]
        for key, value in node.items():
            if key in ("name", "defaults"):
                continue
            having = [d for d in candidates if key in d]
            if having and all(d[key] == value for d in having):
                repeated.append(f"{where}{key}: {value!r}")

    if f"model/{rel}" in PART_GROUPS:
        check(f"model/{rel}", data, "")
    else:  # model-level presets (tcp.yaml, join/*.yaml): their part nodes
        for key, node in data.items():
            if f"model/{key}" in PART_GROUPS and isinstance(node, dict):
                check(f"model/{key}", node, f"{key}.")
    return repeated


def test_no_yaml_in_conf_model_repeats_a_dataclass_default():
    files = sorted(MODEL_DIR.rglob("*.yaml"))
    assert files  # tcp.yaml at least
    repeated = {str(p.relative_to(MODEL_DIR)): r for p in files if (r := _repeated_defaults(p))}
    assert repeated == {}


def test_the_repeat_check_catches_a_repeated_default(tmp_path, monkeypatch):
    fake = tmp_path / "model" / "router"
    fake.mkdir(parents=True)
    (fake / "mine.yaml").write_text("name: dual_aware\ntau: 0.5\nhidden: [128]\n")
    monkeypatch.setattr(__import__(__name__), "MODEL_DIR", tmp_path / "model")
    assert _repeated_defaults(fake / "mine.yaml") == ["tau: 0.5"]


def test_every_part_is_a_typed_node_and_loss_optimizer_are_schemas():
    register_parts_with_hydra()
    cfg = compose(["experiment=geminus", "data=synthetic"])
    assert OmegaConf.get_type(cfg.model.router).__name__ == "DualAwareRouterConfigNode"
    assert OmegaConf.get_type(cfg.model.image_encoder).__name__ == "TimmImageEncoderConfigNode"
    assert OmegaConf.get_type(cfg.loss) is LossWeightsSchema  # LossWeights' fields, torch-free
    assert OmegaConf.get_type(cfg.optimizer) is OptimizerConfig
    assert dataclasses.asdict(OptimizerConfig()) == DEFAULT_OPTIMIZER  # the module's defaults, one source
    assert OmegaConf.to_container(cfg.loss) == dataclasses.asdict(LossWeights())
    assert cfg.optimizer.lr == pytest.approx(3e-3)  # data=synthetic's learning rate is not overridden back
    assert cfg.model.image_encoder.backbone == "test_resnet"  # the preset on top of the timm schema
    for entry in DATASETS.entries():
        assert dataclasses.is_dataclass(schema_class(entry))


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("model.router.tau=abc", "model.router.tau"),
        ("model.router.taux=0.3", "model.router.taux"),
        ("model.experts.hidden=1.5", "model.experts.hidden"),
        ("model.image_encoder.num_features=many", "model.image_encoder.num_features"),
        ("loss.traj=heavy", "loss.traj"),
        ("optimizer.lr=fast", "optimizer.lr"),
        ("data.dataset.seed=abc", "data.dataset.seed"),  # conf/data/*.yaml extend the schema
        ("data.dataset.noize=1", "data.dataset.noize"),
    ],
)
def test_a_wrong_type_or_unknown_field_fails_at_composition_naming_the_key(override, key):
    from hydra.errors import ConfigCompositionException

    register_parts_with_hydra()
    with pytest.raises(ConfigCompositionException) as err:
        compose(["experiment=geminus", "data=synthetic", override])
    assert key in str(err.value) or getattr(err.value.__cause__, "full_key", None) == key


def test_router_tau_abc_is_one_line_exit_2():
    result = run_moedrive("fit", "experiment=geminus", "data=synthetic", "model.router.tau=abc", check=False)
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]  # run_moedrive shows tracebacks (HYDRA_FULL_ERROR=1)
    assert last.startswith("moedrive: error:") and "model.router.tau" in last and "Float" in last


def test_loader_and_optimizer_defaults_have_one_home():
    """A dataset without a YAML preset gets LoaderConfig's loader keys; the optimizer node is OptimizerConfig."""
    from hydra.core.config_store import ConfigStore

    from moedrive.cli.schema import SCHEMA_GROUP, store_datasets
    from moedrive.registry import register_dataset
    from moedrive.training import defaults

    @dataclasses.dataclass
    class _NoPresetConfig:
        size: int = 3

    register_dataset("no_preset_for_test", config=_NoPresetConfig)(type("NoPreset", (), {}))
    store = ConfigStore.instance()
    # store_datasets re-stores every dataset's node (as if none had a YAML): put the store back afterwards, or
    # later compositions in this process merge a preset with another copy of its schema class and fail
    groups = (
        store.repo.setdefault("data", {}),
        store.repo.setdefault(SCHEMA_GROUP, {}).setdefault("dataset", {}),
    )
    saved = [dict(group) for group in groups]
    try:
        store_datasets(store, yaml_options=set())
        node = store.load("data/no_preset_for_test.yaml").node
        data = OmegaConf.to_container(node)["data"]
        assert data == {
            "dataset": {"name": "no_preset_for_test", "size": 3},
            **dataclasses.asdict(defaults.LoaderConfig()),
        }
        assert data["batch_size"] == 32 and data["num_workers"] == 0
    finally:
        DATASETS.unregister("no_preset_for_test")
        for group, before in zip(groups, saved):
            group.clear()
            group.update(before)
    assert OptimizerConfig is defaults.OptimizerConfig
    assert DEFAULT_OPTIMIZER == {"lr": 1e-4, "weight_decay": 1e-7, "lr_milestones": [30], "lr_gamma": 0.5}
