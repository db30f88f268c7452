"""The Python API of inference on in-memory images: ``Predictor.predict_pair`` takes files, NumPy arrays and
PIL images alike (same answer to the last bit), returns a typed ``Prediction`` whose ``to_json()`` is the
command line's record, encodes an image seen before (same pixels) only once, and refuses malformed arrays
with a message that says what is wrong."""

from __future__ import annotations

import cv2
import hydra
import numpy as np
import pytest
import torch
from PIL import Image

from gageo.config import compose_config
from gageo.inference import PredictInputError, Prediction, Predictor


@pytest.fixture(scope="module")
def predictor():
    torch.manual_seed(0)
    net = hydra.utils.instantiate(compose_config("train", ["size=tiny"]).model.net, _convert_="partial")
    return Predictor(net.eval(), device="cpu")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    rng = np.random.default_rng(0)
    folder = tmp_path_factory.mktemp("pair")
    query = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    reference = rng.integers(0, 256, (150, 150, 3), dtype=np.uint8)
    cv2.imwrite(str(folder / "q.png"), cv2.cvtColor(query, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "r.png"), cv2.cvtColor(reference, cv2.COLOR_RGB2BGR))
    return folder, query, reference


def _numbers(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in ("id", "query", "reference", "checkpoint")}


def test_files_arrays_and_pil_images_give_the_same_answer(predictor, images):
    folder, query, reference = images
    from_files = predictor.predict_pair(folder / "q.png", folder / "r.png", point=(60, 45))
    from_arrays = predictor.predict_pair(query, reference, point=(60, 45))
    from_pil = predictor.predict_pair(Image.fromarray(query), Image.fromarray(reference), point=(60, 45))
    assert isinstance(from_arrays, Prediction)
    assert _numbers(from_files.to_json()) == _numbers(from_arrays.to_json()) == _numbers(from_pil.to_json())
    assert from_arrays.record["query"] == "<array 120x90>"
    x1, y1, x2, y2 = from_arrays.box_xyxy
    assert 0 <= x1 <= x2 <= 150 and 0 <= y1 <= y2 <= 150  # original reference pixels
    assert from_arrays.box_xywh == pytest.approx((x1, y1, x2 - x1, y2 - y1))
    assert from_arrays.mask.shape == (150, 150) and from_arrays.mask.dtype == bool
    assert from_arrays.rotation_matrix.shape == (3, 3)
    assert from_arrays.camera_position == tuple(from_arrays.record["camera_position"])


def test_every_prompt_type_in_memory(predictor, images):
    _, query, reference = images
    mask = np.zeros(query.shape[:2], bool)
    mask[30:60, 40:80] = True
    for prompt in ({"point": (60, 45)}, {"box": (40, 30, 40, 30)}, {"mask": mask}):
        result = predictor.predict_pair(query, reference, overlay=True, **prompt)
        assert result.record["prompt"]["type"] == next(iter(prompt))
        assert result.overlay is not None and result.overlay.dtype == np.uint8 and result.overlay.ndim == 3


def test_an_image_seen_before_is_encoded_once(predictor, images):
    _, query, reference = images
    tile = reference.copy()
    tile[0, 0] = 255 - tile[0, 0]  # new pixels: not in the cache yet
    before = predictor.encoded_images
    predictor.predict_pair(query, tile, point=(10, 10))
    after_first = predictor.encoded_images
    predictor.predict_pair(query.copy(), tile.copy(), box=(10, 10, 30, 30))  # equal pixels, new arrays
    assert after_first - before == 1  # only the new tile (the query was cached by the tests above)
    assert predictor.encoded_images == after_first


def test_float_and_grey_arrays_are_accepted(predictor, images):
    _, query, reference = images
    as_uint8 = predictor.predict_pair(query, reference, point=(5, 5)).to_json()
    as_float = predictor.predict_pair(query / 255.0, reference / 255.0, point=(5, 5)).to_json()
    assert _numbers(as_uint8) == _numbers(as_float)
    grey = predictor.predict_pair(query[..., 0], reference, point=(5, 5))
    assert grey.record["query_size"] == [120, 90]


@pytest.mark.parametrize("bad, message", [
    (np.zeros((40, 40, 2), np.uint8), "must be \\[H, W, 3\\]"),
    (np.full((40, 40, 3), 2.0), "within \\[0, 1\\]"),
    (np.full((40, 40, 3), np.nan), "finite"),
    (np.zeros((40, 40, 3), bool), "dtype bool"),
    (np.zeros((8, 8, 3), np.uint8), "at least 32 px"),
])
def test_malformed_arrays_are_refused_clearly(predictor, images, bad, message):
    _, _, reference = images
    with pytest.raises(PredictInputError, match=message):
        predictor.predict_pair(bad, reference, point=(1, 1))


def test_mask_array_must_match_the_query(predictor, images):
    _, query, reference = images
    with pytest.raises(PredictInputError, match="mask prompt array has shape"):
        predictor.predict_pair(query, reference, mask=np.ones((10, 10), bool))
    with pytest.raises(PredictInputError, match="empty"):
        predictor.predict_pair(query, reference, mask=np.zeros(query.shape[:2], bool))
