"""Collect a run or a multirun folder into the paper's tables and the ablation figure:
``python src/report.py outputs/ablation_loss/multiruns/<timestamp> [--out DIR]``. Installed: ``gageo-report``
(``gageo.cli.report``).
"""

from __future__ import annotations

import sys

from gageo.cli.report import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
