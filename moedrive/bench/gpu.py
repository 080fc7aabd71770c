"""``moedrive bench --device cuda``: absolute training images/s and batch-1 latency on one GPU, paper config.

What it measures (ResNet-34 at 256x900, GEMINUS and SingleExpert, bf16 autocast + channels-last on by default):

- ``gpu-latency``: batch-1 forward latency of each policy (CUDA-synchronised per call), interleaved rounds;
  ratio GEMINUS / SingleExpert (target <= 1.05);
- ``gpu-head``: router + chosen expert (encoders cut out) vs one plain TCP GRU decoder, batch 1;
- ``gpu-train``: training steps (forward, GEMINUS losses, backward, fused Adam) on batches already on the GPU
  (the model bound), ratio GEMINUS / SingleExpert;
- ``gpu-loader``: end to end, loader included, on generated photo-like clips through the frame cache: (a) the
  compact JPEG entries shipped to the GPU and decoded there in one batched ``torchvision.io.decode_jpeg(...,
  device="cuda")`` call, (b) the CPU loader (PIL decode in worker processes), each feeding the same GEMINUS
  training step; the faster one is the figure (target >= 2500 images/s on one H100), and both are shown, with
  the GPU decode alone (the loader's decode bound).

``--compile`` adds ``torch.compile`` of the image encoder as extra cases (kept where it is faster). On a machine
without CUDA the command stops with one line: ``no CUDA device``. The loader's pieces that do not need a GPU live in
:mod:`moedrive.bench.gpu_loader` and are tested on CPU (tests/bench/test_gpu_bench.py); the targets are
:data:`moedrive.bench.suite_table.GPU_TARGETS`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from moedrive.bench.rows import Log, Row


# --- measurements ---------------------------------------------------------------------------------------------
def _sync_timer(device: torch.device) -> Callable[[Callable[[], Any], int], float]:
    def time_it(fn: Callable[[], Any], inner: int) -> float:
        torch.cuda.synchronize(device)
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        torch.cuda.synchronize(device)
        return (time.perf_counter() - start) / inner

    return time_it


def _interleaved(
    cases: dict[str, Callable[[], Any]], rounds: int, inner: int, device: torch.device
) -> dict[str, list[float]]:
    time_it = _sync_timer(device)
    for fn in cases.values():  # warm-up (cuDNN autotune, compile)
        time_it(fn, 2)
    seconds: dict[str, list[float]] = {k: [] for k in cases}
    names = list(cases)
    for r in range(rounds):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            seconds[name].append(time_it(cases[name], inner))
    return seconds


def _ratio(seconds: dict[str, list[float]], case: str, base: str) -> float:
    return statistics.median(a / b for a, b in zip(seconds[case], seconds[base]))


def _modules(args: argparse.Namespace, runtime: dict[str, bool], device: torch.device) -> dict[str, Any]:
    """GEMINUS and SingleExpert in the paper config on ``device`` (``--compile``: compiled copies too)."""
    from moedrive.bench.setups import PAPER, model_configs
    from moedrive.training.module import MoEDriveModule

    def module(name: str, compiled: bool = False) -> MoEDriveModule:
        cfg = model_configs([name], PAPER.encoder)[name]
        torch.manual_seed(args.seed)
        return MoEDriveModule(model=cfg, runtime={**runtime, "compile": compiled}).to(device)

    names = ["single_expert", "geminus"]
    modules = {n: module(n) for n in names}
    if args.compile:
        modules.update({f"{n}+compile": module(n, True) for n in names})
    return modules


def _latency_rows(
    modules: dict[str, Any],
    one: dict[str, Tensor],
    label: str,
    rounds: int,
    inner: int,
    device: torch.device,
    log: Log,
) -> list[Row]:
    """``gpu-latency``: batch-1 forward of each policy vs SingleExpert, CUDA-synchronised per call."""
    for m in modules.values():
        m.eval()
    cases = {n: (lambda p=m.policy: p(one)) for n, m in modules.items()}
    log(f"gpu latency b1: {len(cases)} cases x {rounds} rounds x {inner} calls")
    with torch.inference_mode():
        lat = _interleaved(cases, rounds, inner, device)
    return [
        Row(
            "gpu-latency",
            label,
            1,
            n,
            "single_expert",
            1e3 * statistics.median(lat[n]),
            1e3 * statistics.median(lat["single_expert"]),
            "ms/frame",
            _ratio(lat, n, "single_expert"),
        )
        for n in lat
        if n != "single_expert"
    ]


def _head_row(
    policy: Any, feature: Tensor, one: dict[str, Tensor], rounds: int, inner: int, device: torch.device
) -> Row:
    """``gpu-head``: router + chosen expert (encoders cut out) vs one plain TCP GRU decoder, batch 1."""
    from moedrive.bench.reference import TCPDecoder
    from moedrive.bench.setups import encode_fixed
    from moedrive.types import TARGET_POINT

    gru = TCPDecoder().to(device).eval()
    f1 = feature[:1]
    with encode_fixed(policy, f1), torch.inference_mode():
        head = _interleaved(
            {"gru_decoder": lambda: gru(f1, one[TARGET_POINT]), "geminus": lambda: policy(one)},
            rounds,
            inner * 5,
            device,
        )
    return Row(
        "gpu-head",
        "planner feature",
        1,
        "geminus",
        "gru_decoder",
        1e3 * statistics.median(head["geminus"]),
        1e3 * statistics.median(head["gru_decoder"]),
        "ms/call",
        _ratio(head, "geminus", "gru_decoder"),
    )


def _train_rows(
    modules: dict[str, Any],
    optimizers: dict[str, torch.optim.Optimizer],
    batch: dict[str, Tensor],
    label: str,
    rounds: int,
    inner: int,
    device: torch.device,
    log: Log,
) -> tuple[list[Row], dict[str, list[float]]]:
    """``gpu-train``: training steps on batches already on the GPU (the model bound) vs SingleExpert; the rows
    and each module's seconds per step."""
    from moedrive.bench.setups import train_step

    size = next(iter(batch.values())).shape[0]
    cases = {n: (lambda m=m, o=optimizers[n]: train_step(m, o, batch)) for n, m in modules.items()}
    log(f"gpu train b{size}: {len(cases)} cases x {rounds} rounds x {inner} steps")
    train = _interleaved(cases, rounds, inner, device)
    model_bound = {n: size / statistics.median(s) for n, s in train.items()}
    rows = [
        Row(
            "gpu-train",
            label,
            size,
            n,
            "single_expert",
            model_bound[n],
            model_bound["single_expert"],
            "images/s",
            1.0 / _ratio(train, n, "single_expert"),
            None,
            "batches already on the GPU (model bound)",
        )
        for n in train
        if n != "single_expert"
    ]
    return rows, train


def _generated_dataset(args: argparse.Namespace, tmp: Path, quick: bool, log: Log) -> Any:
    """Textured 900x1600 clips under ``tmp`` with their JPEG frame cache, as the training dataset reads them."""
    from moedrive.bench.setups import PAPER
    from moedrive.bench.textured_clips import write_textured_clips
    from moedrive.data.bench2drive.dataset import Bench2DriveConfig, build_bench2drive_dataset
    from moedrive.data.bench2drive.index import build_index
    from moedrive.subsets import SCENARIO_TYPE_SUBSETS

    size = PAPER.image_size
    root = tmp / "root"
    types = sorted(SCENARIO_TYPE_SUBSETS)
    n_clips, n_frames = (2, 30) if quick else (8, 66)
    clip_names = [f"{types[k % len(types)]}_Town05_Route{3000 + k}_Weather1" for k in range(n_clips)]
    log(f"gpu loader: writing {n_clips} clips x {n_frames - 26} textured 900x1600 JPEGs, building the cache")
    write_textured_clips(root, clip_names, n_frames, (900, 1600), seed=args.seed)
    cache_dir = tmp / "cache"
    cfg = {"root": str(root), "image_size": list(size), "cache_dir": str(cache_dir), "index_workers": 0}
    options = Bench2DriveConfig.from_dict(cfg).scan_options
    build_index(
        root, options=options, workers=args.workers, progress=False, cache_size=size, cache_dir=cache_dir
    )
    return build_bench2drive_dataset(cfg, "train")


def _loaders(dataset: Any, indices: list[int], batch_size: int, workers: int) -> tuple[Any, Any]:
    """The GPU-decoding loader (JPEG bytes shipped) and the CPU loader (PIL decode in the workers), same samples."""
    from torch.utils.data import DataLoader

    from moedrive.bench.gpu_loader import CacheBytesDataset, collate_jpeg

    gpu_loader = DataLoader(
        CacheBytesDataset(dataset),
        batch_size=batch_size,
        sampler=indices,
        num_workers=workers,
        collate_fn=collate_jpeg,
        pin_memory=True,
        persistent_workers=workers > 0,
    )
    cpu_loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=indices,
        num_workers=workers,
        pin_memory=True,
        persistent_workers=workers > 0,
    )
    return gpu_loader, cpu_loader


def _epoch(
    loader: Any,
    to_gpu: Callable[[Any], dict[str, Tensor]],
    step: Callable[[dict[str, Tensor]], None] | None,
    device: torch.device,
) -> float:
    """Images/s of one pass over ``loader``, each batch moved (and decoded) by ``to_gpu`` and, given ``step``,
    trained on; the clock starts once the workers are up and the first batch is in."""
    from moedrive.types import IMAGE

    it = iter(loader)
    first = to_gpu(next(it))  # workers started, first batch in
    if step is not None:
        step(first)
    torch.cuda.synchronize(device)
    start, images = time.perf_counter(), 0
    for b in it:
        g = to_gpu(b)
        if step is not None:
            step(g)
        images += g[IMAGE].shape[0]
    torch.cuda.synchronize(device)
    return images / (time.perf_counter() - start)


def _loader_rows(
    args: argparse.Namespace,
    geminus: Any,
    optimizer: torch.optim.Optimizer,
    best_model: str,
    bound: float,
    train_batch: int,
    label: str,
    device: torch.device,
    log: Log,
) -> tuple[list[Row], dict[str, float]]:
    """``gpu-loader``: end to end, loader included: the GPU-decoding loader and the CPU loader, each feeding the
    same training step, against the model bound; and the GPU-decoding loader against its decode alone."""
    from moedrive.bench.gpu_loader import gpu_batch
    from moedrive.bench.setups import train_step

    quick = bool(args.quick)
    with tempfile.TemporaryDirectory(prefix="moedrive-gpu-bench-") as tmp:
        dataset = _generated_dataset(args, Path(tmp), quick, log)
        n_batches = 4 if quick else args.loader_batches
        indices = [k % len(dataset) for k in range(n_batches * train_batch)]

        gpu_loader, cpu_loader = _loaders(dataset, indices, train_batch, args.workers)

        def step(b: dict[str, Tensor]) -> None:
            train_step(geminus, optimizer, b)

        def cpu_to_gpu(b: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: v.to(device, non_blocking=True) for k, v in b.items()}

        def gpu_to_gpu(b: dict[str, Any]) -> dict[str, Tensor]:
            return gpu_batch(b, device)

        e2e: dict[str, list[float]] = {"gpu decode": [], "cpu decode": [], "gpu decode alone": []}
        for r in range(1 if quick else 3):
            log(f"  gpu loader: round {r + 1}, {n_batches} batches of {train_batch}, {args.workers} workers")
            e2e["gpu decode"].append(_epoch(gpu_loader, gpu_to_gpu, step, device))
            e2e["cpu decode"].append(_epoch(cpu_loader, cpu_to_gpu, step, device))
            e2e["gpu decode alone"].append(_epoch(gpu_loader, gpu_to_gpu, None, device))
    med = {k: statistics.median(v) for k, v in e2e.items()}
    best = max(("gpu decode", "cpu decode"), key=lambda k: med[k])
    rows = [
        Row(
            "gpu-loader",
            label,
            train_batch,
            f"train e2e, {k}",
            "model bound",
            med[k],
            bound,
            "images/s",
            med[k] / bound,
            None,
            f"{best_model}, {args.workers} workers, frame cache jpeg" + (" (chosen)" if k == best else ""),
        )
        for k in ("gpu decode", "cpu decode")
    ]
    rows.append(
        Row(
            "gpu-loader",
            label,
            train_batch,
            "loader",
            "decode_bound",
            med["gpu decode"],
            med["gpu decode alone"],
            "images/s",
            med["gpu decode"] / med["gpu decode alone"],
            None,
            "training loader with GPU decode / the same loader and decode without the training step",
        )
    )
    return rows, {"train_images_per_s": med[best], "train_loader": best}


def run(args: argparse.Namespace, log: Log) -> tuple[list[Row], dict[str, Any]]:
    """Every GPU measurement in turn: latency, head, training (model bound), then end to end with the loader."""
    from moedrive.bench.setups import PAPER, calibrate_router, slice_batch, synthetic_batch

    device = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    runtime = {"bf16": not args.no_bf16, "channels_last": not args.no_channels_last}
    quick = bool(args.quick)
    size = PAPER.image_size
    label = f"paper {size[0]}x{size[1]}"
    train_batch = 16 if quick else args.batch
    info: dict[str, Any] = {"runtime": runtime, "batch": train_batch, "image_size": list(size)}

    log(f"gpu: {torch.cuda.get_device_name(0)}, runtime {runtime}, batch {train_batch}, {size[0]}x{size[1]}")
    batch = {k: v.to(device) for k, v in synthetic_batch(train_batch, size, seed=args.seed).items()}
    modules = _modules(args, runtime, device)
    with torch.no_grad():
        feature = modules["geminus"].policy.eval().encode(batch)[0]
    for m in modules.values():
        calibrate_router(m.policy, feature)

    one = slice_batch(batch, 1)
    rounds, inner = (3, 3) if quick else (30, 10)
    rows = _latency_rows(modules, one, label, rounds, inner, device, log)
    rows.append(_head_row(modules["geminus"].policy, feature, one, rounds, inner, device))

    optimizers = {}
    for n, m in modules.items():
        m.train()
        optimizers[n] = m.configure_optimizers()["optimizer"]
    t_rounds, t_inner = (2, 2) if quick else (7, 5)
    train_rows, train = _train_rows(modules, optimizers, batch, label, t_rounds, t_inner, device, log)
    rows += train_rows
    best_model = min(
        (n for n in modules if n.startswith("geminus")), key=lambda n: statistics.median(train[n])
    )
    bound = train_batch / statistics.median(train[best_model])
    loader_rows, loader_info = _loader_rows(
        args, modules[best_model], optimizers[best_model], best_model, bound, train_batch, label, device, log
    )
    info.update(loader_info)
    return rows + loader_rows, info


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="moedrive bench --device cuda", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--markdown", type=Path)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the image encoder")
    parser.add_argument("--no-bf16", action="store_true", help="fp32 encoder (bf16 autocast is the default)")
    parser.add_argument("--no-channels-last", action="store_true")
    parser.add_argument("--batch", type=int, default=96, help="training batch (paper: 96)")
    parser.add_argument("--workers", type=int, default=8, help="loader workers")
    parser.add_argument("--loader-batches", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args, _ = parser.parse_known_args(argv)
    if not torch.cuda.is_available():
        print("moedrive bench: error: no CUDA device (torch.cuda.is_available() is False)", file=sys.stderr)
        return 2
    from moedrive.bench.formatting import format_markdown, format_table, format_targets
    from moedrive.bench.machine import describe_machine, machine_line
    from moedrive.bench.suite_table import GPU_TARGETS, evaluate_targets

    start = time.perf_counter()

    def log(message: str) -> None:
        print(f"[bench {time.perf_counter() - start:6.1f}s] {message}", flush=True)

    machine = describe_machine()
    machine["clock"] = "wall (CUDA-synchronised)"
    rows, info = run(args, log)
    targets = evaluate_targets(rows, GPU_TARGETS, {"gpu_train_images_per_s": info.get("train_images_per_s")})
    print(f"\nMachine: {machine_line(machine)}\n")
    print(format_table(rows))
    print("\nTargets:")
    print(format_targets(targets, bool(args.quick)))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(format_markdown(rows, targets, machine))
    if args.out:
        report = {
            "machine": machine,
            "info": info,
            "table": [r.to_dict() for r in rows],
            "targets": targets,
            **{k: t["ratio"] for k, t in targets.items()},
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0
