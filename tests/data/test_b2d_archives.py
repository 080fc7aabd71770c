"""``moedrive data verify`` / ``extract``: clip archives against Bench2Drive's published sha256 list."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest

from moedrive.cli.data import main
from moedrive.data.bench2drive.archives import ClipListError, load_clip_list
from moedrive.data.bench2drive.generator import write_clip

CLIPS = ("Accident_Town03_Route156_Weather0", "HardBreakRoute_Town01_Route30_Weather3")


def _archive(path: Path, clip_dir: Path) -> None:
    with tarfile.open(path, "w:gz") as tar:
        tar.add(clip_dir, arcname=clip_dir.name)  # Bench2Drive's layout: the clip folder at the top


def _published(archives: Path) -> dict:
    return {
        p.name: {"sha256": hashlib.sha256(p.read_bytes()).hexdigest(), "size": p.stat().st_size}
        for p in sorted(archives.glob("*.tar.gz"))
    }


@pytest.fixture
def archives(tmp_path: Path) -> tuple[Path, Path]:
    """Two clip archives and the clip list JSON in Bench2Drive's format."""
    src, out = tmp_path / "src", tmp_path / "archives"
    out.mkdir()
    for k, name in enumerate(CLIPS):
        _archive(out / f"{name}.tar.gz", write_clip(src, name, n_frames=27, image_size=(8, 8), seed=k))
    listing = tmp_path / "bench2drive_mini.json"
    listing.write_text(json.dumps(_published(out), indent=4))
    return out, listing


def test_verify_passes_then_names_the_damaged_archive(archives, capsys):
    folder, listing = archives
    assert main(["verify", str(folder), "--clips", str(listing)]) == 0
    assert "verified 2 of 2 archives" in capsys.readouterr().out
    damaged = folder / f"{CLIPS[1]}.tar.gz"
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte different
    damaged.write_bytes(bytes(data))
    assert main(["verify", str(folder), "--clips", str(listing)]) == 1
    captured = capsys.readouterr()
    assert f"sha256  {CLIPS[1]}.tar.gz" in captured.err and CLIPS[0] not in captured.err
    assert "verified 1 of 2 archives; 1 missing or mismatching" in captured.out
    damaged.write_bytes(bytes(data[:-10]))  # truncated: caught by the published size before hashing
    (folder / f"{CLIPS[0]}.tar.gz").unlink()
    assert main(["verify", str(folder), "--clips", str(listing)]) == 1
    err = capsys.readouterr().err
    assert f"missing  {CLIPS[0]}.tar.gz" in err and f"size  {CLIPS[1]}.tar.gz" in err


def test_extract_only_verified_archives_into_clip_folders(archives, tmp_path, capsys):
    folder, listing = archives
    nested = folder / "subdir"  # a Hugging Face snapshot may keep archives in sub-folders
    nested.mkdir()
    (folder / f"{CLIPS[1]}.tar.gz").rename(nested / f"{CLIPS[1]}.tar.gz")
    bad = nested / f"{CLIPS[1]}.tar.gz"
    data = bytearray(bad.read_bytes())
    data[100] ^= 0x01
    bad.write_bytes(bytes(data))
    root = tmp_path / "root"
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    captured = capsys.readouterr()
    assert "extracted 1, already present 0, not verified 1, failed 0" in captured.out
    assert f"refused  {CLIPS[1]}.tar.gz" in captured.err
    assert sorted(p.name for p in root.iterdir()) == [CLIPS[0]]  # no temp folder left, no bad clip
    assert len(list((root / CLIPS[0] / "anno").glob("*.json.gz"))) == 27
    assert main(["index", str(root), "--workers", "0", "--no-progress", "--strict"]) == 0  # a usable clip
    # a re-run skips what is there
    capsys.readouterr()
    main(["extract", str(folder), "--clips", str(listing), "--out", str(root)])
    assert "already present 1" in capsys.readouterr().out


def test_extract_refuses_members_escaping_the_root(tmp_path, capsys):
    folder, root = tmp_path / "archives", tmp_path / "root"
    folder.mkdir()
    name = CLIPS[0]
    with tarfile.open(folder / f"{name}.tar.gz", "w:gz") as tar:
        data = b"owned"
        info = tarfile.TarInfo(f"{name}/../../escaped.txt")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    listing = tmp_path / "list.json"  # the list-of-objects format, name without .tar.gz
    sha = hashlib.sha256((folder / f"{name}.tar.gz").read_bytes()).hexdigest()
    listing.write_text(json.dumps([{"name": name, "sha256": sha}]))
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    err = capsys.readouterr().err
    assert "failed" in err and "outside ROOT" in err
    assert not (tmp_path / "escaped.txt").exists() and list(root.iterdir()) == []


def test_bad_clip_lists_are_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "list.json"
    for payload, message in [
        ("not json", "not readable JSON"),
        ('{"a.tar.gz": {"size": 3}}', "must be an object with 'sha256'"),
        ('{"a.tar.gz": {"sha256": "xyz"}}', "64 hex digits"),
        ('[{"name": "../a", "sha256": "' + "0" * 64 + '"}]', "plain file name"),
        ("42", "got a JSON int"),
    ]:
        bad.write_text(payload)
        with pytest.raises(ClipListError, match=message):
            load_clip_list(bad)
    assert main(["verify", str(tmp_path), "--clips", str(tmp_path / "none.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
