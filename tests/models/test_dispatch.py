"""Expert dispatch: every scheme computes the same function (values and gradients), unchosen experts do no work at
inference (their join layers included, in the paper layout where each expert owns its join), and the runtime
options (channels-last, bf16, torch.compile) keep eager fp32's outputs."""

from __future__ import annotations

import copy
from collections.abc import Callable

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode

from moedrive.models.acceleration import (
    AccelerationError,
    RuntimeOptions,
    apply_runtime,
    compile_available,
)
from moedrive.models.experts import (
    DISPATCH_MODES,
    GRUExpertBank,
    GRUExpertConfig,
    LoRAExpertBank,
    LoRAExpertConfig,
)
from moedrive.models.policy import DrivingPolicy
from moedrive.testing import random_batch, tiny_model

NAMES = ["global", "merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"]
MODES = [m for m in DISPATCH_MODES]  # auto, gather, grouped, segment
LAYOUTS = {"shared": (256, []), "per_expert": (48, [64, 256])}
"""layout -> (bank input width, the bank's own join widths): the shared join feeds 256-d planner features; in the
paper layout each expert maps F (here 48-d, small for speed) through its own join to 256."""


def _bank(
    kind: str, dispatch: str = "auto", names: list[str] = NAMES, dropout: float = 0.0, layout: str = "shared"
):
    torch.manual_seed(0)
    width, join = LAYOUTS[layout]
    if kind == "gru":
        return GRUExpertBank(GRUExpertConfig(join=join, dispatch=dispatch, dropout=dropout), names, width)
    bank = LoRAExpertBank(LoRAExpertConfig(join=join, dispatch=dispatch, dropout=dropout), names, width)
    with torch.no_grad():  # adapters that differ from the shared decoder (B starts at zero)
        for module in bank.modules():
            if hasattr(module, "lora_b"):
                module.lora_b.normal_(0.0, 0.05)
    return bank


def _with_dispatch(bank, dispatch: str):
    other = copy.deepcopy(bank)
    other.config = copy.copy(bank.config)
    other.config.dispatch = dispatch
    return other


def _inputs(n: int, seed: int = 1, layout: str = "shared"):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, LAYOUTS[layout][0], generator=g), torch.randn(n, 2, generator=g) * 5


INDICES = {
    "one sample": torch.tensor([3]),
    "a subset of experts": torch.tensor([1, 4, 4, 1, 5, 1, 4]),
    "every expert": torch.tensor([0, 1, 2, 3, 4, 5, 5, 0, 2, 3, 1]),
}


# -- values ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("kind", ["gru", "lora"])
@pytest.mark.parametrize("case", list(INDICES))
def test_every_dispatch_mode_equals_the_all_experts_path(kind, case, layout):
    index = INDICES[case]
    base = _bank(kind, layout=layout).eval()
    feature, target = _inputs(len(index), layout=layout)
    with torch.no_grad():
        every = base(feature, target, None)
        rows = torch.arange(len(index))
        expected = {k: getattr(every, k)[index, rows] for k in ("waypoints", "value", "feature")}
        for mode in MODES:
            out = _with_dispatch(base, mode)(feature, target, index)
            for key, want in expected.items():
                got = getattr(out, key)
                assert got.shape == want.shape, (mode, key)
                torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5, msg=f"{mode} {key}")


@pytest.mark.parametrize("kind", ["gru", "lora"])
def test_int_index_runs_that_expert_on_every_sample(kind):
    bank = _bank(kind).eval()
    feature, target = _inputs(5)
    with torch.no_grad():
        every = bank(feature, target, None)
        for e in range(len(NAMES)):
            out = bank(feature, target, e)
            torch.testing.assert_close(out.waypoints, every.waypoints[e], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(out.feature, every.feature[e], atol=1e-5, rtol=1e-5)
            tensor_index = bank(feature, target, torch.full((5,), e))
            torch.testing.assert_close(out.waypoints, tensor_index.waypoints, atol=1e-6, rtol=1e-6)
    with pytest.raises(IndexError):
        bank(feature, target, len(NAMES))


# -- gradients ---------------------------------------------------------------------------------------------------
def _gradients(bank, feature, target, index) -> dict[str, torch.Tensor]:
    bank.zero_grad(set_to_none=True)
    f = feature.clone().requires_grad_()
    out = bank(f, target, index)
    loss = out.waypoints.square().sum() + out.value.sum() + out.feature.square().mean()
    loss.backward()
    grads = {name: p.grad for name, p in bank.named_parameters() if p.grad is not None}
    grads["<feature>"] = f.grad
    return grads


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("kind", ["gru", "lora"])
@pytest.mark.parametrize("case", ["a subset of experts", "every expert"])
def test_gradients_agree_between_dispatch_modes(kind, case, layout):
    index = INDICES[case]
    base = _bank(kind, dropout=0.0, layout=layout).train()  # dropout 0: modes consume randomness differently
    feature, target = _inputs(len(index), layout=layout)
    per_mode = {mode: _gradients(_with_dispatch(base, mode), feature, target, index) for mode in MODES}
    reference = per_mode["gather"]
    for mode, grads in per_mode.items():
        assert grads.keys() == reference.keys(), mode
        for name, want in reference.items():
            torch.testing.assert_close(grads[name], want, atol=1e-5, rtol=1e-4, msg=f"{mode} {name}")
    if kind == "gru":  # experts that no sample was routed to get exactly zero gradient
        unused = sorted(set(range(len(NAMES))) - set(index.tolist()))
        for mode, grads in per_mode.items():
            for name in ["gru_hh.weight", *(f"join.{i}.weight" for i in range(len(base.join)))]:
                assert all(float(grads[name][e].abs().max()) == 0.0 for e in unused), (mode, name)


def test_constant_expert_gradients_equal_the_routed_path():
    base = _bank("gru").train()
    feature, target = _inputs(6)
    by_int = _gradients(base, feature, target, 0)
    by_tensor = _gradients(_with_dispatch(base, "gather"), feature, target, torch.zeros(6, dtype=torch.long))
    for name, want in by_tensor.items():
        torch.testing.assert_close(by_int[name], want, atol=1e-5, rtol=1e-4, msg=name)


@pytest.mark.parametrize("mode", MODES)
def test_every_dispatch_mode_trains_under_bf16_autocast(mode):
    """Mixed precision (Lightning's ``bf16-mixed``) runs every scheme; gradients stay close to fp32's."""
    base = _bank("gru", dispatch=mode).train()
    feature, target = _inputs(11)
    index = INDICES["every expert"]
    reference = _gradients(base, feature, target, index)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bank = _with_dispatch(base, mode)
        bank.zero_grad(set_to_none=True)
        f = feature.clone().requires_grad_()
        out = bank(f, target, index)
        loss = (
            out.waypoints.float().square().sum()
            + out.value.float().sum()
            + out.feature.float().square().mean()
        )
    loss.backward()
    assert f.grad.dtype == torch.float32 and bank.gru_hh.weight.grad.dtype == torch.float32
    # bf16 rounding flips some ReLU masks: compare the whole gradient's direction, not elementwise
    got = torch.cat([p.grad.flatten() for _, p in bank.named_parameters()] + [f.grad.flatten()])
    want = torch.cat(
        [reference[n].flatten() for n, _ in bank.named_parameters()] + [reference["<feature>"].flatten()]
    )
    assert torch.isfinite(got).all()
    assert float(torch.nn.functional.cosine_similarity(got, want, dim=0)) > 0.99


# -- unchosen experts do no work ---------------------------------------------------------------------------------
class ExpertTouches(TorchDispatchMode):
    """Records which experts' slices of the bank's stacked parameters each computing op reads.

    A view (select/unbind/transpose) reads nothing and is skipped; an op receiving a view of a stacked parameter
    touches the experts its elements span; an indexing op on a stacked parameter touches the indexed experts.
    """

    def __init__(self, bank) -> None:
        super().__init__()
        self.params: dict[int, tuple[str, int]] = {}  # storage ptr -> (name, elements per expert)
        for name, p in bank.named_parameters():
            if name.endswith(("lora_a", "lora_b")) or (p.dim() >= 2 and p.shape[0] == bank.num_experts):
                stride = p.stride(0)
                self.params[p.untyped_storage().data_ptr()] = (name, stride)
        self.touched: dict[str, set[int]] = {}

    def _record(self, name: str, experts) -> None:
        self.touched.setdefault(name, set()).update(int(e) for e in experts)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if not func.is_view and func not in (torch.ops.aten.detach.default, torch.ops.aten.alias.default):
            flat, _ = tree_flatten((args, kwargs))
            indexing = func in (torch.ops.aten.index.Tensor, torch.ops.aten.index_select.default)
            for position, t in enumerate(flat):
                if not isinstance(t, torch.Tensor) or t.numel() == 0:
                    continue
                try:
                    key = t.untyped_storage().data_ptr()
                except RuntimeError:
                    continue
                if key not in self.params:
                    continue
                name, per_expert = self.params[key]
                if indexing and position == 0:
                    index = flat[1] if func is torch.ops.aten.index_select.default else flat[1]
                    if func is torch.ops.aten.index_select.default:
                        index = flat[2]
                    self._record(name, index.reshape(-1).tolist())
                    continue
                last = t.storage_offset() + sum((s - 1) * st for s, st in zip(t.shape, t.stride()))
                self._record(name, range(t.storage_offset() // per_expert, last // per_expert + 1))
        return func(*args, **kwargs)

    def experts(self) -> set[int]:
        return set().union(*self.touched.values()) if self.touched else set()


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("kind", ["gru", "lora"])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", ["one sample", "a subset of experts"])
def test_unchosen_experts_are_not_touched_at_inference(kind, mode, case, layout):
    index = INDICES[case]
    bank = _bank(kind, dispatch=mode, layout=layout).eval()
    feature, target = _inputs(len(index), layout=layout)
    with torch.inference_mode(), ExpertTouches(bank) as touches:
        bank(feature, target, index)
    chosen = set(index.tolist())
    if kind == "lora":  # the tracked parameters are the adapters: slot of each adapted expert
        slots = bank.gru_hh.slots
        chosen = {slots[e] for e in chosen if slots[e] >= 0}
    assert touches.experts() <= chosen, touches.touched
    assert touches.experts() == chosen  # ... and the chosen ones are (the tracker sees them)
    if layout == "per_expert" and chosen:  # the join layers are tracked like the decoder's
        names = ("join.0.lora_a", "join.1.lora_b") if kind == "lora" else ("join.0.weight", "join.1.weight")
        for name in names:
            assert touches.touched.get(name) == chosen, (name, touches.touched)


def test_the_tracker_sees_every_expert_on_the_all_experts_path():
    bank = _bank("gru").eval()
    with torch.inference_mode(), ExpertTouches(bank) as touches:
        bank(*_inputs(3), None)
    assert touches.experts() == set(range(len(NAMES)))


def _flops(fn: Callable[[], object]) -> int:
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("mode", ["auto", "grouped", "segment", "gather"])
@pytest.mark.parametrize("case", list(INDICES))
def test_routed_call_costs_exactly_one_decoder_per_sample(mode, case, layout):
    """FLOPs of a routed call == FLOPs of a single-expert bank on the same samples (nothing else computed)."""
    index = INDICES[case]
    feature, target = _inputs(len(index), layout=layout)
    bank = _bank("gru", dispatch=mode, layout=layout).eval()
    single = _bank("gru", names=["global"], layout=layout).eval()
    one_decoder = _flops(lambda: single(feature, target, torch.zeros_like(index)))
    assert _flops(lambda: bank(feature, target, index)) == one_decoder
    assert (
        _flops(lambda: bank(feature, target, None)) == len(NAMES) * one_decoder
    )  # the tracker of work works


def test_auto_dispatch_needs_no_per_expert_sync_and_picks_the_measured_schemes():
    bank = _bank("gru").eval()
    cpu_one = torch.tensor([2])
    assert bank.resolve_dispatch(cpu_one) == "single"
    with torch.no_grad():
        assert bank.resolve_dispatch(INDICES["every expert"]) == "grouped"
    bank.train()
    assert bank.resolve_dispatch(INDICES["every expert"]) == "segment"
    assert _bank("gru", names=["global"]).resolve_dispatch(INDICES["every expert"]) == "constant"


# -- runtime options ---------------------------------------------------------------------------------------------
def _tiny_policy(router: str = "dual_aware") -> DrivingPolicy:
    torch.manual_seed(0)
    return DrivingPolicy(**tiny_model({"name": router})).eval()


def _outputs(policy, batch):
    with torch.no_grad():
        feature, image_feature = policy.encode(batch)
        return image_feature, policy(batch)


def test_channels_last_matches_eager_fp32():
    policy, batch = _tiny_policy(), random_batch(batch_size=3)
    ref_image, ref = _outputs(policy, batch)
    fast = apply_runtime(copy.deepcopy(policy), RuntimeOptions(channels_last=True))
    conv = next(m for m in fast.image_encoder.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    image, out = _outputs(fast, batch)
    torch.testing.assert_close(image, ref_image, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.waypoints, ref.waypoints, atol=1e-5, rtol=1e-5)
    assert torch.equal(out.routing.assignment, ref.routing.assignment)


def test_bf16_autocast_matches_eager_fp32_loosely():
    policy, batch = _tiny_policy(), random_batch(batch_size=3)
    ref_image, ref = _outputs(policy, batch)
    fast = apply_runtime(copy.deepcopy(policy), RuntimeOptions(bf16=True, channels_last=True))
    image, out = _outputs(fast, batch)
    assert image.dtype == torch.float32 and out.waypoints.dtype == torch.float32  # the head stays fp32
    scale = float(ref_image.abs().max())
    torch.testing.assert_close(image, ref_image, atol=2e-2 * scale, rtol=5e-2)
    same = out.routing.assignment == ref.routing.assignment  # a sample on a routing boundary may flip
    torch.testing.assert_close(out.waypoints[same], ref.waypoints[same], atol=5e-2, rtol=5e-2)
    assert not torch.equal(image, ref_image)  # it did run in bf16


def test_runtime_options_are_validated():
    with pytest.raises(ValueError, match="unknown runtime option"):
        RuntimeOptions.from_dict({"bfloat16": True})
    assert RuntimeOptions.from_dict({"bf16": True}).bf16
    policy = apply_runtime(_tiny_policy(), {"channels_last": True})
    with pytest.raises(AccelerationError, match="already applied"):
        apply_runtime(policy, {"bf16": True})


@pytest.mark.slow
def test_compiled_encoder_matches_eager_fp32():
    ok, why = compile_available()
    if not ok:
        with pytest.raises(AccelerationError, match="compiler"):
            apply_runtime(_tiny_policy("single"), RuntimeOptions(compile=True))
        pytest.skip(f"torch.compile unavailable here: {why}")
    policy, batch = _tiny_policy("single"), random_batch(batch_size=2, height=16, width=32)
    ref_image, ref = _outputs(policy, batch)
    fast = apply_runtime(copy.deepcopy(policy), RuntimeOptions(compile=True))
    # Inductor's own code-generation choices, not moedrive's: one C++ translation unit for the graph and scalar
    # kernels compile in 25 CPU-s instead of 57 (about 20 C++ files with vectorised kernels). What is checked
    # is moedrive's part: the encoder the policy runs is the compiled one and gives eager's figures.
    import torch._inductor.config as inductor
    from torch._dynamo.utils import counters

    counters.clear()
    with inductor.patch({"cpp_wrapper": True, "cpp.vec_isa_ok": False}):
        image, out = _outputs(fast, batch)
    assert counters["stats"]["unique_graphs"] >= 1  # the encoder was traced and compiled, not run eagerly
    torch.testing.assert_close(image, ref_image, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.waypoints, ref.waypoints, atol=1e-4, rtol=1e-4)


def test_planner_from_checkpoint_applies_runtime_options(tmp_path):
    from moedrive.inference import Planner
    from moedrive.training.module import MoEDriveModule

    model = tiny_model({"name": "dual_aware"})
    torch.manual_seed(0)
    module = MoEDriveModule(model=model)
    checkpoint = {
        "hyper_parameters": {"model": model, "loss": {}, "optimizer": {}},
        "state_dict": module.state_dict(),
        "datamodule_hyper_parameters": {"dataset": {"image_size": [32, 64]}},
    }
    path = tmp_path / "tiny.ckpt"
    torch.save(checkpoint, path)
    plain = Planner.from_checkpoint(path)
    fast = Planner.from_checkpoint(path, runtime=RuntimeOptions(channels_last=True, bf16=True))
    assert fast.policy.image_encoder._moedrive_runtime.bf16
    image = random_batch(batch_size=1)["image"][0].permute(1, 2, 0).numpy()
    a = plain.plan(image, 3.0, [10.0, 0.5], 4)
    b = fast.plan(image, 3.0, [10.0, 0.5], 4)
    assert b.waypoints.shape == (4, 2)
    if a.expert == b.expert:
        assert abs(a.waypoints - b.waypoints).max() < 5e-2
