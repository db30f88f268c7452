"""Run a trained GAGeo network on the user's own image pairs and express the answer in their pixels.

``Predictor`` wraps a network (from ``gageo.weights.load_network``) that works at its native square
resolution S and runs it through ``gageo.inference.pipeline`` (the one inference path: images resized to
S x S, the prompt scaled from original query pixels to S, encoder features cached per image, the best object
query decoded into original reference pixels). Around it the Predictor adds what a user of pair lists needs:
every request checked before the first forward (or, with ``skip_errors``, an error record in its place),
consecutive pairs of one prompt type batched, and each answer written as a JSON-ready dict (box xyxy and
xywh, mask as COCO RLE and PNG, objectness score, camera position, yaw / pitch / roll in degrees, the box IoU
and camera error against optional ground truth) with an overlay PNG (query with prompt | reference with box,
mask, camera and heading | position heatmap) next to it.

``predict_pair(query, reference, point=...)`` takes one pair as files, NumPy arrays or PIL images and returns
a typed ``Prediction`` (its ``record`` is the JSON dict ``predict`` gives).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gageo.box_ops import box_iou_px
from gageo.inference.errors import PredictInputError
from gageo.inference.pipeline import InferencePipeline, PreparedPair
from gageo.inference.prediction import Prediction, encode_rle
from gageo.inference.requests import PairRequest, describe, make_request, validate_request
from gageo.inference.runtime_choice import RuntimeChoice, check_precision_choice, choose_runtime
from gageo.models.io import NetOutputs
from gageo.utils.precision import cast_for_inference, check_inference_precision
from gageo.viz.overlay import result_panel, save_png

__all__ = ["Predictor"]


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
        precision: ``fp32``, ``bf16`` (bf16 autocast; the network's Linear / Conv weights are stored in bf16
            once, in place, see ``gageo.utils.precision``) or ``auto`` (the fastest of those within the
            accuracy bounds on this machine, ``gageo.inference.runtime_choice``; ``runtime_choice`` then says
            what was picked and why); outputs are float32 either way.
        runtime_auto_recalibrate: with ``auto``, calibrate again even when the cache has this machine's choice.
        runtime_auto_cache: with ``auto``, the JSON file of cached choices (default: the user cache,
            ``runtime_choice.default_cache_file()``).
    """

    def __init__(self, net: nn.Module, image_size: int | None = None, device: str | torch.device | None = None,
                 batch_size: int = 4, cache_features: bool = True, cache_size: int = 256,
                 mask_threshold: float = 0.0, overlay_height: int = 384, precision: str = "fp32",
                 runtime_auto_recalibrate: bool = False, runtime_auto_cache: str | Path | None = None) -> None:
        device = torch.device(device) if device is not None else next(net.parameters()).device
        check_precision_choice(precision)
        image_size = int(image_size or net.image_size)
        net = net.to(device).eval()
        # what precision=auto picked (None for an explicit precision)
        self.runtime_choice: RuntimeChoice | None = None
        if precision == "auto":
            self.runtime_choice = choose_runtime(net, image_size, device, cache_file=runtime_auto_cache,
                                                 recalibrate=bool(runtime_auto_recalibrate))
            precision = self.runtime_choice.runtime
        precision = check_inference_precision(precision, device.type)
        self.pipeline = InferencePipeline(cast_for_inference(net, precision), image_size, device, precision,
                                          mask_threshold,
                                          max(1, int(cache_size)) if cache_features else None)
        self.batch_size = max(1, int(batch_size))
        self.overlay_height = int(overlay_height)
        self.checkpoint: str | None = None

    @classmethod
    def from_checkpoint(cls, ckpt_path: str | Path, net_overrides: dict | None = None, device: str = "cpu",
                        allow_pickle: bool = False, **kwargs: Any) -> Predictor:
        """Load any supported checkpoint (see ``gageo.inference.network``) and wrap it; the network is built
        without the deep-supervision parts, which inference never runs (``load_network(inference_only=True)``)."""
        from gageo.inference.network import load_network, resolve_device

        loaded = load_network(ckpt_path, net_overrides, device=device, allow_pickle=allow_pickle,
                              inference_only=True)
        predictor = cls(loaded.net, loaded.image_size, resolve_device(device), **kwargs)
        predictor.checkpoint = str(loaded.source)
        return predictor

    # ------------------------------------------------------------------ the pipeline's settings
    @property
    def net(self) -> nn.Module:
        return self.pipeline.net

    @property
    def precision(self) -> str:
        """The precision the network runs in (with ``auto``: the one it picked)."""
        return self.pipeline.precision

    @property
    def image_size(self) -> int:
        return self.pipeline.image_size

    @property
    def device(self) -> torch.device:
        return self.pipeline.device

    @property
    def cache_features(self) -> bool:
        """Whether encoder features are cached per image (off when asked, or for a network without per-view
        features)."""
        return self.pipeline.cache is not None

    @property
    def _cache(self) -> Mapping[tuple, dict[str, Tensor]]:
        return {} if self.pipeline.cache is None else self.pipeline.cache.entries

    @property
    def encoded_images(self) -> int:
        """Images that went through the encoder (cache misses); for tests / logs."""
        return self.pipeline.encoded_images

    # ------------------------------------------------------------------ the pipeline's steps, and the record
    def _prepare(self, req: PairRequest) -> PreparedPair:
        return self.pipeline.prepare(req)

    def _run(self, items: Sequence[PreparedPair]) -> NetOutputs:
        return self.pipeline.run(items, chunk=2 * self.batch_size)

    def _decode(self, it: PreparedPair, out: NetOutputs, i: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """Row ``i`` of ``out`` as the pipeline's answer in the user's terms: the JSON record, and what the overlay
        draws beside it (mask, heading, heatmap)."""
        req = it.request
        answer = self.pipeline.decode(out, i, it.reference.size)
        x1, y1, x2, y2 = answer.box_xyxy
        if req.prompt_type == "mask":
            prompt_json: Any = describe(req.mask)
            prompt_model: Any = None
        else:
            prompt_json = [float(v) for v in it.prompt.original]
            prompt_model = [round(float(v), 4) for v in it.prompt.tensor]
        result = {
            "id": req.id,
            "query": describe(req.query),
            "reference": describe(req.reference),
            "query_size": list(it.query.size),
            "reference_size": list(it.reference.size),
            "model_image_size": self.image_size,
            "precision": self.precision,
            "prompt": {"type": req.prompt_type, req.prompt_type: prompt_json, "model_pixels": prompt_model},
            "box_xyxy": [float(x1), float(y1), float(x2), float(y2)],
            "box_xywh": [float(x1), float(y1), float(x2 - x1), float(y2 - y1)],
            "box_cxcywh_normalized": list(answer.box_cxcywh),
            "score": answer.score,
            "iou_pred": answer.iou_pred,
            "object_query": answer.object_query,
            "mask_rle": encode_rle(answer.mask),
            "mask_area": int(answer.mask.sum()),
            "camera_position": list(answer.camera_position),
            "camera_position_normalized": list(answer.camera_position_normalized),
            "yaw_deg": answer.yaw_deg,
            "pitch_deg": answer.pitch_deg,
            "roll_deg": answer.roll_deg,
            "rotation_matrix": answer.rotation_matrix.astype(float).round(6).tolist(),
            "checkpoint": self.checkpoint,
        }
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
        return result, {"mask": answer.mask, "heading_xy": answer.heading_xy, "heatmap": answer.heatmap}

    def overlay(self, it: PreparedPair, result: dict[str, Any], drawing: dict[str, Any]) -> np.ndarray:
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
        return result_panel(it.query.pixels, it.reference.pixels, it.request.prompt_type, it.prompt.original, prediction,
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

    def _finish(self, it: PreparedPair, out: NetOutputs, i: int, out_dir: Path | None, write_overlays: bool,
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
                slots: list[PreparedPair | str] = []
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
        record, drawing = self._decode(it, self._run([it]), 0)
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
