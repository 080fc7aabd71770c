"""``moedrive tau-sweep``: the open-loop figures for tau = 0.0 ... 1.0 from one evaluation pass.

    moedrive tau-sweep experiment=geminus data=synthetic ckpt_path=RUN/checkpoints/last.ckpt \\
        [taus=[0.0,0.5,1.0]] [out_dir=DIR] [device=cpu|cuda|auto] [experts=candidates|all]

Composes the same Hydra config as ``moedrive test`` (any of its overrides apply), loads the checkpoint's weights
(weights-only), runs the test split once and writes ``tau_sweep.json``, ``tau_sweep.md``,
``metrics_vs_tau.png`` and ``utilization_vs_tau.png`` to ``out_dir`` (default
``outputs/tau_sweep/<experiment>_<dataset>/``). See docs/tau_sweep.md.
"""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path
from typing import Any

USAGE = __doc__ or ""

# Keys of this command, not of the Hydra config: stripped from the overrides before composing.
EXTRA_KEYS = ("taus", "out_dir", "device", "experts")


def parse_taus(text: str) -> list[float]:
    """``[0.0,0.5,1.0]``, ``0.0,0.5`` or ``0.3`` -> floats."""
    body = text.strip()
    if body.startswith("[") and body.endswith("]"):
        body = body[1:-1]
    from moedrive.evaluation.tau_sweep import TauSweepError

    try:
        taus = [float(part) for part in body.split(",") if part.strip()]
    except ValueError as exc:
        raise TauSweepError(f"taus={text!r}: expected a list of numbers such as taus=[0.0,0.5,1.0]") from exc
    if not taus:
        raise TauSweepError(f"taus={text!r} names no threshold")
    bad = [t for t in taus if not math.isfinite(t) or t < 0]
    if bad:
        raise TauSweepError(f"taus={text!r}: {bad[0]} is not a threshold (each must be a finite number >= 0)")
    return taus


def split_extra(argv: list[str]) -> tuple[dict[str, str], list[str]]:
    """Separate this command's own ``key=value`` arguments (``+key=`` too) from the Hydra overrides."""
    extra: dict[str, str] = {}
    overrides: list[str] = []
    for arg in argv:
        key, sep, value = arg.partition("=")
        bare = key.lstrip("+")
        if sep and bare in EXTRA_KEYS:
            extra[bare] = value
        else:
            overrides.append(arg)
    return extra, overrides


def compose_config(overrides: list[str]) -> Any:
    """The config ``moedrive test`` would run with these overrides (``command=test``), without the hydra node.

    ``experiment_name`` interpolates Hydra's runtime choices, which only exist inside a Hydra run; it is filled
    in here from the composed choices instead.
    """
    import hydra
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import open_dict

    from moedrive.cli.config_groups import CONFIG_PACKAGE, check_group_overrides, register_parts_with_hydra

    register_parts_with_hydra()
    check_group_overrides(overrides)
    if GlobalHydra.instance().is_initialized():  # e.g. after an in-process `moedrive fit`
        GlobalHydra.instance().clear()
    with warnings.catch_warnings(), hydra.initialize_config_module(CONFIG_PACKAGE, version_base="1.3"):
        # Built-in parts have both a YAML file and a ConfigStore node (register_parts_with_hydra); Hydra warns.
        warnings.filterwarnings("ignore", message=".*validated against ConfigStore schema.*")
        cfg = hydra.compose("config", overrides=[*overrides, "command=test"], return_hydra_config=True)
    with open_dict(cfg):
        cfg.experiment_name = str(cfg.hydra.runtime.choices.get("experiment") or "default")
        del cfg["hydra"]
    return cfg


def _device(choice: str, accelerator: str | None) -> str:
    import re

    import torch

    if not re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", choice):
        from moedrive.evaluation.tau_sweep import TauSweepError

        raise TauSweepError(f"device={choice!r}: expected auto, cpu, cuda, cuda:N or mps")

    if choice == "auto":
        wants_gpu = str(accelerator or "cpu") in ("gpu", "cuda", "auto")
        return "cuda" if wants_gpu and torch.cuda.is_available() else "cpu"
    if choice.startswith("cuda") and not torch.cuda.is_available():
        from moedrive.evaluation.tau_sweep import TauSweepError

        raise TauSweepError(f"device={choice}: CUDA is not available")
    return choice


def _max_batches(limit: Any, num_batches: int) -> int | None:
    """Lightning's ``limit_test_batches``: an int is a count, a float a fraction of the loader."""
    if limit is None:
        return None
    if isinstance(limit, float) and limit <= 1.0:
        return int(num_batches * limit)
    return int(limit)


def run(argv: list[str]) -> dict[str, Path]:
    """Compose, load, collect, sweep, write; returns the written paths (raises on errors)."""
    import lightning as L
    from omegaconf import OmegaConf

    from moedrive.cli.config_groups import ConfigSelectionError
    from moedrive.evaluation.tau_sweep import (
        DEFAULT_TAUS,
        check_threshold_router,
        collect_routing_pass,
        sweep,
        write_sweep,
    )
    from moedrive.training.datamodule import DrivingDataModule
    from moedrive.training.module import MoEDriveModule

    extra, overrides = split_extra(argv)
    taus = parse_taus(extra["taus"]) if "taus" in extra else list(DEFAULT_TAUS)
    _device(extra.get("device", "auto"), None)  # a bad device= is one line now, not after loading the data
    from moedrive.checkpoints import read_checkpoint
    from moedrive.cli.checks import check_command_line, check_config, unquote
    from moedrive.cli.composition import quote_paths
    from moedrive.cli.config_groups import known_groups
    from moedrive.cli.run_config import apply_checkpoint_config, read_checkpoint_record

    overrides = quote_paths(overrides)
    check_command_line("test", overrides, known_groups(), multirun=False)
    cfg = compose_config(overrides)
    ckpt_path = Path(unquote(str(cfg.ckpt_path))).expanduser()
    # the checkpoint's own config is the base; the command line applies on top (as for `moedrive test`)
    cfg = apply_checkpoint_config(cfg, read_checkpoint_record(ckpt_path), overrides, str(ckpt_path))
    from moedrive.models.encoders import pretrained_weights_disabled

    with pretrained_weights_disabled():
        check_config(cfg)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)

    with pretrained_weights_disabled():  # every weight comes from the checkpoint
        module = MoEDriveModule(model=cfg.model, loss=cfg.loss, optimizer=cfg.optimizer)
    check_threshold_router(module.policy.router)  # before reading weights: the clearer error
    checkpoint = read_checkpoint(ckpt_path)  # weights-only, its content hash checked: one line if not
    state = checkpoint.get("state_dict", checkpoint)
    if not isinstance(state, dict):
        raise ConfigSelectionError(f"{str(ckpt_path)!r} holds no state dict")
    module.load_state_dict(state)

    datamodule = DrivingDataModule(**OmegaConf.to_container(cfg.data, resolve=True))
    datamodule.setup("test")
    loader = datamodule.test_dataloader()
    device = _device(extra.get("device", "auto"), cfg.trainer.get("accelerator"))
    max_batches = _max_batches(cfg.trainer.get("limit_test_batches"), len(loader))

    print(
        f"[moedrive] tau-sweep: {cfg.experiment_name} on {cfg.data.dataset.name} test "
        f"({len(datamodule.dataset('test'))} samples), {ckpt_path}, device {device}"
    )
    record = collect_routing_pass(
        module,
        loader,
        device=device,
        progress=True,
        max_batches=max_batches,
        experts=extra.get("experts", "candidates"),
    )
    results = sweep(record, taus, progress=True)
    out_dir = Path(
        extra.get("out_dir")
        or Path("outputs") / "tau_sweep" / f"{cfg.experiment_name}_{cfg.data.dataset.name}"
    )
    title = f"tau sweep: {cfg.experiment_name} on {cfg.data.dataset.name} (test), {ckpt_path}"
    paths = write_sweep(results, out_dir.resolve(), title=title)
    best = min(results.values(), key=lambda m: m["l2_avg"])
    print(
        f"[moedrive] tau-sweep done: {len(results)} thresholds, lowest Avg. L2 {best['l2_avg']:.4f} m at tau={best['tau']:g}"
    )
    for kind, path in paths.items():
        print(f"[moedrive]   {kind}: {path}")
    return paths


def main(argv: list[str]) -> int:
    """Entry point of ``moedrive tau-sweep``; returns the exit status."""
    from hydra.errors import HydraException

    from moedrive.errors import UserError
    from moedrive.evaluation.tau_sweep import TauSweepError
    from moedrive.registry import PluginLoadError, RegistryError
    from moedrive.runs import FileWriteError

    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    try:
        run(list(argv))
    except (UserError, TauSweepError, RegistryError, PluginLoadError, HydraException) as exc:
        print(f"moedrive tau-sweep: error: {exc}", file=sys.stderr)
        return 2
    except FileWriteError as exc:  # a full disk: one line naming the file; the previous file is kept
        print(f"moedrive tau-sweep: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
