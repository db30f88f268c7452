"""The job behind ``src/predict.py``: turn the composed ``predict`` config into requests, run, write files.

``run_predict(cfg) -> list[dict]`` loads the checkpoint, predicts either the single pair given by
``query`` / ``reference`` / ``prompt.*`` (writing ``result.json``) or every pair of ``pairs`` (writing
``results.jsonl``), plus overlay and mask PNGs, into ``cfg.output_dir``, and prints a short summary. With
``precision=auto`` the choice (``gageo.inference.runtime_choice``) is printed in one line and written to
``runtime_choice.json`` beside the results.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from gageo.inference.errors import PredictInputError
from gageo.inference.predictor import Predictor
from gageo.inference.requests import make_request, read_pair_list
from gageo.inference.runtime_choice import check_precision_choice

__all__ = ["run_predict", "requests_from_config"]


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def requests_from_config(cfg: DictConfig) -> tuple[list, bool]:
    """(requests, batch_mode) from ``pairs`` or from ``query`` / ``reference`` / ``prompt``."""
    prompt = cfg.get("prompt") or {}
    single_given = any(cfg.get(k) for k in ("query", "reference")) or any(prompt.get(k) is not None for k in prompt)
    if cfg.get("pairs"):
        if single_given:
            raise PredictInputError("give either pairs=FILE or query= / reference= / prompt.*, not both")
        return read_pair_list(cfg.pairs), True
    if not single_given:
        raise PredictInputError("nothing to predict: give query=IMG reference=IMG prompt.point=[x,y] "
                                "(or prompt.box=[x,y,w,h] / prompt.mask=PNG), or pairs=FILE.json|csv")
    req = make_request(cfg.get("query"), cfg.get("reference"), _plain(prompt.get("point")), _plain(prompt.get("box")),
                       prompt.get("mask"), id=cfg.get("id"), where="command line")
    return [req], False


def run_predict(cfg: DictConfig) -> list[dict[str, Any]]:
    check_precision_choice(str(cfg.get("precision", "fp32")))  # option and input errors before the slow load
    requests, batch_mode = requests_from_config(cfg)
    if OmegaConf.is_missing(cfg, "ckpt_path") or not cfg.ckpt_path:
        raise PredictInputError("ckpt_path=... is required: a gageo .ckpt or run folder, a converted folder, or an "
                                "official GAGeo checkpoint")
    predictor = Predictor.from_checkpoint(
        cfg.ckpt_path, dict(_plain(cfg.get("net")) or {}), device=str(cfg.get("device", "cpu")),
        allow_pickle=bool(cfg.get("allow_pickle", False)), batch_size=int(cfg.get("batch_size", 4)),
        cache_features=bool(cfg.get("cache_features", True)), cache_size=int(cfg.get("cache_size", 256)),
        mask_threshold=float(cfg.get("mask_threshold", 0.0)), overlay_height=int(cfg.get("overlay_height", 384)),
        precision=str(cfg.get("precision", "fp32")),
        runtime_auto_recalibrate=bool(cfg.get("runtime_auto_recalibrate", False)),
        runtime_auto_cache=cfg.get("runtime_auto_cache") or None,
    )
    out_dir = Path(str(cfg.output_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    if predictor.runtime_choice is not None:
        print(predictor.runtime_choice.summary())
        (out_dir / "runtime_choice.json").write_text(json.dumps(predictor.runtime_choice.to_json(), indent=1) + "\n")
    options = dict(write_overlays=bool(cfg.get("overlay", True)), write_masks=bool(cfg.get("save_mask_png", True)),
                   progress=bool(cfg.get("progress", True)) and batch_mode,
                   skip_errors=bool(cfg.get("skip_errors", False)) and batch_mode)
    if batch_mode:
        results = predictor.predict(requests, out_dir, jsonl_path=out_dir / "results.jsonl", **options)
        failed = [r for r in results if "error" in r]
        print(f"{len(results)} pairs -> {out_dir / 'results.jsonl'} "
              f"({predictor.encoded_images} images encoded for {2 * (len(results) - len(failed))} views)")
        for r in failed:
            print(f"skipped {r['id']}: {r['error']}")
    else:
        results = predictor.predict(requests, out_dir, **options)
        (out_dir / "result.json").write_text(json.dumps(results[0], indent=1) + "\n")
        r = results[0]
        print(f"box xyxy {[round(v, 1) for v in r['box_xyxy']]} score {r['score']:.3f}  camera "
              f"{[round(v, 1) for v in r['camera_position']]} px  yaw/pitch/roll {r['yaw_deg']:.1f} / "
              f"{r['pitch_deg']:.1f} / {r['roll_deg']:.1f} deg")
        print(f"-> {out_dir / 'result.json'}" + (f", {r['overlay_png']}" if r["overlay_png"] else ""))
    return results
