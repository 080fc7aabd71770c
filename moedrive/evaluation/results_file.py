"""Reading Bench2Drive leaderboard results files: strict JSON, the record layout, the totals a file states.

A results file is what the Bench2Drive leaderboard writes to ``CHECKPOINT_ENDPOINT`` (``_checkpoint.records`` plus
``global_record``, ``progress``, ``values``...), or the ``merged.json`` that Bench2Drive's
``tools/merge_route_json.py`` builds from several of them (``_checkpoint.records`` plus ``"driving score"``,
``"success rate"`` and ``"eval num"``). Each record carries ``route_id`` (``RouteScenario_<id>_rep<k>``),
``scenario_name`` (``<ScenarioType>_<n>``, e.g. ``ParkingCutIn_1``), ``status``, ``infractions`` (infraction name ->
list of messages), ``scores`` (``score_route``, ``score_penalty``, ``score_composed``; 0-100, 0-1, 0-100) and ``meta``.
Scoring them is :mod:`moedrive.evaluation.b2d_score`.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


class ResultsFormatError(ValueError):
    """A results file (or dict) that is not in the Bench2Drive leaderboard format; the message names the key."""


def _number(value: Any) -> bool:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float range (10**400)
        return False


def _validated_records(data: Any, source: str) -> list[dict[str, Any]]:
    if not isinstance(data, Mapping):
        raise ResultsFormatError(f"{source}: a results file is a JSON object, got {type(data).__name__}")
    checkpoint = data.get("_checkpoint")
    if checkpoint is None:
        raise ResultsFormatError(
            f"{source}: missing key '_checkpoint' (not a Bench2Drive leaderboard results file)"
        )
    if not isinstance(checkpoint, Mapping):
        raise ResultsFormatError(
            f"{source}: '_checkpoint' must be an object, got {type(checkpoint).__name__}"
        )
    records = checkpoint.get("records")
    if records is None:
        raise ResultsFormatError(f"{source}: missing key '_checkpoint.records'")
    if not isinstance(records, list):
        raise ResultsFormatError(
            f"{source}: '_checkpoint.records' must be a list, got {type(records).__name__}"
        )
    for i, rec in enumerate(records):
        where = f"{source}: _checkpoint.records[{i}]"
        if not isinstance(rec, Mapping):
            raise ResultsFormatError(f"{where} must be an object, got {type(rec).__name__}")
        for key in ("route_id", "scenario_name", "status"):
            if key not in rec:
                raise ResultsFormatError(f"{where}: missing key {key!r}")
            if not isinstance(rec[key], str):
                raise ResultsFormatError(f"{where}: {key!r} must be a string, got {rec[key]!r}")
        where = f"{where} ({rec['route_id']})"
        scores = rec.get("scores")
        if not isinstance(scores, Mapping):
            raise ResultsFormatError(f"{where}: missing key 'scores' (an object with 'score_composed')")
        if "score_composed" not in scores:
            raise ResultsFormatError(f"{where}: missing key 'scores.score_composed'")
        composed = scores["score_composed"]
        if not _number(composed) or not (0.0 <= composed <= 100.0 + 1e-6):
            raise ResultsFormatError(
                f"{where}: 'scores.score_composed' must be a number in [0, 100], got {composed!r}"
            )
        infractions = rec.get("infractions")
        if not isinstance(infractions, Mapping):
            raise ResultsFormatError(f"{where}: missing key 'infractions' (an object of lists)")
        for key, value in infractions.items():
            if not isinstance(value, list):
                raise ResultsFormatError(
                    f"{where}: 'infractions.{key}' must be a list, got {type(value).__name__}"
                )
    return [dict(r) for r in records]


def _leaderboard_reported(data: Mapping[str, Any]) -> dict[str, float]:
    """The totals a file carries itself (the leaderboard's global record, or merge_route_json's figures)."""
    out: dict[str, float] = {}
    checkpoint = data.get("_checkpoint", {})
    global_record = checkpoint.get("global_record") if isinstance(checkpoint, Mapping) else None
    if isinstance(global_record, Mapping):
        mean = global_record.get("scores_mean")
        if isinstance(mean, Mapping) and _number(mean.get("score_composed")):
            out["leaderboard_driving_score"] = float(mean["score_composed"])
            progress = checkpoint.get("progress")
            if isinstance(progress, list) and len(progress) == 2 and _number(progress[1]):
                out["leaderboard_routes_total"] = int(progress[1])
    if _number(data.get("driving score")):
        out["merged_driving_score"] = float(data["driving score"])
    if _number(data.get("success rate")):
        out["merged_success_rate"] = 100.0 * float(data["success rate"])  # the script stores a fraction
    if _number(data.get("eval num")):
        out["merged_eval_num"] = int(data["eval num"])
    return out


def progress_total(data: Mapping[str, Any], source: str = "results") -> int | None:
    """The route total a results dict states itself (``_checkpoint.progress[1]``), ``None`` when it has none.

    The leaderboard writes ``progress = [routes done, routes in the route file]`` (an empty list before the first
    route). Raises :class:`ResultsFormatError` for a malformed progress (not two integers, total not positive, or
    more done than the total).
    """
    checkpoint = data.get("_checkpoint") if isinstance(data, Mapping) else None
    progress = checkpoint.get("progress") if isinstance(checkpoint, Mapping) else None
    if progress is None or progress == []:
        return None
    ok = (
        isinstance(progress, list)
        and len(progress) == 2
        and all(_number(v) and float(v).is_integer() for v in progress)
        and 0 <= progress[0] <= progress[1]
        and progress[1] > 0
    )
    if not ok:
        raise ResultsFormatError(
            f"{source}: '_checkpoint.progress' must be [done, total] with 0 <= done <= total and total > 0, "
            f"got {progress!r}"
        )
    return int(progress[1])


MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays/objects read from a results file (a leaderboard file nests 6 deep)."""
MAX_INT_DIGITS = 30
"""Longest integer read from a results file; beyond it a number is refused, not converted (10**400)."""
_JSON_STRING_RE = re.compile(r'"(?:[^"\\]|\\.)*"')
_JSON_BRACKETS_RE = re.compile(r"[\[\]{}]")


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON ``text`` (brackets inside strings do not count)."""
    depth = deepest = 0
    for bracket in _JSON_BRACKETS_RE.findall(_JSON_STRING_RE.sub("", text)):
        depth += 1 if bracket in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


def _refuse_number(source: str, text: str, why: str) -> Any:
    shown = text if len(text) <= 24 else f"{text[:12]}...{text[-4:]} ({len(text)} characters)"
    raise ResultsFormatError(f"{source}: number {shown} {why}")


def parse_results_json(text: str, source: str = "results") -> dict[str, Any]:
    """Strict JSON of a results file: a top-level object, nesting up to :data:`MAX_JSON_DEPTH`, finite numbers
    only (no ``NaN``/``Infinity``, no float overflow such as ``1e400``), integers of at most
    :data:`MAX_INT_DIGITS` digits. Anything else raises :class:`ResultsFormatError` naming ``source``."""
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise ResultsFormatError(
            f"{source}: nested {depth} levels deep; a results file nests at most {MAX_JSON_DEPTH}"
        )

    def parse_int(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INT_DIGITS:
            _refuse_number(source, digits, f"has more than {MAX_INT_DIGITS} digits")
        return int(digits)

    def parse_float(digits: str) -> float:
        value = float(digits)
        if not math.isfinite(value):
            _refuse_number(source, digits, "is outside the range of a float")
        return value

    def parse_constant(name: str) -> Any:
        raise ResultsFormatError(f"{source}: {name} is not a JSON number (the file must hold finite numbers)")

    try:
        data = json.loads(text, parse_int=parse_int, parse_float=parse_float, parse_constant=parse_constant)
    except json.JSONDecodeError as exc:
        raise ResultsFormatError(f"{source}: not valid JSON ({exc})") from exc
    except RecursionError:  # deeper than Python's parser goes, despite the depth check (odd text)
        raise ResultsFormatError(f"{source}: nested too deeply to read") from None
    if not isinstance(data, Mapping):
        raise ResultsFormatError(
            f"{source}: a results file is a JSON object (with _checkpoint.records), got a JSON "
            f"{_JSON_TYPE_NAMES.get(type(data), type(data).__name__)}"
        )
    return data


_JSON_TYPE_NAMES = {list: "array", str: "string", int: "number", float: "number", bool: "boolean"}
_JSON_TYPE_NAMES[type(None)] = "null"


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read one results JSON file (:func:`parse_results_json`).

    Raises:
        ResultsFormatError: unreadable, not JSON, or not a results object (the message names the path).
    """
    source = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise ResultsFormatError(f"{source}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ResultsFormatError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    return parse_results_json(text, source)


def results_files(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Expand result paths: files as given, a directory to its ``*.json`` files (sorted; Bench2Drive's own
    ``merged.json`` is skipped there, as ``merge_route_json.py`` does)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.glob("*.json") if f.name != "merged.json")
            if not found:
                raise ResultsFormatError(f"{p}: no *.json results files in this directory")
            out.extend(found)
        else:
            out.append(p)
    return out


def merge_results(parts: Sequence[tuple[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """Concatenate the records of several results dicts (e.g. the per-GPU files of a multi-process evaluation),
    in the given order. A single part is returned with its own totals; merged parts carry the records and, when
    every part has a ``_checkpoint.progress``, their summed progress (the total of the whole evaluation)."""
    if len(parts) == 1:
        return dict(parts[0][1])
    records: list[dict[str, Any]] = []
    for source, data in parts:
        records.extend(_validated_records(data, source))
    merged: dict[str, Any] = {"records": records}
    totals = [progress_total(data, source) for source, data in parts]
    if all(t is not None for t in totals):
        done = sum(int(data["_checkpoint"]["progress"][0]) for _, data in parts)
        merged["progress"] = [done, sum(totals)]
    return {"_checkpoint": merged}
