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
without CUDA the command stops with one line: ``no CUDA device``. The pieces that do not need a GPU
(:class:`CacheBytesDataset`, :func:`collate_jpeg`, :func:`decode_jpeg_batch` with ``device="cpu"``) are tested on
CPU (tests/bench/test_gpu_bench.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

JPEG = "image_jpeg"
"""Sample key of a compact frame (``uint8 [n]`` JPEG bytes); in a batch, the batch's JPEGs back to back."""
JPEG_LENGTHS = "image_jpeg_lengths"
"""Batch key: ``int64 [B]`` byte length of each JPEG in ``JPEG`` (one tensor, so one shared-memory segment per
batch crosses from a loader worker instead of one per sample)."""


# --- the GPU-decoding loader (CPU-testable) ---------------------------------------------------------------------
class CacheBytesDataset(torch.utils.data.Dataset):
    """A :class:`~moedrive.data.bench2drive.dataset.Bench2DriveDataset` with a JPEG frame cache, whose samples
    carry the cache entry's checked bytes (``JPEG``) instead of the decoded ``image``."""

    def __init__(self, dataset: Any) -> None:
        cache = getattr(dataset, "_cache", None)
        if cache is None or cache.format != "jpeg":
            raise ValueError("CacheBytesDataset needs a dataset reading a jpeg frame cache")
        self.dataset = dataset
        self.cache = cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        return self.__getitems__([k])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Tensor]]:
        from moedrive.types import IMAGE

        data = self.dataset
        load = data.load_image
        data.load_image = lambda k, out=None: out  # numeric fields only: the frame ships compressed
        try:
            samples = data.__getitems__(indices)
        finally:
            del data.load_image
            assert data.load_image == load
        for k, sample in zip(indices, samples):
            del sample[IMAGE]
            n = len(data)
            k = int(k) + n if int(k) < 0 else int(k)
            raw = self.cache.read_bytes(int(data._clip[k]), int(data._cache_row[k]))
            sample[JPEG] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
        return samples


def collate_jpeg(samples: list[dict[str, Tensor]]) -> dict[str, Any]:
    """Default collate for the numeric fields; the JPEGs (of different lengths) concatenated, with their lengths."""
    from torch.utils.data import default_collate

    jpegs = [s.pop(JPEG) for s in samples]
    batch = default_collate(samples)
    batch[JPEG] = torch.cat(jpegs)
    batch[JPEG_LENGTHS] = torch.tensor([t.numel() for t in jpegs], dtype=torch.int64)
    return batch


def split_jpegs(batch: dict[str, Any]) -> list[Tensor]:
    """The batch's JPEG byte tensors (views of ``batch[JPEG]``)."""
    return list(torch.split(batch[JPEG], batch[JPEG_LENGTHS].tolist()))


def decode_jpeg_batch(jpegs: list[Tensor], device: str | torch.device) -> Tensor:
    """``uint8 [B, 3, H, W]`` on ``device`` from a list of JPEG byte tensors: one batched nvJPEG call on CUDA,
    libjpeg-turbo on CPU."""
    from torchvision.io import ImageReadMode, decode_jpeg

    images = decode_jpeg(jpegs, mode=ImageReadMode.RGB, device=device)
    return torch.stack(images)


def gpu_batch(batch: dict[str, Any], device: torch.device) -> dict[str, Tensor]:
    """A ``collate_jpeg`` batch on ``device`` with ``image`` decoded there."""
    from moedrive.types import IMAGE

    out = {k: v.to(device, non_blocking=True) for k, v in batch.items() if k not in (JPEG, JPEG_LENGTHS)}
    out[IMAGE] = decode_jpeg_batch(split_jpegs(batch), device)
    return out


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


def run(args: argparse.Namespace, log: Callable[[str], None]) -> tuple[list[Any], dict[str, Any]]:
    from torch.utils.data import DataLoader

    from moedrive.bench.data import write_textured_clips
    from moedrive.bench.models import PAPER, calibrate_router, model_configs, slice_batch, synthetic_batch
    from moedrive.bench.reference import TCPDecoder
    from moedrive.bench.suites import Row, _encode_fixed
    from moedrive.data.bench2drive.dataset import Bench2DriveConfig, build_bench2drive_dataset
    from moedrive.data.bench2drive.index import build_index
    from moedrive.models.losses import compute_losses
    from moedrive.scenarios import SCENARIO_TYPE_SUBSETS
    from moedrive.training.module import MoEDriveModule
    from moedrive.types import IMAGE, TARGET_POINT

    device = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    runtime = {"bf16": not args.no_bf16, "channels_last": not args.no_channels_last}
    quick = bool(args.quick)
    size = PAPER.image_size
    train_batch = 16 if quick else args.batch
    rows: list[Row] = []
    info: dict[str, Any] = {"runtime": runtime, "batch": train_batch, "image_size": list(size)}

    def module(name: str, compiled: bool = False) -> MoEDriveModule:
        cfg = model_configs([name], PAPER.encoder)[name]
        torch.manual_seed(args.seed)
        return MoEDriveModule(model=cfg, runtime={**runtime, "compile": compiled}).to(device)

    log(f"gpu: {torch.cuda.get_device_name(0)}, runtime {runtime}, batch {train_batch}, {size[0]}x{size[1]}")
    batch = {k: v.to(device) for k, v in synthetic_batch(train_batch, size, seed=args.seed).items()}
    names = ["single_expert", "geminus"]
    modules = {n: module(n) for n in names}
    if args.compile:
        modules.update({f"{n}+compile": module(n, True) for n in names})
    with torch.no_grad():
        feature = modules["geminus"].policy.eval().encode(batch)[0]
    for m in modules.values():
        calibrate_router(m.policy, feature)

    # batch-1 latency
    one = slice_batch(batch, 1)
    for m in modules.values():
        m.eval()
    cases = {n: (lambda p=m.policy: p(one)) for n, m in modules.items()}
    rounds, inner = (3, 3) if quick else (30, 10)
    log(f"gpu latency b1: {len(cases)} cases x {rounds} rounds x {inner} calls")
    with torch.inference_mode():
        lat = _interleaved(cases, rounds, inner, device)
    for n in lat:
        if n != "single_expert":
            rows.append(
                Row(
                    "gpu-latency",
                    f"paper {size[0]}x{size[1]}",
                    1,
                    n,
                    "single_expert",
                    1e3 * statistics.median(lat[n]),
                    1e3 * statistics.median(lat["single_expert"]),
                    "ms/frame",
                    _ratio(lat, n, "single_expert"),
                )
            )

    # head vs one GRU decoder, batch 1
    gru = TCPDecoder().to(device).eval()
    policy = modules["geminus"].policy
    f1 = feature[:1]
    with _encode_fixed(policy, f1), torch.inference_mode():
        head = _interleaved(
            {"gru_decoder": lambda: gru(f1, one[TARGET_POINT]), "geminus": lambda: policy(one)},
            rounds,
            inner * 5,
            device,
        )
    rows.append(
        Row(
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
    )

    # training steps on batches already on the GPU (the model bound)
    optimizers = {}
    for n, m in modules.items():
        m.train()
        optimizers[n] = m.configure_optimizers()["optimizer"]

    def step(m: MoEDriveModule, opt: torch.optim.Optimizer, b: dict[str, Tensor]) -> None:
        out = m.policy(b)
        loss = compute_losses(out, b, m.policy.router, m.loss_weights)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    cases = {n: (lambda m=m, o=optimizers[n]: step(m, o, batch)) for n, m in modules.items()}
    t_rounds, t_inner = (2, 2) if quick else (7, 5)
    log(f"gpu train b{train_batch}: {len(cases)} cases x {t_rounds} rounds x {t_inner} steps")
    train = _interleaved(cases, t_rounds, t_inner, device)
    model_bound = {n: train_batch / statistics.median(s) for n, s in train.items()}
    for n in train:
        if n != "single_expert":
            rows.append(
                Row(
                    "gpu-train",
                    f"paper {size[0]}x{size[1]}",
                    train_batch,
                    n,
                    "single_expert",
                    model_bound[n],
                    model_bound["single_expert"],
                    "images/s",
                    1.0 / _ratio(train, n, "single_expert"),
                    None,
                    "batches already on the GPU (model bound)",
                )
            )
    best_model = min(
        (n for n in modules if n.startswith("geminus")), key=lambda n: statistics.median(train[n])
    )
    geminus, opt = modules[best_model], optimizers[best_model]

    # end to end: loader included
    with tempfile.TemporaryDirectory(prefix="moedrive-gpu-bench-") as tmp:
        root = Path(tmp) / "root"
        types = sorted(SCENARIO_TYPE_SUBSETS)
        n_clips, n_frames = (2, 30) if quick else (8, 66)
        clip_names = [f"{types[k % len(types)]}_Town05_Route{3000 + k}_Weather1" for k in range(n_clips)]
        log(
            f"gpu loader: writing {n_clips} clips x {n_frames - 26} textured 900x1600 JPEGs, building the cache"
        )
        write_textured_clips(root, clip_names, n_frames, (900, 1600), seed=args.seed)
        cache_dir = Path(tmp) / "cache"
        cfg = {"root": str(root), "image_size": list(size), "cache_dir": str(cache_dir), "index_workers": 0}
        options = Bench2DriveConfig.from_dict(cfg).scan_options
        build_index(
            root, options=options, workers=args.workers, progress=False, cache_size=size, cache_dir=cache_dir
        )
        dataset = build_bench2drive_dataset(cfg, "train")
        n_batches = 4 if quick else args.loader_batches
        indices = [k % len(dataset) for k in range(n_batches * train_batch)]

        def epoch(loader: DataLoader, to_gpu: Callable[[Any], dict[str, Tensor]], train_step: bool) -> float:
            it = iter(loader)
            first = to_gpu(next(it))  # workers started, first batch in
            if train_step:
                step(geminus, opt, first)
            torch.cuda.synchronize(device)
            start, images = time.perf_counter(), 0
            for b in it:
                g = to_gpu(b)
                if train_step:
                    step(geminus, opt, g)
                images += g[IMAGE].shape[0]
            torch.cuda.synchronize(device)
            return images / (time.perf_counter() - start)

        gpu_loader = DataLoader(
            CacheBytesDataset(dataset),
            batch_size=train_batch,
            sampler=indices,
            num_workers=args.workers,
            collate_fn=collate_jpeg,
            pin_memory=True,
            persistent_workers=args.workers > 0,
        )
        cpu_loader = DataLoader(
            dataset,
            batch_size=train_batch,
            sampler=indices,
            num_workers=args.workers,
            pin_memory=True,
            persistent_workers=args.workers > 0,
        )

        def cpu_to_gpu(b: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: v.to(device, non_blocking=True) for k, v in b.items()}

        def gpu_to_gpu(b: dict[str, Any]) -> dict[str, Tensor]:
            return gpu_batch(b, device)

        e2e: dict[str, list[float]] = {"gpu decode": [], "cpu decode": [], "gpu decode alone": []}
        for r in range(1 if quick else 3):
            log(f"  gpu loader: round {r + 1}, {n_batches} batches of {train_batch}, {args.workers} workers")
            e2e["gpu decode"].append(epoch(gpu_loader, gpu_to_gpu, True))
            e2e["cpu decode"].append(epoch(cpu_loader, cpu_to_gpu, True))
            e2e["gpu decode alone"].append(epoch(gpu_loader, gpu_to_gpu, False))
        med = {k: statistics.median(v) for k, v in e2e.items()}
        bound = model_bound[best_model]
        best = max(("gpu decode", "cpu decode"), key=lambda k: med[k])
        for k in ("gpu decode", "cpu decode"):
            rows.append(
                Row(
                    "gpu-loader",
                    f"paper {size[0]}x{size[1]}",
                    train_batch,
                    f"train e2e, {k}",
                    "model bound",
                    med[k],
                    bound,
                    "images/s",
                    med[k] / bound,
                    None,
                    f"{best_model}, {args.workers} workers, frame cache jpeg"
                    + (" (chosen)" if k == best else ""),
                )
            )
        rows.append(
            Row(
                "gpu-loader",
                f"paper {size[0]}x{size[1]}",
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
        info["train_images_per_s"] = med[best]
        info["train_loader"] = best
    return rows, info


GPU_TARGETS: dict[str, tuple[str, str, str, float, str]] = {
    "gpu_train_images_per_s": (
        "gpu-loader",
        "",
        ">=",
        2500.0,
        "paper-config training images/s, loader included",
    ),
    "gpu_geminus_vs_single_latency_b1": (
        "gpu-latency",
        "geminus",
        "<=",
        1.05,
        "GEMINUS / SingleExpert, batch 1",
    ),
    "gpu_head_vs_gru_latency_b1": ("gpu-head", "geminus", "<=", 1.5, "head / one GRU decoder, batch 1"),
    "gpu_geminus_vs_single_train_throughput": ("gpu-train", "geminus", ">=", 0.85, "GEMINUS / Single, train"),
    "gpu_loader_vs_decode_bound": ("gpu-loader", "loader", ">=", 0.85, "loader+step / loader+decode alone"),
}


def evaluate(rows: list[Any], info: dict[str, Any]) -> dict[str, dict[str, Any]]:
    targets = {}
    for key, (suite, case, op, bound, title) in GPU_TARGETS.items():
        if key == "gpu_train_images_per_s":
            value = info.get("train_images_per_s")
        else:
            row = next((r for r in rows if r.suite == suite and r.case == case), None)
            value = None if row is None else float(row.ratio)
        ok = None if value is None else (value >= bound if op == ">=" else value <= bound)
        targets[key] = {"ratio": value, "target": f"{op} {bound}", "pass": ok, "title": title}
    return targets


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
    from moedrive.bench.cli import format_markdown, format_table, format_targets
    from moedrive.bench.machine import describe_machine, machine_line

    start = time.perf_counter()

    def log(message: str) -> None:
        print(f"[bench {time.perf_counter() - start:6.1f}s] {message}", flush=True)

    machine = describe_machine()
    machine["clock"] = "wall (CUDA-synchronised)"
    rows, info = run(args, log)
    targets = evaluate(rows, info)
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
