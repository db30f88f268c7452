"""Area-search evaluation on SynthCity's unseen cities (``python src/search.py ... +experiment=search_eval``).

For each unseen city the whole orthophoto (``geo/<city>.tif``, written into the dataset folder by
``gageo.synthcity.geotiff.ensure_orthophotos`` when missing, so the default laptop data serves as it is) is
searched with each selected ``unseen_test`` query and its prompt (``mono_point`` / ``mono_bbox`` /
``mono_segmentation`` in query pixels, as the records give it), in batch mode through ``Trainer.predict``,
once per precision. Against the record's target footprint and camera (``geo/unseen_test.json``, map
coordinates):

* top-1 / top-5 hit rate: the first candidate / any of the first five has footprint IoU >= ``hit_iou``
  (0.5) with the target's;
* centre distance: metres from the top-1 footprint centroid to the target's (median and mean);
* camera error: metres from the top-1 candidate's camera position to the true one (median; also over
  top-1 hits only, where the window is the right one);
* heading error of the top-1 candidate (degrees, median);
* time: wall seconds of the predict loop per query and per km² of searched raster, per precision (the
  first query of a city also pays for encoding that city's windows; the cache serves the rest).

``max_queries_per_city`` takes that many records per city and setup, evenly spaced over the split (all when
null); the numbers say how many were used. Writes ``search_eval.json`` and ``search_eval.md`` and the
overview PNG of the first ``overviews`` queries (ground truth in green) into the run folder.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["run_search_eval", "select_records"]


def select_records(records: list[dict], n_per_group: int | None, setups: list[str]) -> list[int]:
    """Indices of up to ``n_per_group`` records per (city, setup), evenly spaced, in file order."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(records):
        if r["task_type"] in setups:
            groups.setdefault((r["city"], r["task_type"]), []).append(i)
    chosen = []
    for idx in groups.values():
        if n_per_group is None or n_per_group >= len(idx):
            chosen += idx
        else:
            chosen += [idx[int(k)] for k in np.linspace(0, len(idx) - 1, n_per_group).round()]
    return sorted(set(chosen))


def _prompt(record: dict, kind: str) -> dict[str, Any]:
    if kind == "point":
        return {"point": record["mono_point"]}
    if kind == "box":
        return {"box": record["mono_bbox"]}
    from gageo.data.transforms import decode_rle

    return {"mask": decode_rle(record["mono_segmentation"]).astype(bool)}


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _metrics(rows: list[dict]) -> dict[str, Any]:
    def med(key: str, sel=None) -> float | None:
        v = [r[key] for r in rows if r[key] is not None and (sel is None or sel(r))]
        return float(np.median(v)) if v else None

    def mean(key: str) -> float | None:
        v = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(v)) if v else None

    n = len(rows)
    return {"queries": n, "top1_hit": 100.0 * sum(r["hit1"] for r in rows) / max(n, 1),
            "top5_hit": 100.0 * sum(r["hit5"] for r in rows) / max(n, 1),
            "centre_dist_m_median": med("centre_dist_m"), "centre_dist_m_mean": mean("centre_dist_m"),
            "camera_err_m_median": med("camera_err_m"), "camera_err_m_mean": mean("camera_err_m"),
            "camera_err_m_median_top1_hit": med("camera_err_m", lambda r: r["hit1"]),
            "heading_err_deg_median": med("heading_err_deg"), "top1_iou_mean": mean("iou1")}


def _row(result: Any, target: Any, truth: dict) -> dict[str, Any]:
    from gageo.search.geometry import polygon_iou

    cands = result.candidates
    ious = [polygon_iou(c.footprint, target) for c in cands]
    top = cands[0] if cands else None
    cam = truth["camera_map"]
    return {
        "id": result.query.id, "iou1": ious[0] if ious else 0.0, "hit1": bool(ious and ious[0] >= truth["_hit_iou"]),
        "hit5": any(v >= truth["_hit_iou"] for v in ious[:5]),
        "centre_dist_m": None if top is None else math.dist(top.centre_xy, (target.centroid.x, target.centroid.y)),
        "camera_err_m": None if top is None else math.dist(top.camera_xy, cam),
        "heading_err_deg": None if top is None or top.heading_deg is None
        else _angle_diff(top.heading_deg, truth["heading_deg"]),
        "score1": None if top is None else top.score, "windows": result.windows_searched,
    }


def _table(summary: dict) -> str:
    head = ("| precision | setup | queries | top-1 hit % | top-5 hit % | centre dist m (median / mean) | "
            "camera err m (median / mean) | camera err m, top-1 hits | heading err ° | s / query | s / km² |")
    lines = [head, "|" + "---|" * 11]

    def f(v: Any, d: int = 1) -> str:
        return "–" if v is None else f"{v:.{d}f}"

    for precision, block in summary["precisions"].items():
        for setup, m in block["metrics"].items():
            lines.append(
                f"| {precision} | {setup} | {m['queries']} | {f(m['top1_hit'])} | {f(m['top5_hit'])} | "
                f"{f(m['centre_dist_m_median'])} / {f(m['centre_dist_m_mean'])} | {f(m['camera_err_m_median'])} / "
                f"{f(m['camera_err_m_mean'])} | {f(m['camera_err_m_median_top1_hit'])} | "
                f"{f(m['heading_err_deg_median'])} | {f(block['seconds_per_query'], 3)} | "
                f"{f(block['seconds_per_query_km2'], 2)} |")
    return "\n".join(lines) + "\n"


def run_search_eval(cfg: Any, searcher_factory: Any, out_dir: Path) -> dict[str, Any]:
    """Run the evaluation described in the module docstring; ``searcher_factory(precision)`` gives an
    ``AreaSearcher`` (the CLI's, so that the checkpoint is loaded once)."""
    from shapely.geometry import Polygon

    from gageo.search.batch import default_trainer, search_batch
    from gageo.search.output import write_result
    from gageo.search.raster import open_area
    from gageo.search.searcher import Prior, prepare_query
    from gageo.synthcity.geotiff import ensure_orthophotos
    from gageo.synthcity.manifest import read_manifest

    ev = cfg.search_eval
    root = Path(str(ev.data_root)).expanduser()
    manifest = read_manifest(root)
    if not manifest:
        raise FileNotFoundError(f"eval.data_root={root}: no SynthCity dataset there (synthcity.json missing); "
                                "generate it (python -m gageo.synthcity generate out=...) or point at one")
    records = json.loads((root / "json" / "unseen_test.json").read_text())
    cities = sorted({r["city"] for r in records})
    t0 = time.perf_counter()
    geo = ensure_orthophotos(root, cities)
    geo_seconds = time.perf_counter() - t0
    truths = json.loads((geo / "unseen_test.json").read_text())
    setups = list(ev.setups)
    n = ev.get("max_queries_per_city")
    chosen = select_records(records, None if n is None else int(n), setups)
    summary: dict[str, Any] = {"data_root": str(root), "cities": cities, "prompt": ev.prompt, "setups": setups,
                               "hit_iou": float(ev.hit_iou), "records_available": len(records),
                               "queries": len(chosen), "orthophoto_seconds": round(geo_seconds, 2),
                               "prior_radius_m": ev.get("prior_radius_m"), "prior_error_m": ev.get("prior_error_m"),
                               "torch_threads": torch.get_num_threads(), "precisions": {}}
    overviews_left = int(ev.get("overviews", 0))
    for precision in list(ev.precisions):
        searcher = searcher_factory(precision)
        rng = np.random.default_rng(int(ev.get("seed", 0)))  # the same prior centres in every precision
        rows: list[dict] = []
        wall, km2 = 0.0, 0.0
        for city in cities:
            idx = [i for i in chosen if records[i]["city"] == city]
            if not idx:
                continue
            area = open_area(geo / f"{city}.tif")
            queries, priors, targets = [], [], []
            for i in idx:
                r, truth = records[i], dict(truths[i], _hit_iou=float(ev.hit_iou))
                queries.append(prepare_query(root / "urban" / city / "mono" / r["mono_filename"],
                                             searcher.image_size, id=f"{i:05d}", where=f"unseen_test record {i}",
                                             **_prompt(r, ev.prompt)))
                if ev.get("prior_radius_m"):
                    err = float(ev.get("prior_error_m", 0.0))
                    a = rng.uniform(0, 2 * math.pi)
                    cx, cy = truth["camera_map"]
                    priors.append(Prior(cx + err * math.cos(a), cy + err * math.sin(a), float(ev.prior_radius_m)))
                else:
                    priors.append(None)
                targets.append((Polygon(truth["footprint_map"]), truth))
            t = time.perf_counter()
            results = search_batch(searcher, queries, area, priors=priors, trainer=default_trainer(False), progress=False)
            wall += time.perf_counter() - t
            km2 += sum(area.area_km2 * r.windows_searched / r.windows_total for r in results)
            for res, (target, truth), i in zip(results, targets, idx, strict=True):
                row = _row(res, target, truth)
                row.update(setup=records[i]["task_type"], city=city)
                rows.append(row)
                if overviews_left > 0 and precision == list(ev.precisions)[0]:
                    write_result(res, out_dir / "overviews", truth={"footprint": target, "camera_xy": truth["camera_map"]},
                                 stem=f"{city}_{res.query.id}")
                    overviews_left -= 1
        metrics = {"all": _metrics(rows)}
        for setup in setups:
            metrics[setup] = _metrics([r for r in rows if r["setup"] == setup])
        summary["precisions"][precision] = {
            "metrics": metrics, "seconds": round(wall, 3), "seconds_per_query": wall / max(len(rows), 1),
            "searched_km2_per_query": km2 / max(len(rows), 1),
            "seconds_per_query_km2": wall / km2 if km2 else None,
            "encoded_windows": searcher.encoded_windows, "rows": rows}
    (out_dir / "search_eval.json").write_text(json.dumps(summary, indent=1) + "\n")
    table = _table(summary)
    (out_dir / "search_eval.md").write_text(
        f"Area search on {', '.join(cities)} ({summary['queries']} of {len(records)} unseen_test queries, "
        f"{ev.prompt} prompts, hit = footprint IoU >= {ev.hit_iou}; prior radius {summary['prior_radius_m']})\n\n"
        + table)
    print(table)
    return summary
