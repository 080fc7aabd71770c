"""Inference without Lightning: checkpoint loading, the batched plan API, typed inputs, refused checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from pickled_note import TrainingNote

from moedrive.inference import (
    BatchPlan,
    CheckpointError,
    CheckpointRefusedError,
    Planner,
    PlannerInput,
    commands_one_hot,
    convert_checkpoint,
    load_policy,
    read_checkpoint,
)
from moedrive.testing import random_batch, tiny_model

IMAGE_SIZE = (32, 64)


def save_tiny_checkpoint(path: Path, router: dict | None = None, seed: int = 0) -> dict:
    """A checkpoint with the keys Lightning writes (``state_dict`` with ``policy.`` prefixes, hyper-parameters),
    built from the LightningModule as training builds it."""
    from moedrive.training.module import MoEDriveModule

    torch.manual_seed(seed)
    module = MoEDriveModule(model=tiny_model(router or {"name": "dual_aware", "tau": 0.5}))
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        "datamodule_hyper_parameters": {"dataset": {"image_size": list(IMAGE_SIZE), "crop": None}},
        "epoch": 0,
        "global_step": 0,
    }
    torch.save(checkpoint, path)
    return checkpoint


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    save_tiny_checkpoint(path)
    return path


def _arrays(batch_size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (batch_size, *IMAGE_SIZE, 3), dtype=np.uint8)
    speeds = rng.uniform(0, 8, batch_size)
    targets = rng.normal(0, 5, (batch_size, 2)) + [10.0, 0.0]
    commands = rng.choice([-1, 1, 2, 3, 4, 5, 6], batch_size)
    return images, speeds, targets, commands


def test_plan_batch_equals_single_plans_and_the_policy(tiny_ckpt: Path) -> None:
    planner = Planner.from_checkpoint(tiny_ckpt)
    images, speeds, targets, commands = _arrays(4)
    plans = planner.plan_batch(images, speeds, targets, commands)
    assert isinstance(plans, BatchPlan) and len(plans) == 4
    assert plans.waypoints.shape == (4, 4, 2) and plans.waypoints.dtype == np.float32
    assert plans.expert_index.shape == (4,) and plans.uncertainty.shape == (4,)
    assert plans.experts == [planner.expert_names[i] for i in plans.expert_index]
    assert ((plans.uncertainty >= 0) & (plans.uncertainty <= 1)).all()
    for i in range(4):
        single = planner.plan(images[i], speeds[i], targets[i], commands[i])
        np.testing.assert_allclose(single.waypoints, plans.waypoints[i], atol=1e-5)
        assert single.expert == plans.experts[i] == plans[i].expert
        assert single.uncertainty == pytest.approx(float(plans.uncertainty[i]), abs=1e-6)
    # the same numbers as the policy itself on the equivalent tensors
    inputs = PlannerInput.from_arrays(images, speeds, targets, commands)
    with torch.no_grad():
        out = planner.policy(inputs.as_policy_batch())
    np.testing.assert_allclose(out.waypoints.numpy(), plans.waypoints, atol=1e-6)
    every = planner.plan_batch(images, speeds, targets, commands, all_experts=True)
    assert every.all_waypoints.shape == (len(planner.expert_names), 4, 4, 2)
    for i, e in enumerate(every.expert_index):
        np.testing.assert_allclose(every.all_waypoints[e, i], plans.waypoints[i], atol=1e-5)
    assert set(every[0].all_waypoints) == set(planner.expert_names)


def test_planner_input_is_typed_and_holds_no_targets() -> None:
    batch = random_batch(batch_size=3, height=8, width=16)
    inputs = PlannerInput.from_batch(batch)
    assert inputs.batch_size == 3 and inputs.image_size == (8, 16)
    assert set(inputs.as_policy_batch()) == {"image", "speed", "target_point", "command"}
    assert not hasattr(inputs, "waypoints") and not hasattr(inputs, "scenario")
    assert commands_one_hot([-1, 1, 6]).argmax(1).tolist() == [3, 0, 5]  # VOID -> LANEFOLLOW
    with pytest.raises(ValueError, match="RoadOption"):
        commands_one_hot([0])
    with pytest.raises(ValueError, match=r"target_point must be \[B=3, 2\]"):
        PlannerInput(batch["image"], batch["speed"], batch["target_point"][:2], batch["command"])
    with pytest.raises(ValueError, match=r"image must be uint8 \[B, 3, H, W\]"):
        PlannerInput(batch["image"].float(), batch["speed"], batch["target_point"], batch["command"])
    with pytest.raises(ValueError, match=r"images must be uint8 \[B, H, W, 3\]"):
        PlannerInput.from_arrays(np.zeros((2, 8, 16, 3), np.float32), [0, 0], [[1, 0], [1, 0]], [4, 4])


def test_planner_refuses_a_wrong_image_size(tiny_ckpt: Path) -> None:
    planner = Planner.from_checkpoint(tiny_ckpt)
    images, speeds, targets, commands = _arrays(2)
    with pytest.raises(ValueError, match="planner expects 32x64 images"):
        planner.plan_batch(images[:, :16], speeds, targets, commands)


def test_load_policy_weights_and_overrides(tiny_ckpt: Path) -> None:
    policy, checkpoint = load_policy(tiny_ckpt, overrides={"router.tau": 0.0})
    assert not policy.training
    assert policy.router.tau == 0.0
    saved = checkpoint["state_dict"]
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(value, saved[f"policy.{key}"], rtol=0, atol=0)
    with pytest.raises(KeyError, match="no key 'taus'"):
        load_policy(tiny_ckpt, overrides={"router.taus": 0.0})


def test_bad_checkpoints_get_one_line(tmp_path: Path, tiny_ckpt: Path) -> None:
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(tiny_ckpt.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match=r"truncated\.ckpt: cannot read the checkpoint") as info:
        Planner.from_checkpoint(truncated)
    assert "\n" not in str(info.value)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a moedrive checkpoint"):
        Planner.from_checkpoint(other)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Planner.from_checkpoint(tmp_path / "absent.ckpt")
    wrong = tmp_path / "wrong.ckpt"
    checkpoint = torch.load(tiny_ckpt, weights_only=True)
    checkpoint["hyper_parameters"]["model"]["image_encoder"]["num_features"] = 32
    torch.save(checkpoint, wrong)
    with pytest.raises(CheckpointError, match="weights do not fit the model its config builds"):
        Planner.from_checkpoint(wrong)


def test_a_pickled_class_is_refused_with_a_working_conversion_command(
    tmp_path: Path, tiny_ckpt: Path
) -> None:
    checkpoint = torch.load(tiny_ckpt, weights_only=True)
    checkpoint["note"] = TrainingNote("me", 1e-4)
    path = tmp_path / "it's with code.ckpt"  # a quote and spaces: the command must quote them
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointRefusedError) as info:
        Planner.from_checkpoint(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: refused: it contains pickled Python objects")
    assert "TrainingNote" in message  # names what it found
    assert "moedrive never loads pickled code" in message
    assert "weights_only=False" not in message  # not torch's advice
    command = message.split("convert it once with: ", 1)[1]
    # the printed command works as given (the test module must be importable for the trusted load)
    env_path = str(Path(__file__).parent)
    done = subprocess.run(
        command, shell=True, capture_output=True, text=True, timeout=300, cwd=tmp_path,
        env={"PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin", "PYTHONPATH": env_path},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    converted = tmp_path / "it's with code.plain.ckpt"
    loaded = read_checkpoint(converted)
    assert loaded["note"] == {"author": "me", "lr": 1e-4}
    planner = Planner.from_checkpoint(converted)
    reference = Planner.from_checkpoint(tiny_ckpt)
    images, speeds, targets, commands = _arrays(2)
    np.testing.assert_array_equal(
        planner.plan_batch(images, speeds, targets, commands).waypoints,
        reference.plan_batch(images, speeds, targets, commands).waypoints,
    )


def test_the_cli_refuses_a_pickled_checkpoint_in_one_line(
    tmp_path: Path, tiny_ckpt: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from moedrive.cli.main import main

    checkpoint = torch.load(tiny_ckpt, weights_only=True)
    checkpoint["note"] = TrainingNote("me", 1e-4)
    path = tmp_path / "code.ckpt"
    torch.save(checkpoint, path)
    for argv in (
        ["drive", "--ckpt", str(path), "--types", "SimSpeedLimit", "--routes-per-type", "1", "--no-progress"],
        ["export", "--ckpt", str(path), "--out", str(tmp_path / "p.pt2")],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert "code.ckpt: refused: it contains pickled Python objects" in err
        assert "convert_checkpoint(" in err and "Traceback" not in err
    assert not (tmp_path / "p.pt2").exists()


def test_convert_names_what_it_cannot_convert(tmp_path: Path) -> None:
    path = tmp_path / "fn.ckpt"
    torch.save({"state_dict": {}, "callbacks": {"hook": len}}, path)  # a builtin function: not data
    with pytest.raises(CheckpointError, match=r"checkpoint key '\.callbacks\.hook': cannot convert"):
        convert_checkpoint(path, tmp_path / "out.ckpt")
    assert not (tmp_path / "out.ckpt").exists()


BLOCK_LIGHTNING = textwrap.dedent(
    """
    import sys

    class BlockLightning:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("lightning", "pytorch_lightning", "lightning_fabric"):
                raise ImportError(f"{name} is blocked: inference must not need Lightning")
            return None

    sys.meta_path.insert(0, BlockLightning())
    """
)


def test_inference_agent_and_simulator_without_lightning(tmp_path: Path, tiny_ckpt: Path) -> None:
    """With Lightning's import blocked: load, plan a batch, drive the embedded simulator (``moedrive drive``'s
    code path, for 2 s of simulated time) and run the CARLA agent; Lightning is never imported."""
    agent_cfg = tmp_path / "agent.yaml"
    agent_cfg.write_text(f"checkpoint: {tiny_ckpt}\ndevice: cpu\nlog_dir: logs\n")
    code = BLOCK_LIGHTNING + textwrap.dedent(
        f"""
        import json
        import numpy as np
        import moedrive.inference as inference
        planner = inference.Planner.from_checkpoint({str(tiny_ckpt)!r})
        rng = np.random.default_rng(0)
        plans = planner.plan_batch(
            rng.integers(0, 256, (3, 32, 64, 3), dtype=np.uint8), [1.0, 2.0, 3.0],
            [[10.0, 0.0], [8.0, 1.0], [12.0, -2.0]], [4, 1, -1],
        )
        assert plans.waypoints.shape == (3, 4, 2), plans.waypoints.shape

        from moedrive.sim.closed_loop import EpisodeConfig, run_route
        from moedrive.sim.policies import PlannerPolicy
        from moedrive.sim.scenarios import RouteSpec
        policy = PlannerPolicy.from_checkpoint({str(tiny_ckpt)!r})
        record = run_route(RouteSpec("SimSpeedLimit", seed=0, route_id=0), policy, EpisodeConfig(time_limit_s=2.0))
        usage = record["meta"]["expert_usage"]

        import moedrive.cli.sim  # noqa: F401  (``moedrive drive``: PlannerPolicy.from_checkpoint + run_route)
        import moedrive.export  # noqa: F401  (``moedrive export`` loads through moedrive.inference)

        import moedrive.agents.bench2drive_agent as agent_module
        sys.path.insert(0, {str(Path(__file__).parent / "agents")!r})
        from test_bench2drive_agent import _input, _plan
        agent = agent_module.MoEDriveAgent("localhost", 2000, 0)
        agent.set_global_plan(*_plan([(0.0, -5.0 * k) for k in range(6)], [4] * 6))
        agent.setup({str(agent_cfg)!r} + "+RouteScenario_1_rep0")
        controls = [agent.run_step(_input(0.0, -0.5 * i, 0.0, 2.0), 0.05 * (i + 1)) for i in range(3)]
        agent.destroy()

        print(json.dumps({{
            "lightning": sorted(m for m in sys.modules if "lightning" in m),
            "status": record["status"], "steps": record["meta"].get("steps"), "usage": usage,
            "controls": [[c.throttle, c.steer, c.brake] for c in controls],
        }}))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["lightning"] == []
    assert sum(result["usage"].values()) == pytest.approx(1.0)
    assert set(result["usage"]) <= {
        "merging",
        "overtaking",
        "emergency_brake",
        "give_way",
        "traffic_sign",
        "global",
    }
    assert len(result["controls"]) == 3 and result["controls"][0] == [0.0, 0.0, 0.0]
    assert result["steps"] >= 20  # 2 s at 10 Hz


def test_every_torch_load_in_moedrive_is_the_one_reader() -> None:
    """Checkpoints and weights files are read by moedrive.checkpoints alone (safe loading, one-line errors)."""
    import ast

    import moedrive

    root = Path(moedrive.__file__).parent
    calls = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "load"
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "torch"
            ):
                calls.append(f"{path.relative_to(root.parent).as_posix()}:{node.lineno}")
    # load_torch_file (weights_only=True) and convert_checkpoint (the one trusted unpickling)
    assert [c.rpartition(":")[0] for c in calls] == ["moedrive/checkpoints.py"] * 2, calls


def test_the_reader_s_errors_reach_resume_and_the_backbone_weights_file(
    tmp_path: Path, tiny_ckpt: Path
) -> None:
    from moedrive.checkpoints import load_torch_file
    from moedrive.models.encoders import WeightsLoadError, load_state_dict_file
    from moedrive.training.crash_safety import DamagedCheckpoint, inspect_checkpoint

    checkpoint = torch.load(tiny_ckpt, weights_only=True)
    checkpoint["note"] = TrainingNote("me", 1e-4)
    pickled = tmp_path / "code.ckpt"
    torch.save(checkpoint, pickled)
    with pytest.raises(CheckpointRefusedError) as refused:
        load_torch_file(pickled)
    assert refused.value.reason.startswith("Weights only load failed")
    size = pickled.stat().st_size
    with pytest.raises(DamagedCheckpoint) as damaged:  # resume skips it as it skips a truncated file
        inspect_checkpoint(pickled, for_resume=True)
    assert str(damaged.value).startswith(
        f"checkpoint {pickled} is damaged ({size} bytes, Weights only load failed"
    )
    with pytest.raises(WeightsLoadError) as weights:
        load_state_dict_file(pickled)
    assert str(weights.value).startswith(
        f"could not read weights from {str(pickled)!r} (weights-only load): "
    )
    truncated = tmp_path / "cut.ckpt"
    truncated.write_bytes(tiny_ckpt.read_bytes()[:4096])
    with pytest.raises(
        CheckpointError, match=r"cut\.ckpt: cannot read the checkpoint \(truncated or not a torch"
    ):
        load_torch_file(truncated)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_torch_file(tmp_path / "none.ckpt")


def test_a_forced_expert_drives_every_frame_unscaled_and_the_router_still_reports(tiny_ckpt: Path) -> None:
    planner = Planner.from_checkpoint(tiny_ckpt)
    images, speeds, targets, commands = _arrays(6)
    routed = planner.plan_batch(images, speeds, targets, commands, all_experts=True)
    names = planner.expert_names
    for name in ("merging", "global"):
        planner.force_expert(name)
        assert planner.forced_expert == name
        forced = planner.plan_batch(images, speeds, targets, commands)
        assert forced.experts == [name] * 6
        # exactly that expert's own trajectory, the router's U(x) unchanged (it still runs, its choice is replaced)
        np.testing.assert_allclose(forced.waypoints, routed.all_waypoints[names.index(name)], atol=1e-6)
        np.testing.assert_allclose(forced.uncertainty, routed.uncertainty, atol=1e-7)
    planner.force_expert(None)  # the router chooses again
    assert planner.forced_expert is None
    again = planner.plan_batch(images, speeds, targets, commands)
    assert again.experts == routed.experts and np.array_equal(again.waypoints, routed.waypoints)
    with pytest.raises(ValueError, match=r"no expert 'nope': the model's experts are global, merging, "):
        planner.force_expert("nope")
    with pytest.raises(CheckpointError, match=r"tiny\.ckpt: no expert 'nope'"):
        Planner.from_checkpoint(tiny_ckpt, force_expert="nope")


def test_the_global_expert_forced_is_tau_zero_to_the_bit(tiny_ckpt: Path) -> None:
    # the study drives GEMINUS's forced-global row as its tau = 0 drive when it has one (study.cli same_as)
    images, speeds, targets, commands = _arrays(6)
    at_zero = Planner.from_checkpoint(tiny_ckpt, overrides={"tau": 0.0}).plan_batch(
        images, speeds, targets, commands
    )
    forced = Planner.from_checkpoint(tiny_ckpt, force_expert="global").plan_batch(
        images, speeds, targets, commands
    )
    assert at_zero.experts == forced.experts == ["global"] * 6
    assert np.array_equal(at_zero.waypoints, forced.waypoints)


def test_drive_force_expert_goes_through_that_expert_only(
    tmp_path: Path, tiny_ckpt: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from moedrive.cli.main import main

    out = tmp_path / "forced.json"
    route = ["--types", "SimSpeedLimit", "--routes-per-type", "1", "--no-progress"]
    route += ["--camera-height", "32", "--camera-width", "64"]  # the tiny checkpoint's image size
    assert (
        main(["drive", "--ckpt", str(tiny_ckpt), "--force-expert", "give_way", *route, "--out", str(out)])
        == 0
    )
    assert json.loads(capsys.readouterr().out)["force_expert"] == "give_way"
    (record,) = json.loads(out.read_text())["_checkpoint"]["records"]
    assert record["meta"]["expert_usage"] == {"give_way": 1.0} and len(record["meta"]["expert_log"]) > 10

    assert main(["drive", "--ckpt", str(tiny_ckpt), "--force-expert", "nope", *route]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no expert 'nope': the model's experts are global, merging," in err
    for bad, message in (
        (["--policy", "expert", "--force-expert", "global"], "--force-expert needs a checkpoint"),
        (
            ["--ckpt", str(tiny_ckpt), "--force-expert", "global", "--tau", "0.3"],
            "--tau would change nothing",
        ),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["drive", *bad, *route])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_drive_force_expert_scene_takes_each_routes_scene_expert_in_lock_step(
    tmp_path: Path, tiny_ckpt: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The oracle router: routes of two subsets driven in one lock-step batch, each through its own subset's
    expert; a model without an expert per subset is one line naming its experts."""
    from moedrive.cli.main import main

    out = tmp_path / "scene.json"
    args = ["--types", "SimSpeedLimit,SimCutIn", "--routes-per-type", "1", "--batch", "2", "--no-progress"]
    args += ["--camera-height", "32", "--camera-width", "64"]
    assert main(["drive", "--ckpt", str(tiny_ckpt), "--force-expert", "scene", *args, "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["force_expert"] == "scene"
    usage = {
        r["scenario_name"]: r["meta"]["expert_usage"]
        for r in json.loads(out.read_text())["_checkpoint"]["records"]
    }
    assert usage == {"SimSpeedLimit": {"traffic_sign": 1.0}, "SimCutIn": {"merging": 1.0}}

    single = tmp_path / "single.ckpt"
    save_tiny_checkpoint(single, router={"name": "single"})
    assert main(["drive", "--ckpt", str(single), "--force-expert", "scene", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs an expert per subset" in err and "experts are global" in err


def test_a_worker_keeps_its_planner_between_jobs_of_one_model_and_drives_the_same(
    tiny_ckpt: Path, tmp_path
) -> None:
    from moedrive.pipeline import stages

    def job(route_id: int, name: str = "a", tau: float | None = None) -> dict:
        route = {"sim_type": "SimSpeedLimit", "seed": 50 + route_id, "route_id": route_id}
        part = {"kind": "planner", "ckpt": str(tiny_ckpt), "tau": tau, "batch": 2, "key": (name, "SimSpeedLimit"),
                "routes": [route], "out_json": str(tmp_path / name / f"{route_id}.json")}  # fmt: skip
        return {"parts": [part]}

    def records(outs: list) -> list:
        drop = ("duration_system", "timings_s")
        return [
            {**r, "meta": {k: v for k, v in r["meta"].items() if k not in drop}}
            for r in outs[0]["data"]["_checkpoint"]["records"]
        ]

    stages._KEPT.clear()
    stages.drive_task(job(1))
    kept = stages._KEPT["policy"]
    second = records(stages.drive_task(job(2)))
    assert stages._KEPT["policy"] is kept  # the model's next job drove with the planner already loaded
    stages._KEPT.clear()
    assert records(stages.drive_task(job(2, name="fresh"))) == second  # as a freshly loaded one drives it
    stages.drive_task(job(3, tau=0.0))  # another model (a tau): loaded anew, the previous one let go
    assert stages._KEPT["policy"] is not kept and stages._KEPT["key"][2] == 0.0
    stages._KEPT.clear()
