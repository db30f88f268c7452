"""A feature used without its optional extra names the extra to install (issue 33).

``gageo.extras.require`` is what each optional feature calls first; here the check is made to see an extra's
modules as absent (they are installed in the test environment), and each feature's entry must then refuse
with ``MissingExtraError`` naming the extra and the pip command, before touching the missing package.
"""

from __future__ import annotations

import pytest

from gageo import extras
from gageo.extras import EXTRAS, MissingExtraError, require


@pytest.fixture()
def without(monkeypatch):
    def hide(extra: str) -> None:
        hidden = set(EXTRAS[extra])
        real = extras._installed
        monkeypatch.setattr(extras, "_installed", lambda module: module not in hidden and real(module))
    return hide


def test_require_names_the_extra_and_the_pip_command(without):
    without("geo")
    with pytest.raises(MissingExtraError, match=r"area search needs the optional 'geo' extra .*rasterio, shapely"
                                                r".*pip install -e '\.\[geo\]'"):
        require("geo", "area search")
    require("tensorboard", "logger=tensorboard")  # installed in both CI environments: no error
    with pytest.raises(KeyError, match="unknown extra"):
        require("gpu", "x")
    assert issubclass(MissingExtraError, ImportError)  # callers that catch ImportError still do


def test_every_extra_of_pyproject_is_known():
    from pathlib import Path

    import tomllib

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    optional = set(project["optional-dependencies"]) - {"dev", "browser"}  # test tools, not features
    assert optional == set(EXTRAS)


@pytest.mark.parametrize("extra, entry", [
    ("geo", "search_raster"), ("geo", "synthcity_geotiff"), ("export", "onnx_export"), ("export", "onnx_run"),
    ("deepspeed", "deepspeed_strategy"),
])
def test_each_feature_refuses_naming_its_extra(extra, entry, without, tmp_path):
    without(extra)
    with pytest.raises(MissingExtraError, match=rf"'{extra}' extra"):
        if entry == "search_raster":
            from gageo.search.raster import _rasterio
            _rasterio()
        elif entry == "synthcity_geotiff":
            from gageo.synthcity.geotiff import _rasterio
            _rasterio()
        elif entry == "onnx_export":
            from gageo.export.core import export_onnx
            export_onnx(None, tmp_path / "x.onnx")
        elif entry == "onnx_run":
            from gageo.export.core import run_onnx
            run_onnx(tmp_path / "x.onnx")
        else:
            from gageo.engine.strategies import DeepSpeedStrategy
            DeepSpeedStrategy(stage=2)
