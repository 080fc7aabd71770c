"""The power of a study design: the standard error of a pairwise DS difference from variance components, the
smallest difference detected, and the seeds a difference needs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

ALPHA = 0.05
POWER = 0.80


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
