"""The benchmark suites. Each returns table rows: a measured case, its baseline from the same run, their ratio.

=============  =================================================================================================
``inference``  latency per frame of each ablation vs SingleExpert at batch 1 and 96, paper and embedded configs
``head``       router + chosen expert (encoders excluded) vs one plain TCP GRU decoder, batch 1 and 96
``train``      training samples/s (forward, losses, backward, Adam step) of each ablation vs SingleExpert
``loader``     Bench2Drive loader samples/s vs decoding + resizing the same JPEGs alone, same workers
``tau_sweep``  one routing pass + 11 thresholds vs one plain evaluation pass over the same loader
``startup``    peak RSS of ``--help``, ``data index``, ``b2d-score`` in fresh processes; torch imported or not
``cache``      frame-cache formats; the cache's bytes vs the source JPEGs; its loader vs its own decode bound
``closed_loop``  the embedded simulator's work per frame (render + physics) vs the planner it evaluates
=============  =================================================================================================
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from moedrive.bench.models import (
    ABLATIONS,
    BASELINE,
    EMBEDDED,
    PAPER,
    Setup,
    build_policies,
    calibrate_router,
    slice_batch,
    synthetic_batch,
)
from moedrive.bench.reference import TCPDecoder
from moedrive.bench.timing import Timings, interleaved
from moedrive.types import TARGET_POINT, Batch

Log = Callable[[str], None]


@dataclass
class Row:
    """One line of the table. ``ratio`` is case / baseline of ``value`` (a latency or a throughput)."""

    suite: str
    setup: str
    batch: int | None
    case: str
    baseline: str
    value: float
    baseline_value: float
    unit: str
    ratio: float
    spread: float | None = None
    """Relative interquartile range of the case's rounds (noise)."""
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Settings:
    """Sizes and repeat counts; :meth:`quick` is the smoke-test size (ratios are then only indicative)."""

    quick: bool = False
    full: bool = False
    """Measure the paper config at batch 96 end to end (about 90 s per forward on 2 CPU cores) instead of composing it."""
    seed: int = 0
    ablations: tuple[str, ...] = ABLATIONS
    """Experiments compared (the baseline, SingleExpert, must be among them)."""
    big_batch: int = 96
    paper_image_size: tuple[int, int] = PAPER.image_size
    """The paper config's input size (``--quick`` shrinks it: its ratios are not the benchmark's)."""
    paper_b1_rounds: int = 15
    paper_b96_backbone_batch: int = 4
    paper_b96_backbone_rounds: int = 3
    b96_rounds: int = 9
    small_b1_rounds: int = 25
    small_b1_inner: int = 20
    head_b1_rounds: int = 31
    head_b1_inner: int = 50
    head_b96_rounds: int = 11
    train_batch: int = 96
    train_warmup: int = 2
    train_rounds: int = 9
    loader_clips: int = 12
    loader_source_size: tuple[int, int] = (900, 1600)
    loader_batch: int = 32
    loader_batches: int = 5
    loader_rounds: int = 7
    cache_clips: int = 8
    cache_source_size: tuple[int, int] = (900, 1600)
    cache_frames: int = 46
    """Annotations per generated cache clip (``cache_frames - 26`` samples each)."""
    cache_format_frames: int = 48
    cache_rounds: int = 15
    tau_samples: int = 480
    tau_batch: int = 96
    tau_rounds: int = 3
    warmup: int = 1
    clock: str = "wall"
    deadline: float | None = None
    """``time.perf_counter()`` after which the running suite does only the minimum rounds (set per suite)."""
    """``wall`` or ``cpu`` (thread CPU time; only meaningful with one torch thread). The loader is always wall."""

    @classmethod
    def quick_settings(cls, seed: int = 0) -> Settings:
        return cls(
            quick=True,
            seed=seed,
            ablations=("single_expert", "geminus"),
            big_batch=32,
            paper_image_size=(64, 224),
            paper_b1_rounds=1,
            paper_b96_backbone_batch=1,
            paper_b96_backbone_rounds=1,
            b96_rounds=1,
            small_b1_rounds=2,
            small_b1_inner=3,
            head_b1_rounds=3,
            head_b1_inner=5,
            head_b96_rounds=2,
            train_batch=16,
            train_warmup=1,
            train_rounds=1,
            loader_clips=2,
            loader_source_size=(225, 400),
            loader_batch=32,  # the batch size of the full run: per-batch costs weigh the same
            loader_batches=4,
            loader_rounds=3,
            cache_clips=2,
            cache_frames=30,
            cache_format_frames=6,
            cache_rounds=5,  # one short round is noise; five take ~3 s
            tau_samples=96,
            tau_batch=48,
            tau_rounds=1,
        )


def _rows_vs_baseline(
    suite: str,
    setup: str,
    batch: int | None,
    timings: Timings,
    baseline: str,
    per: float,
    unit: str,
    throughput: bool = False,
    notes: dict[str, str] | None = None,
) -> list[Row]:
    """Rows for every case of ``timings`` against ``baseline``; ``per`` divides seconds (e.g. per frame)."""
    rows = []
    for case in timings.seconds:
        if case == baseline:
            continue
        if throughput:
            value = per / timings.median(case)
            base = per / timings.median(baseline)
            ratio = 1.0 / timings.ratio(case, baseline)
        else:
            value = 1e3 * timings.median(case) / per
            base = 1e3 * timings.median(baseline) / per
            ratio = timings.ratio(case, baseline)
        rows.append(
            Row(
                suite,
                setup,
                batch,
                case,
                baseline,
                value,
                base,
                unit,
                ratio,
                timings.spread(case),
                (notes or {}).get(case, ""),
            )
        )
    return rows


def loader_vs_decode(
    settings: Settings,
    log: Log,
    root: str,
    cfg: dict[str, Any],
    workers: int,
    *,
    rounds: int,
    suite: str,
    setup: str,
    describe: str,
    source: str = "jpeg",
) -> Row:
    """The loader against its decode bound on ``root`` (:func:`~moedrive.data.bench2drive.throughput.
    compare_loader_to_decode`, ``rounds`` rounds of ``settings.loader_batches`` batches, ``workers``): the
    rates are samples per CPU-second of the producing processes (workers, or this one; wall time where no CPU
    time was read), the work done, which the scheduler of a shared machine does not change; the ratio is the
    median of per-round ratios, and the note adds ``describe``, the rounds and the wall-clock ratio."""
    from moedrive.data.bench2drive import throughput

    results = throughput.compare_loader_to_decode(
        root,
        "train",
        workers,
        settings.loader_batch,
        settings.loader_batches,
        rounds,
        cfg=cfg,
        source=source,
        deadline=settings.deadline,
        log=log,
    )
    expected = "frame cache" if source == "cache" else "jpeg"
    assert all(r["source"] == expected for r in results["loader"]), results["loader"][0]
    timings = Timings.from_rates(results)
    wall = {case: [r["samples_per_s"] for r in rounds_] for case, rounds_ in results.items()}
    clock = "CPU time" if results["loader"][-1]["samples_per_cpu_s"] else "wall time"
    wall_ratio = statistics.median(a / b for a, b in zip(wall["loader"], wall["decode_bound"]))
    return Row(
        suite,
        setup,
        settings.loader_batch,
        "loader",
        "decode_bound",
        1.0 / timings.median("loader"),
        1.0 / timings.median("decode_bound"),
        "samples/CPU-s" if clock == "CPU time" else "samples/s",
        1.0 / timings.ratio("loader", "decode_bound"),
        timings.spread("loader"),
        f"{describe}; {clock}, {len(wall['loader'])} interleaved rounds; wall-clock ratio {wall_ratio:.2f} "
        f"({statistics.median(wall['loader']):.0f} vs {statistics.median(wall['decode_bound']):.0f} samples/s)",
    )


def _progress(log: Log, what: str, total: int) -> Callable[[int], None]:
    def report(r: int) -> None:
        log(f"  {what}: round {r + 1}/{total}")

    return report


class _Constant(nn.Module):
    """Stands in for an encoder: returns a fixed output (what the head / composed measurements need)."""

    def __init__(self, value: Tensor, out_dim: int) -> None:
        super().__init__()
        self.value = value
        self.out_dim = out_dim

    def forward(self, *args: Any) -> Tensor:
        return self.value


@contextlib.contextmanager
def _image_feature_fixed(policy: nn.Module, image_feature: Tensor) -> Iterator[None]:
    """The policy runs everything but its image encoder, which returns ``image_feature``."""
    encoder = policy.image_encoder
    policy.image_encoder = _Constant(image_feature, encoder.out_dim)
    try:
        yield
    finally:
        policy.image_encoder = encoder


@contextlib.contextmanager
def _encode_fixed(policy: nn.Module, feature: Tensor) -> Iterator[None]:
    """``policy.encode`` returns ``feature`` (router + experts only: the head)."""
    policy.encode = lambda batch: (feature, feature)  # type: ignore[method-assign]
    try:
        yield
    finally:
        del policy.encode


def _utilisation_note(policy: nn.Module, batch: Batch) -> str:
    with torch.inference_mode():
        assignment = policy(batch).routing.assignment
    counts = torch.bincount(assignment, minlength=len(policy.expert_names)).tolist()
    return "experts used " + "/".join(str(c) for c in counts)


# ---------------------------------------------------------------------------------------------------------------
def inference_suite(settings: Settings, log: Log) -> list[Row]:
    """(a) latency per frame, each ablation vs SingleExpert; paper and embedded configs at batch 1 and 96."""
    rows: list[Row] = []
    big = settings.big_batch
    paper = dataclasses.replace(PAPER, image_size=tuple(settings.paper_image_size))
    for setup in (EMBEDDED, paper):
        log(f"inference: building the five ablations, {setup.label}")
        policies = build_policies(setup, settings.ablations, seed=settings.seed)
        batch = synthetic_batch(big, setup.image_size, seed=settings.seed, teacher=False)
        image_feature = None
        features: dict[str, Tensor] = {}
        with torch.inference_mode():
            if (
                setup.name == PAPER.name
            ):  # a batch of 96 through ResNet-34 costs ~90 s here: a few real frames, jittered
                k = max(settings.paper_b96_backbone_batch, 2)
                real = policies[BASELINE].image_encoder(batch["image"][:k])
                image_feature = _jitter_rows(real, big, settings.seed, nonnegative=False)
            for (
                name,
                p,
            ) in policies.items():  # each policy's own router input (F, or its shared join's output)
                with contextlib.ExitStack() as stack:
                    if image_feature is not None:
                        stack.enter_context(_image_feature_fixed(p, image_feature))
                    features[name] = p.encode(batch)[0]
        for name, policy in policies.items():
            calibrate_router(policy, features[name])
        one = slice_batch(batch, 1)

        # batch 1: the closed-loop case, end to end
        rounds = settings.paper_b1_rounds if setup.name == PAPER.name else settings.small_b1_rounds
        inner = 1 if setup.name == PAPER.name else settings.small_b1_inner
        cases = {name: (lambda p=p, one=one: p(one)) for name, p in policies.items()}
        log(f"inference {setup.name} b1: {len(cases)} ablations x {rounds} rounds x {inner} calls")
        with torch.inference_mode():
            timings = interleaved(
                cases,
                rounds,
                settings.warmup,
                inner,
                _progress(log, f"{setup.name} b1", settings.warmup + rounds),
                clock=settings.clock,
                deadline=settings.deadline,
            )
        rows += _rows_vs_baseline("inference", setup.short, 1, timings, BASELINE, 1, "ms/frame")

        # batch 96
        if setup.name == PAPER.name and not settings.full:
            assert image_feature is not None
            rows += _paper_big_batch_composed(policies, batch, image_feature, setup, settings, log)
        else:
            cases = {name: (lambda p=p, b=batch: p(b)) for name, p in policies.items()}
            rounds = settings.b96_rounds if setup.name == EMBEDDED.name else max(1, settings.b96_rounds // 9)
            log(f"inference {setup.name} b{big}: {len(cases)} ablations x {rounds} rounds")
            notes = {name: _utilisation_note(p, batch) for name, p in policies.items()}
            with torch.inference_mode():
                timings = interleaved(
                    cases,
                    rounds,
                    settings.warmup,
                    1,
                    _progress(log, f"{setup.name} b{big}", settings.warmup + rounds),
                    clock=settings.clock,
                    deadline=settings.deadline,
                )
            rows += _rows_vs_baseline(
                "inference", setup.short, big, timings, BASELINE, big, "ms/frame", notes=notes
            )
        del policies
    return rows


def _jitter_rows(feature: Tensor, rows: int, seed: int, nonnegative: bool = True) -> Tensor:
    """``rows`` feature vectors from a few real ones: repeated, with noise of their own spread."""
    if feature.shape[0] >= rows:
        return feature[:rows]
    g = torch.Generator().manual_seed(seed)
    reps = feature.repeat(math.ceil(rows / feature.shape[0]), 1)[:rows]
    spread = feature.std(0, keepdim=True) if feature.shape[0] > 1 else feature.abs().mean() * 0.1
    out = reps + torch.randn(reps.shape, generator=g) * (spread + 1e-3)
    return out.clamp_min(0) if nonnegative else out


def _paper_big_batch_composed(
    policies: dict[str, nn.Module],
    batch: Batch,
    image_feature: Tensor,
    setup: Setup,
    settings: Settings,
    log: Log,
) -> list[Row]:
    """Paper config at batch 96 as backbone + rest: the ResNet-34 forward is the same module in every ablation,
    so it is timed once (per frame, at a smaller batch) and added to each ablation's own remainder (measurement
    encoder, join, router, experts) timed at batch 96 on real backbone features."""
    big = settings.big_batch
    k = settings.paper_b96_backbone_batch
    baseline = policies[BASELINE]
    small = slice_batch(batch, k)
    log(
        f"inference paper b{big} (composed): ResNet-34 at batch {k} x {settings.paper_b96_backbone_rounds} rounds"
    )
    with torch.inference_mode():
        backbone = interleaved(
            {"backbone": lambda: baseline.image_encoder(small["image"])},
            settings.paper_b96_backbone_rounds,
            settings.warmup,
            clock=settings.clock,
            deadline=settings.deadline,
        )
    per_frame = backbone.median("backbone") / k
    with contextlib.ExitStack() as stack:
        for p in policies.values():
            stack.enter_context(_image_feature_fixed(p, image_feature))
        notes = {name: _utilisation_note(p, batch) for name, p in policies.items()}
        cases = {name: (lambda p=p: p(batch)) for name, p in policies.items()}
        log(
            f"inference paper b{big} (composed): remainder, {len(cases)} ablations x {settings.b96_rounds} rounds"
        )
        with torch.inference_mode():
            rest = interleaved(
                cases,
                settings.b96_rounds,
                settings.warmup,
                1,
                _progress(log, f"paper b{big} rest", settings.warmup + settings.b96_rounds),
                clock=settings.clock,
                deadline=settings.deadline,
            )
    # per round: (96 * backbone per frame + rest) / same for the baseline
    composed = Timings({name: [big * per_frame + t for t in rest.seconds[name]] for name in rest.seconds})
    note = (
        f"composed: ResNet-34 {1e3 * per_frame:.0f} ms/frame (timed at batch {k}) + remainder at batch {big}"
    )
    rows = _rows_vs_baseline(
        "inference",
        setup.short,
        big,
        composed,
        BASELINE,
        big,
        "ms/frame",
        notes={n: f"{note}; {notes[n]}" for n in notes},
    )
    rows += _rows_vs_baseline(
        "inference-rest", setup.short, big, rest, BASELINE, big, "ms/frame", notes=notes
    )
    return rows


# ---------------------------------------------------------------------------------------------------------------
def head_suite(settings: Settings, log: Log) -> list[Row]:
    """(b) router + chosen expert (policy.forward with the encoders cut out) vs one nn.GRUCell TCP decoder."""
    big = settings.big_batch
    policies = build_policies(EMBEDDED, settings.ablations, seed=settings.seed)
    batch = synthetic_batch(big, EMBEDDED.image_size, seed=settings.seed, teacher=False)
    with (
        torch.inference_mode()
    ):  # each policy's own router/bank input: F (per-expert join) or the join output
        features = {name: p.encode(batch)[0] for name, p in policies.items()}
    for name, policy in policies.items():
        calibrate_router(policy, features[name])
    # the baseline is one TCP planner of GEMINUS' layout: with the paper's per-expert join it has that join too
    reference = policies.get("geminus", policies[BASELINE])
    expert_join = tuple(int(w) for w in getattr(reference.experts.config, "join", ()) or ())
    torch.manual_seed(settings.seed)
    gru = TCPDecoder(input_dim=reference.feature_dim, join=expert_join).eval()
    gru_feature = features["geminus" if "geminus" in policies else BASELINE]
    rows: list[Row] = []
    for size, rounds, inner in (
        (1, settings.head_b1_rounds, settings.head_b1_inner),
        (big, settings.head_b96_rounds, 1),
    ):
        sub = slice_batch(batch, size)
        f, target = gru_feature[:size], sub[TARGET_POINT]
        with contextlib.ExitStack() as stack:
            for name, p in policies.items():
                stack.enter_context(_encode_fixed(p, features[name][:size]))
            cases: dict[str, Callable[[], Any]] = {"gru_decoder": lambda f=f, t=target: gru(f, t)}
            cases.update({name: (lambda p=p, b=sub: p(b)) for name, p in policies.items()})
            notes = {name: _utilisation_note(p, sub) for name, p in policies.items()}
            log(f"head b{size}: {len(cases)} cases x {rounds} rounds x {inner} calls")
            with torch.inference_mode():
                timings = interleaved(
                    cases,
                    rounds,
                    settings.warmup,
                    inner,
                    _progress(log, f"head b{size}", settings.warmup + rounds),
                    clock=settings.clock,
                    deadline=settings.deadline,
                )
        layout = (
            f"F {reference.feature_dim} + join {'-'.join(map(str, expert_join))}" if expert_join else "256"
        )
        rows += _rows_vs_baseline(
            "head", f"planner feature {layout}", size, timings, "gru_decoder", 1, "ms/call", notes=notes
        )
    return rows


# ---------------------------------------------------------------------------------------------------------------
def train_suite(settings: Settings, log: Log) -> list[Row]:
    """(c) training step throughput (forward, GEMINUS losses, backward, Adam step), embedded config."""
    from moedrive.bench.models import model_configs
    from moedrive.models.losses import compute_losses
    from moedrive.training.module import MoEDriveModule

    size = settings.train_batch
    batch = synthetic_batch(size, EMBEDDED.image_size, seed=settings.seed, teacher=True)
    modules, optimizers = {}, {}
    for name, cfg in model_configs(settings.ablations, EMBEDDED.encoder).items():
        torch.manual_seed(settings.seed)
        module = MoEDriveModule(model=cfg)
        with torch.no_grad():
            feature = module.policy.eval().encode(batch)[0]
        calibrate_router(module.policy, feature)
        module.train()
        modules[name] = module
        optimizers[name] = module.configure_optimizers()["optimizer"]

    def step(module: MoEDriveModule, optimizer: torch.optim.Optimizer) -> None:
        # MoEDriveModule.training_step without its self.log calls (no Trainer here)
        output = module.policy(batch)
        loss = compute_losses(output, batch, module.policy.router, module.loss_weights)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    cases = {name: (lambda m=m, o=optimizers[name]: step(m, o)) for name, m in modules.items()}
    log(
        f"train b{size}: {len(cases)} ablations x {settings.train_rounds} rounds (+{settings.train_warmup} warm-up)"
    )
    timings = interleaved(
        cases,
        settings.train_rounds,
        settings.train_warmup,
        1,
        _progress(log, "train", settings.train_warmup + settings.train_rounds),
        clock=settings.clock,
        deadline=settings.deadline,
    )
    return _rows_vs_baseline("train", "embedded", size, timings, BASELINE, size, "samples/s", throughput=True)


# ---------------------------------------------------------------------------------------------------------------
def loader_suite(settings: Settings, log: Log) -> list[Row]:
    """(d) Bench2Drive loader on generated clips vs decoding + resizing the same JPEGs, same worker count."""
    from moedrive.data.bench2drive.generator import write_dataset
    from moedrive.scenarios import SCENARIO_TYPE_SUBSETS
    from moedrive.training.datamodule import auto_workers

    workers = auto_workers()
    n_frames = 40  # a clip of n frames has n - 26 samples
    with tempfile.TemporaryDirectory(prefix="moedrive-bench-") as root:
        types = sorted(SCENARIO_TYPE_SUBSETS)
        names = [
            f"{types[k % len(types)]}_Town05_Route{3000 + k}_Weather1" for k in range(settings.loader_clips)
        ]
        log(
            f"loader: writing {len(names)} generated clips ({settings.loader_source_size[0]}x{settings.loader_source_size[1]} JPEGs)"
        )
        write_dataset(
            root,
            names,
            link=True,
            n_frames=n_frames,
            image_size=settings.loader_source_size,
            image_frames=range(n_frames - 26),
        )
        describe = (
            f"{workers} worker(s), {settings.loader_source_size[0]}x{settings.loader_source_size[1]} JPEG -> "
            f"{PAPER.image_size[0]}x{PAPER.image_size[1]}, batch {settings.loader_batch}"
        )
        cfg = {"cache": False, "image_size": list(PAPER.image_size)}
        row = loader_vs_decode(
            settings, log, root, cfg, workers, rounds=settings.loader_rounds, suite="loader",
            setup="bench2drive generated", describe=describe,
        )  # fmt: skip
    return [row]


# ---------------------------------------------------------------------------------------------------------------
def tau_sweep_suite(settings: Settings, log: Log) -> list[Row]:
    """(e) collect_routing_pass + metrics_for_tau for 11 thresholds vs one plain evaluation pass (same loader)."""
    from torch.utils.data import DataLoader

    from moedrive.bench.models import model_configs
    from moedrive.data.synthetic import SyntheticConfig, SyntheticDrivingDataset
    from moedrive.evaluation import tau_sweep
    from moedrive.training.metrics import RoutingStats, WaypointL2, metrics_dict
    from moedrive.training.module import MoEDriveModule
    from moedrive.types import SCENARIO, SCENARIO_MULTI, WAYPOINTS

    cfg = model_configs(["geminus"], EMBEDDED.encoder)["geminus"]
    torch.manual_seed(settings.seed)
    module = MoEDriveModule(model=cfg).eval()
    data = SyntheticDrivingDataset(
        SyntheticConfig(
            num_samples={"val": settings.tau_samples},
            image_size=list(EMBEDDED.image_size),
            seed=settings.seed,
        ),
        "val",
    )
    loader = DataLoader(data, batch_size=settings.tau_batch, shuffle=False, num_workers=0)
    with torch.inference_mode():
        feature = module.policy.encode(next(iter(loader)))[0]
    calibrate_router(module.policy, feature)
    policy = module.policy
    taus = tau_sweep.DEFAULT_TAUS

    def one_pass() -> dict[str, Any]:
        """What ``moedrive test`` computes per evaluation: policy in eval mode + the open-loop metrics."""
        l2, routing = WaypointL2(), RoutingStats(len(policy.expert_names))
        with torch.inference_mode():
            for batch in loader:
                out = policy(batch)
                l2.update(out.waypoints, batch[WAYPOINTS])
                predicted = policy.router.predicted_scenario(out.routing)
                routing.update(
                    out.routing.assignment, batch[SCENARIO], batch[SCENARIO_MULTI].bool(), predicted
                )
            values = routing.compute()
            return metrics_dict(
                l2.compute(), values, policy.expert_names, bool(values["has_accuracy"]), int(l2.count.item())
            )

    def sweep_pass() -> dict[float, dict[str, Any]]:
        record = tau_sweep.collect_routing_pass(module, loader)
        return {tau: tau_sweep.metrics_for_tau(record, tau) for tau in taus}

    plain, swept = one_pass(), sweep_pass()
    agree = abs(plain["l2_avg"] - swept[0.5]["l2_avg"]) <= 1e-4 * max(1.0, abs(plain["l2_avg"]))
    cases = {"one_pass": one_pass, "sweep_11": sweep_pass}
    log(f"tau sweep: {settings.tau_samples} samples, {len(taus)} thresholds, {settings.tau_rounds} rounds")
    timings = interleaved(
        cases,
        settings.tau_rounds,
        settings.warmup,
        1,
        _progress(log, "tau sweep", settings.warmup + settings.tau_rounds),
        clock=settings.clock,
        deadline=settings.deadline,
    )
    note = f"{len(taus)} taus; sweep at tau=0.5 {'matches' if agree else 'DIFFERS FROM'} the plain pass (L2)"
    return _rows_vs_baseline(
        "tau_sweep",
        "embedded geminus",
        settings.tau_batch,
        timings,
        "one_pass",
        1,
        "ms/pass",
        notes={"sweep_11": note},
    )


# ---------------------------------------------------------------------------------------------------------------
DISPATCH_BASELINE = "grouped"


def dispatch_suite(settings: Settings, log: Log) -> list[Row]:
    """Expert dispatch schemes against each other (vs ``grouped``): the measurement behind ``dispatch: auto``.

    Bank alone (GEMINUS' 6-expert bank, samples routed to the scene experts by label) at batch 1 and 96 in
    inference, and at batch 96 forward + backward; then whole GEMINUS training steps (embedded config) per scheme.
    """
    import copy

    from moedrive.bench.models import model_configs
    from moedrive.models.experts import DISPATCH_MODES
    from moedrive.models.losses import compute_losses
    from moedrive.training.module import MoEDriveModule

    modes = [m for m in DISPATCH_MODES if m != "auto"]
    size = settings.train_batch
    batch = synthetic_batch(size, EMBEDDED.image_size, seed=settings.seed, teacher=True)
    cfg = model_configs(["geminus"], EMBEDDED.encoder)["geminus"]
    torch.manual_seed(settings.seed)
    base = MoEDriveModule(model=cfg)
    with torch.no_grad():
        feature = base.policy.eval().encode(batch)[0]
    bank = base.policy.experts
    scene = batch["scenario"] + 1  # GEMINUS' scene experts by label (training routing)
    target = batch[TARGET_POINT]
    rows: list[Row] = []

    def bank_mode(mode: str) -> nn.Module:
        copy_ = copy.deepcopy(bank)
        copy_.config = copy.copy(bank.config)
        copy_.config.dispatch = mode
        return copy_

    banks = {m: bank_mode(m) for m in modes}
    for n in (1, size):
        f, t, index = feature[:n], target[:n], scene[:n]
        for b in banks.values():
            b.eval()
        cases = {m: (lambda b=b, f=f, t=t, i=index: b(f, t, i)) for m, b in banks.items()}
        rounds = settings.head_b1_rounds if n == 1 else settings.head_b96_rounds
        inner = settings.head_b1_inner if n == 1 else 1
        log(f"dispatch: bank inference b{n}, {len(cases)} schemes x {rounds} rounds")
        with torch.inference_mode():
            timings = interleaved(
                cases, rounds, settings.warmup, inner, clock=settings.clock, deadline=settings.deadline
            )
        rows += _rows_vs_baseline(
            "dispatch-bank-eval", "geminus bank", n, timings, DISPATCH_BASELINE, 1, "ms/call"
        )

    def fwd_bwd(b: nn.Module) -> None:
        f = feature.clone().requires_grad_()
        out = b(f, target, scene)
        (out.waypoints.square().mean() + out.value.square().mean() + out.feature.square().mean()).backward()

    def fwd_bwd_constant(b: nn.Module) -> None:
        f = feature.clone().requires_grad_()
        out = b(f, target, 0)
        (out.waypoints.square().mean() + out.value.square().mean() + out.feature.square().mean()).backward()

    for b in banks.values():
        b.train()
    cases = {m: (lambda b=b: fwd_bwd(b)) for m, b in banks.items()}
    cases["constant (global, int index)"] = lambda b=banks[DISPATCH_BASELINE]: fwd_bwd_constant(b)

    log(f"dispatch: bank forward+backward b{size}, {len(cases)} cases x {settings.head_b96_rounds} rounds")
    timings = interleaved(
        cases, settings.head_b96_rounds, settings.warmup, 1, clock=settings.clock, deadline=settings.deadline
    )
    rows += _rows_vs_baseline(
        "dispatch-bank-train", "geminus bank", size, timings, DISPATCH_BASELINE, 1, "ms/step"
    )

    modules, optimizers = {}, {}
    for m in modes:
        mcfg = copy.deepcopy(cfg)
        mcfg["experts"]["dispatch"] = m
        torch.manual_seed(settings.seed)
        modules[m] = MoEDriveModule(model=mcfg).train()
        optimizers[m] = modules[m].configure_optimizers()["optimizer"]

    def step(module: MoEDriveModule, optimizer: torch.optim.Optimizer) -> None:
        output = module.policy(batch)
        loss = compute_losses(output, batch, module.policy.router, module.loss_weights)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    cases = {m: (lambda mod=mod, o=optimizers[m]: step(mod, o)) for m, mod in modules.items()}
    log(f"dispatch: GEMINUS training step b{size}, {len(cases)} schemes x {settings.train_rounds} rounds")
    timings = interleaved(
        cases,
        settings.train_rounds,
        settings.train_warmup,
        1,
        clock=settings.clock,
        deadline=settings.deadline,
    )
    rows += _rows_vs_baseline(
        "dispatch-train-step",
        "embedded geminus",
        size,
        timings,
        DISPATCH_BASELINE,
        size,
        "samples/s",
        throughput=True,
    )
    return rows


def startup_suite(settings: Settings, log: Log) -> list[Row]:
    from moedrive.bench.startup import startup_suite as run

    return run(settings, log)


def cache_suite(settings: Settings, log: Log) -> list[Row]:
    from moedrive.bench.cache_suite import cache_suite as run

    return run(settings, log)


def closed_loop_suite(settings: Settings, log: Log) -> list[Row]:
    from moedrive.bench.closed_loop_suite import closed_loop_suite as run

    return run(settings, log)


SUITES: dict[str, Callable[[Settings, Log], list[Row]]] = {
    "inference": inference_suite,
    "head": head_suite,
    "train": train_suite,
    "loader": loader_suite,
    "tau_sweep": tau_sweep_suite,
    "dispatch": dispatch_suite,
    "startup": startup_suite,
    "cache": cache_suite,
    "closed_loop": closed_loop_suite,
}
DEFAULT_SUITES = ("startup", "inference", "head", "train", "loader", "cache", "tau_sweep", "closed_loop")
"""What ``moedrive bench`` runs unless ``--suites`` says otherwise (``dispatch`` is the scheme comparison)."""
