"""The job behind ``src/search.py``: turn the composed ``search`` config into an area search and write files.

``run_search(cfg)`` validates the inputs before the (slow) checkpoint load, then runs one of three modes:
a single query (``query`` + ``area`` + ``prompt.*``; writes ``result.geojson``, ``result.json`` and
``result_overview.png``), a batch (``queries=LIST`` + ``area``; ``Trainer.predict`` with ``trainer.*``,
writes ``results.jsonl`` and per query ``<id>.geojson`` / ``<id>.json`` / ``<id>_overview.png``; both
write ``search.log``: the settings, the windows and seconds of each stage), or the evaluation (``mode=eval``
with the ``search_eval`` block, both set by ``+experiment=search_eval``; ``gageo.search.evaluate``; there
``ckpt_path`` may list several checkpoints, e.g. seeds).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from gageo.inference.errors import PredictInputError

__all__ = ["run_search", "settings_from_config"]


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def settings_from_config(cfg: DictConfig, precision: str | None = None):
    from dataclasses import fields

    from gageo.search.settings import SearchSettings

    s = dict(_plain(cfg.search))
    known = [f.name for f in fields(SearchSettings) if f.name != "precision"]
    unknown = sorted(set(s) - set(known))
    if unknown:
        raise PredictInputError(f"search.{unknown[0]}: not a search setting (known: {', '.join(known)})")
    s["precision"] = precision or str(cfg.precision)
    if s.get("model_gsd_m") is None:
        s.pop("model_gsd_m")
    return SearchSettings(**s)  # checks every value, naming the key (SearchSettings.__post_init__)


def _prior(cfg: DictConfig, area: Any):
    from gageo.search.query import Prior

    p = cfg.get("prior") or {}
    radius = p.get("radius_m")
    given = {k: p.get(k) for k in ("x", "y", "lon", "lat") if p.get(k) is not None}
    if radius is None and not given:
        return None
    if radius is None or not ({"x", "y"} <= set(given) or {"lon", "lat"} <= set(given)):
        raise PredictInputError("prior: give prior.radius_m with prior.x / prior.y (map CRS) or prior.lon / "
                                f"prior.lat (WGS84); got radius_m={radius} and {given}")
    if "x" in given:
        return Prior(float(given["x"]), float(given["y"]), float(radius))
    return Prior.from_lonlat(float(given["lon"]), float(given["lat"]), float(radius), area.crs)


def _trainer(cfg: DictConfig):
    import lightning as L

    options = dict(_plain(cfg.get("trainer")) or {})
    options.setdefault("enable_progress_bar", bool(cfg.get("progress", True)))
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_model_summary=False, **options)
    from gageo.utils.launch_env import check_single_process_rank

    check_single_process_rank(trainer.world_size)  # a stale RANK=1 would silently write no results
    return trainer


def run_search(cfg: DictConfig) -> Any:
    from gageo.inference.predictor import Predictor
    from gageo.search.output import search_log_lines, summary_lines, write_result
    from gageo.search.raster import open_area
    from gageo.search.searcher import AreaSearcher

    if cfg.get("num_threads"):
        import torch

        torch.set_num_threads(int(cfg.num_threads))
    mode = str(cfg.get("mode", "search"))
    if mode not in ("search", "eval"):
        raise PredictInputError(f"mode={mode!r}: expected search or eval")
    prompt = cfg.get("prompt") or {}
    area = None
    if mode == "search":
        if cfg.get("queries") and (cfg.get("query") or any(prompt.get(k) is not None for k in prompt)):
            raise PredictInputError("give either queries=FILE or query= / prompt.*, not both")
        if not cfg.get("queries") and not cfg.get("query"):
            raise PredictInputError("nothing to search: give query=IMG area=RASTER.tif prompt.point=[x,y] (or "
                                    "prompt.box / prompt.mask), or queries=LIST.json|csv area=RASTER.tif")
        if not cfg.get("area"):
            raise PredictInputError("area=RASTER.tif is required: a georeferenced orthophoto (projected CRS)")
        area = open_area(cfg.area, _plain(cfg.get("area_value_range")))  # raster errors before the checkpoint load
    if OmegaConf.is_missing(cfg, "ckpt_path") or not cfg.ckpt_path:
        raise PredictInputError("ckpt_path=... is required: a gageo .ckpt or run folder, a converted folder, or an "
                                "official GAGeo checkpoint")
    ckpts = _plain(cfg.ckpt_path)
    ckpts = [str(c) for c in ckpts] if isinstance(ckpts, list) else [str(ckpts)]
    if len(ckpts) > 1 and mode != "eval":
        raise PredictInputError(f"ckpt_path: a list of {len(ckpts)} checkpoints is for the evaluation "
                                "(+experiment=search_eval, mean and spread over seeds); a search takes one")
    # every setting checked before the (slow) checkpoint load, each error naming its key
    settings_from_config(cfg)
    max_side = cfg.get("overview_max_side", 1600)
    if isinstance(max_side, bool) or not isinstance(max_side, int) or max_side < 1:
        raise PredictInputError(f"overview_max_side={max_side!r}: expected a whole number of pixels >= 1")
    if area is not None:
        _prior(cfg, area)
    def load(path: str) -> Any:
        return Predictor.from_checkpoint(path, dict(_plain(cfg.get("net")) or {}), device=str(cfg.get("device", "cpu")),
                                         allow_pickle=bool(cfg.get("allow_pickle", False)))

    out_dir = Path(str(cfg.output_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    overview = dict(overview=bool(cfg.get("overview", True)), overview_max_side=max_side)

    if mode == "eval":
        from gageo.search.evaluate import run_search_eval

        predictors = [load(c) for c in ckpts]
        return run_search_eval(cfg, lambda precision, seed=0, **over: AreaSearcher(
            predictors[seed], settings_from_config(cfg, precision), **over), out_dir, ckpts)
    searcher = AreaSearcher(load(ckpts[0]), settings_from_config(cfg))
    log_path = out_dir / "search.log"
    if cfg.get("queries"):
        from gageo.search.batch import read_query_list, search_batch

        queries, priors = read_query_list(cfg.queries, searcher.image_size)
        default_prior = _prior(cfg, area)
        priors = [p if p is not None else default_prior for p in priors]
        trainer = _trainer(cfg)
        results = search_batch(searcher, queries, area, priors=priors, trainer=trainer,
                               progress=bool(cfg.get("progress", True)))
        if not trainer.is_global_zero:  # under DDP every rank holds all answers; one writes them
            return results
        log_path.write_text("\n".join(search_log_lines(searcher.settings, results)) + "\n")
        with open(out_dir / "results.jsonl", "w") as fh:
            for res in results:
                record = res.to_json()
                record["files"] = write_result(res, out_dir, **overview)
                fh.write(json.dumps(record) + "\n")
        print("\n".join(summary_lines(results)))
        print(f"{len(results)} queries -> {out_dir / 'results.jsonl'} ({searcher.encoded_windows} windows encoded)")
        return results
    result = searcher.search(cfg.query, area, point=_plain(prompt.get("point")), box=_plain(prompt.get("box")),
                             mask=prompt.get("mask"), prior=_prior(cfg, area), id=cfg.get("id"),
                             where="command line", progress=bool(cfg.get("progress", True)))
    log_path.write_text("\n".join(search_log_lines(searcher.settings, [result])) + "\n")
    files = write_result(result, out_dir, stem="result", **overview)
    print("\n".join(summary_lines([result])))
    print("-> " + ", ".join(files.values()))
    return result
