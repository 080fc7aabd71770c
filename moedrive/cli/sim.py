"""``moedrive sim record`` and ``moedrive drive``: the embedded simulator from the command line.

moedrive sim record --out DIR [--routes-per-type N] [--seed S] [--val-routes-per-type V] [--workers W]
    record N successful expert clips per scenario type (Bench2Drive format) and the val_clips.txt split (N must
    exceed V: each type keeps one training clip; --val-routes-per-type 0 records no validation split);
    re-running it into the same DIR keeps the complete clips and redoes unfinished ones. Exit status 1 and one
    line naming the file when a write fails (e.g. a full disk); 128 + signal when interrupted (SIGTERM, Ctrl-C)
moedrive drive (ckpt_path=PATH | --ckpt PATH | --policy expert|zero) [--tau T] [--routes-per-type N]
               [--seed S] [--out results.json] [--gif-dir DIR]
    closed-loop evaluation over the suite's evaluation routes; writes Bench2Drive leaderboard results. A
    checkpoint trained on other images than the simulator renders (image size, camera, crop) is refused with
    one line naming both, as are a missing checkpoint and --routes-per-type below 1 (exit status 2)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from moedrive.subsets import EMBEDDED_SCENARIO_TYPE_SUBSETS

EVAL_FIRST_INDEX = 500
"""Evaluation routes use suite indices from here on, so they never coincide with recorded training routes
(which start at 0)."""


def _types(value: str | None) -> tuple[str, ...] | None:
    if not value:
        return None
    from moedrive.sim.scenarios import SCENARIO_TYPES

    names = tuple(v.strip() for v in value.split(",") if v.strip())
    unknown = [n for n in names if n not in SCENARIO_TYPES]
    if unknown:
        raise SystemExit(f"unknown scenario type(s) {', '.join(unknown)}; known: {', '.join(SCENARIO_TYPES)}")
    return names


TYPES_HELP = f"comma-separated scenario types (default: all {len(EMBEDDED_SCENARIO_TYPE_SUBSETS)})"


def _camera_args(parser: argparse.ArgumentParser) -> None:
    from moedrive.sim.camera import CameraConfig

    default = CameraConfig()
    parser.add_argument("--camera-height", type=int, default=default.height)
    parser.add_argument("--camera-width", type=int, default=default.width)
    parser.add_argument("--meters-per-pixel", type=float, default=default.meters_per_pixel)


def _camera(args: argparse.Namespace):
    from moedrive.sim.camera import CameraConfig

    return CameraConfig(
        height=args.camera_height, width=args.camera_width, meters_per_pixel=args.meters_per_pixel
    )


def record_main(argv: list[str] | None = None) -> int:
    """``moedrive sim record``: expert clips in the Bench2Drive format."""
    parser = argparse.ArgumentParser(prog="moedrive sim record", description=record_main.__doc__)
    parser.add_argument("--out", required=True, help="folder to write clip folders into")
    parser.add_argument("--routes-per-type", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-routes-per-type", type=int, default=1)
    parser.add_argument("--workers", type=int, default=1, help="parallel recording processes")
    parser.add_argument("--types", default=None, help=TYPES_HELP)
    parser.add_argument("--no-progress", action="store_true")
    _camera_args(parser)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    prog = "moedrive sim record"
    if args.routes_per_type < 1 or args.val_routes_per_type < 0:
        return _fail(prog, "--routes-per-type must be >= 1 and --val-routes-per-type >= 0")
    if args.val_routes_per_type > 0 and args.routes_per_type <= args.val_routes_per_type:
        return _fail(
            prog,
            f"--routes-per-type {args.routes_per_type} with --val-routes-per-type {args.val_routes_per_type} "
            f"records no validation clip (each type keeps at least one training clip): use --routes-per-type "
            f"{args.val_routes_per_type + 1} or more, or --val-routes-per-type 0 for no validation split",
        )

    from moedrive.sim.recorder import (
        RecorderConfig,
        RecordingInterrupted,
        RecordingWriteError,
        record_dataset,
    )

    try:
        summary = record_dataset(
            args.out,
            args.routes_per_type,
            seed=args.seed,
            val_routes_per_type=args.val_routes_per_type,
            config=RecorderConfig(camera=_camera(args)),
            types=_types(args.types),
            workers=args.workers,
            progress=not args.no_progress,
        )
    except RecordingWriteError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except (RecordingInterrupted, KeyboardInterrupt) as exc:
        signum = exc.signum if isinstance(exc, RecordingInterrupted) else 2
        print(
            f"{prog}: interrupted by {_signal_name(signum)}; complete clips are kept, "
            f"re-run the same command to finish {args.out}",
            file=sys.stderr,
        )
        return 128 + signum
    print(json.dumps({k: v for k, v in summary.items() if k != "per_type"}, indent=2))
    return 0 if summary["clips"] > 0 else 1


def _fail(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


#: the camera the embedded simulator renders and ``sim record`` writes (``camera/rgb_front``)
SIM_CAMERA = "rgb_front"


def check_checkpoint_camera(ckpt: str | Path, camera: Any) -> None:
    """Refuse a checkpoint trained on other images than the simulator renders (size, camera, crop), naming both.

    The planner would resize the simulator's frames to the checkpoint's size without a word, and a policy
    trained on another camera (synthetic data, Bench2Drive's front camera) drives on images it never saw.
    """
    from moedrive.inference import CheckpointError, read_checkpoint

    dataset = (read_checkpoint(ckpt).get("datamodule_hyper_parameters") or {}).get("dataset") or {}
    size = dataset.get("image_size")
    trained_camera = dataset.get("camera") if dataset.get("name") == "bench2drive" else dataset.get("name")
    trained = (
        f"{size[0]}x{size[1]}" if size else "an unrecorded size",
        f"camera {trained_camera!r}" if trained_camera else "an unrecorded camera",
    )
    sim = (f"{camera.height}x{camera.width}", f"camera {SIM_CAMERA!r}")
    differs = size is not None and [int(v) for v in size] != [camera.height, camera.width]
    differs = differs or (trained_camera is not None and trained_camera != SIM_CAMERA)
    crop = dataset.get("crop")
    if differs or crop:
        cropped = f", cropped {list(crop)}" if crop else ""
        raise CheckpointError(
            f"{ckpt}: trained on {trained[0]} images from {trained[1]}{cropped}; the simulator renders "
            f"{sim[0]} images from {sim[1]} (train on `moedrive sim record` clips with data=embedded, or set "
            f"--camera-height {size[0] if size else 'H'} --camera-width {size[1] if size else 'W'})"
        )


def _signal_name(signum: int) -> str:
    import signal

    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


#: ``moedrive drive`` flags that take no value: the word after any other ``--flag`` is that flag's value
_DRIVE_SWITCHES = {"--no-progress", "-h", "--help"}


def _split_hydra_style(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """``ckpt_path=...`` / ``tau=...`` style arguments (as the Hydra verbs take them) next to ``--flags``.

    The value of a ``--flag VALUE`` pair stays a value even when it holds ``=`` (moedrive's run folders are
    named ``experiment=geminus,seed=1``: ``--ckpt multirun/.../experiment=geminus/checkpoints/last.ckpt``).
    """
    flags, assignments = [], {}
    for i, arg in enumerate(argv):
        previous = argv[i - 1] if i else ""
        is_value = previous.startswith("-") and "=" not in previous and previous not in _DRIVE_SWITCHES
        if not arg.startswith("-") and "=" in arg and not is_value:
            key, value = arg.split("=", 1)
            assignments[key.strip()] = value
        else:
            flags.append(arg)
    return flags, assignments


def drive_main(argv: list[str] | None = None) -> int:
    """``moedrive drive``: closed-loop evaluation of a checkpoint (or the expert / zero reference policies)."""
    raw = list(sys.argv[1:] if argv is None else argv)
    flags, assignments = _split_hydra_style(raw)
    parser = argparse.ArgumentParser(prog="moedrive drive", description=drive_main.__doc__)
    parser.add_argument(
        "--ckpt", default=assignments.get("ckpt_path"), help="checkpoint to drive (or ckpt_path=...)"
    )
    parser.add_argument("--policy", choices=("planner", "expert", "zero"), default=None)
    parser.add_argument(
        "--tau", type=float, default=float(assignments["tau"]) if "tau" in assignments else None
    )
    parser.add_argument("--routes-per-type", type=int, default=int(assignments.get("routes_per_type", 2)))
    parser.add_argument("--seed", type=int, default=int(assignments.get("seed", 0)))
    parser.add_argument(
        "--first-index", type=int, default=EVAL_FIRST_INDEX, help="first route index per type"
    )
    parser.add_argument("--types", default=None, help=TYPES_HELP)
    parser.add_argument("--out", default=assignments.get("out", "results.json"))
    parser.add_argument("--gif-dir", default=None, help="also write one GIF per scenario type here")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--batch",
        type=int,
        default=1,
        help="routes driven in lock-step by a checkpoint, one batched network call per step (default 1)",
    )
    parser.add_argument(
        "--force-expert",
        metavar="NAME",
        default=None,
        help="route every frame through this expert of the checkpoint (e.g. global, merging; scene: each route "
        "through the expert of its scenario type's subset): a diagnosis of "
        "whether a loss comes from the routing or from the expert",
    )
    parser.add_argument("--no-progress", action="store_true")
    _camera_args(parser)
    args = parser.parse_args(flags)
    if args.batch < 1:
        parser.error(f"--batch must be >= 1, got {args.batch}")
    unknown = sorted(set(assignments) - {"ckpt_path", "tau", "routes_per_type", "seed", "out"})
    if unknown:
        parser.error(
            f"unknown assignment(s) {', '.join(unknown)}; use ckpt_path=, tau=, routes_per_type=, seed=, out="
        )
    policy_kind = args.policy or ("planner" if args.ckpt else None)
    if policy_kind is None:
        parser.error("give a checkpoint (ckpt_path=PATH or --ckpt PATH) or --policy expert|zero")
    if policy_kind == "planner" and not args.ckpt:
        parser.error("--policy planner needs a checkpoint")
    if args.force_expert is not None and policy_kind != "planner":
        parser.error(f"--force-expert needs a checkpoint (the {policy_kind} policy has no experts)")
    if args.force_expert is not None and args.tau is not None:
        parser.error("--force-expert takes every frame: --tau would change nothing")
    prog = "moedrive drive"
    if args.routes_per_type < 1:
        return _fail(prog, f"--routes-per-type must be >= 1, got {args.routes_per_type}")
    if args.ckpt and policy_kind == "planner":
        if not Path(args.ckpt).expanduser().is_file():
            return _fail(prog, f"--ckpt {args.ckpt}: no such file")
        check_checkpoint_camera(args.ckpt, _camera(args))  # a CheckpointError: one line, exit 2 (cli.main)

    from moedrive.sim.closed_loop import EpisodeConfig, evaluate_suite
    from moedrive.sim.policies import policy_factory
    from moedrive.sim.scenarios import suite

    factory = policy_factory(
        policy_kind, args.ckpt, args.tau, device=args.device, force_expert=args.force_expert
    )
    if args.force_expert is not None:
        # built now: a name the checkpoint's model has not is one line naming its experts, before any route;
        # the drive then uses this policy rather than loading the checkpoint again
        built, make = [factory()], factory
        factory = lambda: built.pop() if built else make()  # noqa: E731

    routes = suite(
        args.routes_per_type, base_seed=args.seed, types=_types(args.types), first_index=args.first_index
    )
    config = EpisodeConfig(camera=_camera(args))
    label = f"drive {policy_kind}" + (f" {Path(args.ckpt).name}" if args.ckpt else "")
    label += f" (every frame: {args.force_expert})" if args.force_expert else ""
    data = evaluate_suite(
        factory,
        routes,
        args.out,
        config=config,
        progress=not args.no_progress,
        label=label,
        batch=args.batch,
    )
    if args.gif_dir:
        from moedrive.sim.render import render_route_gif

        policy = factory()
        seen: set[str] = set()
        for spec in routes:
            if spec.sim_type not in seen:
                seen.add(spec.sim_type)
                render_route_gif(spec, policy, Path(args.gif_dir) / f"{spec.name}.gif", config=config)
    summary = data["_checkpoint"]["global_record"]
    print(
        json.dumps(
            {
                "out": str(args.out),
                "policy": policy_kind,
                **({"force_expert": args.force_expert} if args.force_expert else {}),
                "routes": len(routes),
                "driving_score": summary["driving_score"],
                "success_rate": summary["success_rate"],
                "ability_success": summary["ability_success"],
                "multi_ability_mean": summary["multi_ability_mean"],
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(drive_main())
