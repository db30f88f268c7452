"""Set-up cost of a CMA-Loc dataset at paper image sizes: record validation plus the image check.

Writes (deterministically; into a temporary folder unless ``--root``) a CMA-Loc-layout dataset of
``--records`` training records (518 px ``mono`` query + 1280 px raw ``sate`` tile: what the training split
reads) and as many validation records (518 px ``mono`` + 518 px ``crop_sate``), JPEG like CMA-Loc's
``.jpg`` files (``--format png`` for PNG), textured so that they compress and decode like photographs.
Then builds ``CMALocDataset`` for both splits, in a fresh process per case:

    before         serial full decode of every image and RLE mask, no cache (the set-up until now)
    none           records only (no image opened): the floor
    decode         full decode of every image, no cache
    header         header + end-marker check, no cache (the cmaloc config's default)
    header, cold   header check writing the cache (a first run)
    header, warm   the same again: every image answered by the cache (later runs, other ranks)
    decode, cold / decode, warm / header after decode (a decode result serves a header query)

and prints seconds and seconds per 10 k records side by side; writes outputs/benchmarks/data_setup.{md,csv}.
The files were just written, so the OS page cache is warm: on a network filesystem each opened file adds
its latency (the warm-cache rows only ``stat`` each file). Example:

    python benchmarks/bench_data_setup.py --records 2000
    python benchmarks/bench_data_setup.py --smoke          # 8 records, three cases (seconds; the tests)

The roofline header (``roofline.py``: CPU, flags, torch, matmul peak) comes first.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_note, run_isolated, write_table  # noqa: E402
from roofline import print_header  # noqa: E402

QUERY, RAW, CROP = 518, 1280, 518
CITIES = ("London", "Moscow", "Newyork", "Paris", "Tokyo")
POOL = 8  # distinct encoded images per kind; files are copies (decode cost is per file all the same)


def texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Photo-like uint8 RGB: smooth structure over several scales plus fine grain."""
    import cv2

    image = np.zeros((size, size, 3), dtype=np.float32)
    for cells, weight in ((4, 60.0), (16, 35.0), (64, 20.0), (size // 4, 10.0)):
        coarse = rng.normal(0.0, 1.0, size=(cells, cells, 3)).astype(np.float32)
        image += weight * cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    image += rng.normal(0.0, 4.0, size=image.shape).astype(np.float32)
    return np.clip(image + 110.0, 0, 255).astype(np.uint8)


def encoded_pool(rng: np.random.Generator, size: int, fmt: str) -> list[bytes]:
    import io

    from PIL import Image

    blobs = []
    for _ in range(POOL):
        buffer = io.BytesIO()
        image = Image.fromarray(texture(rng, size))
        if fmt == "jpg":
            image.save(buffer, format="JPEG", quality=90)
        else:
            image.save(buffer, format="PNG")
        blobs.append(buffer.getvalue())
    return blobs


def box_geometry(rng: np.random.Generator, size: int) -> tuple[list[float], dict, list[float]]:
    """(xywh box, its COCO RLE, a point inside) for a ``size``² image."""
    from gageo.synthcity.annotate import encode_rle as rle_of  # the COCO RLE of the CMA-Loc JSON

    w, h = (int(v) for v in rng.integers(size // 10, size // 3, size=2))
    x, y = (int(v) for v in rng.integers(0, size - max(w, h), size=2))
    mask = np.zeros((size, size), dtype=np.uint8)
    mask[y : y + h, x : x + w] = 1
    return [float(x), float(y), float(w), float(h)], rle_of(mask), [x + w / 2, y + h / 2]


def write_dataset(root: Path, records: int, fmt: str, seed: int = 0) -> dict:
    """A CMA-Loc-layout folder with ``records`` train and ``records`` val records; returns file stats."""
    rng = np.random.default_rng(seed)
    pools = {"mono": encoded_pool(rng, QUERY, fmt), "sate": encoded_pool(rng, RAW, fmt), "crop_sate": encoded_pool(rng, CROP, fmt)}
    geometry = {kind: [box_geometry(rng, size) for _ in range(POOL)] for kind, size in (("mono", QUERY), ("sate", RAW), ("crop_sate", CROP))}
    (root / "json").mkdir(parents=True, exist_ok=True)
    for city in CITIES:
        for folder in ("mono", "sate", "crop_sate"):
            (root / "urban" / city / folder).mkdir(parents=True, exist_ok=True)
    total_bytes, files = 0, 0
    for split, reference, json_name in (("train", "sate", "train_all.json"), ("val", "crop_sate", "val_all.json")):
        entries = []
        for k in range(records):
            city = CITIES[k % len(CITIES)]
            drone = k % 2 == 0
            stem = f"{split}_{k:06d}"
            mono_name = f"{'drone_' if drone else 'r-170_'}{stem}.{fmt}"
            sat_name = f"{stem}.{fmt}"
            for folder, name in (("mono", mono_name), (reference, sat_name)):
                blob = pools[folder][int(rng.integers(POOL))]
                (root / "urban" / city / folder / name).write_bytes(blob)
                total_bytes += len(blob)
                files += 1
            mono_box, mono_rle, mono_point = geometry["mono"][k % POOL]
            sate_box, sate_rle, sate_point = geometry[reference][(k * 3) % POOL]
            entries.append({
                "city": city, "mono_filename": mono_name, "sat_filename": sat_name,
                "mono_point": mono_point, "mono_bbox": mono_box, "mono_segmentation": mono_rle,
                "sate_point": sate_point, "sate_bbox": sate_box, "sate_segmentation": sate_rle,
                "camera_position": sate_point, "relative_yaw": float(k % 360 - 180),
                "relative_pitch": 45.0 if drone else 90.0, "task_type": "drone" if drone else "ground",
            })
        (root / "json" / json_name).write_text(json.dumps(entries))
    sizes = {kind: float(np.mean([len(b) for b in blobs]) / 1024) for kind, blobs in pools.items()}
    return {"files": files, "gigabytes": total_bytes / 1e9, "mean_kib": sizes}


def construct(root: str, mode: str, cache: bool, check_threads: int | None, clear: bool = False,
              legacy_rle: bool = False, repeats: int = 1) -> dict:
    """Build the train and val datasets; per split the fastest of ``repeats`` builds and its counters.

    ``clear``: delete the image-check cache before each build (a cold cache). ``legacy_rle``: validate
    each RLE by decoding it, as the set-up did before (``transforms.decode_rle``), instead of the counts check.
    """
    from gageo.data.cmaloc import CMALocDataset
    from gageo.data.validation import records as validation  # rle_problem lives there

    if legacy_rle:
        from gageo.data.transforms import decode_rle

        def decode_check(counts, height, width):  # noqa: ANN001, ANN202
            try:
                decode_rle({"size": [height, width], "counts": counts})
            except Exception as exc:
                return f"cannot decode RLE: {exc}"
            return None

        validation.rle_problem = decode_check
    out: dict[str, dict] = {}
    for _ in range(repeats):
        if clear:
            shutil.rmtree(Path(root) / ".gageo_cache", ignore_errors=True)
        for split in ("train", "val"):
            t0 = time.perf_counter()
            ds = CMALocDataset(
                root, split=split, image_size=QUERY, style="official_train", crop_size=CROP, raw_satellite_size=RAW,
                image_check=mode, image_check_cache=cache, image_check_threads=check_threads,
            )
            seconds = time.perf_counter() - t0
            if split not in out or seconds < out[split]["seconds"]:
                out[split] = {
                    "seconds": seconds, "records": len(ds), "opened": ds.image_cache.opened,
                    "from_cache": ds.image_cache.from_cache, "check_s": ds.image_cache.seconds,
                }
    return out


CASES = [  # (name, mode, cache, clear the cache first, legacy RLE check)
    ("before: serial decode + RLE decode", "decode", False, False, True),
    ("none (records only)", "none", False, False, False),
    ("decode, no cache", "decode", False, False, False),
    ("header, no cache", "header", False, False, False),
    ("header, cache cold", "header", True, True, False),
    ("header, cache warm", "header", True, False, False),
    ("decode, cache cold", "decode", True, True, False),
    ("decode, cache warm", "decode", True, False, False),
    ("header after decode", "header", True, False, False),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--records", type=int, default=2000, help="records per split (train and val)")
    parser.add_argument("--format", default="jpg", choices=["jpg", "png"])
    parser.add_argument("--threads", type=int, default=None, help="image-check threads (default: the dataset's)")
    parser.add_argument("--root", type=Path, default=None, help="data folder (default: a temporary folder)")
    parser.add_argument("--repeats", type=int, default=1, help="builds per case; the fastest is reported")
    parser.add_argument("--smoke", action="store_true", help="8 records per split, three cases (seconds)")
    args = parser.parse_args()
    print_header(1)
    cases = CASES
    if args.smoke:
        args.records = 8
        cases = [c for c in CASES if c[0] in ("none (records only)", "header, cache cold", "header, cache warm")]

    temporary = None
    if args.root is None:
        temporary = tempfile.TemporaryDirectory(prefix="gageo_bench_setup_")
        args.root = Path(temporary.name)
    root = args.root / f"cmaloc_{args.records}_{args.format}"
    t0 = time.perf_counter()
    if not (root / "json" / "val_all.json").is_file():
        stats = write_dataset(root, args.records, args.format)
        print(f"# wrote {stats['files']} files ({stats['gigabytes']:.2f} GB; mean KiB "
              + ", ".join(f"{k} {v:.0f}" for k, v in stats["mean_kib"].items())
              + f") in {time.perf_counter() - t0:.0f} s to {root}", flush=True)
    from gageo.data.validation import default_threads

    threads = args.threads or default_threads()
    rows = []
    for name, mode, cache, clear, legacy_rle in cases:
        result = run_isolated(
            construct, threads=1, timeout_s=1800, root=str(root), mode=mode, cache=cache,
            check_threads=1 if legacy_rle else threads,  # the old check ran serially
            clear=clear, legacy_rle=legacy_rle, repeats=args.repeats,
        )
        if "error" in result:
            rows.append({"case": name, "split": "-", "error": result["error"]})
            continue
        for split in ("train", "val"):
            r = result[split]
            rows.append({
                "case": name, "split": split, "records": r["records"], "opened": r["opened"],
                "from_cache": r["from_cache"], "seconds": r["seconds"], "image_check_s": r["check_s"],
                "s_per_10k_records": r["seconds"] * 10_000 / max(r["records"], 1),
            })
        print(f"# {name}: train {result['train']['seconds']:.2f} s, val {result['val']['seconds']:.2f} s", flush=True)
    note = {"train": f"mono {QUERY}² + sate {RAW}²", "val": f"mono {QUERY}² + crop_sate {CROP}²"}
    for row in rows:
        row.setdefault("note", note.get(row["split"], ""))
    write_table(
        "data_setup", rows,
        ["case", "split", "records", "opened", "from_cache", "seconds", "image_check_s", "s_per_10k_records", "note",
         "error"],
        f"CMA-Loc set-up, {args.records} records per split, {args.format.upper()}, {threads} check threads, "
        f"best of {args.repeats} "
        f"({machine_note()})",
    )
    if temporary is not None:
        temporary.cleanup()


if __name__ == "__main__":
    main()
