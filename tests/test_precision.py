"""The bf16 inference path on a CPU (``precision=bf16`` of predict / eval / area search).

Tolerance of bf16 against float32 with the same weights (tiny preset, all three prompt types): for the
network outputs, the largest absolute difference is at most 5 % of that output's largest magnitude in
float32, taken as at least 0.25 (the rule of ``test_model_bf16_weights.py``); for the Predictor's answer
in reference pixels at most 1.5 px on the box corners and the camera position, and 3 degrees on yaw /
pitch / roll. Measured on the tiny preset with random weights: 2.4e-4 on the normalised box, 5.8e-3 on the
normalised position, 1.3e-2 on rotation-matrix entries.
"""

from __future__ import annotations

import hydra
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.engine.run import apply_eval_precision
from gageo.engine.validation import ConfigError
from gageo.inference import Predictor
from gageo.models import build_gageo
from gageo.models.heads.camera import CameraRegressor
from gageo.utils.precision import (
    cast_for_inference,
    check_inference_precision,
    cpu_supports_bf16,
    inference_autocast,
    outputs_to_float32,
)

needs_bf16 = pytest.mark.skipif(not cpu_supports_bf16(), reason="this CPU has no native bf16 (AVX512-BF16 / AMX)")
REL, FLOOR = 0.05, 0.25
KEYS = ("pred_boxes", "class_logits", "mask_logits", "heatmap", "position", "rotation_matrix", "yaw", "pitch", "roll")


def _inputs(size: int = 112, b: int = 2) -> dict:
    g = torch.Generator().manual_seed(3)
    mask = torch.zeros(b, 1, size, size)
    mask[:, :, 30:60, 40:80] = 1.0
    return {"query_image": torch.rand(b, 3, size, size, generator=g),
            "reference_image": torch.rand(b, 3, size, size, generator=g),
            "prompt_point": torch.tensor([[30.0, 70.0], [90.0, 15.0]]),
            "prompt_box": torch.tensor([[10.0, 12.0, 30.0, 40.0], [50.0, 60.0, 20.0, 30.0]]),
            "prompt_mask": mask}


def _assert_close(fp32: dict, bf16: dict, where: str) -> None:
    for key in KEYS:
        ref, got = fp32[key], bf16[key]
        assert got.dtype == torch.float32, f"{where}/{key}: {got.dtype} (outputs must come back as float32)"
        bound = REL * max(float(ref.abs().max()), FLOOR)
        diff = float((got - ref).abs().max())
        assert diff <= bound, f"{where}/{key}: max |bf16 - fp32| = {diff:.3g} > {bound:.3g}"


@needs_bf16
@pytest.mark.parametrize("prompt", ["point", "box", "mask"])
def test_bf16_forward_is_within_tolerance_of_fp32(prompt):
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=112).eval()
    inputs = {**_inputs(), "prompt_type": prompt}
    with torch.inference_mode():
        fp32 = net(inputs)
        with inference_autocast("bf16", "cpu"):
            autocast_only = outputs_to_float32(net(inputs))
        cast_for_inference(net, "bf16")
        with inference_autocast("bf16", "cpu"):
            stored_bf16 = outputs_to_float32(net(inputs))
    _assert_close(fp32, autocast_only, f"{prompt}/autocast")
    _assert_close(fp32, stored_bf16, f"{prompt}/bf16 weights")
    # storing the weights in bf16 is autocast's own cast done once: the same arithmetic up to bf16 rounding
    for key in ("pred_boxes", "position"):
        assert torch.allclose(stored_bf16[key], autocast_only[key], atol=2e-2), key


def test_cast_keeps_the_float32_parts_float32():
    torch.manual_seed(0)
    net = cast_for_inference(build_gageo(size="tiny", image_size=112).eval(), "bf16")
    regressors = [m for m in net.modules() if isinstance(m, CameraRegressor)]
    assert regressors, "the tiny preset has a camera regressor"
    for reg in regressors:  # runs with autocast off, as the official head: its weights stay float32
        assert reg.fc_rot.weight.dtype == reg.fc_t.weight.dtype == torch.float32
        assert reg.more_mlps[0].weight.dtype == torch.bfloat16
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert sum(m.weight.dtype == torch.bfloat16 for m in linears) == len(linears) - 2 * len(regressors)
    for m in net.modules():
        if isinstance(m, torch.nn.LayerNorm) and m.weight is not None:
            assert m.weight.dtype == torch.float32  # autocast runs layer norms in float32
        if isinstance(m, torch.nn.Linear) and m.bias is not None:
            assert m.bias.dtype == torch.float32
    fp32_net = cast_for_inference(build_gageo(size="tiny", image_size=112).eval(), "fp32")
    assert all(p.dtype == torch.float32 for p in fp32_net.parameters())


@needs_bf16
def test_predictor_bf16_answer_is_within_tolerance_of_fp32():
    rng = np.random.default_rng(0)
    query = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    reference = rng.integers(0, 256, (150, 150, 3), dtype=np.uint8)

    def predictor(precision):
        torch.manual_seed(0)
        net = hydra.utils.instantiate(compose_config("train", ["size=tiny"]).model.net, _convert_="partial")
        return Predictor(net.eval(), device="cpu", precision=precision)

    fp32, bf16 = predictor("fp32"), predictor("bf16")
    for prompt in ({"point": (50, 40)}, {"box": (20, 20, 40, 30)}):
        a, b = fp32.predict_pair(query, reference, **prompt), bf16.predict_pair(query, reference, **prompt)
        assert np.abs(np.subtract(a.box_xyxy, b.box_xyxy)).max() <= 1.5, prompt
        assert np.abs(np.subtract(a.camera_position, b.camera_position)).max() <= 1.5, prompt
        for angle in ("yaw_deg", "pitch_deg", "roll_deg"):
            assert abs(getattr(a, angle) - getattr(b, angle)) <= 3.0, (prompt, angle)
        assert b.rotation_matrix.dtype != np.float16 and np.isfinite(b.rotation_matrix).all()


def test_precision_errors_name_the_option():
    with pytest.raises(ValueError, match="precision='fp16' is not one of"):
        check_inference_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="precision="):
        Predictor(build_gageo(size="tiny", image_size=112), device="cpu", precision="half")


def test_inference_bf16_without_native_support_only_with_the_emulation_override(monkeypatch):
    import gageo.utils.precision as precision

    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: False)
    monkeypatch.delenv(precision.EMULATE_BF16_ENV, raising=False)
    with pytest.raises(ValueError, match="without native bf16.*GAGEO_EMULATE_BF16=1"):
        check_inference_precision("bf16", "cpu")
    monkeypatch.setenv(precision.EMULATE_BF16_ENV, "1")
    assert check_inference_precision("bf16", "cpu") == "bf16"


def test_eval_precision_sets_the_trainer_and_test_precision():
    base = OmegaConf.create({"precision": None, "trainer": {"precision": "32-true"},
                             "model": {"test_precision": "32-true"}})
    assert apply_eval_precision(base) == base
    bf16 = apply_eval_precision(OmegaConf.merge(base, {"precision": "bf16"}))
    assert (bf16.trainer.precision, bf16.model.test_precision) == ("bf16-mixed", "trainer")
    fp32 = apply_eval_precision(OmegaConf.merge(base, {"precision": "fp32", "model": {"test_precision": "trainer"}}))
    assert fp32.model.test_precision == "32-true"
    with pytest.raises(ConfigError, match="precision='int8'"):
        apply_eval_precision(OmegaConf.merge(base, {"precision": "int8"}))
    assert compose_config("eval", ["ckpt_path=x"]).precision is None
    assert compose_config("predict", ["ckpt_path=x"]).precision == "fp32"


def test_a_onednn_isa_cap_below_bf16_means_no_native_bf16(monkeypatch):
    # ONEDNN_MAX_CPU_ISA=AVX2 (how a benchmark runs an AVX2-only CPU's kernels here) leaves the bf16 units
    # unused, so bf16 is emulated whatever the CPU has; ALL / unset keep the CPU's own answer
    import gageo.utils.precision as precision

    for env in precision.ONEDNN_ISA_ENVS:
        monkeypatch.delenv(env, raising=False)
    uncapped = precision.cpu_supports_bf16()
    assert precision.onednn_isa_cap() is None
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "all")
    assert precision.onednn_isa_cap() is None and precision.cpu_supports_bf16() == uncapped
    for cap in ("avx2", "AVX512_CORE", "AVX512_CORE_VNNI"):
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
        assert precision.onednn_isa_cap() == cap.upper()
        assert precision.cpu_supports_bf16() is False
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "AVX2")  # oneDNN's older name
    assert precision.cpu_supports_bf16() is False
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "AVX512_CORE_BF16")
    assert precision.cpu_supports_bf16() == uncapped
