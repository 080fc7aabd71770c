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

CONFIDENCE = 0.95
ALPHA = 0.05
N_RESAMPLES = 4999
"""Bootstrap replicates of the U(x) rank correlation (over validation clips)."""
POWER = 0.80
SCENARIO_ROUTED = {"geminus": 0.5, "scenario_moe": 0.5, "single_expert": -0.5, "vanilla_moe": -0.5}
"""The pre-registered primary contrast: the scenario-routed variants against the other two."""
HEADLINE = {"geminus": 1.0, "single_expert": -1.0}
"""The paper's headline comparison, GEMINUS - SingleExpert."""
PREREGISTERED = {"scenario_routed": SCENARIO_ROUTED, "geminus-single_expert": HEADLINE}
DEFAULT_COMPONENTS = {"model": 4.2, "route": 600.0, "route_x_variant": 60.0, "residual": 220.0}
"""DS^2 components used by ``moedrive study --plan`` without a previous study: the split the first default study
(commit 1e2c4ce, README) implies: variants ~84 DS with 95% intervals ~11 wide, GEMINUS - SingleExpert -5.4 with
an interval ~7.6 wide, at 5 seeds x 100 routes (docs/study.md, "Power")."""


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


def strata_codes(strata: Sequence[Any] | None, n_routes: int) -> tuple[np.ndarray, bool]:
    """Integer type codes of the routes and whether the design is stratified (a balanced 2+ routes per type).

    ``None``, one type, or a single route per type: unstratified (the route term then holds the type effects).
    Unequal numbers of routes per type are an error (the closed form needs the balanced design).
    """
    if strata is None:
        return np.zeros(n_routes, dtype=np.intp), False
    labels = list(strata)
    if len(labels) != n_routes:
        raise ValueError(f"strata: {len(labels)} scenario types for {n_routes} routes")
    names = sorted(set(map(str, labels)), key=lambda x: [str(v) for v in labels].index(x))
    codes = np.array([names.index(str(x)) for x in labels], dtype=np.intp)
    counts = np.bincount(codes)
    if len(set(counts.tolist())) != 1:
        raise ValueError(
            f"strata: unequal routes per scenario type ({dict(zip(names, counts.tolist()))}); "
            "the study's design is balanced"
        )
    stratified = len(names) > 1 and counts[0] > 1
    return (codes if stratified else np.zeros(n_routes, dtype=np.intp)), stratified


# -- the balanced two-way fit, vectorised over leading axes -----------------------------------------------
def mean_squares(d: np.ndarray, codes: np.ndarray) -> dict[str, np.ndarray]:
    """``MS_seed``, ``MS_route`` (within type), ``MS_res`` and their df of ``d[..., S, R]``."""
    n_seeds, n_routes = d.shape[-2:]
    n_types = int(codes.max()) + 1
    grand = d.mean(axis=(-2, -1), keepdims=True)
    seed_means = d.mean(axis=-1, keepdims=True)
    route_means = d.mean(axis=-2, keepdims=True)  # [..., 1, R]
    onehot = np.eye(n_types)[codes]  # [R, T]
    type_means = (route_means @ onehot) / onehot.sum(axis=0)  # [..., 1, T]
    out: dict[str, np.ndarray] = {}
    out["df_seed"] = np.asarray(n_seeds - 1)
    out["df_route"] = np.asarray(n_routes - n_types)
    out["df_res"] = np.asarray((n_seeds - 1) * (n_routes - 1))
    ss_seed = n_routes * ((seed_means - grand) ** 2).sum(axis=(-2, -1))
    ss_route = n_seeds * ((route_means - type_means[..., codes]) ** 2).sum(axis=(-2, -1))
    ss_res = ((d - seed_means - route_means + grand) ** 2).sum(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        out["ms_seed"] = ss_seed / out["df_seed"] if n_seeds > 1 else np.full(ss_seed.shape, np.nan)
        out["ms_route"] = (
            ss_route / out["df_route"] if n_routes > n_types else np.full(ss_route.shape, np.nan)
        )
        out["ms_res"] = (
            ss_res / out["df_res"] if n_seeds > 1 and n_routes > 1 else np.full(ss_res.shape, np.nan)
        )
    return out


def fit(d: Any, codes: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Mean, variance components, standard error and Satterthwaite df of the mean of ``d[..., S, R]``.

    Returns arrays over the leading axes: ``mean``, ``var`` (of the mean), ``se``, ``df``, and the components
    ``seed`` (the trained model), ``route`` (within type) and ``residual``, truncated at zero. With one seed the
    model term is not estimable: the variance is the routes' alone (conditional on the trained model); with one
    route per type (``codes`` all zero) the route term holds the type effects.
    """
    d = np.asarray(d, dtype=float)
    n_seeds, n_routes = d.shape[-2:]
    codes = np.zeros(n_routes, dtype=np.intp) if codes is None else np.asarray(codes, dtype=np.intp)
    ms = mean_squares(d, codes)
    mean = d.mean(axis=(-2, -1))
    zeros = np.zeros(mean.shape)
    # coefficient c_k of each mean square in S*R*Var(mean); a component truncated at zero drops its MS and
    # hands its share back to the residual (Var = sum_k c_k MS_k)
    if n_seeds > 1 and n_routes > 1:
        keep_seed = ms["ms_seed"] > ms["ms_res"]
        keep_route = (
            ms["ms_route"] > ms["ms_res"] if n_routes > codes.max() + 1 else np.zeros(mean.shape, bool)
        )
        c_seed, c_route = keep_seed.astype(float), keep_route.astype(float)
        c_res = 1.0 - c_seed - c_route
        terms = [(c_seed, ms["ms_seed"], ms["df_seed"]), (c_res, ms["ms_res"], ms["df_res"])]
        if n_routes > codes.max() + 1:
            terms.append((c_route, ms["ms_route"], ms["df_route"]))
        s2_res = ms["ms_res"]
        s2_seed = np.where(keep_seed, (ms["ms_seed"] - s2_res) / n_routes, 0.0)
        s2_route = (
            np.where(keep_route, (np.nan_to_num(ms["ms_route"]) - s2_res) / n_seeds, 0.0)
            if n_routes > codes.max() + 1
            else zeros
        )
    elif n_routes > 1:  # one seed: the routes alone (model x route is not separable from route)
        if n_routes <= codes.max() + 1:
            codes = np.zeros(n_routes, dtype=np.intp)
            ms = mean_squares(d, codes)
        terms = [(np.ones(mean.shape), ms["ms_route"], ms["df_route"])]
        s2_seed, s2_res = zeros, zeros
        s2_route = ms["ms_route"] / n_seeds
    elif n_seeds > 1:  # one route: the seeds alone
        terms = [(np.ones(mean.shape), ms["ms_seed"], ms["df_seed"])]
        s2_seed, s2_route, s2_res = ms["ms_seed"] / n_routes, zeros, zeros
    else:
        terms, s2_seed, s2_route, s2_res = [], zeros, zeros, zeros
    total = sum((c * m for c, m, _ in terms), zeros)
    denom = sum((np.where(c != 0, (c * m) ** 2 / np.maximum(df, 1), 0.0) for c, m, df in terms), zeros)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.maximum(total, 0.0) / (n_seeds * n_routes)
        df = np.where(denom > 0, total**2 / denom, np.nan)
    return {
        "mean": mean,
        "var": var,
        "se": np.sqrt(var),
        "df": df,
        "seed": s2_seed,
        "route": s2_route,
        "residual": s2_res,
    }


def t_interval(mean, se, df, confidence: float = CONFIDENCE):
    """``(lo, hi, p)`` of the t interval and the two-sided t test of ``mean = 0`` (arrays broadcast)."""
    from scipy.stats import t as student

    q = student.ppf(0.5 + confidence / 2, df)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = 2.0 * student.sf(np.abs(mean) / se, df)
    return mean - q * se, mean + q * se, p


def holm(p_values: Any) -> np.ndarray:
    """Holm's step-down adjusted p-values along the last axis (NaN-free input)."""
    p = np.asarray(p_values, dtype=float)
    m = p.shape[-1]
    if m == 0:
        return p.copy()
    order = np.argsort(p, axis=-1)
    ranked = np.take_along_axis(p, order, axis=-1) * (m - np.arange(m))
    ranked = np.minimum(np.maximum.accumulate(ranked, axis=-1), 1.0)
    out = np.empty_like(ranked)
    np.put_along_axis(out, order, ranked, axis=-1)
    return out


def wilson(mean_pct: float, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson's score interval of a percentage ``mean_pct`` out of ``n`` trials, in percent."""
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = min(max(mean_pct / 100.0, 0.0), 1.0)
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # at p = 0 (p = 1) the bound is exactly 0 (1); rounding must not move it past the estimate itself
    lo = 0.0 if p == 0.0 else min(max(0.0, centre - half), p)
    hi = 1.0 if p == 1.0 else max(min(1.0, centre + half), p)
    return 100.0 * lo, 100.0 * hi


# -- the full model: pooled components, vectorised over leading axes --------------------------------------
def design_mean_squares(y: np.ndarray, codes: np.ndarray) -> dict[str, tuple[np.ndarray, int]]:
    """The full model's mean squares of ``y[..., V, S, R]`` and their df (only the estimable ones).

    ``route`` (route within type; E = s2_e + S s2_rv + V S s2_route), ``rv`` (route x variant within type;
    E = s2_e + S s2_rv), ``model`` (trained model within variant; E = s2_e + R s2_model), ``res`` (model x route;
    E = s2_e). With one seed, ``rv`` is the residual (model x route is not separable from route x variant).
    """
    n_var, n_seeds, n_routes = y.shape[-3:]
    n_types = int(codes.max()) + 1
    onehot = np.eye(n_types)[codes]
    per_type = onehot.sum(axis=0)
    cell = y.mean(axis=-2)  # [..., V, R]
    route = cell.mean(axis=-2)  # [..., R]
    route_type = (route @ onehot) / per_type  # [..., T]
    out: dict[str, tuple[np.ndarray, int]] = {}
    if n_routes > n_types:
        ss = n_var * n_seeds * ((route - route_type[..., codes]) ** 2).sum(axis=-1)
        out["route"] = (ss / (n_routes - n_types), n_routes - n_types)
        if n_var > 1:
            cell_type = (cell @ onehot) / per_type  # [..., V, T]
            inter = cell - cell_type[..., codes] - route[..., None, :] + route_type[..., None, codes]
            df = (n_var - 1) * (n_routes - n_types)
            out["rv"] = (n_seeds * (inter**2).sum(axis=(-2, -1)) / df, df)
    if n_seeds > 1:
        vs = y.mean(axis=-1)  # [..., V, S]
        v = vs.mean(axis=-1)  # [..., V]
        df = n_var * (n_seeds - 1)
        out["model"] = (n_routes * ((vs - v[..., None]) ** 2).sum(axis=(-2, -1)) / df, df)
        if n_routes > 1:
            res = y - vs[..., None] - cell[..., None, :] + v[..., None, None]
            df = n_var * (n_seeds - 1) * (n_routes - 1)
            out["res"] = ((res**2).sum(axis=(-3, -2, -1)) / df, df)
    return out


def components_of(ms: Mapping[str, tuple[np.ndarray, int]], n_var: int, n_seeds: int, n_routes: int):
    """Variance components (truncated at zero) as linear combinations of the mean squares.

    Returns ``{component: {ms_name: coefficient array}}`` for ``model``, ``route_x_variant``, ``route``,
    ``residual``; a truncated component has all-zero coefficients (the REML boundary of the balanced design).
    """
    shape = next(iter(ms.values()))[0].shape if ms else ()

    def zero():
        return {}

    def value(combo):
        return sum((c * ms[k][0] for k, c in combo.items()), np.zeros(shape))

    comps: dict[str, dict[str, np.ndarray]] = {}
    comps["residual"] = {"res": np.ones(shape)} if "res" in ms else zero()
    e = comps["residual"]

    def diff_over(name: str, base: dict, scale: float) -> dict:
        combo = {name: np.ones(shape) / scale}
        for k, c in base.items():
            combo[k] = combo.get(k, 0.0) - c / scale
        keep = value(combo) > 0
        return {k: np.where(keep, c, 0.0) for k, c in combo.items()}

    comps["model"] = diff_over("model", e, n_routes) if "model" in ms else zero()
    if "rv" in ms and "res" in ms:
        comps["route_x_variant"] = diff_over("rv", e, n_seeds)
    elif "rv" in ms:  # one seed: rv is the residual of the design
        comps["residual"] = {"rv": np.ones(shape)}
        comps["route_x_variant"] = zero()
    else:
        comps["route_x_variant"] = zero()
    if "route" in ms:
        # E[MS_route] = s2_e + S s2_rv + V S s2_route: subtract the (truncated) lower terms
        base: dict[str, np.ndarray] = {}
        for k, c in comps["residual"].items():
            base[k] = base.get(k, 0.0) + c
        for k, c in comps["route_x_variant"].items():
            base[k] = base.get(k, 0.0) + n_seeds * c
        comps["route"] = diff_over("route", base, n_var * n_seeds)
    else:
        comps["route"] = zero()
    return comps, value


def combination(y: np.ndarray, weights: np.ndarray, codes: np.ndarray) -> dict[str, np.ndarray]:
    """Mean, variance, se and Satterthwaite df of ``sum_v w[v] mean(y[..., v, :, :])`` under the full model.

    ``Var = sum w^2 (s2_model / S + s2_rv / R + s2_e / (S R)) + (sum w)^2 s2_route / R``, each component the
    truncated moment (= REML) estimate, so ``Var = sum_k c_k MS_k`` and ``df = (sum c_k MS_k)^2 / sum (c_k
    MS_k)^2 / df_k`` (Satterthwaite 1946).
    """
    y = np.asarray(y, dtype=float)
    n_var, n_seeds, n_routes = y.shape[-3:]
    ms = design_mean_squares(y, codes)
    comps, value = components_of(ms, n_var, n_seeds, n_routes)
    w = np.asarray(weights, dtype=float)
    a, b = float((w**2).sum()), float(w.sum()) ** 2
    factors = {
        "residual": a / (n_seeds * n_routes),
        "model": a / n_seeds,
        "route_x_variant": a / n_routes,
        "route": b / n_routes,
    }
    shape = y.shape[:-3]
    coef: dict[str, np.ndarray] = {}
    for name, factor in factors.items():
        for k, c in comps[name].items():
            coef[k] = coef.get(k, np.zeros(shape)) + factor * c
    var = sum((coef[k] * ms[k][0] for k in coef), np.zeros(shape))
    denom = sum(((coef[k] * ms[k][0]) ** 2 / ms[k][1] for k in coef), np.zeros(shape))
    with np.errstate(invalid="ignore", divide="ignore"):
        df = np.where(denom > 0, var**2 / denom, np.nan)
    mean = np.tensordot(y.mean(axis=(-2, -1)), w, axes=([-1], [0]))
    out = {"mean": mean, "var": np.maximum(var, 0.0), "se": np.sqrt(np.maximum(var, 0.0)), "df": df}
    for name in factors:
        out[name] = value(comps[name])
    return out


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
        if single and (design.bounded or 0.0 <= w * mean <= 100.0):  # a percentage (the MultiAbility mean)
            wl, wh = wilson(w * mean, n_routes, confidence)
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


# -- power ------------------------------------------------------------------------------------------------
def _pair_se_df(components: Mapping[str, float], n_seeds: int, n_routes: int, n_types: int, n_var: int = 4):
    """Standard error and Satterthwaite df of a pairwise difference under the full model of ``n_var`` variants,
    from the components (their expected mean squares): ``Var = 2 (MS_model + MS_rv - MS_res) / (S R)``."""
    s2m, s2rv, s2e = (max(0.0, float(components[k])) for k in ("model", "route_x_variant", "residual"))
    ms = (s2e + n_routes * s2m, s2e + n_seeds * s2rv, s2e)
    coef = (1.0, 1.0, -1.0)
    dfs = (
        n_var * (n_seeds - 1),
        (n_var - 1) * max(n_routes - n_types, 1),
        n_var * (n_seeds - 1) * (n_routes - 1),
    )
    total = sum(c * m for c, m in zip(coef, ms))
    denom = sum((c * m) ** 2 / d for c, m, d in zip(coef, ms, dfs))
    if total <= 0:
        return 0.0, float("inf")
    return float(np.sqrt(2 * total / (n_seeds * n_routes))), float(total**2 / denom)


def power_of(diff: float, se: float, df: float, alpha: float = ALPHA) -> float:
    """Power of the two-sided t test at level ``alpha`` for a true difference ``diff`` (noncentral t)."""
    from scipy.stats import nct
    from scipy.stats import t as student

    q = student.ppf(1 - alpha / 2, df)
    ncp = abs(diff) / se
    upper = float(nct.sf(q, df, ncp))
    if not np.isfinite(upper):  # far in the tail: scipy's nct may give NaN
        upper = 1.0 if ncp > q else 0.0
    return min(1.0, upper + float(np.nan_to_num(nct.cdf(-q, df, ncp))))


def detectable(se: float, df: float, power: float = POWER, alpha: float = ALPHA) -> float:
    """The smallest true difference the two-sided t test detects with probability ``power``."""
    from scipy.optimize import brentq

    return float(brentq(lambda d: power_of(d, se, df, alpha) - power, 1e-9 * se, 10 * se + 1e-9))


def power_analysis(
    components: Mapping[str, float],
    n_seeds: int,
    n_routes: int,
    n_types: int = 1,
    targets: Sequence[float] = (3.0, 5.0),
    power: float = POWER,
    alpha: float = ALPHA,
    max_seeds: int = 200,
    n_var: int = 4,
) -> dict[str, Any]:
    """The pairwise difference detectable at ``power`` with ``n_seeds`` x ``n_routes``, and the seeds (at these
    routes) each of ``targets`` needs; ``None`` when even ``max_seeds`` do not reach it (the route x variant
    term, which seeds cannot shrink, is too large)."""
    se, df = _pair_se_df(components, n_seeds, n_routes, n_types, n_var)
    seeds_needed: dict[str, int | None] = {}
    for target in targets:

        def enough(s: int, target: float = target) -> bool:
            return power_of(target, *_pair_se_df(components, s, n_routes, n_types, n_var), alpha) >= power

        need = None
        if enough(max_seeds):  # power rises with the seeds: bisect for the fewest
            lo, hi = 1, max_seeds
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (lo, mid) if enough(mid) else (mid, hi)
            need = hi
        seeds_needed[f"{target:g}"] = need
    return {
        "power": power,
        "alpha": alpha,
        "seeds": n_seeds,
        "routes": n_routes,
        "pair_se": se,
        "pair_df": df,
        "detectable_difference": detectable(se, df, power, alpha),
        "seeds_needed": seeds_needed,
        "components": {k: float(components[k]) for k in ("model", "route_x_variant", "residual")},
        "method": "two-sided t test of a pairwise difference, noncentral t with Satterthwaite df from the "
        "expected mean squares of the components",
    }


# -- U(x): a rank correlation with a bootstrap over clips --------------------------------------------------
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
