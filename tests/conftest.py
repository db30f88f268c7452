"""Shared fixtures: the official reference data folder and small helpers.

The reference folder is ``$GAGEO_REFERENCE_DIR`` when that is set, else the reduced set shipped with the
project in ``tests/reference`` (same layout as the full public set: ``*_state_dict.tsv`` manifests at the top,
``vectors/`` below; see ``tests/reference/vectors/README.md``). Tests read every shape, count and
hyper-parameter from the data, so the full set and the shipped one both pass.

Where the folder (or a file a test needs) is absent the test skips with the reason, except under
``GAGEO_REQUIRE_REFERENCE=1`` (set by CI), where it fails instead.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# Image-check caches of read-only dataset folders (the shared reference data) go to the user cache
# folder; during tests that is a throw-away folder, never the user's ~/.cache, removed when the test
# process ends (each pytest process and xdist worker makes its own; they used to pile up in /tmp)
_TEST_CACHE_HOME = tempfile.mkdtemp(prefix="gageo-test-cache-")
os.environ["XDG_CACHE_HOME"] = _TEST_CACHE_HOME
atexit.register(shutil.rmtree, _TEST_CACHE_HOME, ignore_errors=True)
SHIPPED_REFERENCE_DIR = Path(__file__).resolve().parent / "reference"
REFERENCE_DIR = Path(os.environ.get("GAGEO_REFERENCE_DIR") or SHIPPED_REFERENCE_DIR)
REQUIRE_REFERENCE = os.environ.get("GAGEO_REQUIRE_REFERENCE", "").strip().lower() not in ("", "0", "false", "no")
# The VGGT / WorldMirror aggregator vectors (scripts/make_backbone_reference.py) are not part of the official
# GAGeo set: they are read from the chosen folder where it holds them, else from the shipped folder.
BACKBONE_VECTOR_FILES = ("vggt_aggregator.json", "worldmirror_aggregator.json")


def missing_reference(message: str) -> None:
    """Skip (or, under ``GAGEO_REQUIRE_REFERENCE=1``, fail) a test whose reference data is absent."""
    message += " (set GAGEO_REFERENCE_DIR; GAGEO_REQUIRE_REFERENCE=1 turns this skip into a failure)"
    if REQUIRE_REFERENCE:
        pytest.fail(message, pytrace=False)
    pytest.skip(reason=message)


def require_files(folder: Path, *names: str) -> Path:
    """``folder`` after checking that every named file is in it (else :func:`missing_reference`)."""
    absent = [n for n in names if not (folder / n).is_file()]
    if absent:
        missing_reference(f"reference file(s) {', '.join(absent)} not found in {folder}")
    return folder


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """The reference folder (its top holds the ``*_state_dict.tsv`` manifests)."""
    if not (REFERENCE_DIR / "vectors" / "README.md").is_file():
        missing_reference(f"official reference data not found at {REFERENCE_DIR}")
    return REFERENCE_DIR


@pytest.fixture(scope="session")
def vectors_dir(reference_dir: Path) -> Path:
    return reference_dir / "vectors"


@pytest.fixture(scope="session")
def backbone_vectors_dir() -> Path:
    """Folder of the VGGT / WorldMirror aggregator vectors: the chosen reference folder's ``vectors`` where it
    holds them, else the shipped ``tests/reference/vectors``."""
    chosen = REFERENCE_DIR / "vectors"
    if all((chosen / n).is_file() for n in BACKBONE_VECTOR_FILES):
        return chosen
    return require_files(SHIPPED_REFERENCE_DIR / "vectors", *BACKBONE_VECTOR_FILES)
