"""The command lines answer ``--help`` without importing torch or Lightning (issue 33: a fast front door).

The engine is imported by the Hydra task when a job runs; ``--help`` and ``--cfg`` only compose configs. A
structural check, not a timing: ``python -X importtime`` lists every module a command imported, and none
may be torch or lightning (``benchmarks/bench_front_door.py`` measures the time beside ``import torch``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "lightning", "pytorch_lightning", "torchmetrics")


def _imported(args: list[str]) -> set[str]:
    proc = subprocess.run([sys.executable, "-X", "importtime", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    names = set()
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip())
    return names


@pytest.mark.parametrize("entry", ["train", "eval", "predict", "search"])
def test_help_imports_neither_torch_nor_lightning(entry):
    imported = _imported([str(REPO / "src" / f"{entry}.py"), "--help"])
    assert "hydra" in imported  # the measurement saw the imports at all
    heavy = sorted(n for n in imported if n.split(".")[0] in HEAVY)
    assert not heavy, f"src/{entry}.py --help imported {heavy[:5]}"
