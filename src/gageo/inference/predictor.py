"""Run a trained GAGeo network on the user's own image pairs and express the answer in their pixels.

``Predictor`` wraps a network (from ``gageo.weights.load_network``) that works at its native square
resolution S. For each ``PairRequest`` it resizes both images to S x S (OpenCV bilinear, as the official
evaluator), scales the prompt from original query pixels to S (x by S/W, y by S/H; a mask prompt by
nearest neighbour), runs one forward, and maps the outputs back to **original reference pixels**: the box of
the best-scoring object query (xyxy and xywh, clipped to the image), the mask (its logits upsampled
bilinearly to the reference size, then prob > 0.5 as the evaluator) as COCO RLE and PNG, the objectness
score, the camera position (normalised x * W, y * H) and yaw / pitch / roll in degrees. Each result is a
JSON-ready dict; an overlay PNG (query with prompt | reference with box, mask, camera and heading | position
heatmap) is written next to it.

``predict_pair(query, reference, point=...)`` takes one pair as files, NumPy arrays or PIL images and returns
a typed ``Prediction`` (its ``record`` is the JSON dict ``predict`` gives).

Frozen-encoder work is done once per distinct image: features come from ``GAGeo.encode`` and are cached by
file (path, size, mtime) or, for an in-memory image, by its pixels, so many queries against one satellite
tile encode the tile once. This relies on
the encoder treating every image of its batch independently (true of the DINOv2 ViT) and on ``encode``
returning per-view keys prefixed ``reference`` / ``query`` (contracts §2); if a network's ``encode`` says
otherwise the cache switches itself off and each batch is encoded as a whole.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.box_ops import box_iou_px
from gageo.data.transforms import image_to_tensor, resize_rgb
from gageo.inference.errors import PredictInputError
from gageo.inference.prediction import Prediction, encode_rle, heading_from_rotation
from gageo.inference.requests import (
    ImageSource,
    PairRequest,
    describe,
    make_request,
    read_image,
    read_mask,
    validate_request,
)
from gageo.models.io import NetOutputs, net_inputs
from gageo.postprocess import box_to_image_xyxy, select_best
from gageo.utils.precision import (
    cast_for_inference,
    check_inference_precision,
    inference_autocast,
    outputs_to_float32,
)
from gageo.viz.overlay import result_panel, save_png

__all__ = ["Predictor"]


@dataclass
class _Prepared:
    request: PairRequest
    query_rgb: np.ndarray  # original pixels
    reference_rgb: np.ndarray
    query: Tensor  # [3,S,S]
    reference: Tensor
    prompt: Tensor  # [2] point, [4] box or [1,S,S] mask, in S-pixels
    prompt_original: Any  # point / box tuple or bool mask in original query pixels


class Predictor:
    """Predict box, mask, camera position and rotation for pairs given in original pixels.

    Args:
        net: a GAGeo network (``forward`` / ``encode`` as in contracts §2) in eval mode.
        image_size: its resolution S (default ``net.image_size``).
        device: where to run (default: the network's device).
        batch_size: pairs per forward (consecutive pairs with the same prompt type share a batch).
        cache_features: reuse encoder features per image file.
        cache_size: most images kept in the feature cache (least recently used dropped first).
        mask_threshold: logit threshold of the mask (0 = probability 0.5, the evaluator's rule).
        overlay_height: height in pixels of the overlay panels.
        precision: ``fp32`` or ``bf16`` (bf16 autocast; the network's Linear / Conv weights are stored in bf16
            once, in place, see ``gageo.utils.precision``); outputs are float32 either way.
    """

    def __init__(self, net: nn.Module, image_size: int | None = None, device: str | torch.device | None = None,
                 batch_size: int = 4, cache_features: bool = True, cache_size: int = 256,
                 mask_threshold: float = 0.0, overlay_height: int = 384, precision: str = "fp32") -> None:
        self.device = torch.device(device) if device is not None else next(net.parameters()).device
        self.precision = check_inference_precision(precision, self.device.type)
        self.net = cast_for_inference(net.to(self.device).eval(), self.precision)
        self.image_size = int(image_size or net.image_size)
        self.batch_size = max(1, int(batch_size))
        self.cache_features = bool(cache_features)
        self.cache_size = max(1, int(cache_size))
        self.mask_threshold = float(mask_threshold)
        self.overlay_height = int(overlay_height)
        self._cache: OrderedDict[tuple, dict[str, Tensor]] = OrderedDict()
        self.encoded_images = 0  # images that went through the encoder (cache misses); for tests / logs
        self.checkpoint: str | None = None

    @classmethod
    def from_checkpoint(cls, ckpt_path: str | Path, net_overrides: dict | None = None, device: str = "cpu",
                        allow_pickle: bool = False, **kwargs: Any) -> Predictor:
        """Load any supported checkpoint (see ``gageo.inference.network``) and wrap it."""
        from gageo.inference.network import load_network, resolve_device

        loaded = load_network(ckpt_path, net_overrides, device=device, allow_pickle=allow_pickle)
        predictor = cls(loaded.net, loaded.image_size, resolve_device(device), **kwargs)
        predictor.checkpoint = str(loaded.source)
        return predictor

    # ------------------------------------------------------------------ preparation
    def _prepare(self, req: PairRequest) -> _Prepared:
        if req.query_size is None:
            validate_request(req)
        s = self.image_size
        query = read_image(req.query, req.where, "query")
        reference = read_image(req.reference, req.where, "reference")
        h, w = query.shape[:2]
        sx, sy = s / w, s / h
        if req.prompt_type == "point":
            x, y = req.point  # type: ignore[misc]
            prompt = torch.tensor([x * sx, y * sy], dtype=torch.float32)
            original: Any = req.point
        elif req.prompt_type == "box":
            x, y, bw, bh = req.box  # type: ignore[misc]
            prompt = torch.tensor([x * sx, y * sy, bw * sx, bh * sy], dtype=torch.float32)
            original = req.box
        else:
            original = read_mask(req.mask, (w, h), req.where)  # type: ignore[arg-type]
            small = cv2.resize(original.astype(np.uint8), (s, s), interpolation=cv2.INTER_NEAREST)
            prompt = torch.from_numpy(small.astype(np.float32))[None]
        return _Prepared(req, query, reference, image_to_tensor(resize_rgb(query, s, "cv2")),
                         image_to_tensor(resize_rgb(reference, s, "cv2")), prompt, original)

    # ------------------------------------------------------------------ encoder features
    @staticmethod
    def _cache_key(source: ImageSource) -> tuple:
        if isinstance(source, np.ndarray):  # in memory: by content (the same pixels share their features)
            return ("array", source.shape, hashlib.blake2b(source.tobytes(), digest_size=16).hexdigest())
        p = source.resolve()
        st = p.stat()
        return (str(p), st.st_size, st.st_mtime_ns)

    def _split_views(self, feats: dict[str, Tensor]) -> tuple[list[str], list[str]] | None:
        ref = sorted(k.removeprefix("reference") for k in feats if k.startswith("reference"))
        qry = sorted(k.removeprefix("query") for k in feats if k.startswith("query"))
        if ref != qry or len(ref) + len(qry) != len(feats) or not ref:
            return None
        return ref, qry

    def _encode_images(self, images: Tensor) -> list[dict[str, Tensor]] | None:
        """Per-image encoder features (suffix -> tensor) using ``net.encode`` on both view slots."""
        n = images.shape[0]
        half = (n + 1) // 2
        ref, qry = images[:half], images[half:]
        if qry.shape[0] < half:  # odd count: the query slot gets one image twice
            qry = torch.cat([qry, images[:1]])
        with inference_autocast(self.precision, self.device.type):
            feats = self.net.encode(qry.to(self.device), ref.to(self.device))
        views = self._split_views(feats)
        if views is None:
            return None
        suffixes = views[0]
        # clones, so that a cached image does not keep its whole encoder batch alive
        out = [{s: feats["reference" + s][i].clone() for s in suffixes} for i in range(half)]
        out += [{s: feats["query" + s][j].clone() for s in suffixes} for j in range(n - half)]
        return out

    def _features(self, items: Sequence[_Prepared]) -> dict[str, Tensor] | None:
        if not self.cache_features:
            return None
        wanted: dict[tuple, Tensor] = {}
        for it in items:
            for path, image in ((it.request.query, it.query), (it.request.reference, it.reference)):
                key = self._cache_key(path)
                if key in self._cache:
                    self._cache.move_to_end(key)
                else:
                    wanted.setdefault(key, image)
        keys = list(wanted)
        step = 2 * self.batch_size
        for start in range(0, len(keys), step):
            chunk = keys[start : start + step]
            per_image = self._encode_images(torch.stack([wanted[k] for k in chunk]))
            if per_image is None:
                warnings.warn("net.encode() does not return reference*/query* keys; feature cache disabled",
                              stacklevel=2)
                self.cache_features = False
                return None
            self.encoded_images += len(chunk)
            for key, feats in zip(chunk, per_image, strict=True):
                self._cache[key] = feats
        needed = {self._cache_key(it.request.query) for it in items} | {self._cache_key(it.request.reference) for it in items}
        while len(self._cache) > max(self.cache_size, len(needed)):
            self._cache.popitem(last=False)
        suffixes = list(self._cache[self._cache_key(items[0].request.query)])
        return {
            **{"reference" + s: torch.stack([self._cache[self._cache_key(it.request.reference)][s] for it in items])
               for s in suffixes},
            **{"query" + s: torch.stack([self._cache[self._cache_key(it.request.query)][s] for it in items])
               for s in suffixes},
        }

    # ------------------------------------------------------------------ forward + decoding
    @torch.inference_mode()
    def _run(self, items: Sequence[_Prepared]) -> dict[str, Tensor]:
        kind = items[0].request.prompt_type
        features = self._features(items)
        inputs = net_inputs(torch.stack([it.query for it in items]).to(self.device),
                            torch.stack([it.reference for it in items]).to(self.device), kind,
                            torch.stack([it.prompt for it in items]).to(self.device), encoder_features=features)
        if features is None:
            self.encoded_images += 2 * len(items)
        with inference_autocast(self.precision, self.device.type):
            return outputs_to_float32(self.net(inputs, return_aux=False))

    def _decode(self, it: _Prepared, out: NetOutputs, i: int) -> tuple[dict[str, Any], dict[str, Any]]:
        req = it.request
        hr, wr = it.reference_rgb.shape[:2]
        hq, wq = it.query_rgb.shape[:2]
        s = self.image_size
        best = select_best({key: out[key][i : i + 1] for key in ("pred_boxes", "bbox_scores", "mask_logits")})
        k = int(best.index[0])
        cx, cy, bw, bh = (float(v) for v in best.box_cxcywh[0].float())
        x1, y1, x2, y2 = box_to_image_xyxy((cx, cy, bw, bh), wr, hr)
        logits = F.interpolate(best.mask_logits[None, :1].float(), size=(hr, wr), mode="bilinear",
                               align_corners=False)[0, 0]
        mask = (logits > self.mask_threshold).cpu().numpy()
        px, py = (float(v) for v in out["position"][i].float())
        rotation = out["rotation_matrix"][i].float().cpu().numpy()
        heading = heading_from_rotation(rotation) * np.array([wr / s, hr / s])  # S-pixels -> original pixels
        if req.prompt_type == "mask":
            prompt_json: Any = describe(req.mask)
            prompt_model: Any = None
        else:
            prompt_json = [float(v) for v in it.prompt_original]
            prompt_model = [round(float(v), 4) for v in it.prompt]
        iou = out.get("iou_pred")
        result = {
            "id": req.id,
            "query": describe(req.query),
            "reference": describe(req.reference),
            "query_size": [wq, hq],
            "reference_size": [wr, hr],
            "model_image_size": s,
            "prompt": {"type": req.prompt_type, req.prompt_type: prompt_json, "model_pixels": prompt_model},
            "box_xyxy": [float(x1), float(y1), float(x2), float(y2)],
            "box_xywh": [float(x1), float(y1), float(x2 - x1), float(y2 - y1)],
            "box_cxcywh_normalized": [cx, cy, bw, bh],
            "score": float(best.score[0].float()),
            "iou_pred": None if iou is None else float(iou[i, k]),
            "object_query": k,
            "mask_rle": encode_rle(mask),
            "mask_area": int(mask.sum()),
            "camera_position": [px * wr, py * hr],
            "camera_position_normalized": [px, py],
            "yaw_deg": math.degrees(float(out["yaw"][i])),
            "pitch_deg": math.degrees(float(out["pitch"][i])),
            "roll_deg": math.degrees(float(out["roll"][i])),
            "rotation_matrix": rotation.astype(float).round(6).tolist(),
            "checkpoint": self.checkpoint,
        }
        drawing = {"mask": mask, "heading_xy": heading, "heatmap": out["heatmap"][i].float().cpu().numpy()}
        if req.gt_box is not None or req.gt_camera is not None:
            truth: dict[str, Any] = {}
            if req.gt_box is not None:
                gx, gy, gw, gh = req.gt_box
                truth["box_xyxy"] = [gx, gy, gx + gw, gy + gh]
                result["box_iou"] = float(box_iou_px(np.array(result["box_xyxy"]), np.array(truth["box_xyxy"]))[0])
            if req.gt_camera is not None:
                truth["camera_position"] = list(req.gt_camera)
                result["camera_error_px"] = math.dist(result["camera_position"], req.gt_camera)
            result["ground_truth"] = truth
        return result, drawing

    def overlay(self, it: _Prepared, result: dict[str, Any], drawing: dict[str, Any]) -> np.ndarray:
        """The overlay image of one result (see ``gageo.viz.overlay.result_panel``)."""
        prediction = {"box_xyxy": result["box_xyxy"], "mask": drawing["mask"], "camera_xy": result["camera_position"],
                      "heading_xy": drawing["heading_xy"], "heatmap": drawing["heatmap"], "score": result["score"]}
        caption = (f"{result['id']}  score {result['score']:.2f}  camera ({result['camera_position'][0]:.0f}, "
                   f"{result['camera_position'][1]:.0f}) px  yaw {result['yaw_deg']:.1f}  pitch "
                   f"{result['pitch_deg']:.1f}  roll {result['roll_deg']:.1f} deg")
        truth = result.get("ground_truth")
        if truth:
            truth = {"box_xyxy": truth.get("box_xyxy"), "camera_xy": truth.get("camera_position")}
            if "box_iou" in result:
                caption += f"  IoU {result['box_iou']:.2f}"
        return result_panel(it.query_rgb, it.reference_rgb, it.request.prompt_type, it.prompt_original, prediction,
                            ground_truth=truth, height=self.overlay_height, caption=caption)

    # ------------------------------------------------------------------ public API
    def _chunks(self, entries: Sequence[tuple[PairRequest, str | None]]
                ) -> Iterator[list[tuple[PairRequest, str | None]]]:
        # consecutive valid requests of one prompt type share a chunk; a failed one is a chunk of its own
        chunk: list[tuple[PairRequest, str | None]] = []
        for req, error in entries:
            if chunk and (error is not None or chunk[0][1] is not None or len(chunk) == self.batch_size
                          or req.prompt_type != chunk[0][0].prompt_type):
                yield chunk
                chunk = []
            chunk.append((req, error))
        if chunk:
            yield chunk

    @staticmethod
    def _error_result(req: PairRequest, error: str) -> dict[str, Any]:
        return {"id": req.id, "query": describe(req.query), "reference": describe(req.reference),
                "prompt": {"type": req.prompt_type}, "error": error}

    def _finish(self, it: _Prepared, out: dict[str, Tensor], i: int, out_dir: Path | None, write_overlays: bool,
                write_masks: bool) -> dict[str, Any]:
        result, drawing = self._decode(it, out, i)
        result["mask_png"] = result["overlay_png"] = None
        if out_dir is not None and write_masks:
            path = out_dir / f"{it.request.id}_mask.png"
            save_png(path, np.repeat((drawing["mask"][..., None] * 255).astype(np.uint8), 3, axis=2))
            result["mask_png"] = str(path)
        if out_dir is not None and write_overlays:
            path = out_dir / f"{it.request.id}_overlay.png"
            save_png(path, self.overlay(it, result, drawing))
            result["overlay_png"] = str(path)
        return result

    def iter_predict(self, requests: Sequence[PairRequest], output_dir: str | Path | None = None,
                     write_overlays: bool = True, write_masks: bool = True, progress: bool = False,
                     skip_errors: bool = False) -> Iterator[dict[str, Any]]:
        """Yield one result dict per request, in order; write ``<id>_overlay.png`` / ``<id>_mask.png``
        into ``output_dir`` when given. Every request is validated before the first forward: a bad one
        raises ``PredictInputError`` naming it, or, with ``skip_errors``, yields ``{"id", ..., "error"}``
        in its place and the others go on."""
        entries: list[tuple[PairRequest, str | None]] = []
        for req in requests:
            try:
                entries.append((validate_request(req), None))
            except PredictInputError as err:
                if not skip_errors:
                    raise
                entries.append((req, str(err)))
        out_dir = Path(output_dir) if output_dir is not None else None
        bar = _progress(len(entries)) if progress else None
        try:
            for chunk in self._chunks(entries):
                slots: list[_Prepared | str] = []
                for req, error in chunk:
                    if error is None:
                        try:
                            slots.append(self._prepare(req))
                        except PredictInputError as err:  # e.g. a header that decodes but pixels that do not
                            if not skip_errors:
                                raise
                            slots.append(str(err))
                    else:
                        slots.append(error)
                items = [x for x in slots if not isinstance(x, str)]
                out = self._run(items) if items else {}
                done = 0
                for (req, _), slot in zip(chunk, slots, strict=True):
                    if isinstance(slot, str):
                        yield self._error_result(req, slot)
                    else:
                        yield self._finish(slot, out, done, out_dir, write_overlays, write_masks)
                        done += 1
                if bar is not None:
                    bar[0].advance(bar[1], len(chunk))
        finally:
            if bar is not None:
                bar[0].stop()

    def predict_pair(self, query: Any, reference: Any, *, point: Any = None, box: Any = None, mask: Any = None,
                     id: str | None = None, overlay: bool = False, gt_box: Any = None, gt_camera: Any = None,
                     where: str = "request") -> Prediction:
        """Predict one pair given as files, NumPy arrays (uint8 RGB) or PIL images, with one prompt in
        original query pixels: ``point=(x, y)``, ``box=(x, y, w, h)`` or ``mask`` (a PNG or a [H, W] array).
        ``gt_box`` (x, y, w, h) / ``gt_camera`` (x, y) in reference pixels add the box IoU / camera error to
        the record; ``where`` names the pair in error messages."""
        req = validate_request(make_request(query, reference, point=point, box=box, mask=mask, id=id, where=where,
                                            gt_box=gt_box, gt_camera=gt_camera))
        it = self._prepare(req)
        with torch.inference_mode():
            out = self._run([it])
        record, drawing = self._decode(it, out, 0)
        return Prediction(
            box_xyxy=tuple(record["box_xyxy"]), score=record["score"], mask=drawing["mask"],
            camera_position=tuple(record["camera_position"]), yaw_deg=record["yaw_deg"],
            pitch_deg=record["pitch_deg"], roll_deg=record["roll_deg"],
            rotation_matrix=np.asarray(record["rotation_matrix"]), heading_xy=drawing["heading_xy"],
            heatmap=drawing["heatmap"], object_query=record["object_query"], record=record,
            overlay=self.overlay(it, record, drawing) if overlay else None)

    def predict(self, requests: Iterable[PairRequest], output_dir: str | Path | None = None,
                jsonl_path: str | Path | None = None, **kwargs: Any) -> list[dict[str, Any]]:
        """All results as a list; with ``jsonl_path`` each is also appended as one JSON line as it comes."""
        results = []
        fh = None
        if jsonl_path is not None:
            Path(jsonl_path).parent.mkdir(parents=True, exist_ok=True)
            fh = open(jsonl_path, "w")
        try:
            for result in self.iter_predict(list(requests), output_dir, **kwargs):
                results.append(result)
                if fh is not None:
                    fh.write(json.dumps(result) + "\n")
                    fh.flush()
        finally:
            if fh is not None:
                fh.close()
        return results


def _progress(total: int):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(TextColumn("[bold]predict"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TextColumn("eta"), TimeRemainingColumn())
    bar.start()
    return bar, bar.add_task("pairs", total=total)
