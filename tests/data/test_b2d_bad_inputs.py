"""Each kind of bad clip is skipped, named and counted by ``moedrive data index``; ``--strict`` fails."""

from __future__ import annotations

import gzip
import json
import os

import pytest

from moedrive.cli.data import main
from moedrive.data.bench2drive.generator import break_clip, write_clip

GOOD = "Accident_Town01_Route1_Weather1"
BAD = "HighwayExit_Town06_Route7_Weather3"

# (defect, frame, key, reason, what the --strict message must name)
DEFECTS = [
    ("truncated_jpeg", 2, "theta", "corrupt_image", "camera/rgb_front/00002.jpg"),
    ("corrupt_jpeg", 3, "theta", "corrupt_image", "camera/rgb_front/00003.jpg"),
    ("missing_image", 1, "theta", "missing_image", "camera/rgb_front/00001.jpg"),
    ("truncated_gzip", 3, "theta", "corrupt_annotation", "anno/00003.json.gz"),
    ("bad_json", 22, "theta", "corrupt_annotation", "anno/00022.json.gz"),
    ("missing_key", 2, "speed", "missing_key", "key 'speed'"),
    ("missing_key", 23, "x", "missing_key", "anno/00023.json.gz, key 'x'"),
    ("bad_value", 1, "y_target", "bad_value", "key 'y_target', value None"),
    ("bad_command", 0, "theta", "bad_command", "key 'next_command', value 9"),
    ("missing_frame", 12, "theta", "missing_frame", "anno/00012.json.gz"),
    ("missing_teacher", 0, "theta", "missing_teacher", "expert_assessment"),
    ("corrupt_teacher", 3, "theta", "corrupt_teacher", "expert_assessment/00003.npz"),
    # incomplete writes: a 0-byte file anywhere, also in frames no sample reads
    ("empty_jpeg", 27, "theta", "incomplete_clip", "camera/rgb_front/00027.jpg"),
    ("empty_jpeg", 1, "theta", "incomplete_clip", "camera/rgb_front/00001.jpg"),
    ("empty_gzip", 29, "theta", "incomplete_clip", "anno/00029.json.gz"),
    # physically implausible values (issue 10: 1e6 m waypoints trained without a word)
    ("position_jump", 10, "theta", "implausible", "anno/00010.json.gz"),
    ("huge_value", 21, "x", "implausible", "anno/00021.json.gz, key 'x', value 1000000.0"),
    ("huge_value", 2, "speed", "implausible", "key 'speed', value 1000000.0"),
    ("huge_value", 0, "x_target", "implausible", "key 'x_target'"),
    # hostile or broken file systems and values (issue 18: each aborted the whole index with a traceback)
    (
        "anno_symlink_loop",
        0,
        "theta",
        "malformed_clip",
        "cannot list anno/: a symlink loop (too many levels of symbolic links) (file anno)",
    ),
    ("camera_symlink_loop", 0, "theta", "malformed_clip", "symbolic links) (file camera/rgb_front)"),
    ("anno_is_file", 0, "theta", "malformed_clip", "anno is a file, not a folder (file anno)"),
    (
        "image_is_folder",
        2,
        "theta",
        "malformed_clip",
        "image path is a folder (file camera/rgb_front/00002.jpg)",
    ),
    (
        "huge_integer",
        3,
        "speed",
        "bad_value",
        "outside float range (file anno/00003.json.gz, key 'speed', value '~1e400')",
    ),
    ("huge_integer", 22, "x", "bad_value", "outside float range (file anno/00022.json.gz, key 'x'"),
    (
        "deep_json",
        1,
        "extra",
        "corrupt_annotation",
        "nested deeper than the parser allows (limit 64) (file anno/00001",
    ),
    (
        "nested_json",
        2,
        "extra",
        "corrupt_annotation",
        "nested more than 64 levels deep (file anno/00002.json.gz",
    ),
    (
        "huge_jpeg_header",
        1,
        "theta",
        "corrupt_image",
        "frame header says 30000x20000 pixels, more than the 67108864",
    ),
]


def _index(root, *extra: str) -> int:
    return main(["index", str(root), "--workers", "0", "--no-progress", *extra])


def _summary(root) -> dict:
    return json.loads((root / "index_summary.json").read_text())


@pytest.mark.parametrize(
    ("defect", "frame", "key", "reason", "named"), DEFECTS, ids=[d[0] + str(d[1]) for d in DEFECTS]
)
def test_defect_is_a_counted_skip_and_a_strict_failure(make_clip, capsys, defect, frame, key, reason, named):
    make_clip(GOOD)
    break_clip(make_clip(BAD), defect, frame=frame, key=key)  # 30 annotations: samples 0..3, futures to 23
    assert _index(make_clip.root) == 0
    out = capsys.readouterr().out
    summary = _summary(make_clip.root)
    assert [(s["clip"], s["reason"]) for s in summary["skipped"]] == [(BAD, reason)]
    assert summary["totals"]["train"]["clips"] == 1 and summary["clips"]["train"]["merging"] == 0
    assert f"skipped 1 clips: {reason} 1" in out and BAD in out

    assert _index(make_clip.root, "--strict") == 1
    err = capsys.readouterr().err
    assert f"clip {BAD}: {reason}" in err and named in err


@pytest.mark.parametrize(
    ("name", "n_frames", "reason", "named"),
    [
        (BAD, 21, "too_few_frames", "length 20 < 21"),
        ("Bogus_Town01_Route1_Weather1", 30, "unknown_type", "value 'Bogus'"),
        ("T_Junction_Town05_Route1_Weather1", 30, "unknown_type", "not named"),
        ("not_a_clip", 30, "unknown_type", "not named"),
    ],
)
def test_too_few_frames_and_unknown_types(make_clip, capsys, name, n_frames, reason, named):
    make_clip(GOOD)
    make_clip(name, n_frames=n_frames)
    assert _index(make_clip.root) == 0
    assert [(s["clip"], s["reason"]) for s in _summary(make_clip.root)["skipped"]] == [(name, reason)]
    capsys.readouterr()
    assert _index(make_clip.root, "--strict") == 1
    err = capsys.readouterr().err
    assert f"clip {name}: {reason}" in err and named in err


def test_a_clip_too_short_for_a_sample_is_counted_but_gives_none(make_clip, capsys):
    make_clip(GOOD)
    make_clip(
        BAD, n_frames=26, image_frames=[], teacher_frames=[]
    )  # length 25: kept by GEMINUS, no sample frame
    assert _index(make_clip.root, "--strict") == 0
    summary = _summary(make_clip.root)
    assert summary["empty_clips"] == [BAD] and summary["skipped"] == []
    assert summary["clips"]["train"]["merging"] == 1 and summary["samples"]["train"]["merging"] == 0
    assert "1 indexed clips give no sample" in capsys.readouterr().out


def test_only_what_samples_use_is_checked(make_clip):
    # 30 annotations: sample frames 0..3 read annotations 0..23; frames 24..29 and later images are never used
    clip = make_clip(BAD)
    break_clip(clip, "truncated_gzip", frame=27)
    break_clip(clip, "truncated_jpeg", frame=10)
    break_clip(clip, "nan_heading", frame=5)  # a heading that is not a sample frame's is never used
    assert _index(make_clip.root, "--strict") == 0
    assert _summary(make_clip.root)["totals"]["train"]["samples"] == 4


def test_nan_heading_is_zero_and_counted_by_default_skip_on_request_refused_when_strict(make_clip, capsys):
    make_clip(GOOD)
    clip = make_clip(BAD)
    break_clip(clip, "nan_heading", frame=1)
    break_clip(clip, "nan_heading", frame=3)
    assert _index(make_clip.root) == 0  # TCP's loader: theta NaN -> 0
    summary = _summary(make_clip.root)
    assert summary["skipped"] == [] and summary["zeroed_headings"] == [{"clip": BAD, "frames": [1, 3]}]
    assert summary["nan_heading"] == {"clips": 1, "frames": 2}
    assert summary["totals"]["train"]["samples"] == 8  # the clip trains
    assert "NaN heading treated as 0 at 2 sample frames in 1 clips" in capsys.readouterr().out

    assert _index(make_clip.root, "--nan-heading", "skip") == 0
    assert [(s["clip"], s["reason"]) for s in _summary(make_clip.root)["skipped"]] == [(BAD, "nan_heading")]
    capsys.readouterr()
    for mode in ("zero", "skip"):
        assert _index(make_clip.root, "--strict", "--nan-heading", mode) == 1
        err = capsys.readouterr().err
        assert f"clip {BAD}: nan_heading" in err and "anno/00001.json.gz, key 'theta', value nan" in err


def test_zeroed_heading_gives_world_axis_waypoints(make_clip):
    from moedrive.data.bench2drive import load_index

    clip = make_clip(BAD)
    break_clip(clip, "nan_heading", frame=0)
    assert _index(make_clip.root) == 0
    index = load_index(make_clip.root)
    anno = [json.loads(gzip.decompress((clip / f"anno/{f:05d}.json.gz").read_bytes())) for f in (0, 5)]
    # theta = 0: forward = -(y - y0) (north = -y), right = x - x0
    forward, right = index.arrays["waypoints"][0, 0]
    assert forward == pytest.approx(-(anno[1]["y"] - anno[0]["y"]), abs=1e-4)
    assert right == pytest.approx(anno[1]["x"] - anno[0]["x"], abs=1e-4)


def _mark_finished(clip) -> None:
    """The embedded recorder's completion marker for a generated clip (what ``moedrive sim record`` writes)."""
    from moedrive.data.bench2drive.layout import CLIP_MARKER, MARKER_FORMAT

    annos, jpegs = sorted((clip / "anno").iterdir()), sorted((clip / "camera/rgb_front").iterdir())
    marker = {
        "format": MARKER_FORMAT,
        "frames": len(annos),
        "anno_bytes": [p.stat().st_size for p in annos],
        "jpeg_bytes": [p.stat().st_size for p in jpegs],
    }
    (clip / CLIP_MARKER).write_text(json.dumps(marker))


def test_unfinished_recording_is_an_incomplete_clip(make_clip, tmp_path, capsys):
    # clips of the embedded recorder count only with their recording.json marker, matching every file
    done, unfinished, truncated = (f"SimCutIn_Town01_Route{k}_Weather0" for k in (1, 2, 3))
    _mark_finished(make_clip(done, teacher=False))
    make_clip(unfinished, teacher=False)  # killed before the marker
    clip = make_clip(truncated, teacher=False)
    _mark_finished(clip)
    break_clip(clip, "truncated_jpeg", frame=28)  # a frame no sample reads: only the marker sees it
    val = make_clip.root / "val_clips.txt"
    val.write_text("")
    args = ["--no-teacher", "--scenario-table", "embedded", "--val-clips", str(val)]
    assert _index(make_clip.root, *args) == 0
    summary = _summary(make_clip.root)
    skipped = {s["clip"]: s for s in summary["skipped"]}
    assert sorted(skipped) == [unfinished, truncated] and summary["totals"]["train"]["clips"] == 1
    assert {s["reason"] for s in skipped.values()} == {"incomplete_clip"}
    assert "no recording.json" in skipped[unfinished]["detail"]
    assert "camera/rgb_front/00028.jpg has" in skipped[truncated]["detail"]
    capsys.readouterr()
    assert _index(make_clip.root, *args, "--strict") == 1
    assert f"clip {unfinished}: incomplete_clip" in capsys.readouterr().err
    # a Bench2Drive clip has no marker and needs none; one that has a marker must match it
    other = tmp_path / "bench2drive"
    bench = write_clip(other, GOOD, n_frames=30, image_size=(18, 32))
    assert _index(other, "--strict") == 0
    _mark_finished(bench)
    break_clip(bench, "truncated_jpeg", frame=28)
    assert _index(other) == 0
    assert [s["reason"] for s in _summary(other)["skipped"]] == ["incomplete_clip"]


def test_no_teacher_accepts_clips_without_expert_assessment(make_clip):
    make_clip(BAD, teacher=False)
    assert _index(make_clip.root, "--strict", "--no-teacher") == 0
    assert _index(make_clip.root, "--strict") == 1


def test_a_clip_folder_that_is_a_symlink_loop_is_a_skipped_clip(make_clip, capsys):
    make_clip(GOOD)
    loop = make_clip.root / BAD
    os.symlink(BAD, loop)  # the clip's folder points at itself
    assert _index(make_clip.root) == 0
    summary = _summary(make_clip.root)
    assert [(s["clip"], s["reason"], s["file"]) for s in summary["skipped"]] == [(BAD, "malformed_clip", ".")]
    assert "a symlink loop" in summary["skipped"][0]["detail"]
    assert summary["totals"]["train"]["clips"] == 1 and summary["totals"]["train"]["samples"] == 4
    capsys.readouterr()
    assert _index(make_clip.root, "--strict") == 1
    err = capsys.readouterr().err
    assert f"clip {BAD}: malformed_clip: cannot open the clip folder: a symlink loop" in err
    assert "Traceback" not in err


def test_every_malformed_clip_is_skipped_and_the_good_ones_indexed_in_worker_processes(make_clip, capsys):
    """All issue-18 clips at once, scanned by two worker processes (the errors cross the process boundary)."""
    make_clip(GOOD)
    defects = [
        "anno_symlink_loop",
        "anno_is_file",
        "image_is_folder",
        "huge_integer",
        "deep_json",
        "huge_jpeg_header",
    ]
    names = [f"HighwayExit_Town06_Route{k}_Weather3" for k in range(len(defects))]
    for name, defect in zip(names, defects, strict=True):
        break_clip(make_clip(name), defect, frame=1, key="speed" if defect == "huge_integer" else "extra")
    assert main(["index", str(make_clip.root), "--workers", "2", "--no-progress"]) == 0
    summary = _summary(make_clip.root)
    assert [(s["clip"], s["reason"]) for s in summary["skipped"]] == [
        (names[0], "malformed_clip"),
        (names[1], "malformed_clip"),
        (names[2], "malformed_clip"),
        (names[3], "bad_value"),
        (names[4], "corrupt_annotation"),
        (names[5], "corrupt_image"),
    ]
    assert summary["totals"]["train"]["clips"] == 1 and summary["totals"]["train"]["samples"] == 4


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (
            ["--camera", "../../etc"],
            "--camera must be a camera folder name (e.g. rgb_front) or tcp_three, got '../../etc'",
        ),
        (["--cache", "--image-size", "0", "0"], "--image-size H W must be 1..8192 each, got 0 0"),
        (
            ["--cache", "--image-size", "100000", "100000"],
            "--image-size H W must be 1..8192 each, got 100000 100000",
        ),
        (
            ["--cache", "--crop", "10", "5", "0", "10"],
            "0 <= TOP < BOTTOM and 0 <= LEFT < RIGHT, got 10 5 0 10",
        ),
        (["--measure", "-1"], "--measure must be >= 0, got -1"),
        (["--workers", "-3"], "--workers must be >= 0, got -3"),
        (["--cache-quality", "500"], "--cache-quality must be 1..100, got 500"),
    ],
)
def test_bad_option_values_are_one_line_and_exit_2_before_any_work(make_clip, capsys, args, named):
    make_clip(GOOD)
    assert _index(make_clip.root, *args) == 2
    err = capsys.readouterr().err
    assert err.startswith("moedrive data index: error: --") and named in err and err.count("\n") == 1
    assert not (make_clip.root / "bench2drive_index").exists()


def test_a_scan_worker_that_dies_is_one_line(make_clip, capsys, monkeypatch):
    from concurrent.futures.process import BrokenProcessPool

    import moedrive.data.bench2drive.index as index_module

    def killed(*args, **kwargs):
        raise BrokenProcessPool("A process in the process pool was terminated abruptly")

    monkeypatch.setattr(index_module, "_scan_all", killed)
    make_clip(GOOD)
    assert _index(make_clip.root) == 1
    err = capsys.readouterr().err
    assert err.startswith("moedrive data index: error: a scan worker process died (killed, or out of memory)")
    assert err.count("\n") == 1 and not (make_clip.root / "bench2drive_index").exists()


def test_an_unreadable_data_tree_is_one_line(make_clip, capsys, monkeypatch):
    import moedrive.data.bench2drive.index as index_module

    def denied(*args, **kwargs):  # what a clip owned by another user gives (root reads everything: simulated)
        raise PermissionError(13, "Permission denied", "/data/clip/anno/00000.json.gz")

    monkeypatch.setattr(index_module, "_scan_all", denied)
    make_clip(GOOD)
    assert _index(make_clip.root) == 2
    assert capsys.readouterr().err == (
        "moedrive data index: error: cannot read /data/clip/anno/00000.json.gz: permission denied\n"
    )
