"""Command line: check a CMA-Loc-layout folder before training (``python -m gageo.data <root>``).

Runs the set-up-time validation of every split present (or those named) and prints, per split, the
number of records per setup, every problem found (file, record, field, message) and the record keys the
reader does not know (with the nearest known name), without building any loader. Exit status 1 when a
problem was found (unknown keys alone do not fail), so it can gate a job script.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

from gageo.data.cmaloc import SPLIT_FILES, CMALocDataset
from gageo.data.validation import IMAGE_CHECKS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gageo.data", description=__doc__)
    parser.add_argument("root", type=Path, help="folder with json/ and urban/")
    parser.add_argument("--splits", nargs="+", default=None, help=f"subset of {sorted(SPLIT_FILES)}")
    parser.add_argument("--image-check", default="decode", choices=IMAGE_CHECKS)
    parser.add_argument("--crop-size", type=int, default=None, help="training window (default: image size)")
    parser.add_argument("--image-size", type=int, default=112)
    parser.add_argument("--max-problems", type=int, default=50, help="problems printed per split")
    args = parser.parse_args(argv)

    splits = args.splits or [s for s, f in SPLIT_FILES.items() if (args.root / "json" / f).is_file()]
    if not splits:
        print(f"no split files under {args.root / 'json'} (expected {sorted(SPLIT_FILES.values())})")
        return 1
    failed = False
    for split in splits:
        dataset = CMALocDataset(
            args.root, split=split, image_size=args.image_size, crop_size=args.crop_size,
            on_bad_record="skip", image_check=args.image_check,
        )
        bad = {p.index for p in dataset.skipped}
        counts = dataset.counts_by_setup()
        print(f"{split}: {dataset.json_file}: {dataset.num_records_in_file} records, {len(dataset)} valid "
              f"(d2s {counts['d2s']}, g2s {counts['g2s']}), {len(bad)} invalid")
        for field, found in dataset.unknown_fields_found.items():
            nearest = f" (did you mean '{found['nearest']}'?)" if found["nearest"] else ""
            print(f"  unknown field '{field}' in {found['count']} records{nearest}")
        if dataset.skipped:
            failed = True
            reasons = Counter(p.reason for p in dataset.skipped)
            print("  reasons: " + ", ".join(f"{r} {n}" for r, n in reasons.most_common()))
            for problem in dataset.skipped[: args.max_problems]:
                print(f"  {problem}")
            if len(dataset.skipped) > args.max_problems:
                print(f"  ... and {len(dataset.skipped) - args.max_problems} more")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
