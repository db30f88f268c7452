"""Samples per second of the data loader alone (no model), for training and evaluation loaders.

Data: SynthCity at the laptop preset when ``gageo.synthcity.ensure_dataset`` is available (generated
once into ``--root``, reused by fingerprint), else a CMA-Loc-format folder written by
``write_cmaloc_folder`` (``tests/helpers/datasets.py``) with the same image sizes (112 px queries / crops, 280 px raw
satellite). Prints one row per (loader, workers); compare with the training step rate. Example:

    python benchmarks/bench_dataloader.py --image-size 112 --batch-size 8 --workers 0 2 --batches 30
    python benchmarks/bench_dataloader.py --smoke   # a small fixture folder, 0 workers, 2 batches (the tests)

The roofline header (``roofline.py``) comes first; the rows also go to ``outputs/benchmarks/dataloader.{md,csv}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, write_table  # noqa: E402
from roofline import print_header  # noqa: E402


def build_folder(root: Path, use_synthcity: bool, image_size: int, smoke: bool = False) -> tuple[Path, str]:
    if use_synthcity:
        try:
            from gageo.synthcity import ensure_dataset

            settings = {"query_size": image_size, "crop_size": image_size}
            return Path(ensure_dataset(root / "synthcity", settings)), "synthcity"
        except (ImportError, AttributeError) as exc:
            print(f"# gageo.synthcity.ensure_dataset unavailable ({exc}); using the CMA-Loc fixture writer")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))   # the tests' dataset writers
    from helpers.datasets import write_cmaloc_folder

    folder = root / "fixture"
    if not (folder / "json" / "train_all.json").is_file():
        write_cmaloc_folder(
            folder,
            records_per_split=({"train": 8, "val": 4, "test": 4, "unseen_test": 2} if smoke else
                               {"train": 160, "val": 32, "test": 32, "unseen_test": 16}),
            crop_size=image_size,
            raw_size=round(image_size * 1280 / 518),
            query_sizes=((image_size, image_size),),
            image_format="jpg",
        )
    return folder, "fixture (jpg)"


def measure(loader, batches: int) -> tuple[float, int]:
    """Samples / second over ``batches`` batches after one warm-up batch (worker start excluded)."""
    iterator = iter(loader)
    next(iterator)
    count, start = 0, time.perf_counter()
    for _ in range(batches):
        try:
            batch = next(iterator)
        except StopIteration:
            iterator = iter(loader)
            batch = next(iterator)
        count += batch["query_image"].shape[0]
    return count / (time.perf_counter() - start), count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=None, help="data folder (default: a temporary folder)")
    parser.add_argument("--image-size", type=int, default=112)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--style", default="official_test", choices=["official_test", "official_train"])
    parser.add_argument("--no-synthcity", action="store_true", help="use the fixture writer even if SynthCity exists")
    parser.add_argument("--smoke", action="store_true", help="small fixture folder, 0 workers, 2 batches of 2")
    args = parser.parse_args()
    if args.smoke:
        args.no_synthcity, args.workers, args.batches, args.batch_size = True, [0], 2, 2
    torch.set_num_threads(1)
    print_header(1)

    from gageo.data.datamodule import GeoLocDataModule

    temporary = None
    if args.root is None:
        temporary = tempfile.TemporaryDirectory(prefix="gageo_bench_dl_")
        args.root = Path(temporary.name)
    folder, source = build_folder(args.root, not args.no_synthcity, args.image_size, args.smoke)
    print(f"# data: {source} at {folder}; S={args.image_size}, batch={args.batch_size}, style={args.style}, "
          f"torch threads=1")
    print(f"{'loader':<12} {'workers':>7} {'samples':>8} {'samples/s':>10} {'ms/batch':>9}")
    rows = []
    for workers in args.workers:
        dm = GeoLocDataModule(
            folder, image_size=args.image_size, batch_size=args.batch_size, num_workers=workers, style=args.style,
            raw_satellite_size=round(args.image_size * 1280 / 518),
        )
        t0 = time.perf_counter()
        dm.setup("fit")
        setup_s = time.perf_counter() - t0
        for name, loader in (("train", dm.train_dataloader()), ("val/" + dm.val_loader_names[0], dm.val_dataloader()[0])):
            rate, count = measure(loader, args.batches)
            print(f"{name:<12} {workers:>7} {count:>8} {rate:>10.1f} {1000 * args.batch_size / rate:>9.1f}")
            rows.append({"case": name, "workers": workers, "samples": count, "samples_per_s": rate,
                         "ms_per_batch": 1000 * args.batch_size / rate, "setup_s": setup_s})
        print(f"# set-up (validation of {len(dm.train_dataset)} train records + val): {setup_s:.2f} s")
    write_table("dataloader", rows, ["case", "workers", "samples", "samples_per_s", "ms_per_batch", "setup_s"],
                f"Data loader alone, {source}, S={args.image_size}, batch {args.batch_size} ({machine_note()})")
    if temporary is not None:
        temporary.cleanup()


if __name__ == "__main__":
    main()
