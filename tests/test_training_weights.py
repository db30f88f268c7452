"""A frozen encoder never trains from random weights by accident (issue 31, item 5).

``scale=paper`` (and any size preset with a frozen encoder) refuses to start without the DINOv2 / SAM2.1 /
backbone weights, naming each and its config key, before any data, step, checkpoint or config file; only
``model.weights.allow_random_encoders=true`` passes, with a WARNING. The laptop default (tiny, trainable
encoder) needs no weights.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gageo.config import compose_config
from gageo.engine.validation import ConfigError, check_training_weights, frozen_parts_without_weights

REPO = Path(__file__).resolve().parents[1]
PAPER_ON_CPU = ["scale=paper", "trainer.accelerator=cpu", "trainer.devices=1", "trainer.precision=32-true"]
ENCODER, BACKBONE, SAM2 = "model.weights.encoder", "model.weights.backbone=<π³ model.safetensors>", "model.weights.sam2"


def _cfg(tmp_path, overrides):
    return compose_config("train", overrides, output_dir=tmp_path / "run")


def _weight_file(tmp_path, name: str) -> str:
    path = tmp_path / name
    path.write_bytes(b"")  # only its existence is checked at start-up
    return path.as_posix()


def test_paper_scale_without_weights_names_each_weight_and_key(tmp_path):
    cfg = _cfg(tmp_path, PAPER_ON_CPU)
    with pytest.raises(ConfigError) as err:
        check_training_weights(cfg)
    message = str(err.value)
    for part in ("DINOv2 image encoder (frozen)", ENCODER, "pi3 backbone", BACKBONE,
                 "SAM2.1 prompt encoder (frozen)", "model.weights.sam2=<sam2.1_hiera_large.pt>",
                 "model.weights.gageo=<official mp_rank_00_model_states.pt", "model.weights.allow_random_encoders=true"):
        assert part in message, (part, message)


@pytest.mark.parametrize(("weights", "missing"), [
    ({"backbone": "pi3.safetensors"}, ["SAM2.1"]),  # π³'s file carries the encoder
    ({"encoder": "dinov2.pth", "sam2": "sam2.pt"}, ["pi3 backbone"]),  # large fine-tunes the π³ decoder
    ({"backbone": "pi3.safetensors", "sam2": "sam2.pt"}, []),
    ({"gageo": "mp_rank_00_model_states.pt"}, []),  # a whole GAGeo checkpoint covers every part
])
def test_each_weight_is_asked_for_until_given(tmp_path, weights, missing):
    cfg = _cfg(tmp_path, PAPER_ON_CPU + [f"model.weights.{k}={_weight_file(tmp_path, v)}" for k, v in weights.items()])
    found = frozen_parts_without_weights(cfg)
    assert [m.split(" (")[0].split(" prompt")[0] for m in found] == missing, found
    if not missing:
        check_training_weights(cfg)


def test_the_rule_follows_the_frozen_encoder_not_the_scale(tmp_path):
    # the laptop default trains its tiny encoder: no weights needed
    assert frozen_parts_without_weights(_cfg(tmp_path, [])) == []
    # a frozen preset at laptop scale needs the encoder and SAM2 (no official backbone exists at that width)
    small = frozen_parts_without_weights(_cfg(tmp_path, ["size=small"]))
    assert [m.split(":")[0] for m in small] == ["DINOv2 image encoder (frozen)", "SAM2.1 prompt encoder (frozen)"]
    # scale=paper freezes the encoder at every size, the shrunk rehearsal's tiny one too
    assert frozen_parts_without_weights(_cfg(tmp_path, PAPER_ON_CPU + ["size=tiny"]))
    assert frozen_parts_without_weights(_cfg(tmp_path, PAPER_ON_CPU + ["model.net.settings.freeze_encoder=false",
                                                                       "size=small"])) == []
    # resuming restores every weight from the checkpoint
    assert frozen_parts_without_weights(_cfg(tmp_path, PAPER_ON_CPU + ["ckpt_path=last.ckpt"])) == []


def test_allow_random_encoders_passes_loudly(tmp_path, caplog):
    cfg = _cfg(tmp_path, PAPER_ON_CPU + ["model.weights.allow_random_encoders=true"])
    with caplog.at_level(logging.WARNING):
        check_training_weights(cfg)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "RANDOM weights" in warnings[0].getMessage()
    assert "numbers of this run mean nothing" in warnings[0].getMessage()


def test_train_job_refuses_before_writing_anything(tmp_path):
    """The job checks before the datamodule is built, even with validate_config=false: no data, no resolved
    config, no checkpoint; the run folder holds Hydra's record, the log and status.json (failed)."""
    from gageo.engine.run import train

    cfg = _cfg(tmp_path, PAPER_ON_CPU + ["data=synthcity", f"data.root={tmp_path / 'never'}", "validate_config=false"])
    with pytest.raises(ConfigError, match="model.weights.sam2"):
        train(cfg)
    assert not (tmp_path / "never").exists()
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["status.json"]


def test_train_py_exits_non_zero_and_writes_no_checkpoint(tmp_path):
    """The command of the issue: ``python src/train.py scale=paper data=synthcity`` on the CPU without weights."""
    run_dir = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.run([sys.executable, str(REPO / "src" / "train.py"), *PAPER_ON_CPU, "data=synthcity",
                           f"data.root={tmp_path / 'never'}", f"hydra.run.dir={run_dir.as_posix()}"],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-3000:]
    for part in (ENCODER, BACKBONE, "model.weights.sam2=<sam2.1_hiera_large.pt>", "allow_random_encoders=true"):
        assert part in out, (part, out[-3000:])
    assert not (tmp_path / "never").exists()
    assert not list(run_dir.rglob("*.ckpt")) and not (run_dir / "checkpoints").exists()
    assert {p.name for p in run_dir.iterdir()} <= {".hydra", "train.log", "status.json"}
