"""The crossed mixed model of a study's design: mean squares, REML components, Satterthwaite t intervals,
Wilson's interval for rows without variance, Holm (the method: :mod:`moedrive.study.stats`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

CONFIDENCE = 0.95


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
ROUNDING = 1e-20
"""A sum of squares below ``ROUNDING * cells * max|score|^2`` is floating-point residue, not variation: it is 0.
(Scores that differ by scenario type only -- the MultiAbility shares of abilities with 2 and 3 types -- leave
deviations of ~1e-14 from their type means, a ~1e-30 "variance" that would give a zero-width t interval.)"""


def _without_rounding(ss: np.ndarray, data: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """``ss`` with the values at the rounding level of ``data`` (over ``axes``, its cells) set to 0."""
    cells = int(np.prod([data.shape[a] for a in axes]))
    floor = ROUNDING * cells * np.max(np.abs(data), axis=axes) ** 2
    return np.where(ss > floor, ss, 0.0)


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
    ss_seed, ss_route, ss_res = (_without_rounding(ss, d, (-2, -1)) for ss in (ss_seed, ss_route, ss_res))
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

    def clean(ss: np.ndarray) -> np.ndarray:
        return _without_rounding(ss, y, (-3, -2, -1))

    if n_routes > n_types:
        ss = n_var * n_seeds * ((route - route_type[..., codes]) ** 2).sum(axis=-1)
        out["route"] = (clean(ss) / (n_routes - n_types), n_routes - n_types)
        if n_var > 1:
            cell_type = (cell @ onehot) / per_type  # [..., V, T]
            inter = cell - cell_type[..., codes] - route[..., None, :] + route_type[..., None, codes]
            df = (n_var - 1) * (n_routes - n_types)
            out["rv"] = (clean(n_seeds * (inter**2).sum(axis=(-2, -1))) / df, df)
    if n_seeds > 1:
        vs = y.mean(axis=-1)  # [..., V, S]
        v = vs.mean(axis=-1)  # [..., V]
        df = n_var * (n_seeds - 1)
        out["model"] = (clean(n_routes * ((vs - v[..., None]) ** 2).sum(axis=(-2, -1))) / df, df)
        if n_routes > 1:
            res = y - vs[..., None] - cell[..., None, :] + v[..., None, None]
            df = n_var * (n_seeds - 1) * (n_routes - 1)
            out["res"] = (clean((res**2).sum(axis=(-3, -2, -1))) / df, df)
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
