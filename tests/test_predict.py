"""Inference on user pairs: a checkpoint trained here through the engine (seconds, tiny limits) predicts on
SynthCity pairs; the JSON fields, the coordinate frames (prompt scaled in, outputs scaled back to original
reference pixels; a resized copy of the inputs gives the same original-pixel box), the overlay / mask
PNGs, batch mode (JSON / CSV in, JSONL out) with the per-image encoder cache, official / converted
checkpoints, and the errors for bad images, prompts and checkpoints."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from gageo.config import compose_config
from gageo.data.transforms import decode_rle
from gageo.inference import (
    CheckpointMismatchError,
    PredictInputError,
    Predictor,
    load_network,
    make_request,
    read_pair_list,
)
from gageo.inference.cli import run_predict
from gageo.utils.precision import cpu_supports_bf16
from gageo.viz.overlay import CAPTION_HEIGHT
from helpers.tiny import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_predict"))


@pytest.fixture(scope="module")
def trained_ckpt(data_root, tmp_path_factory) -> Path:
    """A checkpoint written by the engine's train job after three optimizer steps."""
    from gageo.engine.run import train

    out = tmp_path_factory.mktemp("predict_train_run")
    cfg = compose_config("train", [*tiny_overrides(data_root), "debug=limit", "trainer.max_epochs=1",
                                   "trainer.limit_train_batches=3", "trainer.limit_val_batches=1", "test=false",
                                   "logger=none", "callbacks.lr_monitor=null"], output_dir=out)
    train(cfg)
    ckpt = out / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    return ckpt


@pytest.fixture(scope="module")
def pairs(data_root) -> list[dict]:
    """Test pairs of the SynthCity set with absolute image paths and their point / box prompts."""
    records = json.loads((data_root / "json" / "test_all.json").read_text())
    out = []
    for r in records[:4]:
        out.append({"query": data_root / "urban" / r["city"] / "mono" / r["mono_filename"],
                    "reference": data_root / "urban" / r["city"] / "crop_sate" / r["sat_filename"],
                    "point": r["mono_point"], "box": r["mono_bbox"]})
    return out


@pytest.fixture(scope="module")
def predictor(trained_ckpt) -> Predictor:
    return Predictor.from_checkpoint(trained_ckpt)


def _resized_copy(src: Path, dst: Path, size: tuple[int, int]) -> Path:
    """An enlarged copy by pixel replication: at integer factors the predictor's bilinear resize back to
    the model size reproduces the original pixels exactly, so a network that depends on every pixel still
    sees the same input and only the coordinate mapping is under test."""
    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    cv2.imwrite(str(dst), cv2.resize(image, size, interpolation=cv2.INTER_NEAREST))
    return dst


def _expected_overlay_size(query_wh, reference_wh, height: int) -> tuple[int, int]:
    widths = [round(query_wh[0] * height / query_wh[1]), round(reference_wh[0] * height / reference_wh[1])]
    widths.append(widths[1])  # heatmap panel: the reference's size
    return sum(widths) + 2 * 4, height + CAPTION_HEIGHT


# ---------------------------------------------------------------------------------------------- single pair
def test_single_pair_json_fields_frames_and_pngs(trained_ckpt, pairs, tmp_path):
    pair = pairs[0]
    # non-square sizes that differ from the model resolution, so every scale factor matters
    query = _resized_copy(pair["query"], tmp_path / "q.png", (150, 120))
    reference = _resized_copy(pair["reference"], tmp_path / "r.png", (200, 160))
    point = [pair["point"][0] * 150 / 112, pair["point"][1] * 120 / 112]
    cfg = compose_config("predict", [f"ckpt_path={trained_ckpt}", f"query='{query}'", f"reference='{reference}'",
                                     f"prompt.point=[{point[0]},{point[1]}]", "overlay_height=200"],
                         output_dir=tmp_path / "run")
    results = run_predict(cfg)
    saved = json.loads((tmp_path / "run" / "result.json").read_text())
    assert saved == json.loads(json.dumps(results[0]))
    r = saved
    s = r["model_image_size"]
    assert s == 112 and r["query_size"] == [150, 120] and r["reference_size"] == [200, 160]
    assert r["prompt"]["type"] == "point" and r["prompt"]["point"] == pytest.approx(point)
    assert r["prompt"]["model_pixels"] == pytest.approx([point[0] * s / 150, point[1] * s / 120], abs=1e-3)

    x1, y1, x2, y2 = r["box_xyxy"]
    assert 0 <= x1 <= x2 <= 200 and 0 <= y1 <= y2 <= 160
    assert r["box_xywh"] == pytest.approx([x1, y1, x2 - x1, y2 - y1])
    cx, cy, bw, bh = r["box_cxcywh_normalized"]
    assert x1 == pytest.approx(max(0.0, (cx - bw / 2) * 200), abs=1e-3)
    assert y2 == pytest.approx(min(160.0, (cy + bh / 2) * 160), abs=1e-3)
    assert 0.0 <= r["score"] <= 1.0 and 0.0 <= r["iou_pred"] <= 1.0

    mask = decode_rle(r["mask_rle"])
    assert mask.shape == (160, 200) and int(mask.sum()) == r["mask_area"]
    png = cv2.imread(r["mask_png"], cv2.IMREAD_GRAYSCALE)
    assert png.shape == (160, 200) and np.array_equal(png > 127, mask > 0)

    assert r["camera_position"] == pytest.approx([r["camera_position_normalized"][0] * 200,
                                                  r["camera_position_normalized"][1] * 160])
    rot = np.array(r["rotation_matrix"])
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-4)
    assert r["yaw_deg"] == pytest.approx(math.degrees(math.atan2(rot[1, 0], rot[0, 0])), abs=1e-2)
    assert r["pitch_deg"] == pytest.approx(-math.degrees(math.asin(max(-1, min(1, rot[2, 0])))), abs=1e-2)
    assert r["roll_deg"] == pytest.approx(math.degrees(math.atan2(rot[2, 1], rot[2, 2])), abs=1e-2)

    overlay = cv2.imread(r["overlay_png"])
    assert overlay is not None
    assert (overlay.shape[1], overlay.shape[0]) == _expected_overlay_size((150, 120), (200, 160), 200)


def test_resized_copy_maps_back_to_the_same_original_box(predictor, pairs, tmp_path):
    pair = pairs[1]
    base = predictor.predict([make_request(pair["query"], pair["reference"], box=pair["box"])])[0]
    # the same pair, both images enlarged anisotropically; prompt given in the enlarged query's pixels
    qs, rs = (3.0, 2.0), (2.0, 3.0)
    query = _resized_copy(pair["query"], tmp_path / "q.png", (round(112 * qs[0]), round(112 * qs[1])))
    reference = _resized_copy(pair["reference"], tmp_path / "r.png", (round(112 * rs[0]), round(112 * rs[1])))
    box = [pair["box"][0] * qs[0], pair["box"][1] * qs[1], pair["box"][2] * qs[0], pair["box"][3] * qs[1]]
    big = predictor.predict([make_request(query, reference, box=box)])[0]
    back = [big["box_xyxy"][0] / rs[0], big["box_xyxy"][1] / rs[1], big["box_xyxy"][2] / rs[0],
            big["box_xyxy"][3] / rs[1]]
    assert back == pytest.approx(base["box_xyxy"], abs=2.0)
    camera = [big["camera_position"][0] / rs[0], big["camera_position"][1] / rs[1]]
    assert camera == pytest.approx(base["camera_position"], abs=2.0)
    assert big["mask_rle"]["size"] == [round(112 * rs[1]), round(112 * rs[0])]


class EchoNet(nn.Module):
    """Stand-in network with exactly known outputs: the predicted box is the (normalised) prompt box, the
    position its top-left corner; counts encoder calls. Lets the frame mapping be checked exactly."""

    image_size = 64

    def __init__(self):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(()))
        self.encoded = 0

    def encode(self, query_image, reference_image):
        self.encoded += query_image.shape[0] + reference_image.shape[0]
        return {"reference_tokens": reference_image.mean(dim=(2, 3))[:, None],
                "query_tokens": query_image.mean(dim=(2, 3))[:, None]}

    def forward(self, inputs, return_aux=None):
        feats = inputs.get("encoder_features") or self.encode(inputs["query_image"], inputs["reference_image"])
        b, s = inputs["query_image"].shape[0], self.image_size
        if inputs["prompt_type"] == "box":
            x, y, w, h = inputs["prompt_box"].unbind(-1)
        else:
            x, y = inputs["prompt_point"].unbind(-1)
            w = h = torch.full_like(x, 8.0)
        box = torch.stack([(x + w / 2) / s, (y + h / 2) / s, w / s, h / s], -1)[:, None]
        grid = torch.arange(s, dtype=torch.float32)
        inside = ((grid[None, :, None] >= y[:, None, None]) & (grid[None, :, None] < (y + h)[:, None, None])
                  & (grid[None, None, :] >= x[:, None, None]) & (grid[None, None, :] < (x + w)[:, None, None]))
        signal = feats["reference_tokens"].sum(dim=(1, 2)) + feats["query_tokens"].sum(dim=(1, 2))
        return {"pred_boxes": box, "bbox_scores": torch.sigmoid(signal)[:, None], "iou_pred": torch.ones(b, 1),
                "mask_logits": (inside.float() * 20 - 10)[:, None], "heatmap": torch.ones(b, s, s) / s**2,
                "position": torch.stack([x / s, y / s], -1), "rotation_matrix": torch.eye(3).expand(b, 3, 3),
                "yaw": torch.zeros(b), "pitch": torch.zeros(b), "roll": torch.zeros(b)}


def _write(path: Path, size: tuple[int, int], seed: int) -> Path:
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8))
    return path


def test_prompt_scaled_in_and_outputs_scaled_back_exactly(tmp_path):
    query, reference = _write(tmp_path / "q.png", (200, 100), 0), _write(tmp_path / "r.png", (96, 320), 1)
    # EchoNet echoes the S-pixel prompt box as a normalised reference box: the result must be the prompt
    # box in query fractions, expressed in reference pixels
    truth = [50 / 200 * 96, 20 / 100 * 320, 150 / 200 * 96, 60 / 100 * 320]
    request = make_request(query, reference, box=[50, 20, 100, 40], gt_camera=[24, 64],
                           gt_box=[truth[0], truth[1], truth[2] - truth[0], truth[3] - truth[1]])
    result = Predictor(EchoNet()).predict([request])[0]
    assert result["box_xyxy"] == pytest.approx(truth, abs=1e-3)
    assert result["box_iou"] == pytest.approx(1.0, abs=1e-4) and result["camera_error_px"] == pytest.approx(0, abs=1e-3)
    assert result["ground_truth"]["box_xyxy"] == pytest.approx(truth)
    assert result["camera_position"] == pytest.approx([50 / 200 * 96, 20 / 100 * 320], abs=1e-3)
    assert result["prompt"]["model_pixels"] == pytest.approx([16, 12.8, 32, 25.6], abs=1e-3)
    mask = decode_rle(result["mask_rle"])
    ys, xs = np.nonzero(mask)
    assert mask.shape == (320, 96)
    assert abs(xs.min() - 24) <= 1.5 and abs(xs.max() + 1 - 72) <= 1.5
    assert abs(ys.min() - 64) <= 5 and abs(ys.max() + 1 - 192) <= 5  # 5 = one S-pixel row in reference pixels


def test_exif_rotated_phone_photo_is_used_as_displayed(tmp_path):
    from PIL import Image

    # stored 100 x 40, EXIF orientation 6 (rotate 90): displayed 40 wide, 100 high
    stored = Image.fromarray(np.random.default_rng(0).integers(0, 255, (40, 100, 3), dtype=np.uint8))
    exif = stored.getexif()
    exif[274] = 6
    stored.save(tmp_path / "phone.jpg", exif=exif)
    reference = _write(tmp_path / "r.png", (64, 64), 1)
    result = Predictor(EchoNet()).predict([make_request(tmp_path / "phone.jpg", reference, point=[30, 90])])[0]
    assert result["query_size"] == [40, 100]
    assert result["prompt"]["model_pixels"] == pytest.approx([30 * 64 / 40, 90 * 64 / 100], abs=1e-3)
    with pytest.raises(PredictInputError, match="outside the query image"):
        Predictor(EchoNet()).predict([make_request(tmp_path / "phone.jpg", reference, point=[90, 30])])


# ---------------------------------------------------------------------------------------------- batch mode
def test_batch_mode_json_and_csv_with_encoder_cache(predictor, pairs, tmp_path):
    a, b = pairs[0], pairs[2]
    records = [{"id": "p0", "query": str(a["query"]), "reference": str(a["reference"]), "point": a["point"]},
               {"id": "p1", "query": str(b["query"]), "reference": str(a["reference"]), "box": b["box"]},
               {"id": "p2", "query": str(a["query"]), "reference": str(a["reference"]), "box": a["box"]}]
    list_file = tmp_path / "pairs.json"
    list_file.write_text(json.dumps(records))
    cfg = compose_config("predict", [f"ckpt_path={predictor.checkpoint}", f"pairs={list_file}", "progress=false",
                                     "batch_size=2"], output_dir=tmp_path / "run")
    results = run_predict(cfg)
    lines = [json.loads(x) for x in (tmp_path / "run" / "results.jsonl").read_text().splitlines()]
    assert [x["id"] for x in lines] == ["p0", "p1", "p2"]
    assert [x["prompt"]["type"] for x in lines] == ["point", "box", "box"]
    for line in lines:
        assert Path(line["overlay_png"]).is_file() and Path(line["mask_png"]).is_file()

    # three distinct images (two queries, one shared reference) are encoded once each
    cached = Predictor(predictor.net, batch_size=2)
    with_cache = cached.predict(read_pair_list(list_file))
    assert cached.encoded_images == 3
    plain = Predictor(predictor.net, batch_size=2, cache_features=False).predict(read_pair_list(list_file))
    for x, y, z in zip(with_cache, plain, results, strict=True):
        assert x["box_xyxy"] == pytest.approx(y["box_xyxy"], abs=1e-3) == z["box_xyxy"]
        assert x["camera_position"] == pytest.approx(y["camera_position"], abs=1e-3)
        assert x["score"] == pytest.approx(y["score"], abs=1e-5)

    csv_file = tmp_path / "pairs.csv"
    with open(csv_file, "w", newline="") as fh:  # SynthCity file names contain commas: quoted cells
        writer = csv.writer(fh)
        writer.writerow(["id", "query", "reference", "point_x", "point_y", "box_x", "box_y", "box_w", "box_h",
                         "gt_camera_x", "gt_camera_y"])
        writer.writerow(["c0", a["query"].name, a["reference"].name, *a["point"], "", "", "", "", 10, 20])
        writer.writerow(["c1", b["query"].name, a["reference"].name, "", "", *b["box"], "", ""])
    (tmp_path / a["query"].name).symlink_to(a["query"])
    (tmp_path / b["query"].name).symlink_to(b["query"])
    (tmp_path / a["reference"].name).symlink_to(a["reference"])
    from_csv = Predictor(predictor.net).predict(read_pair_list(csv_file))
    assert [r["id"] for r in from_csv] == ["c0", "c1"]
    assert from_csv[0]["ground_truth"] == {"camera_position": [10.0, 20.0]} and "ground_truth" not in from_csv[1]
    assert from_csv[0]["box_xyxy"] == pytest.approx(with_cache[0]["box_xyxy"], abs=1e-3)
    assert from_csv[1]["box_xyxy"] == pytest.approx(with_cache[1]["box_xyxy"], abs=1e-3)


def test_mask_prompt_through_the_command_line(trained_ckpt, pairs, tmp_path):
    pair = pairs[0]
    mask = np.zeros((112, 112), np.uint8)
    x, y, w, h = (int(v) for v in pair["box"])
    mask[y : y + h, x : x + w] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    run = subprocess.run([sys.executable, str(REPO / "src" / "predict.py"), f"ckpt_path={trained_ckpt}",
                          f"query='{pair['query']}'", f"reference='{pair['reference']}'",
                          f"prompt.mask={tmp_path / 'm.png'}", f"output_dir={tmp_path / 'out'}"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["prompt"] == {"type": "mask", "mask": str(tmp_path / "m.png"), "model_pixels": None}
    assert Path(result["overlay_png"]).is_file()

    bad = subprocess.run([sys.executable, str(REPO / "src" / "predict.py"), f"ckpt_path={trained_ckpt}",
                          f"query='{pair['query']}'", f"reference='{pair['reference']}'", "prompt.point=[500,10]",
                          f"output_dir={tmp_path / 'bad'}"], capture_output=True, text=True, cwd=tmp_path,
                         timeout=300)
    assert bad.returncode == 2
    assert "outside the query image" in bad.stderr and "Traceback" not in bad.stderr


# ---------------------------------------------------------------------------------------------- checkpoints
def test_official_and_converted_checkpoints_load_and_agree(tmp_path, pairs):
    from safetensors.torch import save_file

    from gageo.models import build_gageo, preset_kwargs
    from gageo.weights import convert_gageo_checkpoint, infer_gageo_settings

    torch.manual_seed(0)
    net = build_gageo("tiny", image_size=112).eval()
    official = tmp_path / "official"
    official.mkdir()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(official / "model.safetensors"))
    # the weights cannot tell the resolution: without an override it is the one inferred from them
    inferred = infer_gageo_settings(net.state_dict())["gageo_kwargs"]["image_size"]
    assert load_network(official).image_size == inferred
    # nor the head counts (no shape depends on them): pass the preset's, as a user would with net.*=...
    preset = preset_kwargs("tiny")
    undetermined = {"image_size": 112, "encoder_heads": preset["encoder_heads"], "camera_heads": preset["camera_heads"]}
    loaded = load_network(official, undetermined)
    assert loaded.kind == "official" and loaded.image_size == 112
    convert_gageo_checkpoint(official / "model.safetensors", tmp_path / "converted")
    converted = load_network(tmp_path / "converted", undetermined)
    assert converted.kind == "converted"
    req = [make_request(pairs[0]["query"], pairs[0]["reference"], point=pairs[0]["point"])]
    ours = Predictor(net).predict(req)[0]
    for other in (loaded, converted):
        theirs = Predictor(other.net).predict(req)[0]
        assert theirs["box_xyxy"] == pytest.approx(ours["box_xyxy"], abs=1e-4)
        assert theirs["yaw_deg"] == pytest.approx(ours["yaw_deg"], abs=1e-4)
        assert theirs["mask_rle"] == ours["mask_rle"]


def test_inference_only_network_leaves_out_deep_supervision_and_predicts_the_same(trained_ckpt, pairs, tmp_path):
    from safetensors.torch import save_file

    from gageo.models import build_gageo, preset_kwargs
    from gageo.models.gageo import DEEP_SUPERVISION_KEYS

    req = [make_request(pairs[0]["query"], pairs[0]["reference"], point=pairs[0]["point"]),
           make_request(pairs[1]["query"], pairs[1]["reference"], box=pairs[1]["box"])]
    torch.manual_seed(0)
    official = tmp_path / "official"
    official.mkdir()
    save_file({k: v.contiguous() for k, v in build_gageo("tiny", image_size=112).state_dict().items()},
              str(official / "model.safetensors"))
    preset = preset_kwargs("tiny")
    undetermined = {"image_size": 112, "encoder_heads": preset["encoder_heads"], "camera_heads": preset["camera_heads"]}
    for source, overrides in ((trained_ckpt, {}), (official, undetermined)):
        full = load_network(source, overrides)
        slim = load_network(source, overrides, inference_only=True)
        full_state, slim_state = full.net.state_dict(), slim.net.state_dict()
        dropped = [k for k in full_state if k.startswith(DEEP_SUPERVISION_KEYS)]
        # every supervised layer had its box head, mask head and projection; none of them is left
        assert {k.split(".")[0] for k in dropped} == {"inter_bbox_heads", "inter_mask_heads", "backbone"}
        assert not [k for k in slim_state if k.startswith(DEEP_SUPERVISION_KEYS)]
        assert set(slim_state) == set(full_state) - set(dropped)
        assert all(torch.equal(slim_state[k], full_state[k]) for k in slim_state)  # every other weight loaded
        assert slim.settings["supervision_layers"] == [] and full.settings["supervision_layers"]
        ours, theirs = Predictor(full.net).predict(req), Predictor(slim.net).predict(req)
        for a, b in zip(ours, theirs, strict=True):
            assert a["box_xyxy"] == b["box_xyxy"] and a["yaw_deg"] == b["yaw_deg"]
            assert a["mask_rle"] == b["mask_rle"] and a["camera_position"] == b["camera_position"]
    # what predict / search / the demo load is the inference-only network, still checked strictly
    assert not [k for k in Predictor.from_checkpoint(trained_ckpt).net.state_dict()
                if k.startswith(DEEP_SUPERVISION_KEYS)]
    with pytest.raises(CheckpointMismatchError, match=r"(?s)shape mismatches.*backbone\.learnable_queries"):
        load_network(trained_ckpt, {"num_object_tokens": 2}, inference_only=True)


def test_checkpoint_that_does_not_match_the_config(trained_ckpt, tmp_path):
    with pytest.raises(CheckpointMismatchError,
                       match=r"(?s)does not match the network.*shape mismatches.*backbone\.learnable_queries"):
        load_network(trained_ckpt, {"num_object_tokens": 2})
    with pytest.raises(CheckpointMismatchError, match=r"(?s)network keys missing from the checkpoint"):
        load_network(trained_ckpt, {"supervision_layers": [0, 1, 2, 3]})
    with pytest.raises(CheckpointMismatchError, match="no checkpoint file"):
        load_network(tmp_path / "absent.ckpt")
    run_folder = load_network(trained_ckpt.parent.parent)  # <run>/checkpoints/best*.ckpt is picked
    assert run_folder.kind == "lightning" and run_folder.source.name.startswith("best")
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointMismatchError, match="garbage.ckpt"):
        load_network(garbage)


# ---------------------------------------------------------------------------------------------- input errors
def test_clear_errors_for_bad_images_and_prompts(pairs, tmp_path):
    q, r = pairs[0]["query"], pairs[0]["reference"]
    predictor = Predictor(EchoNet())
    with pytest.raises(PredictInputError, match=r"query image: image file not found: .*absent\.jpg"):
        predictor.predict([make_request(tmp_path / "absent.jpg", r, point=[1, 1])])
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG but not really")
    with pytest.raises(PredictInputError, match=r"reference image: cannot decode image .*broken\.png"):
        predictor.predict([make_request(q, broken, point=[1, 1])])
    with pytest.raises(PredictInputError, match=r"point prompt \(113, 5\) lies outside the query image"):
        predictor.predict([make_request(q, r, point=[113, 5])])
    with pytest.raises(PredictInputError, match="extends outside the query image"):
        predictor.predict([make_request(q, r, box=[100, 10, 20, 20])])
    with pytest.raises(PredictInputError, match="positive width and height"):
        predictor.predict([make_request(q, r, box=[10, 10, 0, 20])])
    small = tmp_path / "small_mask.png"
    cv2.imwrite(str(small), np.full((10, 10), 255, np.uint8))
    with pytest.raises(PredictInputError, match=r"mask prompt .* is 10x10 but the query image is 112x112"):
        predictor.predict([make_request(q, r, mask=small)])
    with pytest.raises(PredictInputError, match="gt_box .* is not a box inside the reference image"):
        predictor.predict([make_request(q, r, point=[5, 5], gt_box=[100, 100, 30, 30])])
    with pytest.raises(PredictInputError, match="exactly one prompt"):
        make_request(q, r, point=[1, 1], box=[1, 1, 2, 2])
    with pytest.raises(PredictInputError, match="point must be 2 finite numbers"):
        make_request(q, r, point=[1, 2, 3])
    # a bad record in a list is named, and nothing runs before every record is checked
    good = {"query": str(q), "reference": str(r), "point": [5, 5]}
    (tmp_path / "list.json").write_text(json.dumps([good, {**good, "point": [-1, 5]}]))
    echo = EchoNet()
    with pytest.raises(PredictInputError, match=r"list\.json record 1: point prompt"):
        Predictor(echo).predict(read_pair_list(tmp_path / "list.json"))
    assert echo.encoded == 0
    for overrides, message in ((["ckpt_path=x.ckpt"], "nothing to predict"),
                               ([f"query='{q}'", f"reference='{r}'", "prompt.point=[1,1]"], "ckpt_path=... is required"),
                               (["ckpt_path=x", f"query='{q}'", f"pairs={tmp_path / 'list.json'}"], "not both")):
        with pytest.raises(PredictInputError, match=message):
            run_predict(compose_config("predict", overrides, output_dir=tmp_path / "cli"))
    # ... unless asked to skip bad pairs: each gets an error line in its place, the others are predicted
    (tmp_path / "mixed.json").write_text(json.dumps([good, {**good, "point": [-1, 5]}, {**good, "query": "gone.jpg"},
                                                     {**good, "point": [6, 6]}]))
    cfg = compose_config("predict", ["ckpt_path=unused", f"pairs={tmp_path / 'mixed.json'}", "skip_errors=true",
                                     "progress=false"], output_dir=tmp_path / "mixed")
    results = Predictor(EchoNet()).predict(read_pair_list(cfg.pairs), skip_errors=True)
    assert ["error" in r for r in results] == [False, True, True, False]
    assert "point prompt" in results[1]["error"] and "gone.jpg" in results[2]["error"]
    assert results[3]["camera_position"] == pytest.approx([6, 6], abs=1e-3)
    (tmp_path / "typo.json").write_text(json.dumps([{**good, "pointt": [1, 1]}]))
    with pytest.raises(PredictInputError, match=r"typo\.json record 0: unknown field"):
        read_pair_list(tmp_path / "typo.json")


# ---------------------------------------------------------------------------------------------- eval grids
def test_grid_callback_in_an_evaluation_run(trained_ckpt, data_root, tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger

    from gageo.engine.run import build_datamodule, build_trainer, load_model
    from gageo.viz.callback import QualitativeGridCallback

    overrides = [o for o in tiny_overrides(data_root) if not o.startswith("callbacks")]
    cfg = compose_config("eval", [*overrides, f"ckpt_path={trained_ckpt}", "+trainer.limit_test_batches=1"],
                         output_dir=tmp_path)
    callback = QualitativeGridCallback(num_samples=3, prompt_types=["point", "box"])
    logger = TensorBoardLogger(str(tmp_path), name="tb")
    trainer = build_trainer(cfg, [callback], [logger])
    trainer.test(model=load_model(trained_ckpt), datamodule=build_datamodule(cfg), verbose=False)
    names = sorted(p.name for p in callback.written)
    assert names == sorted(f"test_{split}_{setup}_{prompt}.png" for split in ("seen", "unseen")
                           for setup in ("d2s", "g2s") for prompt in ("point", "box"))
    grid = cv2.imread(str(callback.written[0]))
    assert grid.shape[0] == 3 * (192 + CAPTION_HEIGHT + 4) and grid.shape[1] == 3 * 192 + 2 * 4
    logger.experiment.flush()
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


@pytest.mark.skipif(not cpu_supports_bf16(), reason="this CPU has no native bf16")
def test_precision_bf16_through_the_command_line_config(trained_ckpt, pairs, tmp_path):
    """``predict.py precision=bf16`` reaches the Predictor; the answer is within docs/precision.md's per-pair
    tolerance of the fp32 one (1.5 px on the box corners and the camera, 3 degrees)."""
    pair = pairs[0]
    answers = {}
    for precision in ("fp32", "bf16"):
        cfg = compose_config("predict", [f"ckpt_path={trained_ckpt}", f"query='{pair['query']}'",
                                         f"reference='{pair['reference']}'",
                                         f"prompt.point=[{pair['point'][0]},{pair['point'][1]}]", "overlay=false",
                                         f"precision={precision}"], output_dir=tmp_path / precision)
        answers[precision] = run_predict(cfg)[0]
    a, b = answers["fp32"], answers["bf16"]
    assert (a["box_xyxy"], a["camera_position"]) != (b["box_xyxy"], b["camera_position"])  # bf16 did run
    assert np.abs(np.subtract(a["box_xyxy"], b["box_xyxy"])).max() <= 1.5
    assert np.abs(np.subtract(a["camera_position"], b["camera_position"])).max() <= 1.5
    assert all(abs(a[k] - b[k]) <= 3.0 for k in ("yaw_deg", "pitch_deg", "roll_deg"))
