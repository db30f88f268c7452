"""The README's Python API snippet runs exactly as printed: it is read out of README.md and executed in a
folder holding the files it names (a saved tiny network, a query photo and a tile)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import torch

from gageo.models import build_gageo
from gageo.pretrained import save_pretrained

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippet(section: str) -> str:
    text = README.read_text()
    start = text.index(f"## {section}\n")
    block = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert block is not None, f"no python block under '## {section}'"
    return block.group(1)


def test_python_api_snippet_runs_as_printed(tmp_path, monkeypatch, capsys):
    torch.manual_seed(0)
    save_pretrained(build_gageo(size="tiny", image_size=112), tmp_path / "gageo-tiny")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "query.jpg"), rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    cv2.imwrite(str(tmp_path / "tile.png"), rng.integers(0, 256, (160, 160, 3), dtype=np.uint8))
    monkeypatch.chdir(tmp_path)
    exec(compile(_snippet("Python API"), "README.md:Python API", "exec"), {"__name__": "__readme__"})
    printed = capsys.readouterr().out.strip()
    assert printed.startswith("(") and len(printed.split()) >= 6  # box, score, camera position, yaw
    assert (tmp_path / "gageo-tiny-copy" / "model.safetensors").is_file()
