"""Shared fixtures: the official reference data folder (``../shared/reference``) and small helpers.

Tests that compare with the official implementation read everything from that folder and skip with a
clear reason only where it is absent (set ``GAGEO_REFERENCE_DIR`` to point elsewhere).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# Image-check caches of read-only dataset folders (the shared reference data) go to the user cache
# folder; during tests that is a throw-away folder, never the user's ~/.cache.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="gageo-test-cache-")
REFERENCE_DIR = Path(os.environ.get("GAGEO_REFERENCE_DIR", REPO_ROOT.parent / "shared" / "reference"))


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """The official reference folder; skips the test where it is absent."""
    if not (REFERENCE_DIR / "vectors" / "README.md").is_file():
        pytest.skip(reason=f"official reference data not found at {REFERENCE_DIR} (set GAGEO_REFERENCE_DIR)")
    return REFERENCE_DIR


@pytest.fixture(scope="session")
def vectors_dir(reference_dir: Path) -> Path:
    return reference_dir / "vectors"
