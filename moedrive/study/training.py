"""The study's training stage: one Hydra multirun over variants x seeds at one epochs budget (the budgets come
from :mod:`moedrive.study.budget`), and which finished runs it reuses.

A run folder that already holds the finished fit of the same settings (:func:`run_is_complete`) is reused; the
rest train in one ``moedrive fit -m`` (:func:`moedrive.pipeline.stages.step_watched`), the run-folder rules
resuming equal configs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from moedrive.pipeline import stages

PROG = "moedrive study"


def fail(message: str) -> SystemExit:
    """A one-line usage error (exit status 2, as argparse's)."""
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return SystemExit(2)


RUNTIME = {"channels_last": True}
"""The study's image-encoder runtime options, in its fits and its closed-loop drives: the channels-last layout
makes a training step ~16% and a lock-step batch's encoder ~19% faster on these CPUs (the same network, float
rounding of its own, tested to match eager fp32: docs/performance.md); moedrive's default keeps it for CUDA."""


def fit_overrides(args: argparse.Namespace, data_dir: Path, epochs: int | None = None) -> list[str]:
    """The overrides every fit job of ``epochs`` epochs shares (the sweep adds ``experiment=`` and ``seed=``);
    ``epochs=None``: the ones every fit of the study shares, whatever its budget."""
    from moedrive.pipeline.recipe import fit_recipe

    budget = []
    if epochs is not None:
        budget = [
            *fit_recipe(epochs),  # the last epoch at a tenth of the learning rate
            # the study reads the final validation only: validating after every epoch cost ~15% of a fit
            f"++trainer.check_val_every_n_epoch={epochs}",
        ]
    return [
        "data=embedded",
        f"data.dataset.root={data_dir}",
        f"data.dataset.max_samples={args.max_samples}",
        *budget,
        "++trainer.num_sanity_val_steps=0",
        "trainer.deterministic=true",
        "trainer.enable_progress_bar=false",
        *(f"runtime.{key}={str(value).lower()}" for key, value in RUNTIME.items()),
        # no loader worker processes: the launcher's jobs already share the cores, and joblib's loky workers
        # cannot start a DataLoader worker (one value for every launcher, so a run resumes under any of them)
        "data.num_workers=0",
        *args.fit_override,
    ]


def find_runs(runs_dir: Path) -> dict[tuple[str, int], Path]:
    """(experiment, seed) -> run folder, for every folder under ``runs_dir`` holding a finished fit."""
    import yaml

    found: dict[tuple[str, int], Path] = {}
    for metrics_file in sorted(runs_dir.glob("*/metrics.json")):
        folder = metrics_file.parent
        try:
            metrics = json.loads(metrics_file.read_text())
            config = yaml.safe_load((folder / "config.yaml").read_text())
        except (OSError, ValueError, yaml.YAMLError):
            continue
        if not (folder / "checkpoints" / "last.ckpt").exists() or metrics.get("command") != "fit":
            continue
        found[(str(metrics.get("experiment")), int(config.get("seed", -1)))] = folder
    return found


_NEUTRAL = ("experiment", "seed", "launcher", "trainer.max_epochs", "trainer.enable_progress_bar")


def _same_overrides(recorded: dict[str, Any], wanted: list[str]) -> bool:
    """The run was trained with exactly the study's fit overrides (other than the swept and neutral keys)."""

    def norm(items: dict[str, Any]) -> dict[str, str]:
        return {
            k.lstrip("+"): str(v).lower()
            for k, v in items.items()
            if k.lstrip("+") not in _NEUTRAL and not k.lstrip("+").startswith("hydra.")
        }

    return norm(recorded) == norm(dict(o.split("=", 1) for o in wanted))


def run_is_complete(folder: Path, args: argparse.Namespace, data_dir: Path, epochs: int) -> bool:
    """A finished fit of this study's settings at ``epochs`` epochs: every epoch done, same data and sample cap."""
    import yaml

    try:
        metrics = json.loads((folder / "metrics.json").read_text())
        config = yaml.safe_load((folder / "config.yaml").read_text())
    except (OSError, ValueError, yaml.YAMLError):
        return False
    dataset = (config.get("data") or {}).get("dataset") or {}
    if not _same_overrides(metrics.get("overrides") or {}, fit_overrides(args, data_dir, epochs)):
        return False
    return (
        int(metrics.get("epoch", -1)) + 1 >= epochs
        and int((config.get("trainer") or {}).get("max_epochs", -1)) == epochs
        and Path(str(dataset.get("root"))).resolve() == data_dir.resolve()
        and dataset.get("max_samples") == args.max_samples
    )


def _finished_since(runs_dir: Path, missing, args, data_dir: Path, epochs: int) -> int:
    found = find_runs(runs_dir) if runs_dir.exists() else {}
    return sum(1 for key in missing if key in found and run_is_complete(found[key], args, data_dir, epochs))


def fit_threads(args: argparse.Namespace) -> int:
    """Torch threads of each fit, under every launcher: ``OMP_NUM_THREADS`` when it is set (e.g. a SLURM
    node's ``cpus_per_task``), else this machine's share of the cores for ``--workers`` jobs at a time."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise fail(f"OMP_NUM_THREADS={value!r}: expected a positive integer (torch threads of each fit)")
        return int(value)
    return max(1, (os.cpu_count() or 1) // args.workers)


def train(
    args: argparse.Namespace,
    data_dir: Path,
    runs_dir: Path,
    variants: list[str],
    seeds: list[int],
    epochs: int,
) -> dict[tuple[str, int], Path]:
    """One Hydra multirun over ``variants`` x ``seeds`` at ``epochs`` epochs into ``runs_dir`` (skipped when every
    run is already complete there)."""
    wanted = [(v, s) for v in variants for s in seeds]
    found = find_runs(runs_dir) if runs_dir.exists() else {}

    def complete(key: tuple[str, int], found: dict[tuple[str, int], Path]) -> bool:
        return key in found and run_is_complete(found[key], args, data_dir, epochs)

    missing = [key for key in wanted if not complete(key, found)]
    if not missing:
        print(
            f"[study] all {len(wanted)} runs of {epochs} epochs are complete in {runs_dir}: reused",
            flush=True,
        )
        return {key: found[key] for key in wanted}
    print(
        f"[study] training {len(missing)} of {len(wanted)} runs at {epochs} epochs (the rest resume or are reused)",
        flush=True,
    )
    # seed=choice(...) is swept even for one seed, so every job's folder is named by its seed: the budget stage and
    # the study train one seed, then others, into the same folder of a budget (moedrive.study.budget)
    launcher: list[str] = []
    if args.launcher == "joblib":
        launcher = ["+launcher=joblib", f"hydra.launcher.n_jobs={args.workers}"]
    elif args.launcher == "slurm":
        launcher = ["+launcher=slurm"]
    # every launcher trains with the same torch threads per fit (sbatch passes the environment on): a fit's
    # figures depend on its intra-op thread count, so the launcher alone must not change the report
    previous_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(fit_threads(args))
    try:
        stages.step_watched(
            PROG,
            [
                "fit", "-m", f"experiment={','.join(variants)}", f"seed=choice({','.join(map(str, seeds))})",
                *fit_overrides(args, data_dir, epochs), f"hydra.sweep.dir={runs_dir}", *launcher,
            ],
            log=runs_dir / "fit.log",
            count_done=lambda: _finished_since(runs_dir, missing, args, data_dir, epochs),
            total=len(missing),
        )  # fmt: skip
    finally:
        if previous_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = previous_threads
    found = find_runs(runs_dir)
    bad = [key for key in wanted if not complete(key, found)]
    if bad:
        names = ", ".join(f"{v} seed {s}" for v, s in bad)
        raise SystemExit(
            f"moedrive study: error: the multirun left no finished run for: {names} (in {runs_dir})"
        )
    return {key: found[key] for key in wanted}
