"""The study's report: Table III with intervals, the pairwise table, the tau curve, the paper side by side.

:func:`build_report` turns the closed-loop records of every (variant, seed) model into per-route score matrices
and hands them to :mod:`moedrive.study.stats`; every overall figure is also recomputed from the same records with
:func:`moedrive.evaluation.b2d_score.score_results` (the Bench2Drive scorer) and the two must agree, so the
intervals describe exactly the numbers the scorer reports. :func:`write` writes ``report.json``, ``report.md`` and
the plots.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.evaluation.b2d_score import score_results
from moedrive.evaluation.report import VARIANT_TITLES, closed_loop_utilization, plot_utilization_per_ability
from moedrive.evaluation.score import closed_loop_score, route_abilities
from moedrive.runs import write_json
from moedrive.scenarios import SUBSET_TITLES, SUBSETS
from moedrive.study import stats
from moedrive.types import HORIZONS

PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "geminus": {"driving_score": 65.39, "success_rate": 37.73, "multi_ability_mean": 37.77},
    "scenario_moe": {"driving_score": 62.38, "success_rate": 32.27, "multi_ability_mean": 34.46},
    "vanilla_moe": {"driving_score": 59.23, "success_rate": 29.09, "multi_ability_mean": 32.05},
    "single_expert": {"driving_score": 60.73, "success_rate": 30.91, "multi_ability_mean": 31.63},
}
"""The paper's Table III (ablation on Bench2Drive, 220 routes, one training run each)."""
PAPER_GEMINUS_ABILITIES = {
    "merging": 11.11, "overtaking": 37.50, "emergency_brake": 55.00, "give_way": 40.00, "traffic_sign": 45.26,
}  # fmt: skip
"""The paper's Table II row of GEMINUS (Bench2Drive ability success rates, %)."""
PAPER_FIG5 = (
    "Fig. 5 (DS against tau = 0.0 ... 1.0, step 0.1): the figure's values are not in the paper's text; it states "
    "that DS first rises then falls with tau, with its optimum at tau = 0.5 (DS 65.39)."
)
PAPER_ORDER = ("geminus", "scenario_moe", "single_expert", "vanilla_moe")
"""The paper's Driving Score ordering of the four ablations, best first."""


class StudyError(RuntimeError):
    """Inconsistent study results (a scorer disagreement, a missing route): the study stops, exit non-zero."""


# -- score matrices -------------------------------------------------------------------------------------------
def route_scores(records: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Per-route vectors of one model: ``ds`` (score_composed), ``success`` (0 / 100), ``ma`` (its share of the
    MultiAbility mean), the route shares of :func:`moedrive.evaluation.score.closed_loop_score`: their means over
    the routes are the model's DS, SR and MultiAbility mean."""
    shares = closed_loop_score(records, None, "embedded")["route_shares"]
    return {key: np.array(shares[key], dtype=float) for key in ("ds", "success", "ma")}


def ability_mask(records: Sequence[Mapping[str, Any]], ability: str) -> np.ndarray:
    return np.array([ability in route_abilities(r["scenario_name"], "embedded") for r in records])


def _check_scores(label: str, records: Sequence[Mapping[str, Any]], scores: Mapping[str, np.ndarray]) -> dict:
    data = {"_checkpoint": {"records": list(records), "progress": [len(records), len(records)]}}
    official = score_results(data, len(records), abilities="embedded", source=label)
    for key, vec in (("driving_score", scores["ds"]), ("success_rate", scores["success"])):
        if not math.isclose(official[key], float(vec.mean()), abs_tol=1e-6):
            raise StudyError(
                f"{label}: {key} {vec.mean()} from the records but {official[key]} from score_results"
            )
    return official


def model_matrices(
    records: Mapping[str, Sequence[Mapping[str, Any]]], labels: Sequence[str]
) -> tuple[dict[str, np.ndarray], list[dict], list[Mapping[str, Any]]]:
    """``{"ds", "success", "ma"}`` -> ``[seeds, routes]`` matrices of the models ``labels`` (one per seed)."""
    rows: dict[str, list[np.ndarray]] = {"ds": [], "success": [], "ma": []}
    official = []
    first = records[labels[0]]
    for label in labels:
        recs = records[label]
        if [r["route_id"] for r in recs] != [r["route_id"] for r in first]:
            raise StudyError(
                f"{label}: driven over other routes than {labels[0]}; a paired study needs the same"
            )
        scores = route_scores(recs)
        official.append(_check_scores(label, recs, scores))
        for key in rows:
            rows[key].append(scores[key])
    return {k: np.vstack(v) for k, v in rows.items()}, official, first


METRICS = {"ds": "driving_score", "success": "success_rate", "ma": "multi_ability_mean"}


def _interval(entry: Mapping[str, Any]) -> dict[str, Any]:
    """The fields of one analysed estimate the report keeps (mean, interval, df, method, components)."""
    keep = ("mean", "lo", "hi", "se", "df", "method", "components", "own_components")
    return {k: entry[k] for k in keep if k in entry}


def _stack(matrices: Mapping[str, Mapping[str, np.ndarray]], variants: Sequence[str], key: str) -> np.ndarray:
    return np.stack([matrices[v][key] for v in variants])


def analyse_metrics(
    matrices: Mapping[str, Mapping[str, np.ndarray]],
    variants: Sequence[str],
    route_records: Sequence[Mapping[str, Any]],
) -> dict[str, Any]:
    """:func:`stats.analyse` of DS, SR and the MultiAbility mean over ``variants``, and per ability of SR (each
    variant against SingleExpert when it is one of them)."""
    strata = [r["scenario_name"] for r in route_records]
    out: dict[str, Any] = {
        name: stats.analyse(_stack(matrices, variants, key), variants, strata)
        for key, name in METRICS.items()
    }
    reference = "single_expert" if "single_expert" in variants and len(variants) > 1 else None
    out["abilities"] = {}
    for ability in SUBSETS:
        mask = ability_mask(route_records, ability)
        if mask.any():
            y = _stack(matrices, variants, "success")[:, :, mask]
            out["abilities"][ability] = stats.analyse(
                y,
                variants,
                [s for s, m in zip(strata, mask) if m],
                reference=reference,
                contrasts={},
                power=False,
            )
        else:
            out["abilities"][ability] = None
    return out


def summarize(analysis: Mapping[str, Any], variant: str, matrices: Mapping[str, np.ndarray]) -> dict:
    """One variant's row: DS, SR, MultiAbility mean and each ability's SR with their intervals; seed spread."""
    ds, success = matrices["ds"], matrices["success"]
    out: dict[str, Any] = {name: _interval(analysis[name]["variants"][variant]) for name in METRICS.values()}
    out["abilities"] = {
        a: None if entry is None else _interval(entry["variants"][variant])
        for a, entry in analysis["abilities"].items()
    }
    out.update(
        seeds=int(ds.shape[0]),
        routes=int(ds.shape[1]),
        seed_spread={"driving_score": stats.seed_spread(ds), "success_rate": stats.seed_spread(success)},
    )
    return out


def _pair_entry(ds: Mapping[str, Any], sr: Mapping[str, Any]) -> dict[str, Any]:
    """A pair of report.json: the DS test at the top level (mean, lo, hi, df, p, p_holm, significant, method),
    the SR one under ``success_rate``, and the keys of earlier reports (``ds_diff``, ``p_value``, ...)."""
    keep = ("mean", "lo", "hi", "se", "df", "p", "p_holm", "significant", "method", "components")
    return {
        **{k: ds[k] for k in keep},
        "success_rate": {k: sr[k] for k in keep},
        "ds_diff": {k: ds[k] for k in ("mean", "lo", "hi")},
        "p_value": ds["p"],
        "ds_diff_width": ds["hi"] - ds["lo"],
        "sr_diff": {k: sr[k] for k in ("mean", "lo", "hi")},
        "sr_p_value": sr["p"],
        "sr_p_holm": sr["p_holm"],
        "sr_significant": sr["significant"],
    }


def tau_point(
    matrix: Mapping[str, np.ndarray],
    trained: Mapping[str, np.ndarray],
    route_records: Sequence[Mapping[str, Any]],
    is_trained: bool,
) -> dict[str, Any]:
    """One tau: GEMINUS's DS / SR there (:func:`stats.analyse` of that row) and the paired difference against
    the trained tau on the same routes and seeds (:func:`stats.paired_difference`)."""
    strata = [r["scenario_name"] for r in route_records]
    point: dict[str, Any] = {}
    for key, name in (("ds", "driving_score"), ("success", "success_rate")):
        row = stats.analyse(matrix[key][None], ["geminus"], strata, contrasts={}, power=False)
        point[name] = _interval(row["variants"]["geminus"])
        if not is_trained:
            point[f"{name}_vs_trained"] = stats.paired_difference(matrix[key], trained[key], strata)
    return point


# -- open loop ------------------------------------------------------------------------------------------------
def _mean_std(values: Sequence[float | None]) -> dict[str, float | None]:
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return {
        "mean": float(np.mean(xs)) if xs else None,
        "std": float(np.std(xs, ddof=1)) if len(xs) > 1 else None,
        "n": len(xs),
    }


def open_loop_summary(open_loop: Mapping[str, Mapping[str, Any]], variant: str, seeds: Sequence[int]) -> dict:
    """Tables I / IV / V figures of one variant, mean and sample standard deviation over its seeds."""
    runs = [open_loop[f"{variant},seed={s}"] for s in seeds]
    out: dict[str, Any] = {
        "l2_avg": _mean_std([m.get("l2_avg") for m in runs]),
        "l2": {h: _mean_std([(m.get("l2") or {}).get(h) for m in runs]) for h in HORIZONS},
        "router_accuracy": _mean_std([m.get("router_accuracy") for m in runs]),
        "router_accuracy_per_subset": {},
        "expert_utilization": {},
        "expert_utilization_per_subset": {},
    }
    for subset in SUBSETS:
        vals = [(m.get("router_accuracy_per_subset") or {}).get(subset) for m in runs]
        if any(v is not None for v in vals):
            out["router_accuracy_per_subset"][subset] = _mean_std(vals)
    experts = sorted({e for m in runs for e in (m.get("expert_utilization") or {})})
    for e in experts:
        out["expert_utilization"][e] = _mean_std(
            [(m.get("expert_utilization") or {}).get(e, 0.0) for m in runs]
        )
    for subset in SUBSETS:
        per = [(m.get("expert_utilization_per_subset") or {}).get(subset) or {} for m in runs]
        if any(per):
            out["expert_utilization_per_subset"][subset] = {
                e: _mean_std([p.get(e, 0.0) for p in per]) for e in experts
            }
    return out


# -- the report -----------------------------------------------------------------------------------------------
def ordering_statement(
    variants: Mapping[str, Mapping[str, Any]], pairs: Mapping[str, Mapping[str, Any]]
) -> dict:
    """Is the paper's DS ordering reproduced? The measured order and each of the paper's adjacent claims."""
    present = [v for v in PAPER_ORDER if v in variants]
    measured = sorted(present, key=lambda v: -variants[v]["driving_score"]["mean"])
    claims = []
    for better, worse in zip(present, present[1:]):
        key = f"{better}-{worse}" if f"{better}-{worse}" in pairs else f"{worse}-{better}"
        pair = pairs[key]
        sign = 1.0 if key.startswith(f"{better}-") else -1.0
        diff = sign * pair["ds_diff"]["mean"]
        verdict = (
            "reproduced (significant after Holm)" if pair["significant"] and diff > 0
            else "reversed (significant after Holm)" if pair["significant"] and diff < 0
            else "not resolved (not significant after Holm)"
        )  # fmt: skip
        claims.append(
            {
                "claim": f"{better} > {worse}",
                "ds_diff": diff,
                "p_value": pair["p"],
                "p_holm": pair["p_holm"],
                "verdict": verdict,
            }
        )
    reproduced = measured == present
    return {
        "paper": present,
        "measured": measured,
        "same_order": reproduced,
        "claims": claims,
        "text": (
            f"The paper's Driving Score ordering {' > '.join(present)} is "
            f"{'reproduced in the means' if reproduced else 'NOT reproduced'}: measured {' > '.join(measured)}; "
            + "; ".join(f"{c['claim']}: {c['verdict']}" for c in claims)
            + "."
        ),
    }


def _holm_tau(curve: list[dict[str, Any]]) -> None:
    """Holm across the tau points' differences from the trained tau (one family per metric)."""
    for name in ("driving_score", "success_rate"):
        entries = [p[f"{name}_vs_trained"] for p in curve if f"{name}_vs_trained" in p]
        if entries:
            for e, ph in zip(entries, stats.holm([e["p"] for e in entries])):
                e["p_holm"] = float(ph)
                e["significant"] = bool(ph < stats.ALPHA)


def build_report(
    *,
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    routes: Sequence[Any],
    runs: Mapping[str, str],
    open_loop: Mapping[str, Mapping[str, Any]],
    variants: Sequence[str],
    seeds: Sequence[int],
    taus: Sequence[float],
    tau_seeds: Sequence[int] | None = None,
    taus_default: Mapping[int, float],
    uncertainty: Mapping[str, Any] | None,
    settings: Mapping[str, Any],
) -> dict[str, Any]:
    """Everything ``report.json`` holds (see docs/study.md for the keys)."""
    from moedrive.study.stats import model_label

    matrices, scorer, route_records = {}, {}, None
    for v in variants:
        m, official, first = model_matrices(records, [model_label(v, s) for s in seeds])
        route_records = route_records or first
        matrices[v] = m
        scorer[v] = {
            "driving_score_per_seed": [o["driving_score"] for o in official],
            "success_rate_per_seed": [o["success_rate"] for o in official],
        }
    analysis = analyse_metrics(matrices, variants, route_records)
    summary = {v: {**summarize(analysis, v, matrices[v]), "scorer": scorer[v]} for v in variants}
    references = {}
    for label in ("expert", "zero_policy"):
        if label in records:
            m, _, first = model_matrices(records, [label])
            references[label] = summarize(analyse_metrics({label: m}, [label], first), label, m)
    ds_an, sr_an = analysis["driving_score"], analysis["success_rate"]
    pairs = {key: _pair_entry(ds_an["pairs"][key], sr_an["pairs"][key]) for key in ds_an["pairs"]}
    contrasts = {
        name: {**_pair_entry(entry, sr_an["contrasts"][name]), "weights": entry["weights"]}
        for name, entry in ds_an["contrasts"].items()
    }
    abilities = {
        a: None
        if entry is None
        else {
            "routes": int(entry["design"]["routes"]),
            "pairs": {
                k: {x: p[x] for x in ("mean", "lo", "hi", "df", "p", "p_holm", "significant", "method")}
                for k, p in entry["pairs"].items()
            },
        }
        for a, entry in analysis["abilities"].items()
    }
    tau_curve = []
    tau_seeds = list(seeds if tau_seeds is None else tau_seeds)
    if "geminus" in variants:
        default = sorted(set(taus_default.values()))
        points = sorted({*taus, *default})
        trained_labels = [model_label("geminus", s) for s in tau_seeds]
        trained, _, _ = model_matrices(records, trained_labels)
        for tau in points:
            labels = [
                model_label("geminus", s) if math.isclose(tau, taus_default.get(s, float("nan")))
                else model_label("geminus", s, tau)
                for s in tau_seeds
            ]  # fmt: skip
            m, _, first = model_matrices(records, labels)
            is_trained = labels == trained_labels
            tau_curve.append(
                {
                    "tau": tau,
                    "default": any(math.isclose(tau, d) for d in default),
                    "seeds": len(tau_seeds),
                    **tau_point(m, trained, first, is_trained),
                }
            )
        _holm_tau(tau_curve)
    utilization = None
    if "geminus" in variants:
        pooled = [r for s in seeds for r in records[model_label("geminus", s)]]
        utilization = closed_loop_utilization(pooled)
    report = {
        "variants": summary,
        "references": references,
        "pairs": pairs,
        "contrasts": contrasts,
        "abilities": abilities,
        "components": {name: analysis[name]["components"] for name in METRICS.values()},
        "design": ds_an["design"],
        "power": ds_an.get("power"),
        "tau_curve": tau_curve,
        "open_loop": {v: open_loop_summary(open_loop, v, seeds) for v in variants},
        "closed_loop_utilization": utilization,
        "uncertainty": uncertainty,
        "paper": {
            "table_iii": {v: PAPER_TABLE_III[v] for v in variants if v in PAPER_TABLE_III},
            "geminus_abilities": PAPER_GEMINUS_ABILITIES,
            "fig5": PAPER_FIG5,
        },
        "ordering": ordering_statement(summary, pairs),
        "method": {
            "model": "y = variant + type + variant x type + route(type) + route x variant + model(variant) + "
            "residual; variants, types and their interaction fixed; the four variance components by REML (the "
            "closed form of the balanced design, truncated at zero)",
            "interval": "95% t interval with Satterthwaite degrees of freedom (Wilson score interval for a row at "
            "0% or 100%); route-only, conditional on the trained model, where there is one seed",
            "paired_test": "t test of the model's contrast with its Satterthwaite df, two-sided",
            "multiplicity": "Holm across the pairs of each metric (p_holm); Holm across the two pre-registered "
            "contrasts; per ability, Holm across the comparisons with SingleExpert",
            "significant": "p_holm < 0.05",
            "primary": "scenario_routed = (GEMINUS + ScenarioMoE) / 2 - (SingleExpert + VanillaMoE) / 2, fixed "
            "before the data (issue 17), then the headline GEMINUS - SingleExpert",
        },
        "runs": dict(runs),
        "route_ids": [r.route_id for r in routes],
        "settings": dict(settings),
    }
    return report


# -- plots ----------------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _err(entry: Mapping[str, float]) -> tuple[float, float]:
    # error-bar lengths; an interval holds its estimate (stats.wilson), the clip only guards matplotlib
    return max(0.0, entry["mean"] - entry["lo"]), max(0.0, entry["hi"] - entry["mean"])


def plot_variants(report: Mapping[str, Any], path: Path) -> None:
    """DS and SR per variant with their 95% intervals (and the two reference policies)."""
    plt = _pyplot()
    rows = {**report["references"], **report["variants"]}
    names = list(rows)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(names)), 3.4), dpi=120)
    for offset, key, label in (
        (-0.18, "driving_score", "Driving Score"),
        (0.18, "success_rate", "Success Rate (%)"),
    ):
        means = [rows[n][key]["mean"] for n in names]
        errs = np.array([_err(rows[n][key]) for n in names]).T
        ax.bar(x + offset, means, width=0.36, yerr=errs, capsize=3, label=label)
    ax.set_xticks(x, [VARIANT_TITLES.get(n, n).split(" (")[0] for n in names], rotation=15, fontsize=7)
    ax.set_ylim(0, 105)
    ax.set_ylabel("score (95% CI)")
    ax.set_title("Closed loop per variant: mean over seeds and routes")
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_tau(curve: Sequence[Mapping[str, Any]], path: Path) -> None:
    """GEMINUS DS / SR against tau with 95% intervals (the paper's Fig. 5 with error bars)."""
    plt = _pyplot()
    taus = [p["tau"] for p in curve]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for key, style, label in (
        ("driving_score", "o-", "Driving Score"),
        ("success_rate", "s--", "Success Rate (%)"),
    ):
        means = [p[key]["mean"] for p in curve]
        errs = np.array([_err(p[key]) for p in curve]).T
        ax.errorbar(taus, means, yerr=errs, fmt=style, capsize=3, label=label)
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("score (95% CI)")
    ax.set_ylim(0, 105)
    ax.set_title("GEMINUS closed loop vs tau")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_uncertainty(analysis: Mapping[str, Any], path: Path) -> None:
    """Reliability-style plot: mean L2 of each expert per U(x) bin, and the frame count per bin."""
    plt = _pyplot()
    bins = [b for b in analysis["bins"] if b["frames"]]
    centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(6, 4.6), dpi=120, sharex=True, height_ratios=[3, 1])
    for name in analysis["experts"]:
        if name != "global":
            ax.plot(centres, [b["l2"][name] for b in bins], ":.", lw=1, alpha=0.7, label=name)
    ax.plot(centres, [b["l2_global"] for b in bins], "k-o", lw=2, label="Global Expert")
    ax.plot(centres, [b["l2_router_choice"] for b in bins], "r-s", lw=2, label="router's scene expert")
    if bins and "l2_label_expert" in bins[0]:
        ax.plot(centres, [b["l2_label_expert"] for b in bins], "b--^", lw=1.5, label="label's scene expert")
    ax.set_ylabel("mean L2 (m)")
    ax.set_title("Is U(x) a good signal? Expert L2 per U(x) bin (validation frames)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    ax2.bar(centres, [b["frames"] for b in bins], width=0.8 / max(len(analysis["bins"]), 1))
    ax2.set_xlabel("router uncertainty U(x)")
    ax2.set_ylabel("frames")
    ax2.set_xlim(0, 1)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- markdown -------------------------------------------------------------------------------------------------
def ci(entry: Mapping[str, float] | None, digits: int = 1) -> str:
    if entry is None:
        return "-"
    return f"{entry['mean']:.{digits}f} [{entry['lo']:.{digits}f}, {entry['hi']:.{digits}f}]"


def _num(value: float | None, digits: int = 3, scale: float = 1.0) -> str:
    return "-" if value is None else f"{scale * value:.{digits}f}"


def table_iii(report: Mapping[str, Any]) -> str:
    head = ["Method", "Seeds", "Routes", "Driving Score", "Success Rate (%)", "MultiAbility Mean (%)"]
    head += [SUBSET_TITLES[s] for s in SUBSETS]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, row in {**report["references"], **report["variants"]}.items():
        cells = [VARIANT_TITLES.get(name, name), str(row["seeds"]), str(row["routes"])]
        cells += [ci(row["driving_score"]), ci(row["success_rate"]), ci(row["multi_ability_mean"])]
        cells += [ci(row["abilities"].get(s), 0) for s in SUBSETS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _short(name: str) -> str:
    return VARIANT_TITLES.get(name, name).split(" (")[0]


def _pair_title(key: str) -> str:
    a, b = key.split("-", 1)
    return f"{_short(a)} - {_short(b)}"


def _p(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.4f}" if value >= 1e-4 else f"{value:.1e}"


def _test_cells(entry: Mapping[str, Any]) -> str:
    sig = "**yes**" if entry["significant"] else "no"
    return f"{ci(entry)} | {entry['df']:.1f} | {_p(entry['p'])} | {_p(entry['p_holm'])} | {sig}"


def pairs_table(report: Mapping[str, Any]) -> str:
    lines = [
        "| A - B | DS diff [95% CI] | df | p (DS) | p Holm | significant | SR diff [95% CI] | df | p (SR) | p Holm "
        "| significant |",
        "|---|---:|---:|---:|---:|:---:|---:|---:|---:|---:|:---:|",
    ]
    for key, p in report["pairs"].items():
        lines.append(f"| {_pair_title(key)} | {_test_cells(p)} | {_test_cells(p['success_rate'])} |")
    return "\n".join(lines)


CONTRAST_TITLES = {
    "scenario_routed": "(GEMINUS + ScenarioMoE) / 2 - (SingleExpert + VanillaMoE) / 2 (primary)",
    "geminus-single_expert": "GEMINUS - SingleExpert (the paper's headline)",
}


def contrasts_table(report: Mapping[str, Any]) -> str:
    lines = [
        "| contrast | DS [95% CI] | df | p | p Holm | significant | SR [95% CI] | df | p | p Holm | significant |",
        "|---|---:|---:|---:|---:|:---:|---:|---:|---:|---:|:---:|",
    ]
    for name, c in report["contrasts"].items():
        lines.append(
            f"| {CONTRAST_TITLES.get(name, name)} | {_test_cells(c)} | {_test_cells(c['success_rate'])} |"
        )
    return "\n".join(lines)


def components_text(report: Mapping[str, Any]) -> str:
    c = report["components"]["driving_score"]
    d = report["design"]
    return (
        f"Variance components of the Driving Score (REML, DS^2): trained model (seed) {c['model']:.1f}, route "
        f"within its scenario type {c['route']:.1f}, route x variant {c['route_x_variant']:.1f}, residual "
        f"{c['residual']:.1f}; {d['seeds']} seeds x {d['routes']} routes"
        + (f" in {d['types']} scenario types" if d.get("types") else "")
        + f". Basis: {d['basis']}."
    )


def power_text(power: Mapping[str, Any] | None) -> str:
    if not power:
        return "No power analysis (it needs 2+ seeds and 2+ variants)."
    need = power["seeds_needed"]

    def seeds(x: str) -> str:
        return (
            "more than 200 seeds (the route x variant term caps it)"
            if need[x] is None
            else f"{need[x]} seeds"
        )

    return (
        f"With {power['seeds']} seeds x {power['routes']} routes a pairwise DS difference has standard error "
        f"{power['pair_se']:.2f} ({power['pair_df']:.1f} df): the smallest difference detected with "
        f"{100 * power['power']:.0f}% power (two-sided {100 * power['alpha']:.0f}%) is "
        f"**{power['detectable_difference']:.1f} DS**. At {power['routes']} routes a 3 DS difference needs "
        f"{seeds('3')}, a 5 DS difference {seeds('5')}."
    )


def abilities_table(report: Mapping[str, Any]) -> str:
    """Each ability's success per variant with its interval, and the Holm-adjusted test against SingleExpert."""
    names = list(report["variants"])
    lines = [
        "| Ability | routes | " + " | ".join(_short(v) for v in names) + " |",
        "|---|---:|" + "---:|" * len(names),
    ]
    for ability in SUBSETS:
        entry = (report.get("abilities") or {}).get(ability)
        if entry is None:
            continue
        cells = []
        for v in names:
            cell = ci(report["variants"][v]["abilities"][ability], 0)
            pair = entry["pairs"].get(f"{v}-single_expert")
            if pair is not None:
                cell += f" (p Holm {_p(pair['p_holm'])}{', **sig.**' if pair['significant'] else ''})"
            cells.append(cell)
        lines.append(f"| {SUBSET_TITLES[ability]} | {entry['routes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table(report: Mapping[str, Any]) -> str:
    lines = [
        "| Method | paper DS | measured DS [95% CI] | paper SR | measured SR | paper MultiAbility | measured MultiAbility |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for v, paper in report["paper"]["table_iii"].items():
        row = report["variants"][v]
        lines.append(
            f"| {VARIANT_TITLES.get(v, v)} | {paper['driving_score']:.2f} | {ci(row['driving_score'])} | "
            f"{paper['success_rate']:.2f} | {ci(row['success_rate'])} | {paper['multi_ability_mean']:.2f} | "
            f"{ci(row['multi_ability_mean'])} |"
        )
    if "geminus" in report["variants"]:
        g = report["variants"]["geminus"]["abilities"]
        lines += [
            "",
            "| GEMINUS ability | paper (Table II, Bench2Drive) | measured (embedded) [95% CI] |",
            "|---|---:|---:|",
        ]
        lines += [
            f"| {SUBSET_TITLES[s]} | {report['paper']['geminus_abilities'][s]:.2f} | {ci(g.get(s))} |"
            for s in SUBSETS
        ]
    return "\n".join(lines)


def tau_table(report: Mapping[str, Any]) -> str:
    lines = [
        "| tau | Seeds | Driving Score [95% CI] | DS - trained tau [95% CI] | p Holm | Success Rate [95% CI] "
        "| SR - trained tau [95% CI] | p Holm |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for p in report["tau_curve"]:
        mark = " (trained default)" if p["default"] else ""
        cells = []
        for name in ("driving_score", "success_rate"):
            diff = p.get(f"{name}_vs_trained")
            cells.append(ci(p[name]))
            cells.append("-" if diff is None else ci(diff))
            cells.append("-" if diff is None else _p(diff.get("p_holm")))
        lines.append(f"| {p['tau']:g}{mark} | {p.get('seeds', '-')} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def open_loop_tables(report: Mapping[str, Any]) -> str:
    def ms(entry: Mapping[str, Any], scale: float = 1.0, digits: int = 3) -> str:
        if entry["mean"] is None:
            return "-"
        std = "" if entry["std"] is None else f" ± {scale * entry['std']:.{digits}f}"
        return f"{scale * entry['mean']:.{digits}f}{std}"

    lines = [
        "| Method | Avg. L2 (m) | " + " | ".join(f"L2 {h} s" for h in HORIZONS) + " | Router accuracy (%) |",
        "|---|" + "---:|" * (len(HORIZONS) + 2),
    ]
    for v, m in report["open_loop"].items():
        cells = [ms(m["l2_avg"]), *(ms(m["l2"][h]) for h in HORIZONS), ms(m["router_accuracy"], 100, 1)]
        lines.append(f"| {VARIANT_TITLES.get(v, v)} | " + " | ".join(cells) + " |")
    g = report["open_loop"].get("geminus")
    if g:
        lines += ["", "### Table IV: GEMINUS router accuracy per subset (%, mean ± std over seeds)", ""]
        lines += ["| " + " | ".join(SUBSET_TITLES[s] for s in SUBSETS) + " |", "|" + "---:|" * len(SUBSETS)]
        lines.append(
            "| "
            + " | ".join(
                ms(g["router_accuracy_per_subset"][s], 100, 1)
                if s in g["router_accuracy_per_subset"]
                else "-"
                for s in SUBSETS
            )
            + " |"
        )
        experts = list(g["expert_utilization"])
        lines += [
            "",
            "### Table V: GEMINUS expert utilisation per subset (open loop, %, mean over seeds)",
            "",
        ]
        lines += ["| Subset | " + " | ".join(experts) + " |", "|---|" + "---:|" * len(experts)]
        for s, row in g["expert_utilization_per_subset"].items():
            lines.append(f"| {SUBSET_TITLES[s]} | " + " | ".join(ms(row[e], 100, 1) for e in experts) + " |")
    return "\n".join(lines)


def uncertainty_section(analysis: Mapping[str, Any] | None) -> list[str]:
    if not analysis:
        return ["No GEMINUS run: no U(x) analysis.", ""]
    lines = [
        f"{analysis['frames']} validation frames of {analysis['checkpoints']} GEMINUS checkpoint(s), every expert "
        "decoding every frame. Per U(x) bin: mean L2 (m) of the Global Expert, of the scene expert the router "
        "ranks first, of the scene expert of the frame's own subset, and the share of frames where the Global "
        "Expert beats the router's scene expert.",
        "",
        "| U(x) bin | frames | Global L2 | router's scene expert L2 | label's scene expert L2 | router acc. | Global better |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for b in analysis["bins"]:
        if not b["frames"]:
            lines.append(f"| {b['lo']:.1f}-{b['hi']:.1f} | 0 | - | - | - | - | - |")
            continue
        lines.append(
            f"| {b['lo']:.1f}-{b['hi']:.1f} | {b['frames']} | {b['l2_global']:.3f} | {b['l2_router_choice']:.3f} | "
            f"{_num(b.get('l2_label_expert'))} | {_num(b.get('router_accuracy'), 1, 100)} | "
            f"{100 * b['global_better_share']:.0f}% |"
        )
    corr = analysis.get("spearman_u_vs_gap") or {}
    per = corr.get("per_checkpoint") or []
    if per:
        lines += [
            "",
            "Spearman rho of U(x) with (router's scene expert L2 - Global L2), per checkpoint, with a 95% "
            "percentile bootstrap over its validation clips (no pooled p-value: the checkpoints decode the same "
            "frames and the frames of a clip are not independent). Positive: the more uncertain the router, the "
            "more its scene expert loses to the Global Expert (U(x) is a useful signal); near zero: it is not.",
            "",
            "| checkpoint | frames | clips | rho [95% CI] |",
            "|---:|---:|---:|---:|",
        ]
        for k, c in enumerate(per):
            interval = "" if c.get("lo") is None else f" [{c['lo']:.3f}, {c['hi']:.3f}]"
            lines.append(f"| {k + 1} | {c['frames']} | {c['clips']} | {c['rho']:.3f}{interval} |")
    return [*lines, "", "![U(x) reliability](uncertainty_reliability.png)", ""]


def markdown(report: Mapping[str, Any]) -> str:
    s = report["settings"]
    timings = s.get("timings_s", {})
    lines = [
        "# moedrive study: GEMINUS and its ablations over seeds and routes, with 95% intervals",
        "",
        f"Generated by `moedrive study` on {s['machine']}: {len(s['variants'])} variants x {len(s['seeds'])} seeds "
        f"(seeds {', '.join(map(str, s['seeds']))}), {s['epochs']} epochs, {s['max_samples']} samples per split, "
        f"{s['train_clips']} training / {s['val_clips']} validation clips; every model driven over the same "
        f"{s['routes']} held-out routes ({s['routes_per_type']} per scenario type, indices from {s['first_index']}, "
        f"disjoint from the recorded ones). Embedded simulator, not Bench2Drive. Every number comes from these runs.",
        "",
        f"**Method.** Model: {report['method']['model']}. Intervals: {report['method']['interval']}. Tests: "
        f"{report['method']['paired_test']}. Multiplicity: {report['method']['multiplicity']}. Significant: "
        f"{report['method']['significant']}. See docs/study.md.",
        "",
        components_text(report),
        "",
    ]
    if report.get("contrasts"):
        lines += [
            "## The pre-registered questions (stated before the data)",
            "",
            f"Primary: {report['method']['primary']}.",
            "",
            contrasts_table(report),
            "",
        ]
    lines += [
        "## Closed loop: Table III with 95% intervals",
        "",
        table_iii(report),
        "",
        *(
            ["Rows with one seed (the reference policies) are route-only: conditional on that one model.", ""]
            if report["references"]
            else []
        ),
        "![DS per variant](ds_per_variant.png)",
        "",
        "## Pairwise comparisons (identical routes; mixed model, Holm within each metric)",
        "",
        pairs_table(report),
        "",
        "## Power",
        "",
        power_text(report.get("power")),
        "",
        "## Success per ability (95% intervals; Holm-adjusted test against SingleExpert)",
        "",
        abilities_table(report),
        "",
        "## The paper side by side",
        "",
        paper_table(report),
        "",
        f"**Ordering.** {report['ordering']['text']}",
        "",
        report["paper"]["fig5"],
        "",
    ]
    if report["tau_curve"]:
        one_seed = report["tau_curve"][0].get("seeds") == 1
        lines += [
            "## GEMINUS against tau (closed loop)",
            "",
            "Each tau against the trained tau on the same routes and seeds (paired; Holm across the taus)"
            + (
                ": **one seed, so conditional on that trained model** (route-only), not a statement about GEMINUS "
                "trained again."
                if one_seed
                else "."
            ),
            "",
            tau_table(report),
            "",
            "![DS vs tau](ds_vs_tau.png)",
            "",
        ]
    lines += ["## Open loop (validation clips, mean ± std over seeds)", "", open_loop_tables(report), ""]
    if report.get("closed_loop_utilization"):
        lines += ["## GEMINUS expert utilisation per ability (closed loop, all seeds)", "",
                  "![utilisation](utilization_per_ability.png)", ""]  # fmt: skip
    lines += ["## Is U(x) a good signal?", "", *uncertainty_section(report.get("uncertainty"))]
    lines += [
        "## Timing",
        "",
        "| stage | seconds |",
        "|---|---:|",
        *[f"| {k} | {v:.1f} |" for k, v in timings.items()],
        "",
    ]
    return "\n".join(lines)


def write(out_dir: Path, report: Mapping[str, Any]) -> Path:
    """``report.json``, ``report.md`` and the plots in ``out_dir``; returns the Markdown path."""
    out_dir = Path(out_dir)
    write_json(out_dir / "report.json", report)
    plot_variants(report, out_dir / "ds_per_variant.png")
    if report["tau_curve"]:
        plot_tau(report["tau_curve"], out_dir / "ds_vs_tau.png")
    util = report.get("closed_loop_utilization")
    if util:
        names = {
            *util.get("overall", {}),
            *((report.get("open_loop") or {}).get("geminus") or {}).get("expert_utilization", {}),
        }
        experts = sorted(names, key=lambda e: (e != "global", e))
        plot_utilization_per_ability(util, experts, out_dir / "utilization_per_ability.png")
    if report.get("uncertainty"):
        plot_uncertainty(report["uncertainty"], out_dir / "uncertainty_reliability.png")
    path = out_dir / "report.md"
    path.write_text(markdown(report))
    return path
