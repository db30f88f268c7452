"""``precision=auto`` (``gageo.inference.runtime_choice``): the decision on given timings and differences
(fastest within the bounds, out-of-bounds and failed candidates rejected, the near-tie rule), bf16 left out
without native support (the CPU-flags reader replaced), the differences against hand-computed values, the
cache's round trip and key (a new image size, settings, weights or recalibrate calibrate again), a real
calibration of the tiny network (its weights are fp32 again afterwards), the predict job with
``precision=auto`` reporting its choice and running it, and the refusal of a bad value. No timing thresholds:
fake timings are injected wherever the decision is checked."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from gageo.config import compose_config
from gageo.inference import Predictor
from gageo.inference import runtime_choice as rc
from gageo.inference.cli import run_predict
from gageo.inference.runtime_choice import Trial, pick
from gageo.models import build_gageo
from gageo.utils.precision import EMULATE_BF16_ENV

ZERO = {"box_l1_px": 0.0, "mask_iou": 1.0, "position_px": 0.0, "rotation_deg": 0.0}


def _diff(**changes: float) -> dict[str, float]:
    return {**ZERO, **changes}


@pytest.fixture(scope="module")
def tiny_net() -> nn.Module:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return build_gageo(size="tiny", image_size=112).eval()


# ---------------------------------------------------------------------------------------------- the decision
def test_fastest_within_bounds_is_picked():
    runtime, reasons = pick([Trial("fp32", 0.100, ZERO), Trial("bf16", 0.050, _diff(box_l1_px=0.3))])
    assert runtime == "bf16"
    assert reasons == {"fp32": "slower (100.0 ms vs 50.0 ms)"}
    runtime, _ = pick([Trial("fp32", 0.050, ZERO), Trial("bf16", 0.100, _diff(box_l1_px=0.3))])
    assert runtime == "fp32"


@pytest.mark.parametrize(("key", "at_bound", "beyond", "named"), [
    ("box_l1_px", rc.BOX_L1_PX_MAX, rc.BOX_L1_PX_MAX + 0.01, "box"),
    ("mask_iou", rc.MASK_IOU_MIN, rc.MASK_IOU_MIN - 0.001, "mask IoU"),
    ("position_px", rc.POSITION_PX_MAX, rc.POSITION_PX_MAX + 0.01, "position"),
    ("rotation_deg", rc.ROTATION_DEG_MAX, rc.ROTATION_DEG_MAX + 0.01, "rotation"),
])
def test_each_bound_accepts_its_value_and_rejects_beyond(key, at_bound, beyond, named):
    fp32 = Trial("fp32", 0.100, ZERO)
    assert pick([fp32, Trial("bf16", 0.010, _diff(**{key: at_bound}))])[0] == "bf16"
    runtime, reasons = pick([fp32, Trial("bf16", 0.010, _diff(**{key: beyond}))])
    assert runtime == "fp32"
    assert reasons["bf16"].startswith("out of bounds: " + named), reasons


def test_a_failed_candidate_is_never_picked_and_nothing_within_bounds_is_an_error():
    runtime, reasons = pick([Trial("fp32", 0.1, ZERO), Trial("bf16", None, None, "RuntimeError: no kernel")])
    assert runtime == "fp32" and reasons["bf16"] == "failed: RuntimeError: no kernel"
    with pytest.raises(ValueError, match="no candidate ran within the bounds.*fp32: out of bounds: rotation"):
        pick([Trial("fp32", 0.1, _diff(rotation_deg=1.0))])


def test_near_tie_keeps_the_simpler_path():
    # 3 % faster: within NEAR_TIE (5 %), fp32 (first of CANDIDATES) wins
    runtime, reasons = pick([Trial("fp32", 0.100, ZERO), Trial("bf16", 0.097, ZERO)])
    assert runtime == "fp32" and "fp32 is simpler" in reasons["bf16"]
    # exactly 5 % slower still counts as a tie; 6 % does not
    assert pick([Trial("fp32", 0.105, ZERO), Trial("bf16", 0.100, ZERO)])[0] == "fp32"
    assert pick([Trial("fp32", 0.106, ZERO), Trial("bf16", 0.100, ZERO)])[0] == "bf16"
    # the order given is the simplicity order, whatever the list order of the trials
    assert pick([Trial("bf16", 0.100, ZERO), Trial("fp32", 0.102, ZERO)], order=("bf16", "fp32"))[0] == "bf16"


# ---------------------------------------------------------------------------------------------- the machine
def test_cpu_flags_and_model_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Example CPU 9000\nflags\t\t: fpu avx2 avx512_bf16\n\n"
                    "processor\t: 1\nmodel name\t: Example CPU 9000\nflags\t\t: fpu avx2 avx512_bf16\n")
    assert rc.cpu_flags(info) == frozenset({"fpu", "avx2", "avx512_bf16"})
    assert rc.cpu_model(info) == "Example CPU 9000"
    assert rc.cpu_flags(tmp_path / "missing") == frozenset()


@pytest.mark.parametrize(("flags", "with_bf16"), [
    ({"avx2", "fma"}, False), ({"avx2", "avx512f"}, False), ({"avx512f", "avx512_bf16"}, True), ({"amx_bf16"}, True),
])
def test_bf16_is_a_candidate_only_with_native_support(monkeypatch, flags, with_bf16):
    monkeypatch.setattr(rc, "cpu_flags", lambda: frozenset(flags))
    names, left_out = rc.available_candidates(torch.device("cpu"))
    assert names == (["fp32", "bf16"] if with_bf16 else ["fp32"])
    assert ("bf16" in left_out) is not with_bf16
    if not with_bf16:
        assert "no native bf16" in left_out["bf16"] and "avx512_bf16" in left_out["bf16"]
    assert {"compile", "onnxruntime", "int8_dynamic"} <= set(left_out)


# ---------------------------------------------------------------------------------------------- differences
def test_differences_against_hand_computed_values():
    s = 100
    ref = {"pred_boxes": np.zeros((1, 2, 4)), "mask_logits": np.array([[[[1.0, 1.0], [1.0, -1.0]]]]),
           "position": np.array([[0.5, 0.5]]), "rotation_matrix": np.eye(3)[None]}
    a = math.radians(0.3)
    out = {"pred_boxes": np.array([[[0.0, 0.0, 0.0, 0.0], [0.004, -0.003, 0.0, 0.001]]]),  # query 1: 0.8 px
           "mask_logits": np.array([[[[1.0, -1.0], [1.0, 1.0]]]]),  # 2 of 4 agree positive, union 4 -> IoU 0.5
           "position": np.array([[0.53, 0.54]]),  # (3, 4) px -> 5 px
           "rotation_matrix": np.array([[[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]])}
    d = rc.differences(out, ref, s)
    assert d["box_l1_px"] == pytest.approx(0.8, abs=1e-5)
    assert d["mask_iou"] == pytest.approx(2 / 4)
    assert d["position_px"] == pytest.approx(5.0, abs=1e-4)
    assert d["rotation_deg"] == pytest.approx(0.3, abs=1e-4)
    assert rc.differences(ref, ref, s) == ZERO


# ---------------------------------------------------------------------------------------------- the cache
class _Settled(nn.Linear):
    """A stand-in network with recorded settings (the key reads ``net.settings`` and the weights)."""

    def __init__(self, settings: dict) -> None:
        super().__init__(3, 2)
        self.settings = settings


def test_cache_round_trip_and_what_recalibrates(monkeypatch, tmp_path):
    calls: list[tuple[int, list[str]]] = []

    def fake_calibrate(net, image_size, device, names, repeats=3):
        calls.append((image_size, list(names)))
        return [Trial("fp32", 0.2, ZERO), Trial("bf16", 0.1, _diff(position_px=0.4))]

    monkeypatch.setattr(rc, "cpu_flags", lambda: frozenset({"avx512_bf16"}))
    monkeypatch.setattr(rc, "calibrate", fake_calibrate)
    cache = tmp_path / "choices.json"
    torch.manual_seed(0)
    net = _Settled({"size": "tiny", "image_size": 112})

    first = rc.choose_runtime(net, 112, "cpu", cache_file=cache)
    assert first.calibrated and first.runtime == "bf16" and calls == [(112, ["fp32", "bf16"])]
    stored = json.loads(cache.read_text())
    assert len(stored) == 1
    (entry,) = stored.values()
    assert entry["precision"] == "bf16" and entry["key"]["image_size"] == 112
    assert entry["key"]["threads"] == torch.get_num_threads() and entry["key"]["torch"] == torch.__version__

    again = rc.choose_runtime(net, 112, "cpu", cache_file=cache)
    assert not again.calibrated and len(calls) == 1
    assert again.runtime == "bf16" and again.trials == first.trials and again.cache_file == str(cache)
    assert "cached calibration" in again.summary()

    rc.choose_runtime(net, 112, "cpu", cache_file=cache, recalibrate=True)
    assert len(calls) == 2
    rc.choose_runtime(net, 224, "cpu", cache_file=cache)  # another image size
    assert calls[-1][0] == 224 and len(calls) == 3
    torch.manual_seed(0)
    rc.choose_runtime(_Settled({"size": "tiny", "image_size": 112, "num_object_tokens": 2}), 112, "cpu",
                      cache_file=cache)  # other settings, same weights
    assert len(calls) == 4
    torch.manual_seed(1)
    rc.choose_runtime(_Settled({"size": "tiny", "image_size": 112}), 112, "cpu", cache_file=cache)  # other weights
    assert len(calls) == 5
    monkeypatch.setattr(rc, "cpu_flags", lambda: frozenset({"avx2"}))  # another CPU: fp32 only
    only = rc.choose_runtime(net, 112, "cpu", cache_file=cache)
    assert calls[-1] == (112, ["fp32"]) and only.calibrated
    assert len(json.loads(cache.read_text())) == 5  # 112, 224, other settings, other weights, other CPU
    rc.choose_runtime(net, 112, "cpu", cache_file=cache)  # that CPU's choice is cached now
    assert len(calls) == 6
    # a broken file calibrates again instead of failing
    cache.write_text("{not json")
    assert rc.choose_runtime(net, 112, "cpu", cache_file=cache).calibrated and len(calls) == 7


# ---------------------------------------------------------------------------------------------- real calibration
def test_calibration_of_the_tiny_network_leaves_its_fp32_weights(tiny_net):
    before = {k: v.clone() for k, v in tiny_net.state_dict().items()}
    trials = rc.calibrate(tiny_net, 112, torch.device("cpu"), ["fp32", "bf16"], repeats=1)
    assert [t.runtime for t in trials] == ["fp32", "bf16"]
    fp32, bf16 = trials
    assert fp32.error is None and fp32.differences == ZERO and fp32.seconds > 0
    after = tiny_net.state_dict()
    assert all(after[k].dtype == v.dtype and torch.equal(after[k], v) for k, v in before.items())
    # bf16 ran (its outputs differ from fp32's) unless this torch cannot run it at all
    assert bf16.error is not None or bf16.differences != ZERO, bf16


# ---------------------------------------------------------------------------------------------- predict / Predictor
def _image(path: Path, size: tuple[int, int], seed: int) -> Path:
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8))
    return path


def test_predict_with_precision_auto_reports_and_runs_its_choice(tiny_net, tmp_path, capsys):
    from gageo.pretrained import save_pretrained

    folder = save_pretrained(tiny_net, tmp_path / "model")
    query, reference = _image(tmp_path / "q.png", (160, 120), 0), _image(tmp_path / "r.png", (200, 200), 1)
    cache = tmp_path / "cache" / "choices.json"
    common = [f"ckpt_path={folder}", f"query={query}", f"reference={reference}", "prompt.point=[80,60]",
              "overlay=false", "save_mask_png=false", f"runtime_auto_cache={cache}"]
    result = run_predict(compose_config("predict", [*common, "precision=auto"], output_dir=tmp_path / "auto"))[0]
    printed = capsys.readouterr().out
    choice = json.loads((tmp_path / "auto" / "runtime_choice.json").read_text())
    assert choice["precision"] in rc.CANDIDATES and choice["calibrated"] and cache.is_file()
    assert f"precision=auto picked {choice['precision']}: " in printed and "vs fp32" in printed
    assert [t["runtime"] for t in choice["trials"]][0] == "fp32"
    assert ("bf16" in [t["runtime"] for t in choice["trials"]]) is rc.native_bf16(torch.device("cpu"))
    assert result["precision"] == choice["precision"]
    # the same answer as asking for the picked precision by name: the choice is what ran
    named = run_predict(compose_config("predict", [*common, f"precision={choice['precision']}"],
                                       output_dir=tmp_path / "named"))[0]
    assert result["box_xyxy"] == named["box_xyxy"] and result["camera_position"] == named["camera_position"]
    # the second run reads the cache
    run_predict(compose_config("predict", [*common, "precision=auto"], output_dir=tmp_path / "again"))
    assert not json.loads((tmp_path / "again" / "runtime_choice.json").read_text())["calibrated"]
    assert "cached calibration" in capsys.readouterr().out


def test_predictor_runs_what_auto_picked(monkeypatch, tmp_path):
    """A choice of bf16 (injected) reaches the pipeline: weights cast, bf16 autocast, recorded precision."""
    monkeypatch.setenv(EMULATE_BF16_ENV, "1")  # so that bf16 runs on a CPU without it too
    monkeypatch.setattr(rc, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    monkeypatch.setattr(rc, "calibrate", lambda net, s, d, names, repeats=3: [
        Trial("fp32", 0.3, ZERO), Trial("bf16", 0.1, _diff(box_l1_px=0.2))])
    torch.manual_seed(0)
    predictor = Predictor(build_gageo(size="tiny", image_size=112), device="cpu", precision="auto",
                          runtime_auto_cache=tmp_path / "c.json")
    assert predictor.precision == "bf16" and predictor.runtime_choice.runtime == "bf16"
    assert {p.dtype for p in predictor.net.parameters()} == {torch.float32, torch.bfloat16}
    record = predictor.predict_pair(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8),
                                    point=(32, 32)).record
    assert record["precision"] == "bf16"


def test_bad_precision_is_refused_naming_the_key_and_the_choices(tmp_path):
    with pytest.raises(ValueError, match=r"precision='fastest' is not one of fp32, bf16, auto"):
        Predictor(build_gageo(size="tiny", image_size=112), device="cpu", precision="fastest")
    cfg = compose_config("predict", ["ckpt_path=unused", "query=q.png", "reference=r.png", "prompt.point=[1,1]",
                                     "precision=fast"], output_dir=tmp_path)
    with pytest.raises(Exception, match=r"precision='fast' is not one of fp32, bf16, auto"):
        run_predict(cfg)
