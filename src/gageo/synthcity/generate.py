"""Generate a SynthCity dataset in the official CMA-Loc layout and schema, and reuse it by fingerprint.

Output under ``root``::

    json/{train_all,val_all,test_all,unseen_test}.json     official records (one list per split)
    urban/<city>/mono/<file>        query views (ground: ``r{yaw}_..._z3``; drone: ``drone_..._p45``)
    urban/<city>/sate/<tile>        raw satellite tiles (raw_size px), referenced by train records
    urban/<city>/crop_sate/<file>   satellite crops (crop_size px) containing target and camera: val / test
    urban/<city>/ids/<file>.png     uint16 instance ids of every written view (``write_instance_ids``)
    meta/<split>.json               per record, same order: building id, exact cameras (intrinsics, poses)
    triplets/{seen,unseen}_triplets.json   ground -> drone triplets (University-1652 style; paths from root)
    geo/                            with ``geotiff``: city orthophoto GeoTIFFs, footprints, map-frame records
                                    (``gageo.synthcity.geotiff``)
    synthcity.json                  manifest: dataset version (only from 2 on), settings, fingerprint, statistics, ``complete`` flag, and
                                    ``files``: what the generation wrote (``gageo.synthcity.owned_files``),
                                    the only files a later regeneration removes

Work is split into units (one city x one setup, ``gageo.synthcity.units``), each seeded from (seed, city,
setup) only, so the bytes do not depend on the number of processes; records are concatenated in unit
order. This module is the driver: it runs the units, writes the split files, meta, triplets and
manifest, and reuses a complete output by fingerprint (``ensure_dataset``). Seen cities are split
spatially (``gageo.synthcity.context``): the city is cut into 80 m cells, a seeded share of the cells is
val / test, and a view belongs to the split of its main target (other targets of the view must share that
split). The rotation and image conventions are those of ``gageo.synthcity.camera``.
"""

from __future__ import annotations

import fcntl
import multiprocessing as mp
import os
import time
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from gageo.synthcity.geotiff import write_geo_records
from gageo.synthcity.manifest import MANIFEST, SPLIT_FILES, manifest_version, read_manifest, write_json
from gageo.synthcity.owned_files import owned_file_list, remove_owned_files
from gageo.synthcity.settings import GENERATOR_VERSION, SynthCitySettings
from gageo.synthcity.units import SETUPS, run_unit


# ------------------------------------------------------------------------------------------ driver
def _triplets(split_records: list[tuple[dict, dict]]) -> list[dict]:
    """Ground -> drone triplets: the first ground and first drone record of every building seen in both."""
    first: dict[tuple[str, int, str], tuple[dict, dict]] = {}
    for rec, extra in split_records:
        key = (rec["city"], extra["building_id"], rec["task_type"])
        first.setdefault(key, (rec, extra))
    out = []
    for (city, bid, task), (g, _) in first.items():
        if task != "ground" or (city, bid, "drone") not in first:
            continue
        d, _ = first[(city, bid, "drone")]
        out.append({
            "city": city,
            "building_id": bid,
            "ground_image": f"urban/{city}/mono/{g['mono_filename']}",
            "drone_image": f"urban/{city}/mono/{d['mono_filename']}",
            "satellite_image": f"urban/{city}/crop_sate/{d['sat_filename']}",
            "ground_image_point": {"x": g["mono_point"][0], "y": g["mono_point"][1]},
            "ground_image_bbox": g["mono_bbox"],
            "ground_segmentation": g["mono_segmentation"],
            "drone_image_point": {"x": d["mono_point"][0], "y": d["mono_point"][1]},
            "drone_image_bbox": d["mono_bbox"],
            "drone_segmentation": d["mono_segmentation"],
            "satellite_image_bbox": d["sate_bbox"],
            "satellite_segmentation": d["sate_segmentation"],
        })
    return out


def _default_workers(settings: SynthCitySettings) -> int:
    return settings.workers if settings.workers > 0 else max(1, min(2, os.cpu_count() or 1))


def generate(root: str | os.PathLike, settings: SynthCitySettings | Mapping[str, Any] | None = None,
             progress: bool = True) -> Path:
    """Write a SynthCity dataset into ``root`` (which must be empty or a previous SynthCity output)."""
    settings = SynthCitySettings.from_any(settings)
    settings.validate()
    root = Path(root)
    _clear_previous(root)
    root.mkdir(parents=True, exist_ok=True)
    # version 1 writes no version key: its manifest keeps the bytes it had before versions existed
    manifest = {"version": settings.version} if settings.version != 1 else {}
    manifest |= {"generator": GENERATOR_VERSION, "fingerprint": settings.fingerprint(),
                "settings": settings.recorded_dict(),  # bytes: no worker count, no default-valued later extras
                "complete": False, "files": {}}  # an interrupted run lists nothing: its files are never removed
    write_json(root / MANIFEST, manifest)
    units = [(settings.to_dict(), str(root), i, setup)
             for i in range(settings.cities + settings.unseen_cities) for setup in SETUPS]
    workers = min(_default_workers(settings), len(units))
    t0 = time.perf_counter()
    results = []
    with _progress(progress, len(units)) as advance:
        if workers <= 1:
            for u in units:
                results.append(run_unit(u))
                advance(results[-1])
        else:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(workers) as pool:
                for res in pool.imap(run_unit, units, chunksize=1):
                    results.append(res)
                    advance(res)
    by_split: dict[str, list[tuple[dict, dict]]] = {k: [] for k in SPLIT_FILES}
    for res in results:
        for split, rec, extra in res["records"]:
            by_split[split].append((rec, extra))
    for split, fname in SPLIT_FILES.items():
        write_json(root / "json" / fname, [r for r, _ in by_split[split]])
        write_json(root / "meta" / fname, [e for _, e in by_split[split]])
    if settings.geotiff:

        write_geo_records(root, settings)
    n_triplets = {}
    if settings.triplets:
        for name, split in (("seen", "test"), ("unseen", "unseen_test")):
            trip = _triplets(by_split[split])
            n_triplets[name] = len(trip)
            write_json(root / "triplets" / f"{name}_triplets.json", trip)
    manifest["stats"] = dataset_stats(by_split, results, n_triplets)
    manifest["complete"] = True
    manifest["files"] = owned_file_list(root)  # last key: long; sizes and hashes are the same for the same bytes
    write_json(root / MANIFEST, manifest)
    if progress:
        _print_summary(manifest["stats"], time.perf_counter() - t0)
    return root


def dataset_stats(by_split, results, n_triplets) -> dict:
    stats: dict[str, Any] = {"pairs": {}, "size_category": {}, "shape_category": {}, "cities": {}}
    for split, items in by_split.items():
        for setup in SETUPS:
            recs = [r for r, _ in items if r["task_type"] == setup]
            stats["pairs"][f"{split}/{setup}"] = len(recs)
            for key in ("size_category", "shape_category"):
                for r in recs:
                    k = f"{split}/{setup}/{r[key]}"
                    stats[key][k] = stats[key].get(k, 0) + 1
    for res in results:
        c = stats["cities"].setdefault(res["city"], {"style": res["style"], "buildings": res["buildings"],
                                                      "trees": res["trees"], "views": {}, "pairs": {}})
        c["views"][res["setup"]] = res["views"]
        c["pairs"][res["setup"]] = len(res["records"])
    stats["triplets"] = n_triplets
    stats["total_pairs"] = sum(len(v) for v in by_split.values())
    return stats


def _print_summary(stats: dict, seconds: float) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"SynthCity: {stats['total_pairs']} pairs in {seconds:.1f} s")
    table.add_column("split")
    for setup in SETUPS:
        table.add_column(setup, justify="right")
    for split in SPLIT_FILES:
        table.add_row(split, *(str(stats["pairs"][f"{split}/{s}"]) for s in SETUPS))
    Console(stderr=True).print(table)


@contextmanager
def _progress(enabled: bool, total: int):
    if not enabled:
        yield lambda res: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]SynthCity[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("cities x setups", total=total)

        def advance(res: dict) -> None:
            bar.update(task, advance=1, description=f"{res['city']} {res['setup']}: {len(res['records'])} pairs")

        yield advance


def _clear_previous(root: Path) -> None:
    """Remove a previous SynthCity output in ``root`` (only the files its manifest lists, each unchanged);
    refuse to touch a folder that is not one, or files it did not write (``owned_files``)."""
    if not root.exists():
        return
    entries = [p for p in root.iterdir() if p.name != ".synthcity.lock"]
    if not entries:
        return
    if not (root / MANIFEST).is_file():
        raise FileExistsError(f"{root} is not empty and holds no {MANIFEST}: refusing to overwrite it with "
                              f"SynthCity (choose an empty folder)")
    remove_owned_files(root, read_manifest(root), MANIFEST)


def is_complete(root: str | os.PathLike, settings: SynthCitySettings) -> bool:
    manifest = read_manifest(root)
    return bool(manifest and manifest.get("complete") and manifest.get("fingerprint") == settings.fingerprint()
                and all((Path(root) / "json" / f).is_file() for f in SPLIT_FILES.values()))


@contextmanager
def _lock(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".synthcity.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)   # one generator per folder (e.g. several DDP ranks)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_dataset(root: str | os.PathLike, settings: SynthCitySettings | Mapping[str, Any] | None = None,
                   progress: bool = True) -> Path:
    """Return ``root`` holding the SynthCity dataset for ``settings``, generating it only when needed.

    An existing output whose manifest is complete and whose fingerprint matches is reused as is (a quick
    check of one JSON file); a previous SynthCity output with other settings of the same dataset version is
    replaced. One of another version is refused (``ValueError`` naming the manifest and both versions):
    versions are kept side by side in their own folders (the config's default root depends on the
    version) rather than replaced by a switch of ``data.synthcity.version``; ``generate`` (the command
    line's ``force=true``) replaces it on purpose.
    """
    settings = SynthCitySettings.from_any(settings)
    root = Path(root)
    if is_complete(root, settings):
        return root
    with _lock(root):
        _refuse_other_version(root, settings)
        if not is_complete(root, settings):   # another process may have finished it meanwhile
            generate(root, settings, progress=progress)
    return root


def _refuse_other_version(root: Path, settings: SynthCitySettings) -> None:
    manifest = read_manifest(root)
    if not isinstance(manifest, dict):
        return
    found = manifest_version(manifest, root / MANIFEST)
    if found != settings.version:
        raise ValueError(
            f"{root / MANIFEST}: this folder holds SynthCity version {found}, but version {settings.version} is "
            f"configured (data.synthcity.version={settings.version}); choose another folder (data.root=... in a run, "
            f"out=... on the command line; each version has its own default one), or replace it on purpose with `python -m gageo.synthcity "
            f"generate out={root} version={settings.version} force=true`")
