"""Datasets only through the registry: a built-in and a plugin dataset are built the same way, a built-in is
declared by its own file (read without importing it), and each dataset checks its own options."""

from __future__ import annotations

import dataclasses
import inspect
import textwrap

import pytest
from omegaconf import OmegaConf

from moedrive.cli.checks import UsageError, check_data
from moedrive.data import SPLITS, build_dataset
from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
from moedrive.parts import BUILTIN_PARTS, DatasetDeclarationError, declared_datasets
from moedrive.registry import DATASETS, RegistryError, register_dataset
from moedrive.training.datamodule import DrivingDataModule
from moedrive.training.defaults import LoaderConfig

TINY = {"num_samples": {"train": 6, "val": 3, "test": 2}, "image_size": [8, 16]}


def test_built_in_and_plugin_datasets_are_built_by_the_registry():
    built = build_dataset({"name": "synthetic", **TINY}, "val")
    assert type(built) is SyntheticDrivingDataset and len(built) == 3
    assert DATASETS.get("synthetic").cls is SyntheticDrivingDataset

    @dataclasses.dataclass
    class HalfConfig:
        every: int = 2

    @register_dataset("half_synthetic_for_test", config=HalfConfig)
    class Half:
        def __init__(self, config: HalfConfig, split: str) -> None:
            self.base = SyntheticDrivingDataset(SyntheticConfig(**TINY), split)
            self.every = config.every

        def __len__(self) -> int:
            return len(self.base) // self.every

    try:
        assert len(build_dataset({"name": "half_synthetic_for_test", "every": 3}, "train")) == 2
        with pytest.raises(RegistryError, match=r"has no option\(s\) \['evry'\]"):
            build_dataset({"name": "half_synthetic_for_test", "evry": 3}, "train")
    finally:
        DATASETS.unregister("half_synthetic_for_test")


def test_build_dataset_errors_are_the_datasets_own():
    with pytest.raises(ValueError, match=r"synthetic data has no option\(s\) \['noize'\]; its options are"):
        build_dataset({"name": "synthetic", "noize": 1.0}, "train")
    with pytest.raises(ValueError, match=r"unknown split 'training'; use one of \('train', 'val', 'test'\)"):
        build_dataset({"name": "synthetic"}, "training")
    with pytest.raises(ValueError, match="needs a 'name'; registered datasets: .*'synthetic'"):
        build_dataset({}, "train")
    with pytest.raises(RegistryError, match="Did you mean 'synthetic'"):
        build_dataset({"name": "synthetc"}, "train")
    assert SPLITS == ("train", "val", "test")


def test_a_built_in_dataset_is_declared_by_its_file_without_importing_it(tmp_path):
    names = {spec.name: spec for spec in BUILTIN_PARTS if spec.kind == "datasets"}
    assert sorted(names) == ["bench2drive", "synthetic"]
    assert names["synthetic"].target == "moedrive.data.synthetic:SyntheticDrivingDataset"
    assert names["synthetic"].config == "moedrive.data.synthetic:SyntheticConfig"
    source = tmp_path / "tiny.py"
    source.write_text(
        textwrap.dedent(
            '''
            import torch  # never run: the file is read, not imported
            from dataclasses import dataclass, field
            from moedrive.registry import register_dataset

            @dataclass
            class TinyConfig:
                size: list[int] = field(default_factory=lambda: [4, 8])
                """(H, W)."""
                root: str | None = None
                seed: int = 3

            @register_dataset("tiny", config=TinyConfig)
            class Tiny(torch.utils.data.Dataset):
                pass
            '''
        )
    )
    (spec,) = declared_datasets(source, "mypkg.tiny")
    assert (spec.kind, spec.name, spec.target, spec.config) == (
        "datasets",
        "tiny",
        "mypkg.tiny:Tiny",
        "mypkg.tiny:TinyConfig",
    )
    schema = spec.schema()
    assert (schema.size, schema.root, schema.seed) == ([4, 8], None, 3)
    assert schema.size is not spec.schema().size  # a fresh list per instance, as field(default_factory=...)
    assert [(f.name, f.type) for f in dataclasses.fields(spec.schema)] == [
        ("size", list[int]),
        ("root", str | None),
        ("seed", int),
    ]
    source.write_text(source.read_text().replace("seed: int = 3", "seed: int = SEED"))
    with pytest.raises(
        DatasetDeclarationError, match=r"tiny.py: TinyConfig.seed: the default SEED is not a literal"
    ):
        declared_datasets(source, "mypkg.tiny")


def _data_node(dataset: dict, **loader) -> OmegaConf:
    return OmegaConf.create({"dataset": dataset, "batch_size": 4, **loader})


def test_the_dataset_checks_its_own_node_with_the_same_one_line_errors(tmp_path):
    cases = [
        ({"name": "bench2drive", "root": "???"}, "data.dataset.root is not set: pass data.dataset.root="),
        (
            {"name": "bench2drive", "root": str(tmp_path / "no")},
            f"data.dataset.root={tmp_path / 'no'}: no such folder",
        ),
        (
            {"name": "bench2drive", "root": str(tmp_path), "max_samples": 0},
            "data.dataset.max_samples=0: must be a positive integer",
        ),
        (
            {"name": "synthetic", "num_samples": {"train": 0}},
            "data.dataset.num_samples.train=0: must be a positive integer",
        ),
    ]
    for dataset, message in cases:
        with pytest.raises(UsageError) as err:
            check_data(_data_node(dataset))
        assert str(err.value).startswith(message), (dataset, str(err.value))
    missing = OmegaConf.create(
        {"dataset": {"name": "bench2drive", "root": "???", "val_clips": "${.root}/v.txt"}}
    )
    with pytest.raises(UsageError, match="for data=bench2drive$"):
        check_data(missing)
    with pytest.raises(UsageError, match=r"^data.batch_size=0: must be a positive integer$"):
        check_data(_data_node({"name": "synthetic", **TINY}, batch_size=0))


def test_loader_defaults_have_one_home():
    defaults = dataclasses.asdict(LoaderConfig())
    assert defaults == {"batch_size": 32, "eval_batch_size": None, "num_workers": 0, "pin_memory": None}
    params = inspect.signature(DrivingDataModule.__init__).parameters
    assert {key: params[key].default for key in defaults} == defaults
