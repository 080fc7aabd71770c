"""``logger=`` and ``callbacks=`` config groups through the command line (``moedrive.cli.main.main`` in this
process: the files each logger writes are the point, not the process)."""

from __future__ import annotations

import csv
import importlib.util
import struct
from pathlib import Path

import pytest
import yaml

from moedrive.cli.trainer_parts import build_callbacks, progress_bar
from moedrive.testing import QUIET, moedrive_in_process, read_metrics

TINY = [
    "experiment=single_expert",
    "data=synthetic",
    "data.dataset.num_samples={train:32,val:16,test:16}",
    "data.batch_size=16",
    "trainer.max_epochs=1",
    *QUIET,
]


def _fit(run_dir: Path, *extra: str, check: bool = True):
    return moedrive_in_process("fit", *TINY, f"hydra.run.dir={run_dir}", *extra, check=check)


def _tensorboard_scalars(folder: Path) -> dict[str, list[float]]:
    """Every scalar in the TFRecord event files under ``folder`` (read with the protobuf tensorboardX ships)."""
    from tensorboardX.proto.event_pb2 import Event

    scalars: dict[str, list[float]] = {}
    files = sorted(folder.rglob("events.out.tfevents.*"))
    assert files, f"no TensorBoard event file under {folder}"
    for path in files:
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack_from("<Q", data, offset)
            record = data[offset + 12 : offset + 12 + length]  # u64 length, u32 crc, data, u32 crc
            offset += 12 + length + 4
            event = Event.FromString(record)
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append(value.simple_value)
    return scalars


def _csv_column(path: Path, column: str) -> list[float]:
    with path.open() as handle:
        return [float(row[column]) for row in csv.DictReader(handle) if row.get(column)]


needs_tensorboard = pytest.mark.skipif(
    importlib.util.find_spec("tensorboard") is None and importlib.util.find_spec("tensorboardX") is None,
    reason="needs moedrive[tensorboard] (or tensorboardX from the dev extra)",
)


@needs_tensorboard
def test_logger_tensorboard_writes_event_files_in_the_run_folder(tmp_path):
    _fit(tmp_path, "logger=tensorboard")
    scalars = _tensorboard_scalars(tmp_path / "tensorboard")
    metrics = read_metrics(tmp_path)
    assert scalars["val/l2_avg"][-1] == pytest.approx(metrics["l2_avg"], rel=1e-5)
    assert len(scalars["train/loss"]) == 2  # two steps, logged every step
    lr = yaml.safe_load((tmp_path / "config.yaml").read_text())["optimizer"]["lr"]
    assert scalars["lr-Adam"] == [pytest.approx(lr)]  # the learning-rate monitor, once per epoch
    assert not (tmp_path / "logs").exists()  # no CSV logger unless asked for


@needs_tensorboard
def test_logger_many_writes_csv_and_tensorboard(tmp_path):
    _fit(tmp_path, "logger=many")
    metrics = read_metrics(tmp_path)
    from_csv = _csv_column(tmp_path / "logs" / "metrics.csv", "val/l2_avg")
    from_tb = _tensorboard_scalars(tmp_path / "tensorboard")["val/l2_avg"]
    assert from_csv[-1] == pytest.approx(metrics["l2_avg"], rel=1e-5)
    assert from_tb[-1] == pytest.approx(metrics["l2_avg"], rel=1e-5)


needs_mlflow = pytest.mark.skipif(
    importlib.util.find_spec("mlflow") is None or importlib.util.find_spec("sqlalchemy") is None,
    reason="needs moedrive[mlflow] (or mlflow-skinny with sqlalchemy and alembic)",
)


@needs_mlflow
def test_logger_mlflow_works_as_installed_with_a_sqlite_store_in_the_run_folder(tmp_path, monkeypatch):
    """Recent MLflow refuses a plain file store without MLFLOW_ALLOW_FILE_STORE; conf/logger/mlflow.yaml uses
    ``sqlite:///<run>/mlflow.db``, accepted as installed, in a folder named like moedrive's (``=`` and ``,``)."""
    from mlflow.tracking import MlflowClient

    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    run_dir = tmp_path / "experiment=single_expert,seed=0"
    moedrive_in_process("fit", *TINY, f"hydra.run.dir='{run_dir}'", "logger=mlflow", cwd=tmp_path)
    assert (run_dir / "mlflow.db").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [run_dir.name]  # no ./mlruns beside the run
    client = MlflowClient(tracking_uri=f"sqlite:///{run_dir}/mlflow.db")
    experiment = client.get_experiment_by_name("moedrive")
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 1
    logged = runs[0].data.metrics["val/l2_avg"]
    assert logged == pytest.approx(read_metrics(run_dir)["l2_avg"], rel=1e-6)  # float32 in the store
    assert runs[0].info.run_name == "single_expert_synthetic" and runs[0].info.status == "FINISHED"


def test_logger_none_runs_and_writes_no_logs(tmp_path):
    _fit(tmp_path, "logger=none")
    assert read_metrics(tmp_path)["num_samples"] == 16
    assert (tmp_path / "checkpoints" / "best.ckpt").is_file() and (
        tmp_path / "checkpoints" / "last.ckpt"
    ).is_file()
    assert not (tmp_path / "logs").exists() and not (tmp_path / "tensorboard").exists()


def test_trainer_logger_false_is_no_logger_instead_of_a_type_error(tmp_path):
    _fit(tmp_path, "+trainer.logger=false")
    assert read_metrics(tmp_path)["num_samples"] == 16 and not (tmp_path / "logs").exists()


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed")
def test_a_logger_without_its_package_names_the_extra_to_install(tmp_path):
    result = _fit(tmp_path, "logger=wandb", check=False)
    assert result.returncode != 0
    assert "pip install 'moedrive[wandb]'" in result.stdout + result.stderr
    assert not (tmp_path / "metrics.json").exists()


USER_CALLBACK = """
from pathlib import Path
from lightning.pytorch.callbacks import Callback

class TouchOnFitEnd(Callback):
    def __init__(self, path):
        self.path = Path(path)

    def on_fit_end(self, trainer, pl_module):
        self.path.write_text(f"fit end at step {trainer.global_step}")
"""


def test_a_user_callback_added_on_the_command_line_runs(tmp_path, monkeypatch):
    (tmp_path / "my_callbacks.py").write_text(USER_CALLBACK)
    monkeypatch.syspath_prepend(str(tmp_path))  # as PYTHONPATH=... for a fresh process
    marker = tmp_path / "marker.txt"
    _fit(
        tmp_path / "run",
        "+callbacks.touch._target_=my_callbacks.TouchOnFitEnd",
        f"+callbacks.touch.path={marker}",
        "~callbacks.lr_monitor",
    )
    assert marker.read_text() == "fit end at step 2"


def test_build_callbacks_checkpoints_and_progress_bar_choice(tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint, RichProgressBar, TQDMProgressBar

    cfg = {
        "logger": {},
        "callbacks": {
            "checkpoints": {
                "_target_": "moedrive.cli.trainer_parts.run_checkpoints",
                "dirpath": str(tmp_path),
                "every_n_train_steps": 5,
            },
            "lr_monitor": {"_target_": "lightning.pytorch.callbacks.LearningRateMonitor"},
            "off": None,
        },
    }
    callbacks = build_callbacks(cfg)
    assert [type(c) for c in callbacks] == [
        ModelCheckpoint,
        ModelCheckpoint,
    ]  # no lr monitor without a logger
    assert [c.filename for c in callbacks] == ["best", "last"] and callbacks[1]._every_n_train_steps == 5
    assert progress_bar(enabled=False) is None
    assert isinstance(progress_bar(rich=False, plain_refresh_rate=50), TQDMProgressBar)
    assert progress_bar(rich=False, plain_refresh_rate=50).refresh_rate == 50
    if importlib.util.find_spec("rich") is not None:
        assert isinstance(progress_bar(rich=True), RichProgressBar)
