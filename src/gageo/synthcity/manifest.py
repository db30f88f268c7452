"""The SynthCity folder's manifest and file names, below everything that writes or reads the folder.

``synthcity.json`` records the dataset version (key ``version``; absent = 1, the version written before
versions existed, which still writes no key so that its bytes stay the same), the settings, their
fingerprint, whether the generation completed and the files it wrote (``owned_files``); ``read_manifest``
refuses a version this code does not know, naming the file. ``SPLIT_FILES`` names the CMA-Loc annotation file of each split. The generator
(``generate``), the GeoTIFF writer (``geotiff``), the CVOGL export and area-search evaluation read them here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from gageo.synthcity.settings import DATASET_VERSIONS

__all__ = ["MANIFEST", "SPLIT_FILES", "manifest_version", "read_manifest", "write_json"]

SPLIT_FILES = {"train": "train_all.json", "val": "val_all.json", "test": "test_all.json",
               "unseen_test": "unseen_test.json"}
MANIFEST = "synthcity.json"


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as one-line JSON at ``path`` (the generator's byte-stable format), parents created."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, separators=(", ", ": ")) + "\n")


def manifest_version(manifest: dict, path: str | os.PathLike = MANIFEST) -> int:
    """The dataset version a manifest records (1 where it records none); ``ValueError`` naming ``path`` for a
    version this code does not know or one that disagrees with the version in its settings."""
    version = manifest.get("version", 1)
    settings = manifest.get("settings")
    recorded = settings.get("version", 1) if isinstance(settings, dict) else version
    if isinstance(version, bool) or version not in DATASET_VERSIONS:
        raise ValueError(f"{path}: SynthCity dataset version {version!r} is not one this gageo knows "
                         f"({list(DATASET_VERSIONS)}); it was written by another gageo: read it with that one or "
                         f"regenerate it")
    if recorded != version:
        raise ValueError(f"{path}: its version ({version!r}) and the version in its settings ({recorded!r}) differ; "
                         f"the manifest was edited by hand: regenerate the folder")
    return int(version)


def read_manifest(root: str | os.PathLike) -> dict | None:
    """The manifest of the SynthCity folder ``root``; None where there is none or it is not JSON.

    A manifest of an unknown dataset version is refused (``manifest_version``)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if isinstance(manifest, dict):
        manifest_version(manifest, path)
    return manifest
