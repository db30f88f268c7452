"""Start-up configuration checks: each bad setting fails before anything is built, with a message that
names the offending key (gageo.engine.validation)."""

from __future__ import annotations

from unittest import mock

import pytest

from gageo.config import compose_config
from gageo.engine.validation import ConfigError, validate_config


def _check(tmp_path, overrides, stage="fit"):
    cfg = compose_config("train", overrides, output_dir=tmp_path)
    validate_config(cfg, stage=stage)


def test_default_config_is_valid(tmp_path):
    _check(tmp_path, [])
    _check(tmp_path, ["scale=paper", "trainer.accelerator=cpu", "trainer.precision=32-true", "trainer.devices=1"])


@pytest.mark.parametrize(("overrides", "key"), [
    (["data.image_size=100"], r"data\.image_size=100 is not a multiple of the encoder patch size 14"),
    (["data.image_size=-112"], r"data\.image_size=-112 must be a positive multiple of the encoder patch size 14"),
    (["data.image_size=0"], r"data\.image_size=0 must be a positive multiple of the encoder patch size 14"),
    (["data.image_size=112.5"], r"data\.image_size=112\.5 must be a whole number of pixels"),
    (["data.image_size=abc"], r"data\.image_size='abc' must be a whole number of pixels"),
    (["model.net.settings.image_size=-14"], r"model\.net\.settings\.image_size=-14 must be a positive multiple"),
    (["model.net.settings.supervision_layers=[1,2,4]"], r"model\.net\.settings\.supervision_layers=\[1, 2, 4\].*layer\(s\) \[4\] outside"),
    (["size=large", "model.net.settings.supervision_layers=[4,11,18]"], r"model\.net\.settings\.supervision_layers.*\[18\] outside.*18 pair-layers"),
    (["model.net.settings.supervision_layers=[3,1,2]"], r"model\.net\.settings\.supervision_layers=\[3, 1, 2\] must be strictly increasing"),
    (["model.net.settings.num_object_tokens=0"], r"model\.net\.settings\.num_object_tokens=0"),
    (["data.fixed_prompt_type=scribble"], r"data\.fixed_prompt_type='scribble' is not a prompt type"),
    (["model.val_prompt=text"], r"model\.val_prompt='text'"),
    (["model.test_prompts=[point,lasso]"], r"model\.test_prompts contains 'lasso'"),
    (["model.weights.backbone=/nonexistent/pi3.safetensors"], r"model\.weights\.backbone=/nonexistent/pi3\.safetensors: file not found"),
    (["data.batch_size=0"], r"data\.batch_size=0"),
    (["trainer.accumulate_grad_batches=0"], r"trainer\.accumulate_grad_batches=0"),
    (["+data.not_an_argument=1"], r"data\.not_an_argument: not an argument of gageo\.data\.datamodule\.GeoLocDataModule"),
    (["size=huge"], None),  # an unknown group option fails at composition already
])
def test_bad_setting_names_the_key(tmp_path, overrides, key):
    if key is None:
        with pytest.raises(Exception, match="huge"):
            _check(tmp_path, overrides)
        return
    with pytest.raises(ConfigError, match=key):
        _check(tmp_path, overrides)


def test_bf16_on_a_cpu_without_support(tmp_path, monkeypatch, caplog):
    monkeypatch.delenv("GAGEO_EMULATE_BF16", raising=False)
    with mock.patch("gageo.engine.validation.cpu_supports_bf16", return_value=False):
        with pytest.raises(ConfigError, match=r"trainer\.precision=bf16-mixed on a CPU without native bf16.*"
                                              r"GAGEO_EMULATE_BF16=1 to emulate"):
            _check(tmp_path, ["trainer.precision=bf16-mixed"])
        # the one named override: bf16 runs emulated, with a warning (the paper rehearsal on any CPU)
        monkeypatch.setenv("GAGEO_EMULATE_BF16", "1")
        _check(tmp_path, ["trainer.precision=bf16-mixed"])
        assert "emulated in software (GAGEO_EMULATE_BF16=1)" in caplog.text
        monkeypatch.setenv("GAGEO_EMULATE_BF16", "0")
        with pytest.raises(ConfigError, match="without native bf16"):
            _check(tmp_path, ["trainer.precision=bf16-mixed"])
    with mock.patch("gageo.engine.validation.cpu_supports_bf16", return_value=True):
        _check(tmp_path, ["trainer.precision=bf16-mixed"])


def test_gpu_accelerator_without_cuda(tmp_path):
    with mock.patch("torch.cuda.is_available", return_value=False):
        with pytest.raises(ConfigError, match=r"trainer\.accelerator=gpu but no CUDA device"):
            _check(tmp_path, ["trainer=gpu"])


def test_train_job_fails_before_building_anything(tmp_path):
    """The entry job validates first: no data is generated for a config that cannot work."""
    from gageo.engine.run import train

    cfg = compose_config("train", ["data.image_size=113", f"data.root={tmp_path / 'never'}"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match="data.image_size=113"):
        train(cfg)
    assert not (tmp_path / "never").exists()
    assert '"status": "failed"' in (tmp_path / "status.json").read_text()


def test_validation_prompt_the_data_cannot_provide(tmp_path):
    """Triplet loaders carry point prompts only: validating them with box prompts fails, naming the key."""
    from gageo.engine.run import build_lit_module

    cfg = compose_config("train", ["model.val_prompt=box"], output_dir=tmp_path)
    model = build_lit_module(cfg.model)
    from gageo.data.loaders import EvalLoader

    model.eval_loaders["val"] = [EvalLoader.of("seen", "d2s", ("point", "box", "mask")),
                                 EvalLoader.of("seen", "g2d", ("point",))]
    with pytest.raises(ConfigError, match=r"model\.val_prompt='box': validation loader 'seen/g2d' only provides \['point'\]"):
        model.setup("fit")
