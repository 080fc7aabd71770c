"""Is U(x) a good signal? The router's uncertainty against every expert's L2 on the same validation frames.

For each GEMINUS checkpoint the validation clips it was trained with (its own saved data config) are decoded by
*every* expert (``DrivingPolicy.forward(batch, all_experts=True)``), and each frame keeps ``U(x)``
(``routing.uncertainty``, the normalised entropy of the scene router), the L2 of each expert's waypoints against
the expert driver's (mean over the K waypoints, metres), the scene expert the router ranks first, and the
scene expert of the frame's own subset (its label), and the validation clip it comes from. Frames of all seeds
are pooled and binned by U(x) (a description); the rank correlation of U(x) with the scene expert's excess L2 is
given per checkpoint, with a bootstrap over the validation clips (frames of one clip, and five checkpoints
decoding the same frames, are not independent: no pooled iid p-value).

A good signal shows the chosen scene expert's L2 rising with U(x) past the Global Expert's: then the frames the
router is unsure of are the ones where scene experts err, and handing them to the Global Expert (U >= tau) pays.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.study.spearman import N_RESAMPLES, clustered_spearman


def frame_errors(ckpt: str | Path, batch_size: int = 128) -> dict[str, Any]:
    """Per validation frame of one checkpoint: U(x), each expert's L2, the router's top scene expert, the label;
    its data config (``dataset``)."""
    import torch

    from moedrive.data import build_dataset
    from moedrive.inference import load_policy
    from moedrive.types import SCENARIO, WAYPOINTS

    torch.set_num_threads(max(1, torch.get_num_threads()))
    policy, checkpoint = load_policy(ckpt)
    names = list(policy.expert_names)
    if "global" not in names or len(names) < 2:
        raise ValueError(f"{ckpt}: the U(x) analysis needs a Global Expert and scene experts (has {names})")
    dataset_cfg = (checkpoint.get("datamodule_hyper_parameters") or {}).get("dataset")
    if not dataset_cfg:
        raise ValueError(f"{ckpt}: records no data.dataset config to find its validation clips")
    dataset_cfg = dict(dataset_cfg)
    dataset = build_dataset(dataset_cfg, "val")
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    offset = names.index("global") + 1 if names[0] == "global" else 0
    clip_of = getattr(dataset, "_clip", None)  # the validation clip of each sample (bench2drive-format data)
    u_all, l2_all, top_all, label_all = [], [], [], []
    with torch.inference_mode():
        for batch in loader:
            out = policy(batch, all_experts=True)
            if out.routing.uncertainty is None or out.routing.probs is None:
                raise ValueError(f"{ckpt}: its router gives no uncertainty U(x)")
            every = out.all_experts.waypoints.float()  # [E, B, K, 2]
            target = batch[WAYPOINTS].float()[None]  # [1, B, K, 2]
            l2_all.append(torch.linalg.vector_norm(every - target, dim=-1).mean(-1).T.numpy())  # [B, E]
            u_all.append(out.routing.uncertainty.float().numpy())
            top_all.append(out.routing.probs.argmax(-1).numpy() + offset)
            label_all.append(batch[SCENARIO].long().numpy() + offset if SCENARIO in batch else None)
    labels = None if any(x is None for x in label_all) else np.concatenate(label_all)
    n = sum(len(u) for u in u_all)
    clips = np.asarray(clip_of)[:n] if clip_of is not None and len(clip_of) == n else None
    return {
        "experts": names,
        "clip": clips,
        "uncertainty": np.concatenate(u_all),
        "l2": np.concatenate(l2_all),
        "top": np.concatenate(top_all),
        "label": labels,
        "dataset": dataset_cfg,
    }


def u_gap_correlation(frame: dict[str, Any], n_resamples: int = N_RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """Spearman's rho of U(x) with (router's scene expert L2 - Global L2) over one checkpoint's frames, with a
    percentile bootstrap over its validation clips (every frame its own clip when the clips are unknown, and
    the method says so)."""
    l2 = frame["l2"]
    rows = np.arange(len(l2))
    gap = l2[rows, frame["top"]] - l2[:, frame["experts"].index("global")]
    clips = frame.get("clip")
    out = clustered_spearman(
        frame["uncertainty"],
        gap,
        np.arange(len(gap)) if clips is None else clips,
        n_resamples=n_resamples,
        seed=seed,
    )
    if clips is None:
        out["method"] = f"{out.get('method', '')} (clips unknown: frames resampled, too narrow)"
    return out


def bin_errors(
    frames: Sequence[dict[str, Any]], bins: int = 10, n_resamples: int = N_RESAMPLES
) -> dict[str, Any]:
    """Pool per-frame errors of several checkpoints and bin them by U(x) on [0, 1] (normalised entropy); the
    rank correlation per checkpoint (:func:`u_gap_correlation`)."""
    names = frames[0]["experts"]
    if any(f["experts"] != names for f in frames):
        raise ValueError("the checkpoints of a U(x) analysis must have the same experts")
    u = np.concatenate([f["uncertainty"] for f in frames])
    l2 = np.concatenate([f["l2"] for f in frames])
    top = np.concatenate([f["top"] for f in frames])
    labels = None if any(f["label"] is None for f in frames) else np.concatenate([f["label"] for f in frames])
    rows = np.arange(len(u))
    top_l2 = l2[rows, top]
    label_l2 = None if labels is None else l2[rows, labels]
    global_index = names.index("global")
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(u, edges[1:-1]), 0, bins - 1)
    table = []
    for b in range(bins):
        mask = which == b
        n = int(mask.sum())
        entry: dict[str, Any] = {"lo": float(edges[b]), "hi": float(edges[b + 1]), "frames": n}
        if n:
            entry["l2"] = {name: float(l2[mask, i].mean()) for i, name in enumerate(names)}
            entry["l2_router_choice"] = float(top_l2[mask].mean())
            entry["l2_global"] = float(l2[mask, global_index].mean())
            if label_l2 is not None:
                entry["l2_label_expert"] = float(label_l2[mask].mean())
                entry["router_accuracy"] = float((top[mask] == labels[mask]).mean())
            entry["global_better_share"] = float((l2[mask, global_index] < top_l2[mask]).mean())
        table.append(entry)
    per_checkpoint = [u_gap_correlation(f, n_resamples=n_resamples) for f in frames]
    corr = {
        "per_checkpoint": per_checkpoint,
        "median_rho": float(np.nanmedian([c["rho"] for c in per_checkpoint])) if per_checkpoint else None,
        "method": "Spearman rho per checkpoint, percentile bootstrap over its validation clips; no pooled p-value "
        "(the checkpoints decode the same frames, the frames of a clip are not independent)",
    }
    return {
        "experts": names,
        "frames": int(len(u)),
        "checkpoints": len(frames),
        "l2_per_subset": None if labels is None else l2_per_subset(frames),
        "bins": table,
        "spearman_u_vs_gap": corr,
        "mean_l2": {name: float(l2[:, i].mean()) for i, name in enumerate(names)},
        "mean_l2_router_choice": float(top_l2.mean()),
    }


def l2_per_subset(frames: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The open-loop half of the expert x subset matrix: each expert's mean L2 on the validation frames of each
    subset (a frame's subset is its label), per checkpoint and their mean, with the frame counts. An expert
    that is best on its own subset and worse elsewhere has specialised; one that is worse everywhere is starved."""
    names = frames[0]["experts"]
    scene = [n for n in names if n != "global"]
    per_checkpoint: list[dict[str, dict[str, float | None]]] = []
    counts: dict[str, int] = dict.fromkeys(scene, 0)
    for frame in frames:
        table: dict[str, dict[str, float | None]] = {}
        for subset in scene:
            mask = frame["label"] == names.index(subset)
            counts[subset] += int(mask.sum())
            table[subset] = {
                name: float(frame["l2"][mask, i].mean()) if mask.any() else None
                for i, name in enumerate(names)
            }
        per_checkpoint.append(table)

    def mean(values: list[float | None]) -> float | None:
        xs = [v for v in values if v is not None]
        return float(np.mean(xs)) if xs else None

    return {
        "subsets": scene,
        "experts": names,
        "frames": counts,
        "mean": {
            subset: {name: mean([t[subset][name] for t in per_checkpoint]) for name in names}
            for subset in scene
        },
        "per_checkpoint": per_checkpoint,
        "method": "mean L2 over the K waypoints (m) of each expert's decode of every validation frame of the "
        "subset, per checkpoint; the mean over checkpoints (they decode the same frames)",
    }


def training_samples(dataset_cfg: dict[str, Any]) -> dict[str, Any]:
    """The training samples of each subset under a run's data config (its split, its sample cap): what each
    label-dispatched scene expert trained on; the Global Expert (and SingleExpert) trained on ``total``."""
    from moedrive.data import build_dataset
    from moedrive.subsets import SUBSETS

    labels = getattr(build_dataset(dict(dataset_cfg), "train"), "scenario_labels", None)
    if labels is None:
        return {"total": None, "per_subset": None}
    counts = np.bincount(np.asarray(labels, dtype=np.int64), minlength=len(SUBSETS))
    return {"total": int(counts.sum()), "per_subset": {s: int(n) for s, n in zip(SUBSETS, counts)}}


def reliability(
    ckpts: Sequence[str | Path], bins: int = 10, n_resamples: int = N_RESAMPLES
) -> dict[str, Any]:
    """:func:`bin_errors` over the validation frames of every checkpoint in ``ckpts``, with the training samples
    of each subset (:func:`training_samples` of the first one's data config; the study's runs share one)."""
    frames = [frame_errors(c) for c in ckpts]
    out = bin_errors(frames, bins=bins, n_resamples=n_resamples)
    out["training_samples"] = training_samples(frames[0]["dataset"])
    return out
