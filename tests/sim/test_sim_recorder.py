"""Recorded clips: Bench2Drive layout and keys, determinism, the moedrive Bench2Drive reader on them, and the
recorder's guarantees (complete-or-hidden clips, resume, interruption, full disk)."""

from __future__ import annotations

import errno
import gzip
import json
import math
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from moedrive.cli.sim import record_main
from moedrive.data.bench2drive.clips import list_clip_dirs
from moedrive.data.bench2drive.layout import CLIP_MARKER, clip_problem, read_marker
from moedrive.run_folder import pid_alive
from moedrive.sim.recorder import (
    MIN_FRAMES,
    RecorderConfig,
    RecordingWriteError,
    parse_partial,
    partial_dir,
    record_dataset,
    record_route,
)
from moedrive.sim.scenarios import RouteSpec

SPEC_KEYS = {"x", "y", "theta", "speed", "x_target", "y_target", "next_command", "only_ap_brake"}


def read_anno(path) -> dict:
    return json.loads(gzip.decompress(path.read_bytes()))


def test_clip_layout_and_annotation_keys(recorded_clips):
    root, summary = recorded_clips
    assert summary["clips"] == 2 and not summary["expert_failures"]
    clip = root / "SimCutIn_Town01_Route10000_Weather0"
    annos = sorted((clip / "anno").glob("*.json.gz"))
    frames = sorted((clip / "camera" / "rgb_front").glob("*.jpg"))
    assert len(annos) == len(frames) >= MIN_FRAMES
    assert [p.name for p in annos[:2]] == ["00000.json.gz", "00001.json.gz"]
    assert [p.name for p in frames[:2]] == ["00000.jpg", "00001.jpg"]
    first = read_anno(annos[0])
    assert set(first) >= SPEC_KEYS and first["only_ap_brake"] is False
    assert first["next_command"] in (1, 2, 3, 4, 5, 6)
    assert not (clip / "expert_assessment").exists()
    with Image.open(frames[0]) as image:
        assert image.size == (128, 64) and image.mode == "RGB"
    # Consecutive frames are 0.1 s apart and the ego heading agrees with its motion.
    a, b = read_anno(annos[10]), read_anno(annos[11])
    assert math.isclose(b["sim_time"] - a["sim_time"], 0.1, abs_tol=1e-6)
    phi = a["theta"] - math.pi / 2
    motion = np.array([b["x"] - a["x"], b["y"] - a["y"]])
    assert motion @ np.array([math.cos(phi), math.sin(phi)]) > 0.5
    clip_dirs = sorted(p.name for p in root.iterdir() if p.name.endswith("_Weather0"))
    assert (root / "train_clips.txt").read_text().split() == clip_dirs


def test_same_seed_gives_identical_files(tmp_path):
    spec = RouteSpec("SimLeaderHardBrake", seed=4004, route_id=40004)
    for name in ("a", "b"):
        assert record_route(spec, tmp_path / name)["kept"]
    clip_a, clip_b = tmp_path / "a" / spec.clip_name, tmp_path / "b" / spec.clip_name
    files_a = sorted(p.relative_to(clip_a) for p in clip_a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(clip_b) for p in clip_b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 2 * MIN_FRAMES
    for rel in files_a:
        assert (clip_a / rel).read_bytes() == (clip_b / rel).read_bytes(), rel


def test_failed_expert_routes_are_not_written(tmp_path, monkeypatch):
    import moedrive.sim.policies as policies

    class Standing:
        needs_image = False
        name = "standing"

        def reset(self):
            pass

        def act(self, obs):
            return np.zeros((4, 2))

    monkeypatch.setattr(policies, "ExpertPolicy", Standing)
    result = record_route(RouteSpec("SimCutIn", seed=0, route_id=10000), tmp_path)
    assert not result["kept"] and "expert failed" in result["reason"]
    assert not (tmp_path / "SimCutIn_Town01_Route10000_Weather0").exists()


def test_the_bench2drive_reader_trains_on_the_clips(recorded_clips):
    from moedrive.data.bench2drive import build_bench2drive_dataset

    root, _ = recorded_clips
    val = root / "val_clips.txt"
    val.write_text("SimSpeedLimit_Town01_Route90000_Weather0\n")
    config = {
        "root": str(root),
        "image_size": [64, 128],
        "teacher": False,
        "scenario_table": "embedded",
        "val_clips": str(val),
        "cache": False,
    }
    train = build_bench2drive_dataset(config, "train")
    sample = train[0]
    n_frames = len(list((root / "SimCutIn_Town01_Route10000_Weather0" / "anno").glob("*.json.gz")))
    assert len(train) == n_frames - 1 - 25
    assert tuple(sample["image"].shape) == (3, 64, 128) and tuple(sample["waypoints"].shape) == (4, 2)
    waypoints = sample["waypoints"].numpy()
    # The cut-in route starts at 11 m/s straight down the lane: labels go forward ~5.5 m per 0.5 s, no sideways.
    np.testing.assert_allclose(waypoints[:, 0], 5.5 * np.arange(1, 5), atol=0.6)
    assert np.abs(waypoints[:, 1]).max() < 0.2
    assert sample["target_point"][0] > 20.0 and int(sample["scenario"]) == 0  # merging
    validation = build_bench2drive_dataset(config, "val")
    assert int(validation[0]["scenario"]) == 4  # traffic sign


# --- complete clips, resume, interruption, failed writes --------------------------------------------------------


def _dot_folders(root) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith("."))


def test_marker_is_written_last_and_checked(recorded_clips, tmp_path):
    root, _ = recorded_clips
    source = root / "SimCutIn_Town01_Route10000_Weather0"
    assert clip_problem(source) is None
    marker = json.loads((source / CLIP_MARKER).read_text())
    frames = len(list((source / "anno").glob("*.json.gz")))
    assert marker["frames"] == frames and marker["route_id"] == 10000 and marker["sim_type"] == "SimCutIn"
    assert len(marker["anno_bytes"]) == len(marker["jpeg_bytes"]) == frames
    # written last: no clip file is newer than the marker
    newest = max(p.stat().st_mtime_ns for p in source.rglob("*") if p.is_file() and p.name != CLIP_MARKER)
    assert (source / CLIP_MARKER).stat().st_mtime_ns >= newest
    assert clip_problem(source, {"route_id": 10000, "seed": marker["seed"]}) is None
    assert "settings is" in clip_problem(source, {"settings": {**marker["settings"], "jpeg_quality": 50}})

    clip = tmp_path / source.name
    shutil.copytree(source, clip)
    (clip / "camera" / "rgb_front" / "00007.jpg").write_bytes(b"")  # what a full disk leaves
    problem = clip_problem(clip)
    assert problem.startswith("camera/rgb_front/00007.jpg has 0 bytes") and "recording.json says" in problem
    shutil.copy(source / "camera" / "rgb_front" / "00007.jpg", clip / "camera" / "rgb_front" / "00007.jpg")
    assert clip_problem(clip) is None
    shutil.copy(clip / "anno" / "00000.json.gz", clip / "anno" / f"{frames:05d}.json.gz")
    assert clip_problem(clip) == f"anno/ holds {frames + 1} files, recording.json says {frames}"
    (clip / "anno" / f"{frames:05d}.json.gz").unlink()
    (clip / "anno" / "00003.json.gz").unlink()
    assert clip_problem(clip) == f"anno/ holds {frames - 1} files, recording.json says {frames}"
    (clip / CLIP_MARKER).unlink()
    assert clip_problem(clip) == "no recording.json (an unfinished recording)"


def test_rerun_reuses_complete_clips_and_redoes_other_settings(tmp_path):
    types = ("SimSpeedLimit",)
    first = record_dataset(tmp_path, 1, val_routes_per_type=0, types=types, progress=False)
    clip = tmp_path / "SimSpeedLimit_Town01_Route90000_Weather0"
    assert first["clips"] == 1 and first["reused_clips"] == 0 and clip_problem(clip) is None
    stamp = (clip / CLIP_MARKER).stat().st_mtime_ns, (clip / "anno" / "00000.json.gz").stat().st_ino
    stale = partial_dir(tmp_path, "SimSpeedLimit_Town01_Route90001_Weather0", pid=2**22 + 12345)  # a dead PID
    (stale / "anno").mkdir(parents=True)
    (stale / "anno" / "00000.json.gz").write_bytes(b"")
    again = record_dataset(tmp_path, 1, val_routes_per_type=0, types=types, progress=False)
    assert (
        again["reused_clips"] == 1 and again["removed_partials"] == 1 and again["frames"] == first["frames"]
    )
    assert ((clip / CLIP_MARKER).stat().st_mtime_ns, (clip / "anno" / "00000.json.gz").stat().st_ino) == stamp
    assert _dot_folders(tmp_path) == []
    assert json.loads((tmp_path / "summary.json").read_text())["reused_clips"] == 1
    other = record_dataset(
        tmp_path,
        1,
        val_routes_per_type=0,
        types=types,
        progress=False,
        config=RecorderConfig(jpeg_quality=70),
    )
    assert other["reused_clips"] == 0 and other["clips"] == 1
    assert read_marker(clip)["settings"]["jpeg_quality"] == 70 and clip_problem(clip) is None


@pytest.mark.parametrize("failing", ["anno/00003.json.gz", CLIP_MARKER])
def test_full_disk_exits_1_naming_the_file_and_leaves_no_clip(tmp_path, monkeypatch, capsys, failing):
    import moedrive.sim.recorder as recorder

    real = recorder._write_file

    def full_disk(path, data):
        if path.as_posix().endswith(failing):
            path.write_bytes(b"")  # a full disk leaves the file created and empty
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)

    monkeypatch.setattr(recorder, "_write_file", full_disk)
    argv = [
        "--out",
        str(tmp_path),
        "--routes-per-type",
        "1",
        "--val-routes-per-type",
        "0",
        "--types",
        "SimSpeedLimit",
    ]
    argv += ["--no-progress"]
    assert record_main(argv) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and captured.out == ""
    assert lines[0].startswith("moedrive sim record: error: cannot write ")
    assert f"SimSpeedLimit_Town01_Route90000_Weather0.partial-{os.getpid()}/{failing}" in lines[0]
    assert "No space left on device (ENOSPC)" in lines[0]
    assert list(tmp_path.iterdir()) == []  # no clip, no temp folder, no summary claiming a finished run
    assert list_clip_dirs(tmp_path) == []


def test_write_error_pickles_back_from_a_worker():
    err = pickle.loads(pickle.dumps(RecordingWriteError("/d/anno/00001.json.gz", "No space left on device")))
    assert str(err).startswith("cannot write /d/anno/00001.json.gz: No space left on device")


def _start_recording(out):
    code = (
        "from moedrive.cli.sim import record_main; raise SystemExit(record_main(["
        f"'--out', {str(out)!r}, '--routes-per-type', '2', '--types', 'SimCutIn,SimSpeedLimit', "
        "'--workers', '2', '--val-routes-per-type', '0', '--no-progress']))"
    )
    env = dict(os.environ, SDL_VIDEODRIVER="offscreen")
    return subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        # as from a terminal: a shell's background job inherits SIGINT ignored, and Python then never raises
        # KeyboardInterrupt (the recording would finish instead of stopping)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_mid_run(proc, out, want_pids: int, want_clips: int) -> set[int]:
    """Poll ``out`` until temp folders of ``want_pids`` worker PIDs were seen and, at once, a clip is being
    written and ``want_clips`` are finished."""
    pids: set[int] = set()
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        names = [p.name for p in out.iterdir()] if out.is_dir() else []
        now = {parsed[1] for parsed in map(parse_partial, names) if parsed is not None}
        pids |= now
        if now and len(pids) >= want_pids and sum(n.endswith("_Weather0") for n in names) >= want_clips:
            return pids
        time.sleep(0.02)
    proc.kill()
    pytest.fail(f"the recording did not reach mid-run (rc {proc.poll()}, seen PIDs {pids})")


def _dead(pid: int) -> bool:
    return not pid_alive(pid)  # a zombie (exited, not yet reaped) counts as dead


def _all_dead(pids: set[int], wait_s: float = 15.0) -> bool:
    deadline = time.monotonic() + wait_s
    while not all(_dead(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return all(_dead(pid) for pid in pids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_stops_the_workers_without_leaks(tmp_path, signum):
    out = tmp_path / "clips"
    proc = _start_recording(out)
    workers = _wait_mid_run(proc, out, want_pids=2, want_clips=0)
    assert os.getpid() not in workers and proc.pid not in workers
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum
    assert "leaked semaphore" not in err
    assert err.strip().splitlines() == [
        f"moedrive sim record: interrupted by {signal.Signals(signum).name}; complete clips are kept, re-run the "
        f"same command to finish {out}"
    ]
    assert _all_dead(workers), f"workers survived: {[p for p in workers if not _dead(p)]}"
    assert _dot_folders(out) == []  # the parent removed its workers' unfinished clips
    assert all(clip_problem(out / name) is None for name in list_clip_dirs(out))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killed_mid_clip_then_rerun_completes_every_clip(tmp_path):
    out = tmp_path / "clips"
    proc = _start_recording(out)
    workers = _wait_mid_run(proc, out, want_pids=1, want_clips=1)
    proc.kill()  # SIGKILL: no clean-up at all in the parent
    proc.communicate(timeout=120)
    assert _all_dead(workers), "the workers outlived their killed parent"
    finished = set(list_clip_dirs(out))
    partials = _dot_folders(out)
    assert finished and partials  # killed mid-clip, after a first clip was complete
    assert all(clip_problem(out / name) is None for name in finished)
    # what the kill left behind is hidden from the index and carries no marker
    assert not any(name.lstrip(".").split(".partial-")[0] in finished for name in partials)
    for name in partials:
        assert clip_problem(out / name) == "no recording.json (an unfinished recording)"
    stamps = {name: (out / name / CLIP_MARKER).stat().st_mtime_ns for name in finished}

    summary = record_dataset(
        out, 2, val_routes_per_type=0, types=("SimCutIn", "SimSpeedLimit"), progress=False, workers=1
    )
    assert summary["clips"] == 4 and summary["reused_clips"] == len(finished)
    assert summary["removed_partials"] == len(partials)
    assert _dot_folders(out) == []
    names = list_clip_dirs(out)
    assert len(names) == 4 and all(clip_problem(out / name) is None for name in names)
    assert {name: (out / name / CLIP_MARKER).stat().st_mtime_ns for name in finished} == stamps
