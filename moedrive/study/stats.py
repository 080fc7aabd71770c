"""Statistics of a study: a crossed mixed model of the design, Satterthwaite t intervals, Holm, power.

The data of a study is a score array ``scores[v, s, r]``: the score of the model trained with seed ``s`` of
variant ``v`` on held-out route ``r`` (its Driving Score, or 100 x its success). Every model is driven over the
same routes, and the routes are drawn within fixed scenario types (``strata[r]``, the same number per type).

**The model** (docs/study.md writes it out)::

    y[v,s,r] = mu[v] + type[t(r)] + (variant x type)[v,t(r)] + route[r] + (route x variant)[v,r]
               + model[v,s] + e[v,s,r]

with the variants, the scenario types and their interaction fixed, and four random terms: the route within its
type (``route``), the route x variant interaction, the trained model (the seed, nested in its variant) and the
residual (model x route). Every estimate the study reports is a linear combination ``sum_v w[v] y[v, ., .]``
of the variants' ``[seed, route]`` matrices: a variant mean (``w = e_v``), a pairwise difference
(``e_a - e_b``) or a contrast (``(GEMINUS + ScenarioMoE) / 2 - (SingleExpert + VanillaMoE) / 2``). The combined
matrix ``D = sum_v w[v] y[v]`` follows the same balanced two-way design: a seed term (variance
``sum w^2 sigma_model^2``), a route-within-type term and a residual. Its three mean squares

* ``MS_seed  = R sum_s (D[s.] - D[..])^2 / (S - 1)``                  E = s2_e + R s2_seed
* ``MS_route = S sum_r (D[.r] - D[.t(r)])^2 / (R - T)``              E = s2_e + S s2_route
* ``MS_res   = sum (D - D[s.] - D[.r] + D[..])^2 / ((S-1)(R-1))``     E = s2_e

give the variance components by the method of moments truncated at zero, which for a balanced design equals
the REML estimate whenever it is non-negative (Searle, Casella & McCulloch 1992, ch. 4 and 6; checked against
statsmodels' MixedLM in tests/study/test_stats.py), and the variance of the mean
``Var(D[..]) = s2_seed / S + s2_route / R + s2_e / (S R)``: a linear combination of the mean squares, whose
degrees of freedom are Satterthwaite's (1946). The interval is ``mean +- t(0.975, df) se``, the test of
``mean = 0`` is the t test with those df, and the p-values of the pairs of one metric are Holm-adjusted (1979);
``significant`` is ``p_holm < alpha``.

Rows without variance: a matrix that is constant (a 0% or 100% success row, the privileged expert's 100 DS) has
no variance to estimate; its interval is Wilson's score interval (1927) for ``mean / 100`` with ``n`` = the
routes (a [0, 100]-bounded score of mean ``p`` has at most the Bernoulli variance, and the seeds of one route
count once: conservative), and a combination whose matrix has no variance takes the MOVER interval of its rows'
intervals (Newcombe 1998; Zou & Donner 2008). No interval has zero width.

Everything is written on arrays with leading batch axes (``[..., S, R]``), so that the calibration test can fit
thousands of simulated studies at once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from moedrive.study.mixed_model import (
    CONFIDENCE,
    as_matrix,
    combination,
    fit,
    holm,
    strata_codes,
    t_interval,
    wilson,
)
from moedrive.study.power import ALPHA, _pair_se_df, power_analysis

SCENARIO_ROUTED = {"geminus": 0.5, "scenario_moe": 0.5, "single_expert": -0.5, "vanilla_moe": -0.5}
"""The pre-registered primary contrast: the scenario-routed variants against the other two."""
HEADLINE = {"geminus": 1.0, "single_expert": -1.0}
"""The paper's headline comparison, GEMINUS - SingleExpert."""
PREREGISTERED = {"scenario_routed": SCENARIO_ROUTED, "geminus-single_expert": HEADLINE}
DEFAULT_COMPONENTS = {"model": 4.2, "route": 600.0, "route_x_variant": 60.0, "residual": 220.0}
"""DS^2 components used by ``moedrive study --plan`` without a previous study: the split the first default study
(commit 1e2c4ce, README) implies: variants ~84 DS with 95% intervals ~11 wide, GEMINUS - SingleExpert -5.4 with
an interval ~7.6 wide, at 5 seeds x 100 routes (docs/study.md, "Power")."""


# -- analyse ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Design:
    codes: np.ndarray
    stratified: bool
    bounded: bool  # every score in [0, 100]


def _basis(n_seeds: int, design: _Design) -> str:
    if n_seeds == 1:
        return "route-only: one seed, conditional on these trained models"
    return "mixed model (models x routes" + (" within scenario types" if design.stratified else "") + ")"


def _estimate(
    y: np.ndarray, weights: np.ndarray, design: _Design, rows: Mapping[int, dict], confidence: float
) -> dict[str, Any]:
    """One linear combination of the variants: its fit, t interval and test, with the degenerate fallbacks."""
    from scipy.stats import norm

    n_routes = y.shape[-1]
    f = {k: float(v) for k, v in combination(y, weights, design.codes).items()}
    mean = f["mean"]
    d = np.tensordot(weights, y, axes=(0, 0))  # the combination's own [S, R] matrix
    constant = bool(np.ptp(d) == 0.0)
    used = {int(v): float(w) for v, w in enumerate(weights) if w != 0}
    single = len(used) == 1 and abs(next(iter(used.values()))) == 1.0
    if f["var"] > 0 and np.isfinite(f["df"]) and not (single and constant):
        lo, hi, p = (float(x) for x in t_interval(mean, f["se"], f["df"], confidence))
        method = f"t, Satterthwaite df; {_basis(y.shape[1], design)}"
        se, df = f["se"], f["df"]
    else:
        # no variance of its own: Wilson for a single bounded row, MOVER over the rows otherwise
        w = next(iter(used.values()))
        if single and (design.bounded or -1e-9 <= w * mean <= 100.0 + 1e-9):  # a percentage (the MA mean)
            wl, wh = wilson(min(max(w * mean, 0.0), 100.0), n_routes, confidence)
            lo, hi = (wl, wh) if w > 0 else (-wh, -wl)
            method = f"Wilson score interval, n = {n_routes} routes (a row without variance)"
        else:
            if any(v not in rows for v in used):
                raise ValueError("scores: a constant unbounded row has no interval (no variance to estimate)")
            lower = sum(((w * (rows[v]["mean"] - (rows[v]["lo"] if w > 0 else rows[v]["hi"]))) ** 2)
                        for v, w in used.items())  # fmt: skip
            upper = sum(((w * ((rows[v]["hi"] if w > 0 else rows[v]["lo"]) - rows[v]["mean"])) ** 2)
                        for v, w in used.items())  # fmt: skip
            lo, hi = mean - float(np.sqrt(lower)), mean + float(np.sqrt(upper))
            method = "MOVER from the rows' intervals (no variance to estimate)"
        z = float(norm.ppf(0.5 + confidence / 2))
        se, df = max((hi - lo) / 2, 1e-12) / z, float("inf")
        p = 1.0 if mean == 0 else float(2 * norm.sf(abs(mean) / se))
    if design.bounded:
        span = (0.0, 100.0) if np.all(weights >= 0) and np.isclose(weights.sum(), 1) else (-100.0, 100.0)
        lo, hi = max(lo, span[0]), min(hi, span[1])
    own = fit(d, design.codes)
    return {
        "mean": mean,
        "lo": float(lo),
        "hi": float(hi),
        "se": float(se),
        "df": float(df),
        "p": float(p),
        "method": method,
        "components": {k: float(f[k]) for k in ("model", "route", "route_x_variant", "residual")},
        "own_components": {
            "model": float(own["seed"]),
            "route": float(own["route"]),
            "residual": float(own["residual"]),
        },  # fmt: skip
    }


def _weights(spec: Mapping[str, float], variants: Sequence[str]) -> np.ndarray | None:
    if any(v not in variants for v in spec):
        return None
    w = np.zeros(len(variants))
    for v, x in spec.items():
        w[list(variants).index(v)] = x
    return w


def analyse(
    scores: Any,
    variants: Sequence[str],
    strata: Sequence[Any] | None = None,
    *,
    reference: str | None = None,
    contrasts: Mapping[str, Mapping[str, float]] | None = None,
    alpha: float = ALPHA,
    power: bool = True,
) -> dict[str, Any]:
    """The study's analysis of one metric: ``scores[variant, seed, route]`` (see the module docstring).

    Returns a plain dict:

    * ``variants[v]``: ``mean, lo, hi, se, df, method``, ``components`` (the full model's pooled REML
      components used for it) and ``own_components`` (the variant's own ``[seed, route]`` matrix);
    * ``pairs["a-b"]`` (every pair, later variant first, or each variant against ``reference``): ``mean, lo,
      hi, se, df, p, p_holm, significant, method``; Holm across the pairs;
    * ``contrasts[name]``: the pre-registered ones present among ``variants`` (``scenario_routed``, the
      primary; ``geminus-single_expert``, the headline) or ``contrasts``, Holm-adjusted among themselves;
    * ``components``: the full model's REML components (``model``, ``route``, ``route_x_variant``,
      ``residual``), DS^2 for Driving Scores;
    * ``power`` (2+ seeds and 2+ variants): :func:`power_analysis` at this design;
    * ``design``: seeds, routes, types, whether stratified, the basis of the intervals.
    """
    y = np.asarray(scores, dtype=float)
    if y.ndim != 3 or 0 in y.shape:
        raise ValueError(f"scores: expected a non-empty [variant, seed, route] array, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("scores: holds NaN or infinite values")
    names = list(variants)
    if len(names) != y.shape[0] or len(set(names)) != len(names):
        raise ValueError(f"variants: {y.shape[0]} distinct names needed for the score rows, got {names}")
    n_var, n_seeds, n_routes = y.shape
    if n_routes < 2:
        raise ValueError(f"scores: {n_routes} route; the analysis needs at least 2")
    codes, stratified = strata_codes(strata, n_routes)
    design = _Design(codes, stratified, bool(y.min() >= 0.0 and y.max() <= 100.0))
    rows: dict[int, dict] = {}
    out_variants = {}
    for i, v in enumerate(names):
        rows[i] = _estimate(y, np.eye(n_var)[i], design, rows, 1 - alpha)
        out_variants[v] = rows[i]
    if reference is not None and reference not in names:
        raise ValueError(f"reference {reference!r} is not among the variants {names}")
    keys = [(a, reference) for a in names if a != reference] if reference is not None else pair_keys(names)
    pairs = {}
    for a, b in keys:
        w = np.zeros(n_var)
        w[names.index(a)], w[names.index(b)] = 1.0, -1.0
        pairs[f"{a}-{b}"] = _estimate(y, w, design, rows, 1 - alpha)
    _adjust(pairs, alpha)
    specs = PREREGISTERED if contrasts is None else contrasts
    out_contrasts = {}
    for name, spec in specs.items():
        w = _weights(spec, names)
        if w is not None:
            out_contrasts[name] = {**_estimate(y, w, design, rows, 1 - alpha), "weights": dict(spec)}
    _adjust(out_contrasts, alpha)
    comps = combination(y, np.ones(n_var) / n_var, codes)
    n_types = int(codes.max()) + 1
    result: dict[str, Any] = {
        "variants": out_variants,
        "pairs": pairs,
        "contrasts": out_contrasts,
        "components": {k: float(comps[k]) for k in ("model", "route", "route_x_variant", "residual")},
        "design": {
            "variants": n_var,
            "seeds": n_seeds,
            "routes": n_routes,
            "types": n_types if stratified else None,
            "stratified": bool(stratified),
            "basis": _basis(n_seeds, design),
            "alpha": alpha,
            "multiplicity": "Holm across the pairs of this metric; Holm across the pre-registered contrasts",
        },
    }
    if (
        power
        and n_seeds > 1
        and n_var > 1
        and _pair_se_df(result["components"], n_seeds, n_routes, n_types, n_var)[0] > 0
    ):
        result["power"] = power_analysis(result["components"], n_seeds, n_routes, n_types, n_var=n_var)
    return result


def paired_difference(
    a: Any, b: Any, strata: Sequence[Any] | None = None, confidence: float = CONFIDENCE
) -> dict[str, Any]:
    """``mean(a - b)`` of the *same* trained models at two settings (GEMINUS at two taus): the model effect
    cancels, the difference's own ``[seed, route]`` matrix is fitted (:func:`fit`), t with Satterthwaite df.
    With one seed it is route-only and says so: conditional on that trained model."""
    ma, mb = as_matrix(a, "a"), as_matrix(b, "b")
    if ma.shape != mb.shape:
        raise ValueError(f"paired scores need equal [seeds, routes] shapes, got {ma.shape} and {mb.shape}")
    codes, stratified = strata_codes(strata, ma.shape[1])
    d = ma - mb
    f = {k: float(v) for k, v in fit(d, codes).items()}
    basis = _basis(ma.shape[0], _Design(codes, stratified, False))
    if ma.shape[0] == 1:
        basis = "route-only: one seed, conditional on this trained model"
    if f["var"] > 0 and np.isfinite(f["df"]):
        lo, hi, p = (float(x) for x in t_interval(f["mean"], f["se"], f["df"], confidence))
        method = f"t, Satterthwaite df; paired on the same models and routes; {basis}"
    else:  # no variance to estimate: MOVER of the two rows' Wilson intervals (scores in [0, 100])
        from scipy.stats import norm

        n = ma.shape[1]
        (la, ua), (lb, ub) = wilson(ma.mean(), n, confidence), wilson(mb.mean(), n, confidence)
        m_a, m_b = ma.mean(), mb.mean()
        lo = f["mean"] - float(np.hypot(m_a - la, ub - m_b))
        hi = f["mean"] + float(np.hypot(ua - m_a, m_b - lb))
        se = max((hi - lo) / 2, 1e-12) / float(norm.ppf(0.5 + confidence / 2))
        p = 1.0 if f["mean"] == 0 else float(2 * norm.sf(abs(f["mean"]) / se))
        method = f"MOVER of the two rows' Wilson intervals (no variance to estimate; {basis})"
    return {"mean": f["mean"], "lo": lo, "hi": hi, "se": f["se"], "df": f["df"], "p": p, "method": method,
            "components": {"model": f["seed"], "route": f["route"], "residual": f["residual"]}}  # fmt: skip


def _adjust(entries: dict[str, dict], alpha: float) -> None:
    if not entries:
        return
    adjusted = holm([e["p"] for e in entries.values()])
    for e, ph in zip(entries.values(), adjusted):
        e["p_holm"] = float(ph)
        e["significant"] = bool(ph < alpha)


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
