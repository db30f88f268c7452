"""One inference path (issue 33): every front end gives, bit for bit, what ``gageo.inference.pipeline`` gives
on the same inputs. ``Predictor.predict_pair`` against ``InferencePipeline.answer`` with the tiny network,
file and in-memory images, the three prompts; ``AreaSearcher``'s candidate of each window against the
pipeline's answer with that window's pixels as the reference, mapped through the window's transform (a
stub whose every output row depends on its own images only, so the window batching cannot move a bit);
the export's PyTorch reference and the exported function's eager form against the pipeline's forward; and
the one-line ``Prediction`` repr."""

from __future__ import annotations

from pathlib import Path

import cv2
import hydra
import numpy as np
import pytest
import torch
from torch import nn

from gageo.config import compose_config
from gageo.export import OUTPUT_NAMES, ExportedGAGeo
from gageo.export.check import eager_reference
from gageo.inference import InferencePipeline, Predictor, make_request, prepare_pair
from gageo.inference.prediction import encode_rle

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def net() -> nn.Module:
    torch.manual_seed(0)
    return hydra.utils.instantiate(compose_config("train", ["size=tiny"]).model.net, _convert_="partial").eval()


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(0)
    paths = {}
    for name, (w, h) in {"query": (200, 100), "reference": (96, 320)}.items():
        paths[name] = folder / f"{name}.png"
        cv2.imwrite(str(paths[name]), rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8))
    mask = np.zeros((100, 200), np.uint8)
    mask[20:60, 30:120] = 255
    paths["mask"] = folder / "mask.png"
    cv2.imwrite(str(paths["mask"]), mask)
    return paths


def _same_answer(prediction, answer) -> None:
    """Every field of a ``Prediction`` (and its record) equal, to the bit, to the pipeline's ``PairAnswer``."""
    record = prediction.record
    assert prediction.box_xyxy == answer.box_xyxy and record["box_xyxy"] == list(answer.box_xyxy)
    assert record["box_cxcywh_normalized"] == list(answer.box_cxcywh)
    assert prediction.score == answer.score and record["iou_pred"] == answer.iou_pred
    assert prediction.object_query == answer.object_query
    assert np.array_equal(prediction.mask, answer.mask) and record["mask_rle"] == encode_rle(answer.mask)
    assert prediction.camera_position == answer.camera_position
    assert record["camera_position_normalized"] == list(answer.camera_position_normalized)
    assert (prediction.yaw_deg, prediction.pitch_deg, prediction.roll_deg) == (
        answer.yaw_deg, answer.pitch_deg, answer.roll_deg)
    assert record["rotation_matrix"] == answer.rotation_matrix.astype(float).round(6).tolist()
    assert np.array_equal(prediction.heading_xy, answer.heading_xy)
    assert np.array_equal(prediction.heatmap, answer.heatmap)


@pytest.mark.parametrize("prompt", ["point", "box", "mask"])
@pytest.mark.parametrize("images", ["files", "arrays"])
def test_predict_pair_is_the_pipeline_answer(net, pair_files, prompt, images):
    query, reference = pair_files["query"], pair_files["reference"]
    if images == "arrays":
        query, reference = (cv2.imread(str(p))[..., ::-1].copy() for p in (query, reference))
    given = {"point": {"point": (50, 30)}, "box": {"box": (10, 5, 80, 60)},
             "mask": {"mask": pair_files["mask"]}}[prompt]
    prediction = Predictor(net).predict_pair(query, reference, **given)
    pipeline = InferencePipeline(net, net.image_size, CPU)
    answer = pipeline.answer(prepare_pair(make_request(query, reference, **given), net.image_size))
    _same_answer(prediction, answer)
    assert answer.reference_size == (96, 320) and answer.mask.shape == (320, 96)


# ---------------------------------------------------------------------------------------------- area search
S = 112
GSD = 0.75


class RowStub(nn.Module):
    """The GAGeo output contract from per-row rules (max / min and elementwise only, so a row's outputs do not
    depend on the other rows of its batch). Its "encoder" keeps each image's red and green planes; two object
    queries are scored by the reference's brightest red, the mask comes from the reference's planes, box,
    camera and rotation from their extremes."""

    image_size = S

    def __init__(self) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(8.0))

    @staticmethod
    def _planes(images):
        return images[:, :2] * 1.0

    def encode(self, query_image, reference_image):
        return {"reference_planes": self._planes(reference_image), "query_planes": self._planes(query_image)}

    def forward(self, inputs, return_aux=None):
        feats = inputs.get("encoder_features") or self.encode(inputs["query_image"], inputs["reference_image"])
        red, green = feats["reference_planes"].unbind(1)
        query_red = feats["query_planes"][:, 0]
        b = red.shape[0]
        brightest, darkest = red.amax(dim=(1, 2)), green.amin(dim=(1, 2))
        scores = torch.stack([torch.full_like(brightest, 0.3), brightest], 1)
        boxes = torch.stack([torch.stack([brightest, darkest, brightest / 2, brightest / 3], 1) * 0.9 + 0.05,
                             torch.stack([darkest + 0.3, brightest * 0.6, 0.5 * brightest, 0.4 + darkest], 1)], 1)
        masks = torch.stack([green - 0.5, red - query_red.amin(dim=(1, 2))[:, None, None] - 0.7], 1) * self.gain
        angle = brightest * 3.0
        rot = torch.zeros(b, 3, 3)
        rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1] = torch.cos(angle), torch.sin(angle), 1.0
        rot[:, 2, 0], rot[:, 2, 2] = -torch.sin(angle), torch.cos(angle)
        return {"pred_boxes": boxes, "bbox_scores": scores, "mask_logits": masks,
                "position": torch.stack([brightest, 1 - darkest], 1), "rotation_matrix": rot, "heatmap": green * 0.5,
                "yaw": angle, "pitch": -darkest, "roll": brightest - darkest}


def test_each_window_candidate_is_the_pipeline_answer_on_that_window(tmp_path, pair_files):
    rasterio = pytest.importorskip("rasterio")
    pytest.importorskip("shapely")
    from affine import Affine

    from gageo.search import AreaSearcher, SearchSettings, heading_from_rotation_deg, prepare_query
    from gageo.search.geometry import box_to_map, mask_footprint
    from gageo.search.raster import apply, read_window

    rng = np.random.default_rng(3)
    tif = tmp_path / "area.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=300, height=200, count=3, dtype="uint8", crs="EPSG:32632",
                       transform=Affine(GSD, 0, 400_000.0, 0, -GSD, 5_300_000.0)) as dst:
        dst.write(np.moveaxis(rng.integers(0, 255, size=(200, 300, 3), dtype=np.uint8), -1, 0))
    stub = RowStub()
    searcher = AreaSearcher(stub, SearchSettings(model_gsd_m=GSD, overlap=0.5, batch_size=4, mask_threshold=0.5))
    query = prepare_query(pair_files["query"], S, point=(50, 30))
    raster, _, chosen = searcher.plan(tif)
    windows = chosen[:5]
    with rasterio.open(raster.path) as ds:
        candidates = searcher.forward_windows(query, raster, windows, searcher.read_windows(ds, raster, windows))
        pixels = [read_window(ds, raster, w.col_off, w.row_off, w.size_px, w.size_px, S) for w in windows]
    pipeline = InferencePipeline(stub, S, CPU, mask_threshold=0.5)
    assert len(candidates) == len(windows) > 1
    for window, image, cand in zip(windows, pixels, candidates, strict=True):
        answer = pipeline.answer(prepare_pair(make_request(pair_files["query"], image, point=(50, 30)), S))
        t = window.model_transform
        footprint, parts, area_m2 = mask_footprint(answer.mask, t)
        assert cand.window == window.index and cand.object_query == answer.object_query
        assert cand.score == answer.score and cand.box == box_to_map(answer.box_cxcywh, S, t)
        assert cand.camera_xy == apply(t, *answer.camera_position)
        assert cand.heading_deg == heading_from_rotation_deg(answer.rotation_matrix)
        assert (cand.yaw_deg, cand.pitch_deg, cand.roll_deg) == (answer.yaw_deg, answer.pitch_deg, answer.roll_deg)
        assert (cand.mask_parts, cand.mask_area_m2) == (parts, area_m2) and parts > 0
        assert cand.footprint.equals_exact(footprint, 0.0)


# ---------------------------------------------------------------------------------------------- export
@pytest.mark.parametrize("kind", ["point", "box", "mask"])
def test_the_export_reference_and_the_exported_function_are_the_pipeline_forward(net, kind):
    wrapper = ExportedGAGeo(net, kind)
    inputs = wrapper.example_inputs(2, seed=4)
    forward = InferencePipeline(net, net.image_size, CPU, cache_size=None).forward(*inputs[:2], kind, inputs[2])
    reference = eager_reference(net, kind, inputs)
    with torch.no_grad():
        traced_function = dict(zip(OUTPUT_NAMES, wrapper(*inputs), strict=True))
    for name in OUTPUT_NAMES:
        assert np.array_equal(reference[name], forward[name].numpy()), name
        assert torch.equal(traced_function[name], forward[name]), name


# ---------------------------------------------------------------------------------------------- Prediction
def test_prediction_repr_is_one_line_without_arrays(net, pair_files):
    prediction = Predictor(net).predict_pair(pair_files["query"], pair_files["reference"], point=(50, 30), id="p1")
    text = repr(prediction)
    x1, y1, x2, y2 = prediction.box_xyxy
    assert text.startswith("Prediction(id='p1', box_xyxy=(") and "\n" not in text and len(text) < 200
    assert f"({x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f})" in text and f"score={prediction.score:.3f}" in text
    cx, cy = prediction.camera_position
    assert f"camera_position=({cx:.1f}, {cy:.1f})" in text and "heading_xy=(" in text
    assert "array" not in text and "tensor" not in text and "record" not in text
