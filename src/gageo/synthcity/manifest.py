"""The SynthCity folder's manifest and file names, below everything that writes or reads the folder.

``synthcity.json`` records the settings, their fingerprint, whether the generation completed and the files it
wrote (``owned_files``); ``SPLIT_FILES`` names the CMA-Loc annotation file of each split. The generator
(``generate``), the GeoTIFF writer (``geotiff``), the CVOGL export and area-search evaluation read them here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["MANIFEST", "SPLIT_FILES", "read_manifest", "write_json"]

SPLIT_FILES = {"train": "train_all.json", "val": "val_all.json", "test": "test_all.json",
               "unseen_test": "unseen_test.json"}
MANIFEST = "synthcity.json"


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as one-line JSON at ``path`` (the generator's byte-stable format), parents created."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, separators=(", ", ": ")) + "\n")


def read_manifest(root: str | os.PathLike) -> dict | None:
    """The manifest of the SynthCity folder ``root``; None where there is none or it is not JSON."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
