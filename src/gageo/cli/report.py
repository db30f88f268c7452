"""``gageo-report FOLDER`` / ``python src/report.py FOLDER [--out DIR]``: a run or a multirun folder into
the paper's tables and the ablation figure.

Writes detection / segmentation / ablation tables (with several seeds per sweep point also the per-seed
mean ± std and each point against the one before it, with Welch p-values; zero-shot when present) as
Markdown, CSV and LaTeX, and ``ablation.png``, into ``<folder>/report/`` (see
``gageo.metrics.sweep_report``). Failed or unfinished jobs are marked, not dropped; exits with status 2 and
a message when the folder holds no finished run.
"""


from __future__ import annotations

import argparse
import sys

from gageo.metrics.sweep_report import NoFinishedRuns, find_runs, write_report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", help="a run folder or a Hydra multirun folder")
    parser.add_argument("--out", default=None, help="output folder (default: <folder>/report)")
    args = parser.parse_args(argv)
    try:
        written = write_report(args.folder, args.out)
    except (NoFinishedRuns, FileNotFoundError) as err:
        print(f"report.py: {err}", file=sys.stderr)
        return 2
    runs = find_runs(args.folder)
    for run in runs:
        mark = "" if run.finished else f"  <-- {run.status.upper()}" + (f": {run.error}" if run.error else "")
        print(f"{run.label:40s} {run.path}{mark}")
    for name, path in written.items():
        print(f"wrote {name}: {path}")
    bad = [r for r in runs if not r.finished]
    if bad:
        print(f"{len(bad)} of {len(runs)} runs did not finish (marked in the tables)", file=sys.stderr)
    return 0

