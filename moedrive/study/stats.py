"""Statistics of a study: intervals over seeds and routes, paired comparisons, with ``scipy.stats``.

The unit of a study is a **score matrix** ``M[s, r]``: the score of the model trained with seed ``s`` on held-out
route ``r`` (Driving Score of the route, or 100 x its success). Every variant is driven over the same routes with
the same seeds, so two variants' matrices are paired cell by cell.

* **Interval of a mean** (:func:`mean_interval`): a *two-way (crossed) bootstrap*. Seeds and routes are two
  crossed random factors (every seed meets every route), and both vary from one study to the next: a new study
  would train new seeds and could draw new routes. Each bootstrap replicate resamples the seeds with replacement
  *and*, independently, the routes with replacement, and takes the mean of the selected sub-matrix
  ``M[seeds*, routes*]``. This is Owen's "pigeonhole" bootstrap for crossed designs (Owen 2007, Ann. Appl. Stat.);
  resampling the routes alone would ignore seed variation, which issue 13 measured to be the larger part.
  It runs in :func:`scipy.stats.bootstrap` by handing it the seed indices and the route indices as two
  independent samples (``paired=False``: scipy resamples each sample on its own) and a statistic that indexes
  the matrix; the interval is the bias-corrected and accelerated one (BCa, scipy's default), falling back to the
  percentile interval where BCa is undefined (a bootstrap distribution with no spread). With one seed only the
  routes are resampled (the interval then says nothing about seeds, and the report says so).
* **Paired difference** (:func:`paired_comparison`): the same two-way bootstrap on ``M_a - M_b`` (identical seeds
  and routes), and a **paired permutation test** (:func:`scipy.stats.permutation_test`,
  ``permutation_type="samples"``: the two variants' labels are swapped at random within pairs) whose pairs are
  the routes, each route's score averaged over the seeds. The test's null is "the two variants' trained models
  score alike on a route", conditional on the trained seeds; the interval also carries seed variation. A
  difference is called **significant** only when both agree: ``p < alpha`` and the interval excludes zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CONFIDENCE = 0.95
N_RESAMPLES = 4999
"""Bootstrap replicates and random permutations (scipy's default 9999 halved: the intervals move < 0.1 point)."""


@dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval."""

    mean: float
    lo: float
    hi: float
    method: str = ""

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi}

    @property
    def width(self) -> float:
        return self.hi - self.lo

    def excludes(self, value: float = 0.0) -> bool:
        return not (self.lo <= value <= self.hi)


def as_matrix(scores: Any, name: str = "scores") -> np.ndarray:
    """A ``[seeds, routes]`` float matrix (a 1-D sequence is one seed); NaN or empty is an error naming ``name``."""
    matrix = np.asarray(scores, dtype=float)
    if matrix.ndim == 1:
        matrix = matrix[None, :]
    if matrix.ndim != 2 or matrix.size == 0:
        raise ValueError(f"{name}: expected a non-empty [seeds, routes] matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name}: holds NaN or infinite scores")
    return matrix


def _matrix_mean(matrix: np.ndarray):
    def statistic(seed_idx, route_idx, axis=-1):
        # seed_idx [..., S*], route_idx [..., R*] (scipy adds a leading batch axis when vectorized)
        seed_idx = np.asarray(seed_idx, dtype=np.intp)
        route_idx = np.asarray(route_idx, dtype=np.intp)
        return matrix[seed_idx[..., :, None], route_idx[..., None, :]].mean(axis=(-2, -1))

    return statistic


def _route_mean(matrix: np.ndarray):
    def statistic(route_idx, axis=-1):
        # matrix[:, idx] is [S, ..., R*]: move the seed axis next to the routes and average both
        selected = matrix[:, np.asarray(route_idx, dtype=np.intp)]
        return np.moveaxis(selected, 0, -2).mean(axis=(-2, -1))

    return statistic


def mean_interval(
    scores: Any,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
    method: str = "BCa",
) -> Interval:
    """Mean of a ``[seeds, routes]`` score matrix with its two-way bootstrap interval (see the module docstring).

    A matrix with one route has no route variation to resample and one seed no seed variation; a single cell
    (or a constant matrix) gives the degenerate interval ``[mean, mean]``.
    """
    from scipy.stats import bootstrap

    matrix = as_matrix(scores)
    n_seeds, n_routes = matrix.shape
    mean = float(matrix.mean())
    if np.ptp(matrix) == 0.0 or matrix.size == 1:
        return Interval(mean, mean, mean, "degenerate")
    seeds = np.arange(n_seeds)
    routes = np.arange(n_routes)
    if n_seeds > 1 and n_routes > 1:
        data: tuple = (seeds, routes)
        statistic = _matrix_mean(matrix)
        label = "two-way bootstrap (seeds x routes)"
    elif n_routes > 1:
        data = (routes,)
        statistic = _route_mean(matrix)
        label = "bootstrap over routes (one seed)"
    else:
        data = (seeds,)
        column = matrix[:, 0]

        def statistic(seed_idx, axis=-1):
            return column[np.asarray(seed_idx, dtype=np.intp)].mean(axis=-1)

        label = "bootstrap over seeds (one route)"
    kwargs = dict(
        confidence_level=confidence,
        n_resamples=n_resamples,
        vectorized=True,
        paired=False,
        batch=500,
        rng=np.random.default_rng(seed),
    )
    lo = hi = float("nan")
    used = method
    for used in (method, "percentile") if method != "percentile" else ("percentile",):
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = bootstrap(data, statistic, method=used, **kwargs)
        lo, hi = float(result.confidence_interval.low), float(result.confidence_interval.high)
        if np.isfinite(lo) and np.isfinite(hi):
            break
    return Interval(mean, min(lo, mean), max(hi, mean), f"{label}, {used}")


def paired_p_value(
    a: Any, b: Any, n_resamples: int = N_RESAMPLES, seed: int = 0, alternative: str = "two-sided"
) -> float:
    """Paired permutation test of ``mean(a) == mean(b)``: routes are the pairs (scores averaged over seeds).

    Identical per-route means give ``p = 1``.
    """
    from scipy.stats import permutation_test

    ma, mb = as_matrix(a, "a"), as_matrix(b, "b")
    if ma.shape != mb.shape:
        raise ValueError(f"paired scores need equal [seeds, routes] shapes, got {ma.shape} and {mb.shape}")
    x, y = ma.mean(axis=0), mb.mean(axis=0)
    if np.allclose(x, y):
        return 1.0

    def statistic(u, v, axis=-1):
        return np.mean(u - v, axis=axis)

    result = permutation_test(
        (x, y),
        statistic,
        permutation_type="samples",
        vectorized=True,
        n_resamples=n_resamples,
        alternative=alternative,
        rng=np.random.default_rng(seed),
    )
    return float(result.pvalue)


@dataclass(frozen=True)
class PairedComparison:
    diff: Interval
    p_value: float
    significant: bool

    def as_dict(self) -> dict[str, Any]:
        return {"diff": self.diff.as_dict(), "p_value": self.p_value, "significant": self.significant}


def paired_comparison(
    a: Any, b: Any, alpha: float = 0.05, n_resamples: int = N_RESAMPLES, seed: int = 0
) -> PairedComparison:
    """``a - b`` on identical seeds and routes: its two-way bootstrap interval and the paired test's p-value.

    Significant when ``p < alpha`` and the ``1 - alpha`` interval excludes zero.
    """
    ma, mb = as_matrix(a, "a"), as_matrix(b, "b")
    if ma.shape != mb.shape:
        raise ValueError(f"paired scores need equal [seeds, routes] shapes, got {ma.shape} and {mb.shape}")
    diff = mean_interval(ma - mb, confidence=1.0 - alpha, n_resamples=n_resamples, seed=seed)
    p = paired_p_value(ma, mb, n_resamples=n_resamples, seed=seed)
    return PairedComparison(diff, p, bool(p < alpha and diff.excludes(0.0)))


def seed_spread(scores: Any) -> dict[str, float]:
    """Per-seed means of a score matrix: their mean, sample standard deviation and range (how much seeds move it)."""
    per_seed = as_matrix(scores).mean(axis=1)
    std = float(per_seed.std(ddof=1)) if per_seed.size > 1 else 0.0
    return {
        "per_seed": [float(v) for v in per_seed],
        "std": std,
        "min": float(per_seed.min()),
        "max": float(per_seed.max()),
    }


def pair_keys(variants: Sequence[str]) -> list[tuple[str, str]]:
    """Every unordered pair once, later variants first (``geminus-single_expert`` for the paper order)."""
    order = list(variants)
    return [(order[j], order[i]) for i in range(len(order)) for j in range(i + 1, len(order))]


def model_label(variant: str, seed: int | None = None, tau: float | None = None) -> str:
    """The key of one driven model in the study's results: ``geminus,seed=1[,tau=0.5]``."""
    label = variant if seed is None else f"{variant},seed={seed}"
    return label if tau is None else f"{label},tau={tau:g}"
