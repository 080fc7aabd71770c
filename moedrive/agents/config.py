"""The agent config file (the leaderboard's ``--agent-config`` / Bench2Drive's ``TEAM_CONFIG``).

A small YAML or JSON mapping::

    checkpoint: runs/geminus/last.ckpt   # required; relative paths are relative to this file
    device: auto                          # auto (cuda if available) | cpu | cuda | cuda:1 ...
    tau: 0.5                              # optional: override the router's uncertainty threshold
    overrides: {}                         # optional: more model-config overrides ({"router.tau": 0.3} style)
    log_dir: null                         # per-step expert log folder (default: $SAVE_PATH/<route> or ./agent_logs)
    log_format: jsonl                     # jsonl | csv
    jpeg_quality: 20                      # re-encode camera frames like the dataset's JPEGs (null: off)
    all_experts: false                    # also compute every expert's trajectory each step
    zoo_postprocess: true                 # Bench2DriveZoo TCP agent's throttle caps + full brake after the PID
    zero_first_step: true                 # Bench2DriveZoo TCP agent's zero control at step 0 (no model call)
    cache_model: true                     # keep the loaded model between routes of one evaluator process

The two TCP behaviours are on by default because GEMINUS is evaluated with Bench2DriveZoo's TCP agent; turn them
off for the plain PID of the spec (an ablation).

Bench2Drive's evaluator appends ``+<save_name>`` (the route's run name) to the path it passes to ``setup`` once
per route, so route ``k`` receives ``conf.yaml+Name1+...+Namek``; :func:`split_agent_config_path` separates the
config file (before the first ``+``) from the route's name (after the last).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any


class AgentConfigError(ValueError):
    """A bad agent config file; the message names the file and the key."""


@dataclass
class AgentConfig:
    checkpoint: Path
    device: str = "auto"
    tau: float | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    log_dir: Path | None = None
    log_format: str = "jsonl"
    jpeg_quality: int | None = 20
    all_experts: bool = False
    zoo_postprocess: bool = True
    zero_first_step: bool = True
    cache_model: bool = True

    def model_overrides(self) -> dict[str, Any]:
        out = dict(self.overrides)
        if self.tau is not None:
            out["tau"] = float(self.tau)
        return out

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


def split_agent_config_path(path: str) -> tuple[str, str | None]:
    """The evaluator's ``setup`` argument -> ``(config file, route name)``.

    ``"conf.yaml+Route_A"`` -> ``("conf.yaml", "Route_A")``, and for the third route of a run
    ``"conf.yaml+Route_A+Route_B+Route_C"`` -> ``("conf.yaml", "Route_C")``: the evaluator appends one
    ``+<save_name>`` per route to the same string. A path that exists as given (or has no ``+``) is returned with
    ``None``. A config path that itself contains ``+`` (``/runs/a+b/agent.yaml+Route_A``) is found as the
    shortest ``+``-prefix that is an existing file; if none exists, the part before the first ``+`` is the
    config (reading it then fails naming that path).
    """
    if "+" not in path or os.path.exists(path):
        return path, None
    parts = path.split("+")
    name = parts[-1] or None
    for end in range(1, len(parts)):
        candidate = "+".join(parts[:end])
        if os.path.isfile(candidate):
            return candidate, name
    return parts[0], name


def load_agent_config(path: str | os.PathLike[str]) -> AgentConfig:
    """Read and validate an agent config file (``.json``, or YAML for anything else).

    Raises:
        AgentConfigError: unreadable file, unknown or missing keys, or bad values.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise AgentConfigError(f"agent config {str(path)!r}: cannot read: {exc.strerror or exc}") from exc
    try:
        if path.suffix.lower() == ".json":
            raw = json.loads(text)
        else:
            import yaml

            raw = yaml.safe_load(text)
    except Exception as exc:  # json.JSONDecodeError, yaml.YAMLError
        raise AgentConfigError(f"agent config {str(path)!r}: cannot parse: {exc}") from exc
    if not isinstance(raw, dict):
        raise AgentConfigError(f"agent config {str(path)!r}: expected a mapping, got {type(raw).__name__}")
    known = {f.name for f in fields(AgentConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise AgentConfigError(
            f"agent config {str(path)!r}: unknown key(s) {unknown}; known: {sorted(known)}"
        )
    if not raw.get("checkpoint"):
        raise AgentConfigError(f"agent config {str(path)!r}: missing key 'checkpoint'")

    def relative(value: Any) -> Path:
        p = Path(os.path.expandvars(os.path.expanduser(str(value))))
        return p if p.is_absolute() else path.parent / p

    cfg = AgentConfig(checkpoint=relative(raw["checkpoint"]))
    if "device" in raw:
        cfg.device = str(raw["device"])
    if raw.get("tau") is not None:
        try:
            cfg.tau = float(raw["tau"])
        except (TypeError, ValueError):
            raise AgentConfigError(
                f"agent config {str(path)!r}: 'tau' must be a number, got {raw['tau']!r}"
            ) from None
    if raw.get("overrides") is not None:
        if not isinstance(raw["overrides"], dict):
            raise AgentConfigError(f"agent config {str(path)!r}: 'overrides' must be a mapping")
        cfg.overrides = dict(raw["overrides"])
    if raw.get("log_dir") is not None:
        cfg.log_dir = relative(raw["log_dir"])
    if "log_format" in raw:
        if raw["log_format"] not in ("jsonl", "csv"):
            raise AgentConfigError(f"agent config {str(path)!r}: 'log_format' must be jsonl or csv")
        cfg.log_format = raw["log_format"]
    if "jpeg_quality" in raw:
        q = raw["jpeg_quality"]
        if q is not None and (isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 95):
            raise AgentConfigError(
                f"agent config {str(path)!r}: 'jpeg_quality' must be 1..95 or null, got {q!r}"
            )
        cfg.jpeg_quality = q
    for key in ("all_experts", "zoo_postprocess", "zero_first_step", "cache_model"):
        if key in raw:
            if not isinstance(raw[key], bool):
                raise AgentConfigError(f"agent config {str(path)!r}: {key!r} must be true or false")
            setattr(cfg, key, raw[key])
    return cfg
