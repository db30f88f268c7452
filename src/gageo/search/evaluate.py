"""Area-search evaluation on SynthCity's unseen cities (``python src/search.py ... +experiment=search_eval``).

For each unseen city the whole orthophoto (``geo/<city>.tif``, written into the dataset folder by
``gageo.synthcity.geotiff.ensure_orthophotos`` when missing, so the default laptop data serves as it is; a
folder generated with ``unseen_city_size_m=1000`` gives 1 km² rasters) is searched with each selected
``unseen_test`` query and its prompt (``mono_point`` / ``mono_bbox`` / ``mono_segmentation`` in query
pixels, as the records give it), in batch mode through ``Trainer.predict``. One run covers every
combination of checkpoint (``ckpt_path`` may list several, e.g. three seeds), precision and prior setting
(``prior_radius_m`` a list, ``null`` meaning no prior: the whole city). Against the record's target
footprint and camera (``geo/unseen_test.json``, map coordinates):

* top-1 / top-5 / top-10 hit rate: the first candidate / any of the first 5 / 10 has footprint IoU >=
  ``hit_iou`` (0.5) with the target's; beside each the random-chance rate, k over the buildings whose
  centroid lies in the searched windows (capped at 1), averaged over the queries;
* coarse recall@K (with ``search.coarse_top_k``): the share of queries whose target window (a searched
  window holding the whole footprint; when none does, one holding its centroid) is among the K the coarse
  stage keeps, the hit rate's upper bound for the full stage; each row also has ``coarse_rank``, the rank
  of the best-placed target window in the coarse ranking, so recall at any K is ``coarse_rank <= K``
  (``coarse_top_k: 1`` ranks every window at the least full-network cost); beside it the chance that K
  windows drawn at random include a target window;
* centre distance: metres from the top-1 footprint centroid to the target's (median and mean);
* camera error: metres from the top-1 candidate's camera position to the true one (median; also over
  top-1 hits only, where the window is the right one);
* heading error of the top-1 candidate (degrees, median);
* time: wall seconds per query and per km² of searched raster, in total and per stage (plan, coarse, full
  network, merge; the first query of a city also pays for encoding that city's windows);
* "not found" (``false_positive``, no-prior runs, at least two unseen cities): each query is also searched
  on the next unseen city's orthophoto, which does not hold its target; for each threshold of
  ``min_scores`` the share of these searches that still return a candidate (false-positive rate) beside the
  top-1 / top-5 hit rate of the true searches counting only candidates at or above it (the trade-off).

With several checkpoints every number is also given as mean and standard deviation over them.
``max_queries_per_city`` takes that many records per city and setup, evenly spaced over the split (all when
null). Writes ``search_eval.json`` (every run with every query's row, and the aggregates) and
``search_eval.md`` and the overview PNG of the first ``overviews`` queries (ground truth in green) into the
run folder.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["HIT_KS", "aggregate", "chance_rate", "false_positive_table", "recall_chance", "run_search_eval",
           "select_records", "target_windows"]

HIT_KS = (1, 5, 10)
STAGES = ("plan", "coarse", "full", "merge")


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


def target_windows(windows: Sequence[Any], target: Any) -> list[int]:
    """Grid indices of the windows holding the whole target footprint; when none does, those holding its
    centroid (a building larger than a window, or cut by the raster's edge)."""
    from shapely.geometry import box

    whole = [w.index for w in windows if box(*w.map_box()).contains(target)]
    return whole or [w.index for w in windows if box(*w.map_box()).contains(target.centroid)]


def chance_rate(k: int, buildings: int) -> float:
    """The hit rate of k guesses among ``buildings`` equally likely ones: min(1, k / buildings)."""
    return 1.0 if buildings <= k else k / buildings


def recall_chance(k: int, wanted: int, windows: int) -> float:
    """The chance that k windows drawn at random from ``windows`` include one of ``wanted`` target windows:
    1 - C(windows - wanted, k) / C(windows, k)."""
    if wanted <= 0:
        return 0.0
    return 1.0 - math.comb(windows - wanted, k) / math.comb(windows, k) if k <= windows - wanted else 1.0


def _buildings_in(windows: Sequence[Any], centroids: np.ndarray) -> int:
    """Buildings whose centroid lies in the union of the windows' boxes."""
    inside = np.zeros(len(centroids), bool)
    for w in windows:
        x0, y0, x1, y1 = w.map_box()
        inside |= (centroids[:, 0] >= x0) & (centroids[:, 0] <= x1) & (centroids[:, 1] >= y0) & (centroids[:, 1] <= y1)
    return int(inside.sum())


def _metrics(rows: list[dict]) -> dict[str, Any]:
    def med(key: str, sel=None) -> float | None:
        v = [r[key] for r in rows if r[key] is not None and (sel is None or sel(r))]
        return float(np.median(v)) if v else None

    def mean(key: str) -> float | None:
        v = [r[key] for r in rows if r.get(key) is not None]
        return float(np.mean(v)) if v else None

    n = len(rows)
    out: dict[str, Any] = {"queries": n}
    for k in HIT_KS:
        out[f"top{k}_hit"] = 100.0 * sum(r[f"hit{k}"] for r in rows) / max(n, 1)
        out[f"top{k}_chance"] = None if not n else 100.0 * float(np.mean([r[f"chance{k}"] for r in rows]))
    recall = [r["coarse_recall"] for r in rows if r["coarse_recall"] is not None]
    out["coarse_recall"] = 100.0 * float(np.mean(recall)) if recall else None
    chance = [r["coarse_recall_chance"] for r in rows if r["coarse_recall_chance"] is not None]
    out["coarse_recall_chance"] = 100.0 * float(np.mean(chance)) if chance else None
    ranks = [r["coarse_rank"] for r in rows if r["coarse_rank"] is not None]
    out["coarse_rank_median"] = float(np.median(ranks)) if ranks else None
    out.update({
        "centre_dist_m_median": med("centre_dist_m"), "centre_dist_m_mean": mean("centre_dist_m"),
        "camera_err_m_median": med("camera_err_m"), "camera_err_m_mean": mean("camera_err_m"),
        "camera_err_m_median_top1_hit": med("camera_err_m", lambda r: r["hit1"]),
        "heading_err_deg_median": med("heading_err_deg"), "top1_iou_mean": mean("iou1")})
    return out


def _row(result: Any, target: Any, truth: dict, hit_iou: float, chosen: Sequence[Any], centroids: np.ndarray,
         coarse: bool) -> dict[str, Any]:
    from gageo.search.geometry import polygon_iou

    cands = result.candidates
    ious = [polygon_iou(c.footprint, target) for c in cands]
    top = cands[0] if cands else None
    cam = truth["camera_map"]
    buildings = max(_buildings_in(chosen, centroids), 1)
    wanted = set(target_windows(chosen, target))
    row = {
        "id": result.query.id, "iou1": ious[0] if ious else 0.0,
        "scores": [round(c.score, 6) for c in cands], "ious": [round(v, 4) for v in ious],
        "centre_dist_m": None if top is None else math.dist(top.centre_xy, (target.centroid.x, target.centroid.y)),
        "camera_err_m": None if top is None else math.dist(top.camera_xy, cam),
        "heading_err_deg": None if top is None or top.heading_deg is None
        else _angle_diff(top.heading_deg, truth["heading_deg"]),
        "score1": None if top is None else top.score, "best_score": result.best_score,
        "windows": result.windows_searched, "windows_full": result.windows_full, "buildings_searched": buildings,
        "coarse_recall": (bool(wanted & set(result.full_windows)) if wanted else False) if coarse else None,
        "coarse_rank": _coarse_rank(result.coarse_scores, wanted), "target_windows": len(wanted),
        "coarse_recall_chance": recall_chance(result.windows_full, len(wanted), result.windows_searched)
        if coarse else None,
        "stage_seconds": dict(result.stage_seconds),
    }
    for k in HIT_KS:
        row[f"hit{k}"] = any(v >= hit_iou for v in ious[:k])
        row[f"chance{k}"] = chance_rate(k, buildings)
    return row


def _coarse_rank(scores: dict[int, float], wanted: set[int]) -> int | None:
    """1-based rank of the best-ranked target window in the coarse ranking (ties: grid order, as
    ``select_top_k``); recall@K for any K is then rank <= K. None when no coarse score was computed or
    no window holds the target."""
    if not scores or not wanted:
        return None
    order = sorted(scores, key=lambda i: (-scores[i], i))
    return min(order.index(i) + 1 for i in wanted if i in scores)


def false_positive_table(positive: list[dict], negative_best: list[float | None], thresholds: Sequence[Any],
                         hit_iou: float) -> list[dict[str, Any]]:
    """Per threshold t (None: no threshold): the share of negative searches whose best score is >= t (they
    would return a candidate), and the top-1 / top-5 hit rate of the positive searches counting only
    candidates scoring >= t, in percent."""
    out = []
    for t in thresholds:
        def kept(score: float | None, t: float | None = t) -> bool:
            return score is not None and (t is None or score >= t)

        fp = [kept(s) for s in negative_best]
        hits = {}
        for k in (1, 5):
            hits[k] = [any(v >= hit_iou for v, s in zip(r["ious"][:k], r["scores"][:k], strict=True) if kept(s))
                       for r in positive]
        found = [any(kept(s) for s in r["scores"]) for r in positive]
        out.append({"min_score": t, "negatives": len(fp),
                    "false_positive_rate": 100.0 * float(np.mean(fp)) if fp else None,
                    "found_rate": 100.0 * float(np.mean(found)) if found else None,
                    "top1_hit": 100.0 * float(np.mean(hits[1])) if positive else None,
                    "top5_hit": 100.0 * float(np.mean(hits[5])) if positive else None})
    return out


def _mean_std(values: list[Any]) -> tuple[float | None, float | None]:
    v = [x for x in values if x is not None]
    if not v:
        return None, None
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0


def aggregate(runs: list[dict]) -> list[dict[str, Any]]:
    """Mean and sample standard deviation over the checkpoints of every numeric metric, per (prior,
    precision): ``{"prior_radius_m", "precision", "checkpoints", "metrics": {setup: {key: [mean, std]}},
    "seconds_per_query": [mean, std], ..., "false_positive": [{"min_score", key: [mean, std]}]}``."""
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault((run["prior_radius_m"], run["precision"]), []).append(run)
    out = []
    for (prior, precision), group in groups.items():
        entry: dict[str, Any] = {"prior_radius_m": prior, "precision": precision, "checkpoints": len(group),
                                 "metrics": {}}
        for setup in group[0]["metrics"]:
            keys = group[0]["metrics"][setup]
            entry["metrics"][setup] = {k: list(_mean_std([g["metrics"][setup][k] for g in group])) for k in keys}
        for key in ("seconds_per_query", "seconds_per_query_km2"):
            entry[key] = list(_mean_std([g[key] for g in group]))
        entry["stage_seconds_per_query"] = {s: list(_mean_std([g["stage_seconds_per_query"].get(s) for g in group]))
                                            for s in STAGES}
        entry["stage_seconds_per_km2"] = {s: list(_mean_std([g["stage_seconds_per_km2"].get(s) for g in group]))
                                          for s in STAGES}
        fps = [g["false_positive"] for g in group if g.get("false_positive")]
        entry["false_positive"] = [
            {"min_score": fps[0][i]["min_score"],
             **{k: list(_mean_std([f[i][k] for f in fps])) for k in ("false_positive_rate", "found_rate",
                                                                     "top1_hit", "top5_hit")}}
            for i in range(len(fps[0]))] if fps else []
        out.append(entry)
    return out


def _fmt(pair: Any, d: int = 1) -> str:
    mean, std = pair
    if mean is None:
        return "–"
    return f"{mean:.{d}f}" if not std else f"{mean:.{d}f} ± {std:.{d}f}"


def _table(summary: dict) -> str:
    head = ("| prior | precision | setup | ckpts | queries | top-1 hit % (chance) | top-5 hit % (chance) | "
            "top-10 hit % (chance) | coarse recall@K % (chance) | centre dist m (median) | camera err m (median) | "
            "camera err m, top-1 hits | heading err ° | s / query | s / km² | s / query: coarse / full |")
    lines = [head, "|" + "---|" * 16]
    for entry in summary["aggregate"]:
        prior = "none" if entry["prior_radius_m"] is None else f"{entry['prior_radius_m']:g} m"
        for setup, m in entry["metrics"].items():
            stage = entry["stage_seconds_per_query"]
            timing = (f"{_fmt(entry['seconds_per_query'], 3)} | {_fmt(entry['seconds_per_query_km2'], 2)} | "
                      f"{_fmt(stage['coarse'], 3)} / {_fmt(stage['full'], 3)}") if setup == "all" else " | | "
            hits = " | ".join(f"{_fmt(m[f'top{k}_hit'])} ({_fmt(m[f'top{k}_chance'])})" for k in HIT_KS)
            lines.append(
                f"| {prior} | {entry['precision']} | {setup} | {entry['checkpoints']} | {_fmt(m['queries'], 0)} | "
                f"{hits} | {_fmt(m['coarse_recall'])} ({_fmt(m['coarse_recall_chance'])}) | {_fmt(m['centre_dist_m_median'])} | "
                f"{_fmt(m['camera_err_m_median'])} | {_fmt(m['camera_err_m_median_top1_hit'])} | "
                f"{_fmt(m['heading_err_deg_median'])} | {timing} |")
    fp_lines = []
    for entry in summary["aggregate"]:
        for f in entry["false_positive"]:
            t = "none" if f["min_score"] is None else f"{f['min_score']:g}"
            fp_lines.append(f"| {entry['precision']} | {t} | {_fmt(f['false_positive_rate'])} | "
                            f"{_fmt(f['found_rate'])} | {_fmt(f['top1_hit'])} | {_fmt(f['top5_hit'])} |")
    if fp_lines:
        lines += ["", "Not found: queries searched on another unseen city's orthophoto (no prior), by min_score", "",
                  "| precision | min_score | false-positive rate % | true searches with a candidate % | "
                  "top-1 hit % | top-5 hit % |", "|" + "---|" * 6, *fp_lines]
    return "\n".join(lines) + "\n"


def _prior_list(value: Any) -> list[float | None]:
    if value is None or isinstance(value, (int, float)):
        values = [value]
    else:
        values = list(value)
    for v in values:
        if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0):
            from gageo.inference.errors import PredictInputError

            raise PredictInputError(f"search_eval.prior_radius_m={value!r}: expected null, a radius > 0 m or a "
                                    "list of them (null = no prior)")
    return [None if v is None else float(v) for v in values]


def run_search_eval(cfg: Any, searcher_factory: Any, out_dir: Path, checkpoints: Sequence[str] | None = None
                    ) -> dict[str, Any]:
    """Run the evaluation described in the module docstring; ``searcher_factory(precision, seed, **settings)``
    gives an ``AreaSearcher`` for checkpoint ``seed`` of ``checkpoints`` (the CLI's, so that each checkpoint
    is loaded once)."""
    from shapely.geometry import Polygon, shape

    from gageo.search.batch import default_trainer, search_batch
    from gageo.search.output import write_result
    from gageo.search.query import Prior, prepare_query
    from gageo.search.raster import open_area
    from gageo.synthcity.geotiff import ensure_orthophotos
    from gageo.synthcity.manifest import read_manifest

    ev = cfg.search_eval
    root = Path(str(ev.data_root)).expanduser()
    manifest = read_manifest(root)
    if not manifest:
        raise FileNotFoundError(f"eval.data_root={root}: no SynthCity dataset there (synthcity.json missing); "
                                "generate it (python -m gageo.synthcity generate out=...) or point at one")
    checkpoints = list(checkpoints or ["(given network)"])
    records = json.loads((root / "json" / "unseen_test.json").read_text())
    cities = sorted({r["city"] for r in records})
    t0 = time.perf_counter()
    geo = ensure_orthophotos(root, cities)
    geo_seconds = time.perf_counter() - t0
    truths = json.loads((geo / "unseen_test.json").read_text())
    centroids = {}
    for city in cities:
        features = json.loads((geo / f"{city}_buildings.geojson").read_text())["features"]
        centroids[city] = np.array([[(g := shape(f["properties"]["map_geometry"])).centroid.x, g.centroid.y]
                                    for f in features]).reshape(-1, 2)
    setups = list(ev.setups)
    n = ev.get("max_queries_per_city")
    chosen_records = select_records(records, None if n is None else int(n), setups)
    priors_m = _prior_list(ev.get("prior_radius_m"))
    thresholds = [None if t is None else float(t) for t in (ev.get("min_scores") or [None])]
    hit_iou = float(ev.hit_iou)
    top_k = max(HIT_KS)
    summary: dict[str, Any] = {"data_root": str(root), "cities": cities, "prompt": ev.prompt, "setups": setups,
                               "hit_iou": hit_iou, "records_available": len(records),
                               "queries": len(chosen_records), "orthophoto_seconds": round(geo_seconds, 2),
                               "prior_radius_m": priors_m, "prior_error_m": ev.get("prior_error_m"),
                               "checkpoints": checkpoints, "min_scores": thresholds,
                               "city_km2": {c: open_area(geo / f"{c}.tif").area_km2 for c in cities},
                               "torch_threads": torch.get_num_threads(), "runs": []}
    overviews_left = int(ev.get("overviews", 0))
    for seed in range(len(checkpoints)):
        for precision in list(ev.precisions):
            # min_score is applied afterwards, at each threshold of the trade-off table
            searcher = searcher_factory(precision, seed, min_score=None)
            summary["settings"] = asdict(searcher.settings)
            coarse = searcher.settings.coarse
            for prior_m in priors_m:
                rng = np.random.default_rng(int(ev.get("seed", 0)))  # the same prior centres in every run
                rows: list[dict] = []
                wall, km2 = 0.0, 0.0
                stage_sum = dict.fromkeys(STAGES, 0.0)
                negative_best: list[float | None] = []
                for c_index, city in enumerate(cities):
                    idx = [i for i in chosen_records if records[i]["city"] == city]
                    if not idx:
                        continue
                    area = open_area(geo / f"{city}.tif")
                    queries, priors, targets = [], [], []
                    for i in idx:
                        r, truth = records[i], truths[i]
                        queries.append(prepare_query(root / "urban" / city / "mono" / r["mono_filename"],
                                                     searcher.image_size, id=f"{i:05d}",
                                                     where=f"unseen_test record {i}", **_prompt(r, ev.prompt)))
                        if prior_m is not None:
                            err = float(ev.get("prior_error_m", 0.0))
                            a = rng.uniform(0, 2 * math.pi)
                            cx, cy = truth["camera_map"]
                            priors.append(Prior(cx + err * math.cos(a), cy + err * math.sin(a), prior_m))
                        else:
                            priors.append(None)
                        targets.append((Polygon(truth["footprint_map"]), truth))
                    t = time.perf_counter()
                    results = search_batch(searcher, queries, area, priors=priors, trainer=default_trainer(False),
                                           progress=False, top_k=top_k)
                    wall += time.perf_counter() - t
                    km2 += sum(area.area_km2 * r.windows_searched / r.windows_total for r in results)
                    for res, prior, (target, truth), i in zip(results, priors, targets, idx, strict=True):
                        _, _, chosen = searcher.plan(area, prior)
                        row = _row(res, target, truth, hit_iou, chosen, centroids[city], coarse)
                        row.update(setup=records[i]["task_type"], city=city)
                        rows.append(row)
                        for s in STAGES:
                            stage_sum[s] += res.stage_seconds.get(s, 0.0)
                        if overviews_left > 0 and seed == 0 and precision == list(ev.precisions)[0]:
                            write_result(res, out_dir / "overviews", truth={"footprint": target,
                                                                            "camera_xy": truth["camera_map"]},
                                         stem=f"{city}_{res.query.id}_prior{prior_m or 0:g}")
                            overviews_left -= 1
                    if prior_m is None and bool(ev.get("false_positive", True)) and len(cities) > 1:
                        other = open_area(geo / f"{cities[(c_index + 1) % len(cities)]}.tif")
                        negatives = search_batch(searcher, queries, other, trainer=default_trainer(False),
                                                 progress=False, top_k=top_k)
                        negative_best += [r.best_score for r in negatives]
                metrics = {"all": _metrics(rows)}
                for setup in setups:
                    metrics[setup] = _metrics([r for r in rows if r["setup"] == setup])
                n_rows = max(len(rows), 1)
                summary["runs"].append({
                    "checkpoint": checkpoints[seed], "seed_index": seed, "precision": precision,
                    "prior_radius_m": prior_m, "metrics": metrics, "seconds": round(wall, 3),
                    "seconds_per_query": wall / n_rows, "searched_km2_per_query": km2 / n_rows,
                    "seconds_per_query_km2": wall / km2 if km2 else None,
                    "stage_seconds_per_query": {s: v / n_rows for s, v in stage_sum.items()},
                    "stage_seconds_per_km2": {s: (v / km2 if km2 else None) for s, v in stage_sum.items()},
                    "encoded_windows": searcher.encoded_windows,
                    "false_positive": false_positive_table(rows, negative_best, thresholds, hit_iou)
                    if negative_best else [],
                    "rows": rows})
    summary["aggregate"] = aggregate(summary["runs"])
    (out_dir / "search_eval.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    table = _table(summary)
    km2_text = ", ".join(f"{c} {v:.2f} km²" for c, v in summary["city_km2"].items())
    (out_dir / "search_eval.md").write_text(
        f"Area search on {km2_text} ({summary['queries']} of {len(records)} unseen_test queries, {ev.prompt} "
        f"prompts, hit = footprint IoU >= {hit_iou}; {len(checkpoints)} checkpoint(s): mean ± std)\n\n" + table)
    print(table)
    return summary
