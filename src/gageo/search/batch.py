"""Batch area search through Lightning's predict loop: many queries against one raster.

The work is a list of chunks, each one query and up to ``batch_size`` of its windows (the windows a prior
allows and, with ``coarse_top_k``, the coarse stage keeps: that stage runs per query in this process before
the loop, ``AreaSearcher.coarse_stage``); ``WindowChunks`` reads a chunk's windows (a rasterio handle per
process, opened lazily, so loader workers and DDP ranks each have their own) and
``AreaSearchModule.predict_step`` runs ``AreaSearcher.forward_windows`` on it, so the feature caches and the decoding are the single-query path's.
Chunks are ordered query by query, so each query's features are computed once per process. Under DDP
(``Trainer(strategy="ddp", devices=N)``) Lightning's distributed sampler splits the chunks over the ranks
and ``on_predict_epoch_end`` gathers every rank's window answers (``all_gather_object``), so each rank then
holds all of them; merging into candidates is the same function as for one query.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from gageo.inference.errors import PredictInputError
from gageo.inference.requests import read_json_records, refuse_duplicate_id
from gageo.search.query import PreparedQuery, Prior, prepare_query
from gageo.search.raster import AreaRaster, open_area
from gageo.search.searcher import AreaSearcher

__all__ = ["AreaSearchModule", "WindowChunks", "read_query_list", "search_batch"]


class WindowChunks(Dataset):
    """Chunks ``(query index, window indices)``; an item is the chunk with its window images read."""

    def __init__(self, searcher: Any, raster: AreaRaster, windows: list, chunks: list[tuple[int, list[int]]]) -> None:
        self.searcher, self.raster, self.windows, self.chunks = searcher, raster, windows, chunks
        self._ds: Any = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.chunks)

    def _handle(self):
        import rasterio

        if self._ds is None or self._pid != os.getpid():  # rasterio handles must not cross a fork
            self._ds = rasterio.open(self.raster.path)
            self._pid = os.getpid()
        return self._ds

    def __getitem__(self, i: int) -> dict[str, Any]:
        q, idx = self.chunks[i]
        wins = [self.windows[j] for j in idx]
        return {"chunk": i, "query": q, "windows": idx,
                "images": self.searcher.read_windows(self._handle(), self.raster, wins)}

    def __getstate__(self) -> dict:  # for spawned workers: reopen the raster there
        state = dict(self.__dict__)
        state["_ds"] = None
        return state


class AreaSearchModule(L.LightningModule):
    """The predict step of batch area search; ``answers`` holds (chunk, query, candidates) per chunk."""

    def __init__(self, searcher: Any, queries: list, raster: AreaRaster, windows: list) -> None:
        super().__init__()
        self.searcher, self.queries, self.raster, self.windows = searcher, queries, raster, windows
        self.net = searcher.pipeline.net  # a submodule, so that Lightning moves it to the rank's device
        self.answers: list[tuple[int, int, list]] = []

    def on_predict_start(self) -> None:
        self.searcher.pipeline.device = self.device  # the device Lightning placed the network on
        self.answers = []

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> tuple[int, int, list]:
        wins = [self.windows[j] for j in batch["windows"]]
        cands = self.searcher.forward_windows(self.queries[batch["query"]], self.raster, wins, batch["images"])
        answer = (int(batch["chunk"]), int(batch["query"]), cands)
        self.answers.append(answer)
        return answer

    def on_predict_epoch_end(self) -> None:
        if torch.distributed.is_available() and torch.distributed.is_initialized() and self.trainer.world_size > 1:
            gathered: list = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, self.answers)
            by_chunk = {a[0]: a for part in gathered for a in part}  # a padded sampler may repeat a chunk
            self.answers = [by_chunk[k] for k in sorted(by_chunk)]


def default_trainer(progress: bool) -> L.Trainer:
    return L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                     enable_progress_bar=progress, enable_model_summary=False)


def search_batch(searcher: AreaSearcher, queries: Sequence[PreparedQuery], area: Any, *,
                 priors: Sequence[Prior | None] | None = None, trainer: L.Trainer | None = None, progress: bool = True,
                 top_k: int | None = None) -> list:
    """Many prepared queries against one area: a ``SearchResult`` per query (in order), computed by
    ``trainer.predict`` (default: one CPU process)."""
    if not queries:
        raise PredictInputError("search_batch: no queries given")
    queries = list(queries)
    raster = area if isinstance(area, AreaRaster) else open_area(area)
    priors = list(priors) if priors is not None else [None] * len(queries)
    if len(priors) != len(queries):
        raise ValueError(f"{len(priors)} priors for {len(queries)} queries")
    import rasterio

    plans, chunks, stages = [], [], []
    bs = searcher.settings.batch_size
    # the coarse stage runs here, in this process, before the predict loop: its window features land in the
    # cache the full stage then reads (on one process; under DDP each rank encodes its own chunks' windows)
    from tqdm.auto import tqdm

    # one bar over the queries' coarse stages (Lightning's bar then covers the full stage's chunks)
    bar = tqdm(total=len(queries), desc="search: coarse stage", unit="query",
               disable=not (progress and searcher.settings.coarse))
    with rasterio.open(raster.path) as ds:
        for q, prior in enumerate(priors):
            t = time.perf_counter()
            _, windows, chosen = searcher.plan(raster, prior)
            planned = time.perf_counter()
            full, coarse_scores = searcher.coarse_stage(queries[q], raster, ds, chosen)
            bar.update()
            stages.append({"plan": planned - t, "coarse": time.perf_counter() - planned})
            plans.append((windows, chosen, full, coarse_scores))
            ids = [w.index for w in full]
            chunks += [(q, ids[s : s + bs]) for s in range(0, len(ids), bs)]
    bar.close()
    windows = plans[0][0]  # the grid depends only on the raster and the settings
    module = AreaSearchModule(searcher, queries, raster, windows)
    loader = DataLoader(WindowChunks(searcher, raster, windows, chunks), batch_size=None, shuffle=False)
    trainer = trainer or default_trainer(progress)
    t0 = time.perf_counter()
    trainer.predict(module, dataloaders=loader, return_predictions=False)
    seconds = time.perf_counter() - t0
    per_query: list[list] = [[] for _ in queries]
    for _, q, cands in module.answers:
        per_query[q] += cands
    total_windows = sum(len(p[2]) for p in plans) or 1
    results = []
    for q in range(len(queries)):
        windows_q, chosen, full, coarse_scores = plans[q]
        stage = dict(stages[q], full=seconds * len(full) / total_windows)  # the loop's time, shared by windows
        results.append(searcher.finish(queries[q], raster, windows_q, chosen, per_query[q], priors[q],
                                       sum(stage.values()), top_k, full, coarse_scores, stage))
    return results


def read_query_list(path: str | os.PathLike, image_size: int) -> tuple[list, list]:
    """(prepared queries, priors) from a JSON list (or ``{"queries": [...]}``) or a CSV.

    JSON record: ``{"id"?, "query", "point": [x, y] | "box": [x, y, w, h] | "mask": "m.png", "prior"?:
    {"x", "y", "radius_m"}}`` (prior in the raster's map CRS). CSV columns: ``query`` and ``point_x, point_y``
    or ``box_x, box_y, box_w, box_h`` or ``mask``, optional ``id``, ``prior_x, prior_y, prior_radius_m``.
    Relative paths are relative to the list's folder; every record is checked before any compute."""
    p = Path(str(path)).expanduser()
    if not p.is_file():
        raise PredictInputError(f"queries: list file not found: {p}")
    if p.suffix.lower() == ".csv":
        with open(p, newline="") as fh:
            reader = csv.DictReader(fh)
            if not reader.fieldnames or "query" not in reader.fieldnames:
                raise PredictInputError(f"{p}: CSV needs a header with a 'query' column (got {reader.fieldnames})")
            records, lines = [], []
            for row in reader:
                lines.append(reader.line_num)
                rec: dict[str, Any] = {k: (v or "").strip() for k, v in row.items() if k}
                out: dict[str, Any] = {k: rec[k] for k in ("id", "query", "mask") if rec.get(k)}
                if rec.get("point_x") or rec.get("point_y"):
                    out["point"] = [rec.get("point_x"), rec.get("point_y")]
                if any(rec.get(f"box_{c}") for c in "xywh"):
                    out["box"] = [rec.get(f"box_{c}") for c in "xywh"]
                if any(rec.get(f"prior_{c}") for c in ("x", "y", "radius_m")):
                    out["prior"] = {c: rec.get(f"prior_{c}") for c in ("x", "y", "radius_m")}
                unknown = set(rec) - {"id", "query", "mask", "point_x", "point_y", "box_x", "box_y", "box_w", "box_h",
                                      "prior_x", "prior_y", "prior_radius_m"}
                if unknown:
                    raise PredictInputError(f"{p}: unknown CSV column(s) {sorted(unknown)}")
                records.append(out)
    else:
        records, lines = read_json_records(p, "queries", "query"), None
    if not records:
        raise PredictInputError(f"{p}: no queries listed")
    queries, priors, seen = [], [], {}
    for i, rec in enumerate(records):
        where = f"{p.name} record {i}"
        if not isinstance(rec, dict):
            raise PredictInputError(f"{where}: expected an object with query and a prompt, got {rec!r}")
        unknown = set(rec) - {"id", "query", "point", "box", "mask", "prior"}
        if unknown:
            raise PredictInputError(f"{where}: unknown field(s) {sorted(unknown)}")
        q = prepare_query(rec.get("query"), image_size, point=rec.get("point"), box=rec.get("box"),
                          mask=rec.get("mask"), id=rec.get("id") or f"{i:05d}_{Path(str(rec.get('query'))).stem}",
                          where=where, base_dir=p.parent)
        if q.id in seen:  # one output file for both: refused, as predict's pair lists
            refuse_duplicate_id(p, q.id, seen[q.id], i, lines, "queries")
        seen[q.id] = i
        prior = rec.get("prior")
        if prior:
            try:
                prior = Prior(float(prior["x"]), float(prior["y"]), float(prior["radius_m"]))
            except (KeyError, TypeError, ValueError) as err:
                raise PredictInputError(f"{where}: prior must be {{'x', 'y', 'radius_m'}} numbers, got {prior!r}") from err
        queries.append(q)
        priors.append(prior or None)
    return queries, priors
