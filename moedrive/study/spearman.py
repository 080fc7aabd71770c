"""U(x) against the experts' L2: a weighted Spearman rank correlation with a percentile bootstrap over clips."""

from __future__ import annotations

from typing import Any

import numpy as np

from moedrive.study.mixed_model import CONFIDENCE

N_RESAMPLES = 4999
"""Bootstrap replicates of the U(x) rank correlation (over validation clips)."""


def _weighted_ranks(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Average ranks of ``values`` in the multiset where value ``i`` appears ``weights[b, i]`` times (ties of
    equal values share their average rank), for every row ``b`` of ``weights``: ``[B, n]``."""
    order = np.argsort(values, kind="stable")
    uniq, start, inverse = np.unique(values[order], return_index=True, return_inverse=True)
    grouped = np.add.reduceat(weights[:, order], start, axis=1)  # [B, groups], in value order
    rank = np.cumsum(grouped, axis=1) - grouped + (grouped + 1.0) / 2.0
    out = np.empty(weights.shape)
    out[:, order] = rank[:, inverse]
    return out


def _weighted_spearman(x: np.ndarray, y: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Spearman's rho of each multiset (``weights[b, i]`` copies of frame ``i``): Pearson of the average ranks."""
    rx, ry = _weighted_ranks(x, weights), _weighted_ranks(y, weights)
    total = weights.sum(axis=1, keepdims=True)
    mx, my = (weights * rx).sum(1, keepdims=True) / total, (weights * ry).sum(1, keepdims=True) / total
    cov = (weights * (rx - mx) * (ry - my)).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return cov / np.sqrt((weights * (rx - mx) ** 2).sum(1) * (weights * (ry - my) ** 2).sum(1))


def clustered_spearman(
    x: Any,
    y: Any,
    clusters: Any,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
    confidence: float = CONFIDENCE,
) -> dict[str, Any]:
    """Spearman's rho of ``x`` and ``y`` with a percentile bootstrap that resamples whole ``clusters`` (the
    validation clips: frames of one clip are not independent). No p-value: there is no iid sample to give one.

    A resample that draws clip ``c`` ``k`` times holds each of its frames ``k`` times; its rho is computed from
    those multiplicities directly (vectorised, in batches), equal to ``scipy.stats.spearmanr`` of the
    concatenated frames."""
    from scipy.stats import spearmanr

    x, y, clusters = np.asarray(x, float), np.asarray(y, float), np.asarray(clusters)
    rho = float(spearmanr(x, y).statistic) if len(x) > 2 and np.ptp(x) > 0 and np.ptp(y) > 0 else float("nan")
    ids, inverse = np.unique(clusters, return_inverse=True)
    out: dict[str, Any] = {"rho": rho, "lo": None, "hi": None, "clips": int(len(ids)), "frames": int(len(x))}
    if len(ids) < 2 or not np.isfinite(rho):
        out["method"] = "no bootstrap (fewer than 2 clips or no spread)"
        return out
    rng = np.random.default_rng(seed)
    reps = []
    for start in range(0, n_resamples, 256):
        size = min(256, n_resamples - start)
        counts = rng.multinomial(len(ids), np.full(len(ids), 1.0 / len(ids)), size=size)  # [b, clips]
        reps.append(_weighted_spearman(x, y, counts[:, inverse].astype(float)))
    values = np.concatenate(reps)
    values = values[np.isfinite(values)]
    lo, hi = np.quantile(values, [(1 - confidence) / 2, (1 + confidence) / 2])
    out.update(lo=float(lo), hi=float(hi), method=f"percentile bootstrap over {len(ids)} validation clips")
    return out


# -- small helpers the report uses ------------------------------------------------------------------------
