"""The public API is importable from the top-level package, lazily (issue 33).

``import gageo`` must not import torch (the command lines' ``--help`` rides on it); each public name must
resolve to the object its defining module exports, and ``py.typed`` ships with the package.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gageo

REPO = Path(__file__).resolve().parents[1]


def test_import_gageo_imports_no_torch():
    code = "import sys, gageo; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_every_public_name_is_the_defining_modules_object():
    import importlib

    for name, module in gageo._PUBLIC.items():
        assert getattr(gageo, name) is getattr(importlib.import_module(module), name), name
    assert set(gageo.__all__) == {"__version__", *gageo._PUBLIC}
    assert {"GAGeo", "Predictor", "AreaSearcher", "from_pretrained", "Prediction", "SearchResult"} <= set(dir(gageo))


def test_unknown_attribute_is_an_attribute_error():
    try:
        gageo.no_such_thing  # noqa: B018
    except AttributeError as err:
        assert "no_such_thing" in str(err)
    else:
        raise AssertionError("gageo.no_such_thing did not raise")


def test_the_package_is_marked_typed():
    assert (REPO / "src" / "gageo" / "py.typed").is_file()
    assert '"py.typed"' in (REPO / "pyproject.toml").read_text()
