"""Print, for generated SynthCity (or CMA-Loc) folders side by side, how well the referred building's colour
in the query points to it in the satellite tile (``gageo.synthcity.colour_link``), as a Markdown table.

    python scripts/synthcity_colour_link.py data/synthcity data/synthcity_v2 data/synthcity_v3 [--split val_all]

Per folder and setup: the records, the median colour distance of the target between the two views (RGB in
[0, 1]), and the median / mean share of the tile's 16 px blocks whose colour is nearer to the query's target
than the target's own (0: the colour finds the target; about 0.5: it says nothing).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv: list[str] | None = None) -> int:
    from gageo.synthcity.colour_link import BLOCK_PX, colour_link_samples, summarize
    from gageo.synthcity.manifest import MANIFEST, manifest_version

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="generated folders (with json/ and urban/)")
    parser.add_argument("--split", default="val_all", help="annotation file under json/ (without .json)")
    parser.add_argument("--block", type=int, default=BLOCK_PX, help="block side in tile pixels")
    args = parser.parse_args(argv)
    print("| folder | version | setup | records | target colour distance (median) | "
          "tile blocks nearer than the target (median) | (mean) |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for folder in args.folders:
        manifest = folder / MANIFEST   # a CMA-Loc folder has none
        version = manifest_version(json.loads(manifest.read_text()), manifest) if manifest.is_file() else "-"
        for setup, row in summarize(list(colour_link_samples(folder, args.split, args.block))).items():
            print(f"| {folder} | {version} | {setup} | {row['records']} | {row['distance_median']:.3f} | "
                  f"{row['nearer_share_median']:.3f} | {row['nearer_share_mean']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
