"""``moedrive data verify`` / ``extract``: clip archives against Bench2Drive's published sha256 list."""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import subprocess
import sys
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


@pytest.mark.parametrize("member", ["{clip}/../../escaped.txt", "/{tmp}/escaped.txt", "../escaped.txt"])
def test_extract_refuses_members_escaping_the_root(tmp_path, capsys, member):
    folder, root = tmp_path / "archives", tmp_path / "root"
    folder.mkdir()
    name = CLIPS[0]
    member = member.format(clip=name, tmp=str(tmp_path).lstrip("/"))
    with tarfile.open(folder / f"{name}.tar.gz", "w:gz") as tar:
        data = b"owned"
        info = tarfile.TarInfo(member)
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    listing = tmp_path / "list.json"  # the list-of-objects format, name without .tar.gz
    sha = hashlib.sha256((folder / f"{name}.tar.gz").read_bytes()).hexdigest()
    listing.write_text(json.dumps([{"name": name, "sha256": sha}]))
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    err = capsys.readouterr().err
    assert (
        f"   failed  {name}.tar.gz  ({name}.tar.gz: member {member!r} would be written outside the clip"
        in err
    )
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


# --- hostile archives (issue 18) ------------------------------------------------------------------------------
def _listed(tmp_path: Path, folder: Path, with_size: bool = True) -> Path:
    listing = tmp_path / "list.json"
    payload = _published(folder)
    if not with_size:
        payload = {name: {"sha256": info["sha256"]} for name, info in payload.items()}
    listing.write_text(json.dumps(payload))
    return listing


def _hostile(tmp_path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> tuple[Path, Path]:
    """One archive of ``members`` (given as ``(info, data)``) for clip CLIPS[0] and its clip list."""
    folder = tmp_path / "archives"
    folder.mkdir(exist_ok=True)
    with tarfile.open(folder / f"{CLIPS[0]}.tar.gz", "w:gz") as tar:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return folder, _listed(tmp_path, folder)


def _file(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    return tarfile.TarInfo(name), data


def _link(name: str, target: str, kind: bytes = tarfile.SYMTYPE) -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info, None


def _tree(base: Path, skip: Path) -> dict[str, tuple[int, int, str]]:
    """Every file below ``base`` (except under ``skip``): size, mtime and sha256."""
    found = {}
    for dirpath, dirs, files in os.walk(base):
        dirs[:] = [d for d in dirs if Path(dirpath, d) != skip]
        for name in files:
            path = Path(dirpath, name)
            st = path.lstat()
            found[str(path)] = (st.st_size, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())
    return found


def _dir(name: str) -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type = tarfile.DIRTYPE
    return info, None


def test_a_symlink_chain_pointing_out_is_refused_and_writes_nothing_outside(tmp_path, capsys):
    """The issue-18 reproduction: 16 short symlinks to 247-character folder names, so that resolving them makes
    a path longer than PATH_MAX, where ``os.path.realpath`` stops resolving (CPython's realpath bug behind
    tarfile's filter bypass, fixed in later point releases). Every member then looks local to the old string
    check and to ``filter="data"`` on Python 3.11.7, yet ``escape`` points two levels above the temp folder:
    the file written through it overwrote the sentinel (``extracted 1 ... failed 0``, exit 0)."""
    sentinel = tmp_path / "sentinel.txt"
    sentinel.write_text("keep me")
    root = tmp_path / "root"  # the temp folder <tmp>/root/.<clip>.extracting-<pid>: "../.." is <tmp>
    comp, steps, members, path = "d" * 247, "abcdefghijklmnop", [], ""
    for step in steps:
        members += [_dir(os.path.join(path, comp)), _link(os.path.join(path, step), comp)]
        path = os.path.join(path, comp)
    loop = os.path.join(*steps, "l" * 254)
    members += [
        _link(loop, "../" * len(steps)),  # back to the temp folder, through the 16 links
        _link("escape", loop + "/../.."),  # and two levels further up
        _file("escape/sentinel.txt", b"owned"),
        _file("escape/new.txt", b"new"),
    ]
    folder, listing = _hostile(tmp_path, members)
    before = _tree(tmp_path, skip=root)
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    captured = capsys.readouterr()
    assert "extracted 0, already present 0, not verified 0, failed 1" in captured.out
    assert f"{CLIPS[0]}.tar.gz: member 'a' is a symlink (-> '{comp}')" in captured.err
    assert sentinel.read_text() == "keep me" and not (tmp_path / "new.txt").exists()
    assert _tree(tmp_path, skip=root) == before  # nothing new or changed outside the output folder
    assert list(root.iterdir()) == []  # and no temp folder inside it


@pytest.mark.parametrize(
    ("kind", "target", "named"),
    [
        (tarfile.LNKTYPE, f"{CLIPS[0]}/anno/a.txt", "is a hardlink"),
        (tarfile.LNKTYPE, "/etc/passwd", "is a hardlink"),
        (tarfile.SYMTYPE, "a.txt", "is a symlink"),  # even one pointing inside the clip
        (tarfile.CHRTYPE, "", "is a device"),
        (tarfile.BLKTYPE, "", "is a device"),
        (tarfile.FIFOTYPE, "", "is a fifo"),
    ],
)
def test_links_devices_and_fifos_are_refused(tmp_path, capsys, kind, target, named):
    clip = CLIPS[0]
    folder, listing = _hostile(
        tmp_path, [_file(f"{clip}/anno/a.txt", b"x"), _link(f"{clip}/anno/odd", target, kind)]
    )
    root = tmp_path / "root"
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    captured = capsys.readouterr()
    assert f"{clip}.tar.gz: member '{clip}/anno/odd' {named}" in captured.err
    assert "failed 1" in captured.out and list(root.iterdir()) == []


def test_an_expansion_bomb_stops_at_its_budget(tmp_path, capsys):
    """30 MiB of zeros in a ~30 kB archive: the default budget (20 x the listed size, at least 1 MiB) refuses
    the member from its header, before any of its bytes is decompressed or written."""
    clip, big = CLIPS[0], 30 << 20
    folder, listing = _hostile(
        tmp_path, [_file(f"{clip}/anno/a.txt", b"x"), _file(f"{clip}/big", bytes(big))]
    )
    listed = json.loads(listing.read_text())[f"{clip}.tar.gz"]["size"]
    assert listed < 200_000  # the bomb: 1 + 31457280 bytes from this
    root = tmp_path / "root"
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    captured = capsys.readouterr()
    assert (
        f"member '{clip}/big' ({big} bytes) would take the extracted size to {big + 1} bytes, past the budget "
        f"of {1 << 20} bytes (20 x the listed {listed} bytes" in captured.err
    )
    assert "failed 1" in captured.out and list(root.iterdir()) == []
    # a trusted archive goes through with a larger budget
    assert (
        main(["extract", str(folder), "--clips", str(listing), "--out", str(root), "--max-bytes", "40000000"])
        == 0
    )
    assert (root / clip / "big").stat().st_size == big


def test_the_budget_counts_every_member_and_the_members(tmp_path, capsys):
    clip = CLIPS[0]
    members = [_file(f"{clip}/anno/{k}.bin", os.urandom(1000)) for k in range(5)]
    folder, listing = _hostile(tmp_path, members)
    root = tmp_path / "root"
    args = ["extract", str(folder), "--clips", str(listing), "--out", str(root)]
    assert main([*args, "--max-bytes", "3500"]) == 1
    err = capsys.readouterr().err
    assert (
        f"member '{clip}/anno/3.bin' (1000 bytes) would take the extracted size to 4000 bytes, past the budget "
        "of 3500 bytes (--max-bytes" in err
    )
    assert main([*args, "--max-members", "4"]) == 1
    assert f"more than 4 members (member '{clip}/anno/4.bin')" in capsys.readouterr().err
    assert list(root.iterdir()) == []
    assert main([*args, "--max-bytes", "0"]) == 2
    assert "max bytes must be > 0, got 0" in capsys.readouterr().err
    assert main(args) == 0
    assert sorted(p.name for p in (root / clip / "anno").iterdir()) == [f"{k}.bin" for k in range(5)]


def test_without_a_listed_size_the_budget_is_a_multiple_of_the_archive_size(tmp_path, capsys):
    clip, content = CLIPS[0], os.urandom(1_200_000)  # incompressible: the archive is a little larger
    folder, _ = _hostile(tmp_path, [_file(f"{clip}/anno/a.bin", content)])
    listing = _listed(tmp_path, folder, with_size=False)
    size = (folder / f"{clip}.tar.gz").stat().st_size
    root = tmp_path / "root"
    args = ["extract", str(folder), "--clips", str(listing), "--out", str(root)]
    assert main([*args, "--max-expand-ratio", "0.9"]) == 1
    assert (
        f"(1200000 bytes) would take the extracted size to 1200000 bytes, past the budget of {int(0.9 * size)} "
        f"bytes (0.9 x the archive's {size} bytes" in capsys.readouterr().err
    )
    assert main(args) == 0 and (root / clip / "anno/a.bin").read_bytes() == content


def test_a_ctrl_c_mid_extraction_leaves_nothing_behind(archives, tmp_path, capsys, monkeypatch):
    import moedrive.data.bench2drive.archives as archives_module

    folder, listing = archives
    original, calls = archives_module._write_member, []

    def interrupted(*args, **kwargs):
        calls.append(original(*args, **kwargs))
        if len(calls) == 5:  # five files written into the temp folder, then Ctrl-C
            raise KeyboardInterrupt
        return calls[-1]

    monkeypatch.setattr(archives_module, "_write_member", interrupted)
    root = tmp_path / "root"
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 130
    assert "stopped (Ctrl-C) after 0 archive(s)" in capsys.readouterr().err
    assert len(calls) == 5 and list(root.iterdir()) == []


def test_a_sigterm_mid_extraction_leaves_nothing_behind(archives, tmp_path):
    """A real SIGTERM to a real `moedrive data extract` process while it writes the first clip."""
    folder, listing = archives
    root = tmp_path / "root"
    script = (
        "import sys, time\n"
        "import moedrive.data.bench2drive.archives as a\n"
        "original = a._write_member\n"
        "def slow(*args, **kwargs):\n"
        "    n = original(*args, **kwargs)\n"
        "    print('wrote', flush=True)\n"
        "    time.sleep(0.05)\n"
        "    return n\n"
        "a._write_member = slow\n"
        "from moedrive.cli.data import main\n"
        f"sys.exit(main(['extract', {str(folder)!r}, '--clips', {str(listing)!r}, '--out', {str(root)!r}]))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "wrote"
    assert len([p for p in root.iterdir() if p.name.startswith(f".{CLIPS[0]}.extracting-")]) == 1
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "stopped (interrupted by signal SIGTERM) after 0 archive(s)" in err and "Traceback" not in err
    assert list(root.iterdir()) == []


def test_a_temp_folder_left_by_kill_9_is_removed_by_the_next_run(archives, tmp_path, capsys):
    folder, listing = archives
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    root = tmp_path / "root"
    stale = root / f".{CLIPS[0]}.extracting-{int(dead.stdout)}"
    (stale / CLIPS[0] / "anno").mkdir(parents=True)
    (stale / CLIPS[0] / "anno" / "00000.json.gz").write_bytes(b"half")
    alive = root / f".{CLIPS[1]}.extracting-{os.getpid()}-not-ours"  # not the temp-name pattern: kept
    alive.mkdir()
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 0
    assert sorted(p.name for p in root.iterdir()) == sorted([*CLIPS, alive.name])


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda d: d[:200] + bytes(len(d) - 400) + d[-200:], "cannot extract: invalid header"),
        (lambda d: d[: len(d) // 2], "cannot extract: unexpected end of data"),
        (lambda d: b"not an archive " * 100, "cannot extract: invalid header"),
    ],
    ids=["zeroed", "truncated", "not-gzip"],
)
def test_a_broken_archive_matching_its_list_is_a_failed_archive(archives, tmp_path, capsys, damage, reason):
    """The published sha256 matches, but the bytes are no readable tar.gz: one failed line, nothing left."""
    folder, _ = archives
    (folder / f"{CLIPS[1]}.tar.gz").unlink()
    path = folder / f"{CLIPS[0]}.tar.gz"
    path.write_bytes(damage(path.read_bytes()))
    listing, root = _listed(tmp_path, folder), tmp_path / "root"
    assert main(["extract", str(folder), "--clips", str(listing), "--out", str(root)]) == 1
    captured = capsys.readouterr()
    assert f"   failed  {CLIPS[0]}.tar.gz  ({reason})" in captured.err and "failed 1" in captured.out
    assert list(root.iterdir()) == []
