"""The one inference path of every front end: images and a prompt in, a typed answer out.

Predict (``Predictor``), the demo (through the Predictor), area search (``AreaSearcher``: each window is a
reference) and the export check all run the network here, so that a fix made here reaches each of them. Three
steps. **Prepare** (``prepare_pair``, or ``prepare_image`` / ``prepare_prompt``): a request is checked as
``gageo.inference.requests`` checks it, both images are read and resized to the model side S (OpenCV
bilinear, as the official evaluator) as RGB in [0, 1], and the prompt goes from original query pixels to
model pixels (x by S/W, y by S/H; a mask by nearest neighbour). **Run** (``InferencePipeline.run`` /
``forward``): encoder features are computed once per image and kept in a ``FeatureCache`` under the image's
key (a file's path, size and mtime, an in-memory image's pixels, or what the front end names, e.g. a raster
window); the network is called with ``NetInputs`` under ``gageo.utils.precision``'s autocast, its outputs
made float32. **Decode** (``decode_answer``, in the pure ``gageo.inference.decode``): the best object query
(``gageo.postprocess.select_best``, the evaluator's rule) and what it predicts, as a ``PairAnswer`` with the box in model pixels and in the
reference image's pixels, the mask at the reference's size, the score, the camera position, the rotation,
the heading and the angles. Front ends only present the answer (JSON, overlays, map geometry).

The cache relies on the encoder treating every image of its batch on its own (true of the DINOv2 ViT) and on
``GAGeo.encode`` returning per-view ``reference*`` / ``query*`` tensors (contracts §2); for a network whose
``encode`` does not, ``encode_images`` raises ``EncoderViewsError`` and the front end decides (the predictor
then runs without the cache, area search refuses).
"""

from __future__ import annotations

import hashlib
import warnings
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from gageo.data.transforms import image_to_tensor, resize_rgb
from gageo.inference.decode import PairAnswer, decode_answer
from gageo.inference.requests import ImageSource, PairRequest, read_image, read_mask, validate_request
from gageo.models.io import NetOutputs, net_inputs
from gageo.utils.precision import inference_autocast, outputs_to_float32

__all__ = ["EncoderViewsError", "FeatureCache", "InferencePipeline", "ModelImage", "ModelPrompt", "PairAnswer",
           "PreparedPair", "decode_answer", "encode_images", "image_key", "prepare_image", "prepare_pair",
           "prepare_prompt", "stack_views"]


# ---------------------------------------------------------------------------------------------- preparation
def image_key(source: ImageSource) -> tuple:
    """What an image's encoder features are cached by: a file's (resolved path, size, mtime), or an in-memory
    image's shape and pixel digest (the same pixels share their features)."""
    if isinstance(source, np.ndarray):
        return ("array", source.shape, hashlib.blake2b(source.tobytes(), digest_size=16).hexdigest())
    path = Path(source).resolve()
    stat = path.stat()
    return (str(path), stat.st_size, stat.st_mtime_ns)


@dataclass(frozen=True, eq=False)
class ModelImage:
    """One image as read (``pixels``, uint8 RGB ``[H, W, 3]``) and at the model side (``tensor``
    ``[3, S, S]`` float32 in [0, 1]), with the ``key`` its encoder features are cached by."""

    pixels: np.ndarray
    tensor: Tensor
    key: tuple

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the image as read."""
        return int(self.pixels.shape[1]), int(self.pixels.shape[0])


@dataclass(frozen=True, eq=False)
class ModelPrompt:
    """A prompt in model pixels (``tensor``: point ``[2]`` (x, y), box ``[4]`` (x, y, w, h) or mask
    ``[1, S, S]`` {0, 1}) and as given (``original``: the point / box tuple, or the bool ``[H, W]`` mask, in
    original query pixels)."""

    kind: str
    tensor: Tensor
    original: Any


@dataclass(frozen=True, eq=False)
class PreparedPair:
    """A checked request with both images and its prompt ready for the network."""

    request: PairRequest
    query: ModelImage
    reference: ModelImage
    prompt: ModelPrompt


def prepare_image(source: ImageSource, image_size: int, where: str = "request", name: str = "image") -> ModelImage:
    """Read ``source`` (``PredictInputError`` naming it when it cannot be) and resize it to S x S."""
    pixels = read_image(source, where, name)
    return ModelImage(pixels, image_to_tensor(resize_rgb(pixels, image_size, "cv2")), image_key(source))


def prepare_prompt(req: PairRequest, query_size: tuple[int, int], image_size: int) -> ModelPrompt:
    """The prompt of ``req`` (original pixels of a ``query_size`` (W, H) query) in model pixels."""
    w, h = query_size
    sx, sy = image_size / w, image_size / h
    if req.prompt_type == "point":
        x, y = req.point  # type: ignore[misc]
        return ModelPrompt("point", torch.tensor([x * sx, y * sy], dtype=torch.float32), req.point)
    if req.prompt_type == "box":
        x, y, bw, bh = req.box  # type: ignore[misc]
        return ModelPrompt("box", torch.tensor([x * sx, y * sy, bw * sx, bh * sy], dtype=torch.float32), req.box)
    original = read_mask(req.mask, (w, h), req.where)  # type: ignore[arg-type]
    small = cv2.resize(original.astype(np.uint8), (image_size, image_size), interpolation=cv2.INTER_NEAREST)
    return ModelPrompt("mask", torch.from_numpy(small.astype(np.float32))[None], original)


def prepare_pair(req: PairRequest, image_size: int) -> PreparedPair:
    """Check ``req`` (unless ``validate_request`` did already), read the query, the reference and the prompt."""
    if req.query_size is None:
        validate_request(req)
    query = prepare_image(req.query, image_size, req.where, "query")
    reference = prepare_image(req.reference, image_size, req.where, "reference")
    return PreparedPair(req, query, reference, prepare_prompt(req, query.size, image_size))


# ---------------------------------------------------------------------------------------------- encoder features
class EncoderViewsError(TypeError):
    """``net.encode`` does not return per-view ``reference*`` / ``query*`` tensors: no per-image features."""


def encode_images(net: nn.Module, images: Tensor, precision: str, device: torch.device) -> list[dict[str, Tensor]]:
    """Per-image encoder features (suffix -> tensor) of ``images`` [N,3,S,S], through ``net.encode`` with the
    images split over its two view slots (an odd count gives the query slot the first image twice)."""
    n = images.shape[0]
    half = (n + 1) // 2
    ref, qry = images[:half], images[half:]
    if qry.shape[0] < half:
        qry = torch.cat([qry, images[:1]])
    with torch.inference_mode(), inference_autocast(precision, device.type):
        feats = net.encode(qry.to(device), ref.to(device))
    ref_keys = sorted(k.removeprefix("reference") for k in feats if k.startswith("reference"))
    qry_keys = sorted(k.removeprefix("query") for k in feats if k.startswith("query"))
    if not ref_keys or ref_keys != qry_keys or 2 * len(ref_keys) != len(feats):
        raise EncoderViewsError(f"{type(net).__name__}.encode() must return per-view 'reference*' / 'query*' "
                                f"tensors (contracts §2) for features to be cached per image; got {sorted(feats)}")
    # clones, so that a cached image does not keep its whole encoder batch alive
    out = [{s: feats["reference" + s][i].clone() for s in ref_keys} for i in range(half)]
    out += [{s: feats["query" + s][j].clone() for s in ref_keys} for j in range(n - half)]
    return out


class FeatureCache:
    """Encoder features by image key, least recently used dropped first beyond ``capacity`` (never one of the
    call's own); ``encoded`` counts the images that went through the encoder (the misses)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(0, int(capacity))
        self.entries: OrderedDict[tuple, dict[str, Tensor]] = OrderedDict()
        self.encoded = 0

    def __len__(self) -> int:
        return len(self.entries)

    def features(self, net: nn.Module, keys: Sequence[tuple], images: Sequence[Tensor], precision: str,
                 device: torch.device, chunk: int | None = None) -> list[dict[str, Tensor]]:
        """The features of every key (``images[i]`` is key i's [3,S,S] image, read on a miss), the misses
        encoded ``chunk`` images at a time (all at once by default)."""
        wanted: dict[tuple, Tensor] = {}
        for key, image in zip(keys, images, strict=True):
            if key not in self.entries:
                wanted.setdefault(key, image)
        missing = list(wanted)
        step = chunk or max(1, len(missing))
        for start in range(0, len(missing), step):
            part = missing[start : start + step]
            self.entries.update(zip(part, encode_images(net, torch.stack([wanted[k] for k in part]), precision,
                                                        device), strict=True))
            self.encoded += len(part)
        for key in keys:
            self.entries.move_to_end(key)
        while len(self.entries) > max(self.capacity, len(set(keys))):
            self.entries.popitem(last=False)
        return [self.entries[k] for k in keys]


def stack_views(reference: Sequence[Mapping[str, Tensor]],
                query: Sequence[Mapping[str, Tensor]] | Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The ``encoder_features`` input of a batch from per-image features: its references' and its queries'
    stacked under ``reference*`` / ``query*``; one query's features (a mapping) stand for every row
    (expanded, not copied: one query against many references)."""
    n = len(reference)
    single = isinstance(query, Mapping)
    suffixes = list(query if single else query[0])  # type: ignore[arg-type, index]

    def queries(s: str) -> Tensor:
        if single:
            return query[s][None].expand(n, *query[s].shape)  # type: ignore[call-overload]
        return torch.stack([f[s] for f in query])  # type: ignore[index, union-attr]

    return {**{"reference" + s: torch.stack([f[s] for f in reference]) for s in suffixes},
            **{"query" + s: queries(s) for s in suffixes}}


# ---------------------------------------------------------------------------------------------- the pipeline
class InferencePipeline:
    """A network in eval mode and how it is run: its side S, device, precision (``fp32`` | ``bf16``; weights
    already cast by the caller, ``gageo.utils.precision.cast_for_inference``), mask threshold (a logit) and
    per-image feature cache (``cache_size`` images; None: no cache, each batch encoded in its forward).
    ``encoded_images`` counts the images that went through the encoder."""

    def __init__(self, net: nn.Module, image_size: int, device: torch.device, precision: str = "fp32",
                 mask_threshold: float = 0.0, cache_size: int | None = 256) -> None:
        self.net = net
        self.image_size = int(image_size)
        self.device = torch.device(device)
        self.precision = precision
        self.mask_threshold = float(mask_threshold)
        self.cache: FeatureCache | None = None if cache_size is None else FeatureCache(cache_size)
        self.encoded_images = 0

    def prepare(self, req: PairRequest) -> PreparedPair:
        return prepare_pair(req, self.image_size)

    def encode(self, keys: Sequence[tuple], images: Sequence[Tensor], cache: FeatureCache,
               chunk: int | None = None) -> list[dict[str, Tensor]]:
        """Per-image features of ``images`` from ``cache`` (the pipeline's own, or one the front end keeps for
        another kind of image), encoding the misses; raises ``EncoderViewsError``."""
        before = cache.encoded
        try:
            return cache.features(self.net, keys, images, self.precision, self.device, chunk)
        finally:
            self.encoded_images += cache.encoded - before

    def forward(self, query_images: Tensor, reference_images: Tensor, prompt_type: str, prompts: Tensor,
                encoder_features: Mapping[str, Tensor] | None = None) -> NetOutputs:
        """One network call on a batch (images [B,3,S,S] in [0, 1], prompts in model pixels); float32 outputs."""
        inputs = net_inputs(query_images.to(self.device), reference_images.to(self.device), prompt_type,
                            prompts.to(self.device), encoder_features=encoder_features)
        if encoder_features is None:
            self.encoded_images += 2 * query_images.shape[0]
        with torch.inference_mode(), inference_autocast(self.precision, self.device.type):
            return outputs_to_float32(self.net(inputs, return_aux=False))

    @torch.inference_mode()
    def run(self, pairs: Sequence[PreparedPair], chunk: int | None = None) -> NetOutputs:
        """One forward of prepared pairs of one prompt type; with the cache, their images' features come from
        it (misses encoded ``chunk`` at a time). A network without per-view features turns the cache off."""
        features = None
        if self.cache is not None:
            keys = [key for p in pairs for key in (p.query.key, p.reference.key)]
            images = [image for p in pairs for image in (p.query.tensor, p.reference.tensor)]
            try:
                per_image = self.encode(keys, images, self.cache, chunk)
            except EncoderViewsError:
                warnings.warn("net.encode() does not return reference*/query* keys; feature cache disabled",
                              stacklevel=3)
                self.cache = None
            else:
                features = stack_views(per_image[1::2], per_image[0::2])
        return self.forward(torch.stack([p.query.tensor for p in pairs]),
                            torch.stack([p.reference.tensor for p in pairs]), pairs[0].prompt.kind,
                            torch.stack([p.prompt.tensor for p in pairs]), features)

    def decode(self, outputs: NetOutputs, i: int, reference_size: tuple[int, int]) -> PairAnswer:
        return decode_answer(outputs, i, self.image_size, reference_size, self.mask_threshold)

    def answer(self, pair: PreparedPair) -> PairAnswer:
        """The whole path for one prepared pair."""
        return self.decode(self.run([pair]), 0, pair.reference.size)
