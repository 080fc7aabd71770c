"""The clip format has one home, beside its reader: the recorder writes what ``layout`` defines, and nothing in
``moedrive/data`` imports the simulator (not even inside a function)."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import moedrive.data
import moedrive.sim.recorder as recorder
from moedrive.data.bench2drive import layout

DATA = Path(moedrive.data.__file__).parent


def _imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` anywhere in the file names (module level, functions, TYPE_CHECKING)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_no_data_module_imports_the_simulator():
    files = sorted(DATA.rglob("*.py"))
    assert len(files) >= 15
    offenders = {
        str(p.relative_to(DATA)): sorted(
            m for m in _imported_modules(p) if m.split(".")[:2] == ["moedrive", "sim"]
        )
        for p in files
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_recorder_writes_the_layout_of_the_reader():
    assert recorder.clip_problem is layout.clip_problem and recorder.read_marker is layout.read_marker
    assert recorder.CLIP_MARKER == layout.CLIP_MARKER == "recording.json"
    assert recorder.IMAGE_DIR == "camera/rgb_front" and recorder.ANNO_DIR == "anno"
    assert layout.anno_file(7) == "anno/00007.json.gz"
    assert layout.image_file(layout.MARKER_CAMERA, 12) == "camera/rgb_front/00012.jpg"
    assert layout.teacher_file(3) == "expert_assessment/00003.npz"
    assert layout.CLIP_NAME.match("SimCutIn_Town01_Route10000_Weather0")
    assert not layout.CLIP_NAME.match(".SimCutIn_Town01_Route1_Weather0.partial-12")


def test_clip_problem_names_the_first_file_that_differs_from_the_marker(tmp_path):
    clip = tmp_path / "SimCutIn_Town01_Route1_Weather0"
    (clip / "anno").mkdir(parents=True)
    (clip / "camera/rgb_front").mkdir(parents=True)
    assert layout.clip_problem(clip) == "no recording.json (an unfinished recording)"
    for i, (anno, jpeg) in enumerate([(b"ab", b"xyz"), (b"c", b"")]):
        (clip / layout.anno_file(i)).write_bytes(anno)
        (clip / layout.image_file("rgb_front", i)).write_bytes(jpeg)
    marker = {"format": 1, "frames": 2, "anno_bytes": [2, 1], "jpeg_bytes": [3, 4], "seed": 5}
    (clip / layout.CLIP_MARKER).write_text(json.dumps(marker))
    assert layout.read_marker(clip) == marker
    assert layout.clip_problem(clip) == "camera/rgb_front/00001.jpg has 0 bytes, recording.json says 4"
    assert layout.clip_problem(clip, {"seed": 6}) == "recording.json: seed is 5, this recording wants 6"
    (clip / layout.image_file("rgb_front", 1)).write_bytes(b"1234")
    assert layout.clip_problem(clip, {"seed": 5}) is None
    (clip / layout.anno_file(2)).write_bytes(b"stray")
    assert layout.clip_problem(clip) == "anno/ holds 3 files, recording.json says 2"
