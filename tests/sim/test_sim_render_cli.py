"""GIFs of closed-loop routes and the two command-line entry points."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from moedrive.cli.sim import drive_main, record_main
from moedrive.sim.policies import ExpertPolicy
from moedrive.sim.render import render_route_gif
from moedrive.sim.scenarios import RouteSpec


def test_gif_has_frames_with_the_expert_banner(tmp_path):
    out = tmp_path / "route.gif"
    record = render_route_gif(
        RouteSpec("SimCrossingPedestrian", seed=0, route_id=5000), ExpertPolicy(), out, every=4
    )
    assert out.is_file() and record["meta"]["gif_frames"] >= 10
    with Image.open(out) as gif:
        assert gif.n_frames == record["meta"]["gif_frames"]
        frame = np.asarray(gif.convert("RGB"))
    banner = frame[:14]
    assert (banner.max(axis=-1) > 200).sum() > 50  # white text on the black banner
    red = (frame[..., 0] > 200) & (frame[..., 1] < 80) & (frame[..., 2] < 80)
    assert red.sum() > 10  # the predicted waypoints


def test_drive_cli_reference_policies(tmp_path, capsys):
    out = tmp_path / "zero.json"
    assert (
        drive_main(
            [
                "--policy",
                "zero",
                "--types",
                "SimSpeedLimit",
                "--routes-per-type",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert (
        len(data["_checkpoint"]["records"]) == 1
        and data["_checkpoint"]["global_record"]["driving_score"] < 15.0
    )
    printed = json.loads(capsys.readouterr().out)
    assert printed["policy"] == "zero" and printed["routes"] == 1
    out = tmp_path / "expert.json"
    assert (
        drive_main(
            [
                "--policy",
                "expert",
                "--types=SimSpeedLimit",
                "routes_per_type=1",
                f"out={out}",
                "--no-progress",
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())["_checkpoint"]["global_record"]["success_rate"] == 100.0


def test_record_cli(tmp_path, capsys):
    assert (
        record_main(
            [
                "--out",
                str(tmp_path),
                "--routes-per-type",
                "1",
                "--types",
                "SimSpeedLimit",
                "--val-routes-per-type",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["clips"] == 1
    assert (tmp_path / "SimSpeedLimit_Town01_Route90000_Weather0" / "anno" / "00000.json.gz").is_file()
