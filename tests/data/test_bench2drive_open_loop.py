"""`moedrive fit` then `moedrive test` with data=bench2drive on generated clips writes Tables I, IV and V (the
commands in this process: the data path and the tables are the point, not the process)."""

from __future__ import annotations

import pytest

from moedrive.data.bench2drive.clips import official_val_clips
from moedrive.data.bench2drive.generator import write_dataset
from moedrive.testing import QUIET, moedrive_in_process, read_metrics

pytestmark = pytest.mark.slow  # started first by the workers of `make test` (tests/conftest.py)

TRAIN = [
    "Accident_Town03_Route1_Weather1",
    "HighwayCutIn_Town06_Route2_Weather2",
    "HardBreakRoute_Town01_Route3_Weather3",
    "InvadingTurn_Town02_Route4_Weather4",
    "TJunction_Town05_Route5_Weather5",
    "SignalizedJunctionLeftTurn_Town04_Route6_Weather6",  # Merging + TrafficSign
]


def test_fit_then_test_on_bench2drive_clips_writes_the_paper_tables(tmp_path):
    root = tmp_path / "clips"
    val = [
        n for n in official_val_clips() if n.startswith(("Accident_", "ParkingCutIn", "YieldToEmergency"))
    ][:3]
    write_dataset(root, TRAIN + val, n_frames=40, image_size=(48, 96))
    data = [
        "data=bench2drive", f"data.dataset.root={root}", "data.dataset.image_size=[48,96]", "data.batch_size=8",
        "data.num_workers=0", "model/image_encoder=small", "model.image_encoder.num_features=32",
    ]  # fmt: skip
    run = tmp_path / "fit"
    moedrive_in_process(
        "fit", "experiment=geminus", *data, "trainer.max_epochs=1", f"hydra.run.dir={run}", *QUIET
    )
    assert read_metrics(run)["stage"] == "val"

    out = tmp_path / "test"
    ckpt = run / "checkpoints" / "last.ckpt"
    moedrive_in_process(
        "test", "experiment=geminus", *data, f"ckpt_path={ckpt}", f"hydra.run.dir={out}", *QUIET
    )
    metrics = read_metrics(out)
    assert metrics["stage"] == "test" and metrics["num_samples"] == 3 * (
        39 - 25
    )  # 14 samples per 40-frame clip
    assert set(metrics["l2"]) == {"0.5", "1.0", "1.5", "2.0"}  # Table I
    assert set(metrics["router_accuracy_per_subset"]) == {  # Table IV
        "merging", "overtaking", "emergency_brake", "give_way", "traffic_sign",
    }  # fmt: skip
    # the val clips hold Overtaking, EmergencyBrake and GiveWay samples only: the other subsets have no samples
    assert metrics["router_accuracy_per_subset"]["merging"] is None
    assert metrics["router_accuracy_per_subset"]["overtaking"] is not None
    per_subset = metrics["expert_utilization_per_subset"]  # Table V
    assert abs(sum(per_subset["overtaking"].values()) - 1.0) < 1e-9
    tables = (out / "tables.md").read_text()
    for title in ("Table I", "Table IV", "Table V"):
        assert title in tables
    assert "| global |" in tables and "| strict |" in tables
