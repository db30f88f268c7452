"""No path that reads a checkpoint unpickles it: a crafted file whose unpickling would create a marker file
is driven through every entry point and config path that takes a checkpoint (train resume, a DeepSpeed
folder, ``train=false`` testing, the test phase's Lightning read, eval with a file and with a run folder,
predict in Python and from the command line, ``load_model``, the ``model.weights.*`` files, the converter,
CVOGL record files), with ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` set, which would turn torch's default
off. Each refuses with gageo's error naming the file and the ``allow_pickle`` opt-in, and the marker never
appears; ``allow_pickle=true`` does read a trusted file that needs it."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gageo.config import compose_config
from gageo.engine.checkpoint_io import AtomicCheckpointIO
from gageo.engine.run import build_lit_module, evaluate, load_model, train
from gageo.inference import CheckpointMismatchError, Predictor, load_network
from gageo.weights import (
    CheckpointReadError,
    UnsafeCheckpointError,
    WeightsError,
    load_torch_file,
    read_weights_file,
    verify_checkpoint,
)
from helpers.tiny import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]
QUIET = ["print_config=false"]


class _Payload:
    """Unpickling this calls ``os.system`` (the classic checkpoint exploit): it touches the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(autouse=True)
def _torch_default_off(monkeypatch):
    # torch honours this only where weights_only is left unset: gageo must never leave it unset
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


@pytest.fixture
def crafted(tmp_path):
    """(checkpoint file, marker): a Lightning-shaped checkpoint whose pickle would run a command."""
    marker = tmp_path / "PWNED"
    ckpt = tmp_path / "crafted.ckpt"
    torch.save({"state_dict": {}, "gageo_config": {"model": {"net": {}}}, "pytorch-lightning_version": "2.6.0",
                "epoch": 0, "global_step": 0, "payload": _Payload(marker)}, ckpt)
    assert not marker.exists()
    return ckpt, marker


def _refused(err: BaseException, path: Path) -> None:
    text = str(err)
    assert str(path) in text, text
    assert "allow_pickle" in text, text


def test_the_payload_really_runs_when_unpickled(crafted):
    """The crafted file is a real exploit: full unpickling creates the marker (so its absence below means
    something)."""
    ckpt, marker = crafted
    torch.load(ckpt, weights_only=False)
    assert marker.exists()


def test_reader_refuses_and_names_the_opt_in(crafted):
    ckpt, marker = crafted
    with pytest.raises(UnsafeCheckpointError) as err:
        load_torch_file(ckpt)
    _refused(err.value, ckpt)
    with pytest.raises(UnsafeCheckpointError):
        verify_checkpoint(ckpt)
    assert not marker.exists()


def test_train_resume_refuses(crafted, data_root, tmp_path):
    ckpt, marker = crafted
    cfg = compose_config("train", [*tiny_overrides(data_root), *QUIET, "debug=fdr", f"ckpt_path={ckpt}"],
                         output_dir=tmp_path / "run")
    with pytest.raises(UnsafeCheckpointError) as err:
        train(cfg)
    _refused(err.value, ckpt)
    assert not marker.exists()


def test_train_resume_from_a_deepspeed_folder_refuses(crafted, data_root, tmp_path):
    """DeepSpeed unpickles its shard files itself: gageo reads each shard safely first."""
    ckpt, marker = crafted
    folder = tmp_path / "last.ckpt"
    (folder / "checkpoint").mkdir(parents=True)
    (folder / "latest").write_text("checkpoint")
    os.replace(ckpt, folder / "checkpoint" / "mp_rank_00_model_states.pt")
    cfg = compose_config("train", [*tiny_overrides(data_root), *QUIET, "debug=fdr", f"ckpt_path={folder}"],
                         output_dir=tmp_path / "run")
    with pytest.raises(UnsafeCheckpointError) as err:
        train(cfg)
    _refused(err.value, folder / "checkpoint" / "mp_rank_00_model_states.pt")
    assert not marker.exists()


def test_train_false_testing_refuses(crafted, data_root, tmp_path):
    ckpt, marker = crafted
    cfg = compose_config("train", [*tiny_overrides(data_root), *QUIET, "train=false", f"ckpt_path={ckpt}"],
                         output_dir=tmp_path / "run")
    with pytest.raises(UnsafeCheckpointError) as err:
        train(cfg)
    _refused(err.value, ckpt)
    assert not marker.exists()


@pytest.mark.parametrize("weights_only", [None, True])
def test_lightning_reads_go_through_the_safe_reader(crafted, weights_only):
    """What ``trainer.fit`` / ``trainer.test`` call for a ``ckpt_path`` (the test phase's best checkpoint
    included): Lightning's default ``weights_only=None`` is safe too."""
    ckpt, marker = crafted
    with pytest.raises(UnsafeCheckpointError):
        AtomicCheckpointIO().load_checkpoint(ckpt, weights_only=weights_only)
    assert not marker.exists()


def test_eval_refuses_a_file_and_a_run_folder(crafted, tmp_path):
    ckpt, marker = crafted
    cfg = compose_config("eval", [*QUIET, f"ckpt_path={ckpt}"], output_dir=tmp_path / "eval")
    with pytest.raises(UnsafeCheckpointError) as err:
        evaluate(cfg)
    _refused(err.value, ckpt)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    best = run / "checkpoints" / "best_epoch000.ckpt"
    os.replace(ckpt, best)
    cfg = compose_config("eval", [*QUIET, f"ckpt_path={run}"], output_dir=tmp_path / "eval2")
    with pytest.raises(UnsafeCheckpointError) as err:
        evaluate(cfg)
    _refused(err.value, best)
    assert not marker.exists()


def test_python_api_refuses(crafted):
    ckpt, marker = crafted
    with pytest.raises(UnsafeCheckpointError):
        load_model(ckpt)
    with pytest.raises(CheckpointMismatchError) as err:
        load_network(ckpt)
    _refused(err.value, ckpt)
    with pytest.raises(CheckpointMismatchError):
        Predictor.from_checkpoint(ckpt)
    assert not marker.exists()


def test_predict_command_line_refuses(crafted, tmp_path):
    ckpt, marker = crafted
    env = {**os.environ, "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"}
    run = subprocess.run([sys.executable, str(REPO / "src" / "predict.py"), f"ckpt_path={ckpt}",
                          "query=q.png", "reference=r.png", "prompt.point=[1,1]",
                          f"hydra.run.dir={tmp_path / 'predict'}"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "allow_pickle" in run.stderr and str(ckpt) in run.stderr
    assert not marker.exists()


@pytest.mark.parametrize("key", ["gageo", "backbone", "encoder", "sam2"])
def test_configured_weight_files_refuse(crafted, key):
    """``model.weights.<key>=FILE`` (official GAGeo, π³ / VGGT / WorldMirror, DINOv2, SAM2.1 files)."""
    ckpt, marker = crafted
    cfg = compose_config("train", ["size=tiny", f"model.weights.{key}={ckpt}"])
    with pytest.raises(WeightsError) as err:
        build_lit_module(cfg.model)
    _refused(err.value, ckpt)
    assert not marker.exists()


def test_converter_refuses(crafted, tmp_path):
    ckpt, marker = crafted
    run = subprocess.run([sys.executable, "-m", "gageo.models.convert", str(ckpt), str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"})
    assert run.returncode != 0
    assert "allow_pickle" in run.stderr or "allow-pickle" in run.stderr, run.stderr[-2000:]
    assert not marker.exists()


def test_cvogl_record_file_refuses(crafted, tmp_path):
    from gageo.data.cvogl import CVOGLDataset
    from gageo.data.transforms import DataError

    ckpt, marker = crafted
    records = tmp_path / "CVOGL_SVI" / "CVOGL_SVI_test.pth"
    records.parent.mkdir()
    os.replace(ckpt, records)
    with pytest.raises(DataError) as err:
        CVOGLDataset(root=tmp_path, subset="CVOGL_SVI", split="test", image_size=28)
    assert str(records) in str(err.value) and "trust_pickle" in str(err.value)
    assert not marker.exists()


def test_allow_pickle_reads_a_trusted_file(tmp_path):
    """The opt-in works: a file holding a harmless non-tensor object is refused by default, read with it."""
    path = tmp_path / "trusted.ckpt"
    torch.save({"state_dict": {}, "args": argparse.Namespace(lr=1e-4)}, path)
    with pytest.raises(UnsafeCheckpointError):
        load_torch_file(path)
    with pytest.raises(WeightsError):
        read_weights_file(path)
    assert load_torch_file(path, allow_pickle=True)["args"].lr == 1e-4
    assert AtomicCheckpointIO().load_checkpoint(path, weights_only=False)["args"].lr == 1e-4


def test_truncated_checkpoint_names_the_file_and_its_neighbours(tmp_path):
    good = tmp_path / "best_epoch003.ckpt"
    torch.save({"state_dict": {"w": torch.ones(256, 256)}}, good)
    broken = tmp_path / "last.ckpt"
    broken.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointReadError) as err:
        AtomicCheckpointIO().load_checkpoint(broken)
    text = str(err.value)
    assert str(broken) in text and str(good) in text and "weights_only=False" not in text
    (tmp_path / "empty.ckpt").write_bytes(b"")
    with pytest.raises(CheckpointReadError, match="empty"):
        load_torch_file(tmp_path / "empty.ckpt")


@pytest.mark.parametrize("content", [b"not a checkpoint at all\n", b"PK\x03\x04garbage", bytes(range(256)) * 4])
def test_garbage_files_are_read_errors_naming_the_file(tmp_path, content):
    path = tmp_path / "garbage.ckpt"
    path.write_bytes(content)
    with pytest.raises(CheckpointReadError) as err:
        load_torch_file(path)
    assert str(path) in str(err.value)
    with pytest.raises(CheckpointMismatchError):
        load_network(path)
