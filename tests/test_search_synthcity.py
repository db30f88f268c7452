"""SynthCity's georeferenced outputs (issue 22): ``geotiff=true`` adds ``geo/`` and changes no other byte
(nor the default fingerprint); ``ensure_orthophotos`` writes the same files into an existing folder; the
GeoTIFF is in a projected CRS at the true GSD and lines up with the footprints and the records' cameras."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

rasterio = pytest.importorskip("rasterio")

from gageo.synthcity import SynthCitySettings, generate  # noqa: E402
from gageo.synthcity.geotiff import GEO_CRS, city_offset, ensure_orthophotos  # noqa: E402

SMALL = {"cities": 1, "unseen_cities": 1, "city_size_m": 220.0, "ground_pairs_per_city": 6,
         "drone_pairs_per_city": 6, "unseen_pairs_per_city": 6, "workers": 1, "write_instance_ids": True}


def _hashes(root: Path, skip_geo: bool = True) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".synthcity.lock" and not (skip_geo and p.relative_to(root).parts[0] == "geo")}


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> tuple[Path, Path]:
    plain = generate(tmp_path_factory.mktemp("plain"), dict(SMALL), progress=False)
    geo = generate(tmp_path_factory.mktemp("geo"), dict(SMALL, geotiff=True), progress=False)
    return Path(plain), Path(geo)


def test_default_fingerprint_and_manifest_are_unchanged():
    # the fingerprint of the default settings before the geotiff option existed (synthcity-6), so every
    # dataset generated before keeps being reused
    assert SynthCitySettings().fingerprint() == "d9329685c7acf4a1"
    assert "geotiff" not in SynthCitySettings().recorded_dict()
    on = SynthCitySettings(geotiff=True)
    assert on.recorded_dict()["geotiff"] is True and on.fingerprint() != SynthCitySettings().fingerprint()


def test_geotiff_adds_files_and_changes_no_other_byte(folders, tmp_path):
    plain, geo = folders
    a, b = _hashes(plain), _hashes(geo)
    assert set(a) == set(b)
    assert [k for k in a if a[k] != b[k]] == ["synthcity.json"]   # it records geotiff: true
    ma, mb = (json.loads((d / "synthcity.json").read_text()) for d in (plain, geo))
    mb["settings"].pop("geotiff")
    assert ma["settings"] == mb["settings"] and ma["stats"] == mb["stats"]
    assert not (plain / "geo").exists()
    # written afterwards into the plain folder: the same geo/ bytes, the rest untouched
    ensure_orthophotos(plain)
    after = _hashes(plain)
    assert {k: v for k, v in after.items() if k != "synthcity.json"} == {k: v for k, v in a.items() if k != "synthcity.json"}
    # the manifest now also lists the geo/ files (so that a regeneration may remove them), the same as generated
    listed = json.loads((plain / "synthcity.json").read_text())["files"]
    assert listed == json.loads((geo / "synthcity.json").read_text())["files"]
    geo_a = {k: v for k, v in _hashes(plain, skip_geo=False).items() if k.startswith("geo")}
    geo_b = {k: v for k, v in _hashes(geo, skip_geo=False).items() if k.startswith("geo")}
    assert geo_a == geo_b and len(geo_a) == 2 * 2 + 5   # per city .tif + .geojson; 4 splits + geo.json


def test_orthophoto_is_georeferenced_and_matches_the_records(folders):
    _, root = folders
    settings = SynthCitySettings.from_any(dict(SMALL, geotiff=True))
    records = json.loads((root / "json" / "unseen_test.json").read_text())
    meta = json.loads((root / "meta" / "unseen_test.json").read_text())
    truth = json.loads((root / "geo" / "unseen_test.json").read_text())
    assert len(records) == len(meta) == len(truth) > 0
    city = records[0]["city"]
    with rasterio.open(root / "geo" / f"{city}.tif") as ds:
        assert ds.crs.to_string() == GEO_CRS and ds.crs.is_projected
        assert ds.res == (settings.gsd, settings.gsd)
        e0, n0 = city_offset(1)                       # the unseen city is city index 1 here
        size = ds.width * settings.gsd
        assert (ds.transform.c, ds.transform.f) == (e0, n0 + size)
        rgb = np.moveaxis(ds.read(), 0, -1)
    # the record's satellite crop is the orthophoto's pixels at its window
    import cv2

    wc, wr, ws = meta[0]["satellite_window_px"]
    crop = cv2.imread(str(root / "urban" / city / "crop_sate" / records[0]["sat_filename"]))[..., ::-1]
    assert np.abs(crop.astype(int) - rgb[wr:wr + ws, wc:wc + ws].astype(int)).mean() < 3   # JPEG vs lossless
    # target footprint and camera: world + the city's offset
    np.testing.assert_allclose(truth[0]["footprint_map"], np.asarray(meta[0]["footprint_world"]) + (e0, n0), atol=1e-5)
    np.testing.assert_allclose(truth[0]["camera_map"], np.asarray(meta[0]["query_camera"]["center_world"][:2]) + (e0, n0),
                               atol=1e-5)
    assert truth[0]["heading_deg"] == meta[0]["heading_deg"]
    footprints = json.loads((root / "geo" / f"{city}_buildings.geojson").read_text())
    by_id = {f["properties"]["building_id"]: f for f in footprints["features"]}
    ring = by_id[truth[0]["building_id"]]["properties"]["map_geometry"]["coordinates"][0]
    np.testing.assert_allclose(ring[:-1], truth[0]["footprint_map"], atol=1e-5)
    lon, lat = by_id[truth[0]["building_id"]]["geometry"]["coordinates"][0][0]
    assert 7 < lon < 8 and 47 < lat < 48.5


def test_ensure_orthophotos_refuses_a_non_synthcity_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no complete SynthCity manifest"):
        ensure_orthophotos(tmp_path)
