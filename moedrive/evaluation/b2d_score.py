"""Bench2Drive closed-loop metrics of leaderboard results files: Driving Score, Success Rate, abilities.

:func:`score_results` reads the records of a results file (:mod:`moedrive.evaluation.results_file`), settles the
number of routes and the duplicates, and scores them with :func:`moedrive.evaluation.score.closed_loop_score`, the
one aggregation (whose docstring gives the metric's semantics and their Bench2Drive sources).

* **The total** (:func:`routes_total_of`): an explicit ``routes_total`` wins; otherwise the file's
  ``_checkpoint.progress[1]`` (the route file it was driven from: 220 for a Bench2Drive run, 100 for
  ``moedrive drive --routes-per-type 10``; several files: the sum of theirs); otherwise, for a file that carries no
  progress (``merge_route_json.py``'s ``merged.json``), Bench2Drive's 220. More records than the total is an error.
  The leaderboard's own ``global_record.scores_mean.score_composed`` is the same mean over the routes of its route
  file, whose number it stores as ``_checkpoint.progress = [done, total]``.
* **Duplicate route ids**: within one file the leaderboard never duplicates a route (on ``--resume`` it overwrites
  the record at the route's index, so the re-run wins); duplicates appear when several files are merged.
  ``merge_route_json.py`` keeps every record (and warns when their number is not 220); ``ability_benchmark.py``
  uses the first record of a route id. moedrive's default ``duplicates="last"`` keeps the latest record of each
  route id, i.e. the leaderboard's own resume semantics; ``"first"`` and ``"all"`` reproduce the two scripts.
  Duplicates are always reported (``duplicates`` in the result).
"""

from __future__ import annotations

import operator
from collections.abc import Mapping, Sequence
from typing import Any

from moedrive.evaluation.results_file import (
    ResultsFormatError,
    _leaderboard_reported,
    _validated_records,
    progress_total,
)
from moedrive.evaluation.score import ABILITIES, ABILITY_TABLES, closed_loop_score
from moedrive.subsets import SUBSET_TITLES

BENCH2DRIVE_ROUTES_TOTAL = 220
DUPLICATE_POLICIES = ("last", "first", "all")

ROUTES_TOTAL_FROM_FILE = "file"
"""``routes_total`` value: take the total from the results' ``_checkpoint.progress`` (see :func:`routes_total_of`)."""


def routes_total_of(
    parts: Sequence[tuple[str, Mapping[str, Any]]], routes_total: int | str | None = ROUTES_TOTAL_FROM_FILE
) -> tuple[int | None, str]:
    """The number of routes to divide by, and where it came from (printed beside the scores).

    Args:
        parts: ``(source, results dict)`` of every file of one evaluation.
        routes_total: an integer (given by the user: wins), ``None`` (the number of routes scored, resolved by
            :func:`score_results`) or :data:`ROUTES_TOTAL_FROM_FILE`: the sum of the files'
            ``_checkpoint.progress[1]``, or Bench2Drive's 220 when no file has a progress.

    Returns:
        ``(total or None, origin)`` with origin ``"given"``, ``"routes scored"``, ``"_checkpoint.progress"`` or
        ``"Bench2Drive default (no _checkpoint.progress in the file)"``.

    Raises:
        ResultsFormatError: a malformed progress, or only some of several files carrying one (the total is then
            unknown: pass it).
    """
    if routes_total is None:
        return None, "routes scored"
    if routes_total != ROUTES_TOTAL_FROM_FILE:
        try:
            if isinstance(routes_total, bool | str):
                raise TypeError
            value = operator.index(routes_total)  # int, numpy integers
        except TypeError:
            raise ValueError(
                f"routes_total must be an integer, None or {ROUTES_TOTAL_FROM_FILE!r}, got {routes_total!r}"
            ) from None
        return value, "given"
    totals = {source: progress_total(data, source) for source, data in parts}
    known = {s: t for s, t in totals.items() if t is not None}
    if not known:
        return BENCH2DRIVE_ROUTES_TOTAL, "Bench2Drive default (no _checkpoint.progress in the file)"
    if len(known) < len(totals):
        lacking = next(s for s, t in totals.items() if t is None)
        raise ResultsFormatError(
            f"{lacking}: no '_checkpoint.progress' while {len(known)} other file(s) have one, so the number of "
            "routes is unknown; pass --routes-total N"
        )
    return sum(known.values()), "_checkpoint.progress"


def _dedupe(records: list[dict[str, Any]], policy: str) -> tuple[list[dict[str, Any]], dict[str, int]]:
    counts: dict[str, int] = {}
    for rec in records:
        counts[rec["route_id"]] = counts.get(rec["route_id"], 0) + 1
    duplicates = {rid: n for rid, n in counts.items() if n > 1}
    if policy == "all" or not duplicates:
        return records, duplicates
    chosen: dict[str, dict[str, Any]] = {}
    for rec in records:
        if policy == "last" or rec["route_id"] not in chosen:
            chosen[rec["route_id"]] = rec
    keep = {id(r) for r in chosen.values()}
    return [r for r in records if id(r) in keep], duplicates


def score_results(
    data: Mapping[str, Any],
    routes_total: int | str | None = ROUTES_TOTAL_FROM_FILE,
    abilities: str = "bench2drive",
    *,
    duplicates: str = "last",
    source: str = "results",
    routes_total_origin: str | None = None,
) -> dict[str, Any]:
    """Driving Score, Success Rate and the five ability success rates of one results dict.

    Args:
        data: a parsed leaderboard results file (``{"_checkpoint": {"records": [...]}, ...}``).
        routes_total: the number of routes of the benchmark; routes missing from ``data`` count as zero.
            ``"file"`` (default, :data:`ROUTES_TOTAL_FROM_FILE`): ``data``'s ``_checkpoint.progress[1]``, or
            Bench2Drive's 220 when it has none (:func:`routes_total_of`). ``None``: the number of routes scored.
        abilities: ``"bench2drive"`` (Bench2Drive's closed-loop ability lists) or ``"embedded"`` (moedrive's
            simulator scenario types, :data:`moedrive.subsets.EMBEDDED_SCENARIO_TYPE_SUBSETS`).
        duplicates: what to do with several records of one route id: ``"last"`` (default, the leaderboard's
            resume semantics), ``"first"`` (``ability_benchmark.py``) or ``"all"`` (``merge_route_json.py``).
        source: a name for error messages (the file path).
        routes_total_origin: where an integer ``routes_total`` came from (reported; default ``"given"``), e.g.
            when the caller resolved it from several files with :func:`routes_total_of`.

    Returns:
        ``{"driving_score", "success_rate", "abilities": {ability: pct or None}, "multi_ability_mean",
        "routes_scored", "routes_total", "routes_total_origin"}`` (percentages 0-100; an ability with no route is
        ``None`` and left out of the mean) plus ``ability_counts`` (``[successes, routes]``), ``duplicates`` (route id -> records),
        ``duplicate_policy``, ``unmatched_scenario_types`` and ``reported`` (the totals the file states itself).

    Raises:
        ResultsFormatError: a missing or malformed key (named in the message), or more routes than
            ``routes_total``.
        ValueError: an unknown ``abilities`` table or ``duplicates`` policy, or an unknown embedded scenario.
    """
    if abilities not in ABILITY_TABLES:
        raise ValueError(f"unknown abilities table {abilities!r}; use one of {', '.join(ABILITY_TABLES)}")
    if duplicates not in DUPLICATE_POLICIES:
        raise ValueError(
            f"unknown duplicates policy {duplicates!r}; use one of {', '.join(DUPLICATE_POLICIES)}"
        )
    records, dup_counts = _dedupe(_validated_records(data, source), duplicates)
    scored = len(records)
    resolved, origin = routes_total_of([(source, data)], routes_total)
    if resolved is not None and origin == "given" and routes_total_origin:
        origin = routes_total_origin
    total = scored if resolved is None else resolved
    if total <= 0:
        raise ResultsFormatError(f"{source}: routes_total must be positive, got {routes_total!r}")
    if scored > total:
        dup = f", {len(dup_counts)} route id(s) duplicated" if dup_counts else ""
        raise ResultsFormatError(
            f"{source}: {scored} route records but the total is {total} routes ({origin}{dup}); "
            "pass the right total (--routes-total N, or 'auto' for the records' count)"
        )

    try:
        score = closed_loop_score(records, total, abilities)
    except ValueError as exc:  # a scenario type the table does not have (the message names the record)
        raise ResultsFormatError(f"{source}: {exc}") from None
    keys = (
        "driving_score",
        "success_rate",
        "abilities",
        "multi_ability_mean",
        "routes_scored",
        "routes_total",
    )
    return {
        **{key: score[key] for key in keys},
        "routes_total_origin": origin,
        "ability_counts": score["ability_counts"],
        "ability_table": abilities,
        "duplicates": dup_counts,
        "duplicate_policy": duplicates,
        "unmatched_scenario_types": score["unmatched_scenario_types"],
        "reported": _leaderboard_reported(data),
    }


def format_report(result: Mapping[str, Any], source: str = "") -> str:
    """A short human-readable table of :func:`score_results`' output."""

    def pct(v: float | None) -> str:
        return "   n/a" if v is None else f"{v:6.2f}"

    head = f"Bench2Drive score{f' of {source}' if source else ''}"
    total = result["routes_total"]
    origin = result.get("routes_total_origin", "")
    lines = [
        head,
        f"  routes scored        {result['routes_scored']} of {total}"
        f" (total: {origin or 'given'}; abilities: {result.get('ability_table', 'bench2drive')})",
        f"  Driving Score        {result['driving_score']:6.2f}  (sum / {total} routes)",
        f"  Success Rate         {result['success_rate']:6.2f}  (successes / {total} routes)",
    ]
    for name in ABILITIES:
        s, n = result["ability_counts"][name]
        lines.append(f"  {SUBSET_TITLES[name]:<20} {pct(result['abilities'][name])}  ({s}/{n})")
    lines.append(f"  MultiAbility-Mean    {pct(result['multi_ability_mean'])}")
    reported = result.get("reported") or {}
    if "leaderboard_driving_score" in reported:
        lines.append(
            f"  file's own DS        {reported['leaderboard_driving_score']:6.2f}"
            f" (leaderboard global record, over {reported.get('leaderboard_routes_total', '?')} routes)"
        )
    if "merged_driving_score" in reported:
        lines.append(f"  file's own DS        {reported['merged_driving_score']:6.2f} (merge_route_json)")
    if "merged_success_rate" in reported:
        lines.append(f"  file's own SR        {reported['merged_success_rate']:6.2f} (merge_route_json)")
    return "\n".join(lines)


def warnings_for(result: Mapping[str, Any]) -> list[str]:
    """Things a user should know about a score: duplicates, missing routes, types in no ability list."""
    out: list[str] = []
    dups = result.get("duplicates") or {}
    if dups:
        listed = ", ".join(f"{rid} x{n}" for rid, n in sorted(dups.items()))
        out.append(
            f"{len(dups)} route id(s) appear more than once ({listed}); policy '{result['duplicate_policy']}'"
        )
    missing = result["routes_total"] - result["routes_scored"]
    if missing > 0:
        out.append(f"{missing} of {result['routes_total']} routes have no record and count as zero")
    unmatched = result.get("unmatched_scenario_types") or {}
    if unmatched:
        out.append(
            "scenario types in no ability list: "
            + ", ".join(f"{k} ({v})" for k, v in sorted(unmatched.items()))
        )
    return out
