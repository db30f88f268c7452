"""Small reliability guarantees of the engine and the entry points: checkpoint files get the usual
permissions and no orphan temporary files; ``task_name`` cannot send a run outside ``outputs/``; predict
refuses images too small to hold a building; a run folder stands for its best checkpoint in eval as in
predict; a misspelled ``model.weights`` key is an error, not a silent no-op."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gageo.config import run_name
from gageo.engine.checkpoint_io import AtomicCheckpointIO
from gageo.engine.loading import load_configured_weights
from gageo.inference import PredictInputError, make_request
from gageo.inference.requests import MIN_IMAGE_SIDE, validate_request
from gageo.weights import resolve_checkpoint

REPO = Path(__file__).resolve().parents[1]


def test_checkpoints_get_umask_permissions_and_orphans_are_cleaned(tmp_path):
    target = tmp_path / "last.ckpt"
    orphan = tmp_path / ".last.ckpt.abc123.tmp"  # what a run killed inside torch.save leaves
    orphan.write_bytes(b"partial")
    other = tmp_path / ".best.ckpt.zzz.tmp"  # another checkpoint's temporary file is not ours to remove
    other.write_bytes(b"partial")
    old = os.umask(0o022)
    try:
        AtomicCheckpointIO().save_checkpoint({"step": 1}, target)
    finally:
        os.umask(old)
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert not orphan.exists() and other.exists()
    assert AtomicCheckpointIO().load_checkpoint(target) == {"step": 1}


@pytest.mark.parametrize("name", ["../../x", "a/b", "/abs", ".hidden", "..", ""])
def test_task_name_must_be_one_folder_name(name):
    with pytest.raises(ValueError, match="task_name"):
        run_name(name)


@pytest.mark.parametrize("name", ["train", "ablation_loss", "paper-v2.1", "seed=3"])
def test_ordinary_task_names_pass(name):
    assert run_name(name) == name


def test_task_name_outside_outputs_writes_nothing(tmp_path):
    """Hydra resolves the run folder first: the refusal comes before any folder is created."""
    run = subprocess.run([sys.executable, str(REPO / "src" / "train.py"), "task_name=../../escaped", "debug=fdr"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert run.returncode == 2
    assert "task_name='../../escaped'" in run.stderr
    # one line, not the refusal buried under Hydra's interpolation traceback
    assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr, run.stderr
    assert not (tmp_path.parent / "escaped").exists()  # outputs/../../escaped, seen from tmp_path
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["task_name=../x"], ["-m", "task_name=ok,../x"], ["task_name=choice(ok,/abs)", "-m"]])
def test_a_bad_task_name_is_one_line_before_hydra(argv, capsys):
    from gageo.cli import refuse_bad_command_line

    with pytest.raises(SystemExit) as exit_:
        refuse_bad_command_line(["debug=fdr", *argv], prog="gageo-train")
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("gageo-train: task_name=") and len(err.strip().splitlines()) == 1
    refuse_bad_command_line(["task_name=ablation_loss", "-m", "task_name=a,b", "seed=1,2"])  # fine names pass


def test_predict_refuses_a_tiny_image(tmp_path):
    good = np.full((64, 64, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "q.png"), good)
    cv2.imwrite(str(tmp_path / "r.png"), good)
    cv2.imwrite(str(tmp_path / "dot.png"), good[:1, :1])
    validate_request(make_request(tmp_path / "q.png", tmp_path / "r.png", point=[10, 10]))
    for query, reference in (("dot.png", "r.png"), ("q.png", "dot.png")):
        with pytest.raises(PredictInputError, match=f"1x1 pixels; at least {MIN_IMAGE_SIDE} px"):
            validate_request(make_request(tmp_path / query, tmp_path / reference, point=[0, 0]))


def test_a_run_folder_stands_for_its_best_checkpoint(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    torch.save({}, folder / "last.ckpt")
    assert resolve_checkpoint(tmp_path) == folder / "last.ckpt"
    torch.save({}, folder / "best_epoch004.ckpt")
    assert resolve_checkpoint(tmp_path) == folder / "best_epoch004.ckpt"
    assert resolve_checkpoint(folder / "last.ckpt") == folder / "last.ckpt"


def test_misspelled_weights_key_is_an_error():
    with pytest.raises(KeyError, match="backbon"):
        load_configured_weights(torch.nn.Linear(1, 1), {"backbon": "/x/model.safetensors"})


def test_skipped_records_and_unknown_fields_reach_status_metrics_and_tables(tmp_path):
    """``data.on_bad_record=skip``: what was dropped is in data_report.json, status.json, metrics.json and
    the head of results.md / results.json, not only in the log; then ``eval.py`` given the run folder
    evaluates its best checkpoint and reproduces the run's tables."""
    import json
    import shutil

    from gageo.config import compose_config
    from gageo.engine.run import train
    from helpers.tiny import tiny_dataset, tiny_overrides

    root = tmp_path / "data"
    shutil.copytree(tiny_dataset(tmp_path / "clean"), root)
    test_json = root / "json" / "test_all.json"
    records = json.loads(test_json.read_text())
    records[0]["relative_r,,oll"] = records[0].pop("relative_roll")  # misspelled: an unknown field
    records[1]["sate_bbox"] = [float("nan"), 0.0, 10.0, 10.0]  # a bad record
    test_json.write_text(json.dumps(records))
    run = tmp_path / "run"
    metrics = train(compose_config("train", [*tiny_overrides(root), "debug=limit", "data.on_bad_record=skip",
                                             "trainer.max_epochs=1", "model.test_prompts=[point]"], output_dir=run))
    assert metrics["data/skipped_records"] == 1.0 and metrics["data/unknown_fields"] == 1.0
    assert json.loads((run / "metrics.json").read_text())["data/skipped_records"] == 1.0
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "finished"
    key = next(k for k in status["data"]["skipped_records"] if k.endswith("test_all.json"))
    assert status["data"]["skipped_records"][key] == {"skipped": 1, "total": len(records)}
    assert status["data"]["unknown_fields"][key]["relative_r,,oll"] == {"count": 1, "nearest": "relative_roll"}
    md = (run / "results.md").read_text()
    assert f"**1 of {len(records)} record(s) skipped**" in md and "did you mean `relative_roll`?" in md
    assert json.loads((run / "results.json").read_text())["data"] == status["data"]

    # eval takes the run folder (its best checkpoint), as predict does, and reproduces the tables
    from gageo.engine.run import evaluate

    evaluate(compose_config("eval", [f"ckpt_path={run}", "print_config=false", "data.on_bad_record=skip",
                                     "+trainer.enable_progress_bar=false", "+trainer.enable_model_summary=false"],
                            output_dir=tmp_path / "eval"))
    rows = [json.loads((folder / "results.json").read_text())["rows"] for folder in (run, tmp_path / "eval")]
    assert rows[0] == rows[1]


@pytest.mark.parametrize("env, rank, writes", [
    ({}, 0, True),
    ({"LOCAL_RANK": "0", "NODE_RANK": "1"}, 0, False),  # Lightning's launcher on node 1: its local rank 0
    ({"SLURM_PROCID": "8", "SLURM_LOCALID": "0"}, 8, False),  # multi-node SLURM: node 1's first task
    ({"SLURM_PROCID": "0"}, 0, True),
    ({"RANK": "3", "LOCAL_RANK": "3"}, 3, False),
])
def test_only_global_rank_zero_writes_run_files(monkeypatch, env, rank, writes):
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    from gageo.engine import jobs

    for key in ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID", "SLURM_LOCALID"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(rank_zero_only, "rank", rank, raising=False)
    assert jobs.is_rank_zero() is writes
