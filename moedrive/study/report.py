"""The study's report: Table III with intervals, the pairwise table, the tau curve, the paper side by side.

:func:`build_report` turns the closed-loop records of every (variant, seed) model into per-route score matrices
and hands them to :mod:`moedrive.study.stats`; the matrices are the per-route shares of the one closed-loop metric,
:func:`moedrive.evaluation.score.closed_loop_score`, whose means are the figures ``moedrive b2d-score`` reports
(each model's are kept under ``scorer``). :func:`write` writes ``report.json``, ``report.md``
(:mod:`moedrive.study.markdown`) and the plots (:mod:`moedrive.study.plots`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.evaluation.b2d_score import score_results
from moedrive.evaluation.figures import plot_utilization_per_ability
from moedrive.evaluation.score import closed_loop_score, route_abilities
from moedrive.evaluation.utilization import closed_loop_utilization, expert_shares, expert_steps
from moedrive.runs import write_json
from moedrive.study import stats
from moedrive.study.forced import forced_rows
from moedrive.subsets import SUBSETS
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


#: a gate that sends more than this share of a model's closed-loop frames to one expert has collapsed: the
#: variant then compares one expert with SingleExpert, not a mixture (issue 22)
COLLAPSE_SHARE = 0.9


# -- score matrices -------------------------------------------------------------------------------------------
def route_scores(records: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Per-route vectors of one model: ``ds`` (score_composed), ``success`` (0 / 100), ``ma`` (its share of the
    MultiAbility mean), the route shares of :func:`moedrive.evaluation.score.closed_loop_score`: their means over
    the routes are the model's DS, SR and MultiAbility mean."""
    shares = closed_loop_score(records, None, "embedded")["route_shares"]
    return {key: np.array(shares[key], dtype=float) for key in ("ds", "success", "ma")}


def ability_mask(records: Sequence[Mapping[str, Any]], ability: str) -> np.ndarray:
    return np.array([ability in route_abilities(r["scenario_name"], "embedded") for r in records])


def _scorer(label: str, records: Sequence[Mapping[str, Any]]) -> dict:
    """``moedrive b2d-score``'s figures for one model's records (the report's ``scorer`` key)."""
    data = {"_checkpoint": {"records": list(records), "progress": [len(records), len(records)]}}
    return score_results(data, len(records), abilities="embedded", source=label)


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
        official.append(_scorer(label, recs))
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


def scenario_type_rows(
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    variants: Sequence[str],
    seeds: Sequence[int],
    matrices: Mapping[str, Mapping[str, np.ndarray]] | None = None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per variant and embedded scenario type: success rate and DS over its routes (pooled over the seeds, and
    the success rate of each seed), and the share of its closed-loop frames each expert drove.

    An ability holds several scenario types (Merging: the on-ramp and the cut-in); a loss on one of them, or one
    that moves between them by seed, shows here and not in the per-ability rows. ``matrices`` are the variants'
    ``[seed, route]`` score matrices when :func:`model_matrices` already made them (else made here).
    """
    from moedrive.study.stats import model_label

    out: dict[str, dict[str, dict[str, Any]]] = {}
    for variant in variants:
        labels = [model_label(variant, s) for s in seeds]
        scores = matrices[variant] if matrices is not None else model_matrices(records, labels)[0]
        types = np.array([r["scenario_name"] for r in records[labels[0]]])  # the same routes for every seed
        out[variant] = {}
        for name in sorted(set(types)):
            here = types == name
            success = scores["success"][:, here]  # [seeds, this type's routes]
            out[variant][name] = {
                "routes": int(here.sum()),
                "success_rate": float(success.mean()),
                "success_rate_per_seed": [float(x) for x in success.mean(axis=1)],
                "driving_score": float(scores["ds"][:, here].mean()),
                "experts": expert_shares(
                    expert_steps(
                        [r for label in labels for r in records[label] if r["scenario_name"] == name]
                    )
                ),
            }
    return out


def routing_balance(
    records: Mapping[str, Sequence[Mapping[str, Any]]], variants: Sequence[str], seeds: Sequence[int]
) -> dict[str, dict[str, Any]]:
    """Per routed variant and seed: the share of closed-loop frames each expert drove, the largest share, and
    whether the gate collapsed (one expert above :data:`COLLAPSE_SHARE`). SingleExpert (one expert) is left out."""
    from moedrive.study.stats import model_label

    out: dict[str, dict[str, Any]] = {}
    for variant in variants:
        if variant == "single_expert":
            continue  # one expert: nothing to balance
        per_seed = {str(s): expert_shares(expert_steps(records[model_label(variant, s)])) for s in seeds}
        top = {s: max(shares.values(), default=0.0) for s, shares in per_seed.items()}
        out[variant] = {
            "experts": per_seed,
            "max_share": top,
            "collapsed_seeds": [int(s) for s, share in top.items() if share > COLLAPSE_SHARE],
        }
    return out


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
    budget: Mapping[str, Any] | None = None,
    subset_controls: Sequence[str] = (),
) -> dict[str, Any]:
    """Everything ``report.json`` holds (see docs/study.md for the keys); ``budget``: the budget stage's record
    (:func:`moedrive.study.budget.select_budget`); ``subset_controls``: the subsets of the one-subset controls
    (:mod:`moedrive.study.controls`), driven with the forced seeds."""
    from moedrive.study.controls import control_means, control_rows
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
    scenario_types = scenario_type_rows(records, variants, seeds, matrices)
    forced, expert_matrix = forced_rows(
        records, scenario_types, seeds, (uncertainty or {}).get("l2_per_subset")
    )
    controls = control_rows(records, scenario_types, seeds, list(subset_controls))
    if controls and expert_matrix is not None:
        expert_matrix["one_subset_single_expert"] = control_means(controls)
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
        "scenario_types": scenario_types,
        "routing_balance": routing_balance(records, variants, seeds),
        "forced": forced,
        "expert_matrix": expert_matrix,
        "subset_controls": controls,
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
        "budget": dict(budget) if budget is not None else None,
        "runs": dict(runs),
        "route_ids": [r.route_id for r in routes],
        "settings": dict(settings),
    }
    return report


def write(out_dir: Path, report: Mapping[str, Any]) -> Path:
    """``report.json``, ``report.md`` and the plots in ``out_dir``; returns the Markdown path."""
    from moedrive.study.markdown import markdown
    from moedrive.study.plots import plot_budget, plot_tau, plot_uncertainty, plot_variants

    out_dir = Path(out_dir)
    write_json(out_dir / "report.json", report)
    plot_variants(report, out_dir / "ds_per_variant.png")
    if report["tau_curve"]:
        plot_tau(report["tau_curve"], out_dir / "ds_vs_tau.png")
    if (report.get("budget") or {}).get("variants"):
        plot_budget(report["budget"], out_dir / "budget_calibration.png")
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
