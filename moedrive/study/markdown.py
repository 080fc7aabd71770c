"""The study's ``report.md``: Table III with intervals, the pairwise and contrast tests, power, the abilities, the
paper side by side, the tau curve, the open-loop tables and the U(x) analysis, from ``report.json``'s figures."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from moedrive.evaluation import tables
from moedrive.evaluation.tables import VARIANT_TITLES
from moedrive.study.forced import forced_lines
from moedrive.subsets import SUBSET_TITLES, SUBSETS


def ci(entry: Mapping[str, float] | None, digits: int = 1, signed: bool = False) -> str:
    """``mean [lo, hi]`` of an interval entry (``signed``: the mean with its sign, for a difference)."""
    if entry is None:
        return "-"
    mean = f"{entry['mean']:{'+' if signed else ''}.{digits}f}"
    return f"{mean} [{entry['lo']:.{digits}f}, {entry['hi']:.{digits}f}]"


def _num(value: float | None, digits: int = 3, scale: float = 1.0) -> str:
    return "-" if value is None else f"{scale * value:.{digits}f}"


def interval_table(report: Mapping[str, Any]) -> str:
    """Table III with 95% intervals: the reference rows, then the variants, with their seeds and routes."""
    lead = [("Seeds", lambda row: str(row["seeds"])), ("Routes", lambda row: str(row["routes"]))]
    rows = {**report["references"], **report["variants"]}
    return tables.table_iii(rows, ci, lambda entry: ci(entry, 0), lead=lead)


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

    lines = [tables.open_loop_table(report["open_loop"], ms, lambda entry: ms(entry, 100, 1))]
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


def scenario_type_table(report: Mapping[str, Any]) -> str:
    """Success rate (%) per embedded scenario type and variant: pooled over seeds, each seed's in brackets."""
    rows = report.get("scenario_types") or {}
    variants = list(rows)
    if not variants:
        return ""
    types = sorted({t for v in variants for t in rows[v]})
    lines = [
        "| Scenario type | " + " | ".join(_short(v) for v in variants) + " |",
        "|---|" + "---:|" * len(variants),
    ]
    for t in types:
        cells = []
        for v in variants:
            row = rows[v].get(t)
            seeds = "/".join(f"{x:.0f}" for x in row["success_rate_per_seed"]) if row else ""
            cells.append("-" if row is None else f"{row['success_rate']:.0f} ({seeds})")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def routing_balance_lines(report: Mapping[str, Any]) -> list[str]:
    """The largest closed-loop expert share of each routed variant and seed; a collapsed gate said plainly."""
    balance = report.get("routing_balance") or {}
    lines = []
    for variant, entry in balance.items():
        tops = ", ".join(f"seed {s}: {100 * share:.1f}%" for s, share in entry["max_share"].items())
        lines.append(f"- {_short(variant)}: the busiest expert's share of the frames {tops}")
        if entry["collapsed_seeds"]:
            seeds = ", ".join(str(s) for s in entry["collapsed_seeds"])
            lines.append(
                f"  **Collapsed gate** (one expert above 90% of the frames) on seed(s) {seeds}: there the "
                f"variant drives as that one expert, and its comparisons are with that expert, not a mixture."
            )
    return lines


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
    return [
        *lines,
        "",
        "![U(x) reliability](uncertainty_reliability.png)",
        "",
        *expert_subset_lines(analysis),
    ]


def expert_subset_lines(analysis: Mapping[str, Any]) -> list[str]:
    """Each expert's open-loop L2 on each subset's validation frames (the row's best in bold)."""
    table = analysis.get("l2_per_subset")
    if not table:
        return []
    experts = table["experts"]
    lines = [
        "Each expert's mean L2 (m) on the validation frames of each subset (mean over the checkpoints; an expert "
        "best on its own subset has specialised, one worse everywhere is starved):",
        "",
        "| subset | frames (all checkpoints) | " + " | ".join(experts) + " |",
        "|---|---:|" + "---:|" * len(experts),
    ]
    for subset in table["subsets"]:
        row = table["mean"][subset]
        known = [v for v in row.values() if v is not None]
        best = min(known) if known else None
        cells = ["-" if v is None else (f"**{v:.3f}**" if v == best else f"{v:.3f}") for v in row.values()]
        lines.append(f"| {subset} | {table['frames'][subset]} | " + " | ".join(cells) + " |")
    trained = (analysis.get("training_samples") or {}).get("per_subset")
    if trained:
        total = analysis["training_samples"]["total"]
        shares = ", ".join(f"{s} {n} ({100 * n / total:.0f}%)" for s, n in trained.items())
        lines += [
            "",
            f"Training samples per subset (each scene expert's; the Global Expert's: all {total}): {shares}.",
        ]
    return [*lines, ""]


def budget_text(budget: Mapping[str, Any]) -> list[str]:
    """report.md's budget section (:mod:`moedrive.study.budget`)."""
    candidates = budget["candidates"]
    lines = [f"**Rule.** {budget['method']}: {budget['rule']}. Sample cap: {budget['max_samples']} per split, "
             f"{budget['sample_cap']}."]  # fmt: skip
    if budget["method"] == "fixed":
        return [*lines, "", "Not selected: one candidate (`--epochs`), so the budget favours no variant only if the "
                "recipe does (it was tuned on SingleExpert, docs/study.md)."]  # fmt: skip
    lines += [
        "",
        f"Candidates {', '.join(map(str, candidates))} epochs, each variant trained with seeds "
        f"{', '.join(map(str, budget['seeds']))} and driven over {budget['routes']} calibration routes "
        f"({budget['routes_per_type']} per type from index {budget['first_index']}; not the held-out routes).",
        "",
        "| variant | "
        + " | ".join(f"calib. DS / SR at {e} ep" for e in candidates)
        + " | chosen | gain (95% CI) |",
        "|---|" + "---:|" * len(candidates) + "---:|---:|",
    ]
    for variant, entry in budget["variants"].items():
        cells = [
            f"{entry['calibration'][str(e)]['driving_score']:.1f} / {entry['calibration'][str(e)]['success_rate']:.0f}"
            for e in candidates
        ]
        gain = entry.get("gain_over_fewest")
        lines.append(
            f"| {variant} | {' | '.join(cells)} | {entry['chosen_epochs']} | "
            f"{ci(gain, signed=True) if gain else '-'} |"
        )
    lines += [
        "",
        "![calibration DS per budget](budget_calibration.png)",
        "",
        "Gain: the chosen candidate minus the fewest epochs on the calibration routes, paired by route"
        + ("; one seed, so conditional on those fits." if len(budget["seeds"]) == 1 else "."),
    ]
    return lines


def epochs_text(epochs: int | Mapping[str, int]) -> str:
    """``5 epochs`` (one budget), else ``epochs single_expert 5, geminus 10`` (the budget stage's choice)."""
    if not isinstance(epochs, Mapping):
        return f"{epochs} epochs"
    if len(set(epochs.values())) == 1:
        return f"{next(iter(epochs.values()))} epochs"
    return "epochs " + ", ".join(f"{v} {e}" for v, e in epochs.items())


def markdown(report: Mapping[str, Any]) -> str:
    s = report["settings"]
    timings = s.get("timings_s", {})
    lines = [
        "# moedrive study: GEMINUS and its ablations over seeds and routes, with 95% intervals",
        "",
        f"Generated by `moedrive study` on {s['machine']}: {len(s['variants'])} variants x {len(s['seeds'])} seeds "
        f"(seeds {', '.join(map(str, s['seeds']))}), {epochs_text(s['epochs'])}, {s['max_samples']} samples per split, "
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
    if report.get("budget"):
        lines += [
            "## Training budget (the same rule for every variant)",
            "",
            *budget_text(report["budget"]),
            "",
        ]
    lines += [
        "## Closed loop: Table III with 95% intervals",
        "",
        interval_table(report),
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
    if report.get("scenario_types"):
        lines += [
            "## Success per scenario type (closed loop, %; each seed's in brackets)",
            "",
            scenario_type_table(report),
            "",
        ]
    if report.get("routing_balance"):
        lines += ["## Closed-loop routing balance", "", *routing_balance_lines(report), ""]
    lines += forced_lines(report)
    from moedrive.study.controls import control_lines

    lines += control_lines(report.get("subset_controls"))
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
