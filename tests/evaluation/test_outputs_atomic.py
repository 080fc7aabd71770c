"""Evaluation outputs (tables, report, figures) through moedrive's one atomic writer: a full disk midway keeps
the previous file byte for byte, leaves no temporary file and raises one line naming the file."""

from __future__ import annotations

import errno
import io
import json

import pytest

from moedrive import runs
from moedrive.evaluation.figures import plot_ds_vs_tau, save_figure
from moedrive.evaluation.tables import write_tables
from moedrive.runs import FileWriteError

METRICS = {
    "experiment": "geminus",
    "stage": "test",
    "num_samples": 8,
    "l2": {"1": 0.5, "2": 1.25},
    "l2_avg": 0.875,
    "router_accuracy": None,
    "expert_utilization": {"global": 0.25, "merging": 0.75},
}


class HalfWritten(io.FileIO):
    """A file on a disk that fills up: half of each write lands, then ENOSPC."""

    def write(self, data):
        super().write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture
def full_disk(monkeypatch):
    def fill() -> None:
        monkeypatch.setattr(
            runs, "open", lambda path, mode="r", *a, **k: HalfWritten(path, "wb"), raising=False
        )

    return fill


def test_tables_on_a_full_disk_keep_the_previous_file(tmp_path, full_disk):
    path = tmp_path / "tables.md"
    write_tables(METRICS, path)
    before = path.read_bytes()
    assert b"| 0.500 | 1.250 | 0.875 |" in before
    full_disk()
    with pytest.raises(FileWriteError) as caught:
        write_tables({**METRICS, "l2_avg": 9.0}, path)
    assert (
        str(caught.value)
        == f"could not write tables {path}: No space left on device; the previous tables.md is kept"
    )
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["tables.md"]


def test_figures_on_a_full_disk_keep_the_previous_image(tmp_path, full_disk):
    path = tmp_path / "ds_vs_tau.png"
    points = [(0.0, 40.0, 20.0), (0.5, 55.0, 30.0), (1.0, 50.0, 25.0)]
    plot_ds_vs_tau(points, path)
    before = path.read_bytes()
    assert before[:8] == b"\x89PNG\r\n\x1a\n" and len(before) > 10_000
    full_disk()
    with pytest.raises(
        FileWriteError, match=rf"could not write figure {path}: No space left on device; the previous"
    ):
        plot_ds_vs_tau(points[:2], path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["ds_vs_tau.png"]


def test_save_figure_takes_the_format_from_the_suffix(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    svg = save_figure(fig, tmp_path / "line.svg")
    plt.close(fig)
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()


def test_report_json_on_a_full_disk_keeps_the_previous_file(tmp_path, full_disk):
    from moedrive.evaluation.report import write_report

    report = {"meta": {}, "closed_loop": {}, "open_loop": {}}  # write_report writes report.json first
    path = tmp_path / "report.json"
    path.write_text(json.dumps({"earlier": True}))
    full_disk()
    with pytest.raises(
        FileWriteError, match=r"could not write report .*report.json: No space left on device"
    ):
        write_report(tmp_path, report, None)
    assert json.loads(path.read_text()) == {"earlier": True} and [p.name for p in tmp_path.iterdir()] == [
        "report.json"
    ]
