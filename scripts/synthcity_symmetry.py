"""Print, for SynthCity dataset versions side by side, how often a building's own satellite image leaves its
heading undetermined (``gageo.synthcity.symmetry``), as a Markdown table.

    python scripts/synthcity_symmetry.py [--versions 1,2,3] [--city-indices 0,1,...] [key=value SynthCitySettings ...]

Builds the cities in memory (no files are written): a footprint counts as symmetric when it overlaps
itself turned by 90°, 180° or 270° about its centroid with IoU >= --min-iou, and as identical when its
roof pixels also differ by at most --max-diff (mean |RGB difference|, 0..255) under such a turn.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

COLUMNS = (("buildings", "buildings", "{:d}"), ("symmetric", "footprint symmetric", "{:.1%}"),
           ("identical", "roof identical under the turn", "{:.1%}"),
           ("identical_of_symmetric", "identical / symmetric", "{:.1%}"),
           ("roof_diff_min", "roof Δ min", "{:.1f}"), ("roof_diff_median", "roof Δ median", "{:.1f}"),
           ("ring_diff_median", "roof + 3 m ring Δ median", "{:.1f}"))


def markdown(rows: dict[int, dict[str, float]]) -> str:
    lines = ["| version | " + " | ".join(label for _, label, _ in COLUMNS) + " |",
             "|---:|" + "---:|" * len(COLUMNS)]
    for version, summary in rows.items():
        lines.append(f"| {version} | " + " | ".join(fmt.format(summary[key]) for key, _, fmt in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from gageo.synthcity.settings import SynthCitySettings
    from gageo.synthcity.symmetry import symmetry_summary

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--versions", default="1,2,3", help="comma-separated dataset versions")
    parser.add_argument("--city-indices", default="", help="comma-separated city indices (default: every city)")
    parser.add_argument("--min-iou", type=float, default=0.9)
    parser.add_argument("--max-diff", type=float, default=4.0)
    parser.add_argument("settings", nargs="*", help="SynthCitySettings fields as key=value")
    args = parser.parse_args(argv)
    base = dict(item.split("=", 1) for item in args.settings)
    rows = {}
    indices = [int(i) for i in args.city_indices.split(",") if i] or None
    for version in (int(v) for v in args.versions.split(",")):
        settings = SynthCitySettings.from_any(base | {"version": version})
        settings.validate()
        rows[version] = symmetry_summary(settings, indices, args.min_iou, args.max_diff)
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
