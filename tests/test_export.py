"""``moedrive export``: torch.export (and TorchScript) programs of one expert's path or the routed policy, equal to
the eager policy to 1e-5 at batch 1 and 4."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from moedrive.export import ExportError, example_inputs, export_policy, load_exported
from moedrive.inference import load_policy
from moedrive.testing import tiny_model

sys.path.insert(0, str(Path(__file__).parent))
from test_inference import IMAGE_SIZE, save_tiny_checkpoint  # noqa: E402


def _eager(policy, inputs, expert_index=None):
    image, speed, target_point, command = inputs
    batch = {"image": image, "speed": speed, "target_point": target_point, "command": command}
    with torch.no_grad():
        if expert_index is None:
            out = policy(batch)
            return out.waypoints, out.routing.assignment
        return policy(batch, all_experts=True).all_experts.waypoints[expert_index], None


@pytest.mark.parametrize(
    ("router", "experts", "expert", "method"),
    [
        ({"name": "dual_aware", "tau": 0.5}, "gru", "routed", "export"),  # GEMINUS
        ({"name": "topk", "num_experts": 3, "k": 2}, "gru", "routed", "export"),  # gated top-2: gates applied
        (
            {"name": "dual_aware", "tau": 0.5},
            "lora",
            "traffic_sign",
            "export",
        ),  # one expert's path, LoRA bank
        ({"name": "scenario_aware"}, "gru", "routed", "torchscript"),
    ],
)
def test_exported_program_equals_the_eager_policy(tmp_path: Path, router, experts, expert, method) -> None:
    ckpt = tmp_path / "tiny.ckpt"
    from moedrive.training.module import MoEDriveModule

    torch.manual_seed(0)
    module = MoEDriveModule(model=tiny_model(router, experts))
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "datamodule_hyper_parameters": {"dataset": {"image_size": list(IMAGE_SIZE)}},
        },
        ckpt,
    )
    policy, _ = load_policy(ckpt)
    out = tmp_path / f"policy.{'pt2' if method == 'export' else 'pt'}"
    result = export_policy(policy, out, expert=expert, image_size=IMAGE_SIZE, method=method)
    assert result.method == method and result.fallback_reason is None
    assert set(result.max_abs_diff) == {1, 4} and max(result.max_abs_diff.values()) <= 1e-5

    run, meta = load_exported(out)  # a fresh load of the file, as a deployment would
    assert meta["expert"] == expert and meta["method"] == method
    assert meta["expert_names"] == policy.expert_names and meta["image_size"] == list(IMAGE_SIZE)
    index = None if expert == "routed" else policy.expert_names.index(expert)
    for batch_size in (1, 4):
        inputs = example_inputs(batch_size, IMAGE_SIZE, seed=batch_size)
        waypoints, expert_index = run(*inputs)
        ref_waypoints, ref_index = _eager(policy, inputs, index)
        assert waypoints.shape == (batch_size, 4, 2)
        torch.testing.assert_close(waypoints, ref_waypoints, atol=1e-5, rtol=0)
        if index is None:
            assert torch.equal(expert_index, ref_index)
        else:
            assert expert_index.tolist() == [index] * batch_size


def test_routed_export_follows_each_samples_expert(tmp_path: Path) -> None:
    """The routing is traced, not baked in: on a batch whose samples the eager router sends to different experts,
    the exported routed program picks the same expert per sample (tau above 1: the scene experts only)."""
    ckpt = tmp_path / "tiny.ckpt"
    save_tiny_checkpoint(ckpt, seed=3)
    policy, _ = load_policy(ckpt, overrides={"tau": 1.5})
    torch.manual_seed(0)
    with torch.no_grad():  # a sharper random router than the initialisation: its choice varies with the input
        for parameter in policy.router.parameters():
            parameter.normal_(0.0, 3.0)
    image, _, _, command = example_inputs(16, IMAGE_SIZE, seed=7)
    image[::2], image[1::2] = 0, 255  # inputs far apart, so that the router's choice differs between them
    inputs = (image, torch.linspace(0.0, 15.0, 16), torch.randn(16, 2) * 20, command)
    _, eager_index = _eager(policy, inputs)
    assert len(set(eager_index.tolist())) >= 2, eager_index  # a batch that really mixes experts
    path = tmp_path / "routed.pt2"
    export_policy(policy, path, image_size=IMAGE_SIZE)
    run, _ = load_exported(path)
    waypoints, expert_index = run(*inputs)
    assert expert_index.tolist() == eager_index.tolist()
    assert "global" not in [policy.expert_names[i] for i in expert_index.tolist()]
    torch.testing.assert_close(waypoints, _eager(policy, inputs)[0], atol=1e-5, rtol=0)


def test_cli_export_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from moedrive.cli.main import main

    ckpt = tmp_path / "tiny.ckpt"
    save_tiny_checkpoint(ckpt)
    out = tmp_path / "global.pt2"
    assert main(["export", "--ckpt", str(ckpt), "--expert", "global", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"exported global path with export to {out}" in printed and "batch 4:" in printed
    run, meta = load_exported(out)
    assert meta["checkpoint"] == str(ckpt) and meta["crop"] is None
    assert main(["export", "--ckpt", str(ckpt), "--expert", "nobody", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--expert 'nobody': the policy's experts are" in err
    with pytest.raises(ExportError, match="--method 'onnx'"):
        export_policy(load_policy(ckpt)[0], out, method="onnx", image_size=IMAGE_SIZE)
    bad = tmp_path / "not_a_program.pt2"
    bad.write_bytes(b"nonsense")
    with pytest.raises(ExportError, match="not an exported policy"):
        load_exported(bad)


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_cli_export_bad_checkpoints_end_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from moedrive.cli.main import main

    out = tmp_path / "p.pt2"
    missing = tmp_path / "no" / "last.ckpt"
    assert main(["export", "--ckpt", str(missing), "--out", str(out)]) == 2
    assert _one_error_line(capsys) == f"moedrive: error: --ckpt {missing}: no such file"
    assert main(["export", "--ckpt", str(tmp_path), "--out", str(out)]) == 2
    assert f"--ckpt {tmp_path}: not a file" in _one_error_line(capsys)

    ckpt = tmp_path / "tiny.ckpt"
    save_tiny_checkpoint(ckpt)
    data = ckpt.read_bytes()
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    for i in range(64, len(flipped), 997):  # bytes flipped all over, zip headers included
        flipped[i] ^= 0xFF
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(bytes(flipped))
    for bad in (truncated, corrupt):
        assert main(["export", "--ckpt", str(bad), "--out", str(out)]) == 2  # not 134 (abort), not 1
        assert _one_error_line(capsys).startswith(f"moedrive: error: {bad}: ")
    assert not out.exists()
    assert main(["export", "--ckpt", str(ckpt), "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: is a folder" in _one_error_line(capsys)


def _full_disk_after(limit: int):
    """An ``open`` for moedrive.runs whose files raise ENOSPC once ``limit`` bytes are written."""
    import errno
    import io

    class FullDisk(io.FileIO):
        written = 0

        def write(self, data):
            if FullDisk.written + len(data) > limit:
                raise OSError(errno.ENOSPC, "No space left on device")
            FullDisk.written += len(data)
            return super().write(data)

    return lambda path, mode="r", *args, **kwargs: FullDisk(path, "wb")


def test_export_on_a_full_disk_keeps_the_previous_program_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from moedrive import runs
    from moedrive.cli.main import main

    ckpt = tmp_path / "tiny.ckpt"
    save_tiny_checkpoint(ckpt)
    out = tmp_path / "global.pt"
    args = ["export", "--ckpt", str(ckpt), "--expert", "global", "--method", "torchscript", "--out", str(out)]
    assert main(args) == 0
    capsys.readouterr()
    before = out.read_bytes()
    monkeypatch.setattr(runs, "open", _full_disk_after(4096), raising=False)
    assert main([*args[:-1], str(out), "--tau", "0.9"]) == 1
    line = _one_error_line(capsys)
    assert line == (
        f"moedrive export: error: could not write exported policy {out}: No space left on device; "
        "the previous global.pt is kept"
    )
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [
        "global.pt",
        "tiny.ckpt",
    ]
