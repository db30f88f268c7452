"""``scale=paper trainer=deepspeed``: the official multi-GPU recipe (Accelerate + DeepSpeed ZeRO-2, bf16
weights, clip 1.0) beside the DDP bf16-mixed default of ``scale=paper``.

The composed trainer node is checked everywhere; the strategy object is built only where the optional
``deepspeed`` package is installed (a Trainer with it needs CUDA GPUs, so none is built here).
"""

from __future__ import annotations

import importlib.util

import hydra
import pytest
from omegaconf import OmegaConf

from gageo.config import compose_config

DEEPSPEED = "gageo.engine.strategies.DeepSpeedStrategy"


def _trainer(overrides: list[str], tmp_path) -> dict:
    cfg = compose_config("train", overrides, output_dir=tmp_path)
    return OmegaConf.to_container(cfg.trainer, resolve=True)


def test_paper_deepspeed_is_zero2_with_bf16_weights(tmp_path):
    cfg = compose_config("train", ["scale=paper", "trainer=deepspeed"], output_dir=tmp_path)
    assert cfg.hydra.runtime.choices.trainer == "deepspeed"  # the command line wins over scale's ddp
    trainer = OmegaConf.to_container(cfg.trainer, resolve=True)
    strategy = trainer["strategy"]
    assert strategy["_target_"] == DEEPSPEED
    ds = strategy["config"]
    assert ds["zero_optimization"]["stage"] == 2
    assert ds["bf16"] == {"enabled": True}  # bf16 weights (fp32 master copy in the ZeRO optimizer)
    assert ds["data_types"]["buffer_dtype"] == "bf16"  # MoCo queue etc. bf16, as DeepSpeed 0.18 did
    assert "fp16" not in ds
    # Lightning writes accumulate_grad_batches into DeepSpeed's config and refuses the key there
    assert "gradient_accumulation_steps" not in ds
    assert ds["gradient_clipping"] == 1.0 == trainer["gradient_clip_val"]
    assert trainer["gradient_clip_algorithm"] == "norm"  # DeepSpeed clips by global norm only
    assert trainer["accumulate_grad_batches"] == 4
    assert trainer["precision"] == "bf16-mixed"
    assert (trainer["accelerator"], trainer["devices"]) == ("gpu", 8)
    assert trainer["plugins"] is None  # DeepSpeed writes its own checkpoint folders: no CheckpointIO plugin
    # the rest of the paper recipe is the same as with DDP
    assert (cfg.data.batch_size, cfg.trainer.max_epochs, cfg.seed) == (3, 30, 42)


def test_paper_default_stays_ddp_bf16_mixed(tmp_path):
    trainer = _trainer(["scale=paper"], tmp_path)
    assert trainer["strategy"]["_target_"] == "lightning.pytorch.strategies.DDPStrategy"
    assert trainer["precision"] == "bf16-mixed"  # fp32 weights, bf16 autocast
    assert (trainer["accumulate_grad_batches"], trainer["gradient_clip_val"]) == (4, 1.0)


def test_deepspeed_clipping_follows_the_trainer_setting(tmp_path):
    trainer = _trainer(["scale=paper", "trainer=deepspeed", "trainer.gradient_clip_val=0.5"], tmp_path)
    assert trainer["strategy"]["config"]["gradient_clipping"] == 0.5


def test_deepspeed_strategy_instantiates(tmp_path):
    if importlib.util.find_spec("deepspeed") is None:
        pytest.skip(reason="scale=paper trainer=deepspeed composes (checked above); building the strategy "
                           "needs the optional deepspeed package (pip install deepspeed)")
    from lightning.pytorch.strategies import DeepSpeedStrategy

    from gageo.engine.strategies import DeepSpeedStrategy as OnceScaled

    cfg = compose_config("train", ["scale=paper", "trainer=deepspeed"], output_dir=tmp_path)
    strategy = hydra.utils.instantiate(cfg.trainer.strategy, _convert_="partial")
    assert isinstance(strategy, OnceScaled) and isinstance(strategy, DeepSpeedStrategy)
    assert isinstance(strategy.config, dict) and not strategy.zero_stage_3
    assert strategy.config["zero_optimization"]["stage"] == 2
    assert strategy.config["bf16"]["enabled"] is True
    assert strategy.config["gradient_clipping"] == 1.0
