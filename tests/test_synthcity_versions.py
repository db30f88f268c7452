"""SynthCity dataset versions: version 1 is written bit for bit as before versions existed (file hashes from
the old generator), version 2 keeps version 1's layout and cameras and adds cues that break the footprints'
rotation symmetry in the satellite image; the manifest records the version, unknown versions and a folder
of another version are refused naming the file, and the config picks the version with one value."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gageo.synthcity import SynthCitySettings, ensure_dataset, generate, read_manifest
from gageo.synthcity.context import city_context
from gageo.synthcity.manifest import manifest_version
from gageo.synthcity.owned_files import present_files
from gageo.synthcity.settings import default_folder
from gageo.synthcity.symmetry import building_symmetry

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs numpy 2

V1_REFERENCE = Path(__file__).parent / "reference" / "synthcity_v1_hashes.json"
# a small city (each generation here takes about a second)
TINY = dict(cities=1, unseen_cities=1, ground_pairs_per_city=6, drone_pairs_per_city=6, unseen_pairs_per_city=4,
            city_size_m=260.0, tile_extent_m=160.0, raw_size=214, workers=1)


def _digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".synthcity.lock"}


def test_version_1_is_written_bit_for_bit_as_before_versions_existed(tmp_path):
    reference = json.loads(V1_REFERENCE.read_text())
    settings = SynthCitySettings.from_any(reference["settings"])
    assert settings.version == 1 and settings == SynthCitySettings.from_any(reference["settings"] | {"version": 1})
    root = generate(tmp_path / "v1", settings, progress=False)
    digest = _digest(root)
    assert sorted(digest) == sorted(reference["files"])
    changed = [name for name in digest if digest[name] != reference["files"][name]]
    assert not changed, f"version 1 output changed: {changed[:5]} (of {len(changed)})"


def test_manifests_record_the_version_from_2_on_and_the_fingerprints_differ(tmp_path):
    v1, v2 = SynthCitySettings(**TINY), SynthCitySettings(**TINY, version=2)
    assert v1.fingerprint() == SynthCitySettings(**TINY, version=1).fingerprint()
    assert "version" not in v1.recorded_dict() and v2.recorded_dict()["version"] == 2
    assert v1.fingerprint() != v2.fingerprint()
    root = generate(tmp_path / "v2", v2, progress=False)
    manifest = read_manifest(root)
    assert manifest["version"] == 2 and manifest["settings"]["version"] == 2
    assert manifest["fingerprint"] == v2.fingerprint() and manifest["complete"]
    # what geotiff / cvogl rebuild from (the worker count is never recorded)
    assert SynthCitySettings.from_any(manifest["settings"]) == v2.replace(workers=0)
    assert manifest_version({"settings": {}}) == 1                    # no key: version 1


def test_unknown_and_inconsistent_versions_are_refused_naming_the_manifest(tmp_path):
    root = generate(tmp_path / "data", SynthCitySettings(**TINY), progress=False)
    path = root / "synthcity.json"
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps({"version": 7} | manifest))
    for call in (lambda: read_manifest(root), lambda: ensure_dataset(root, SynthCitySettings(**TINY), progress=False),
                 lambda: generate(root, SynthCitySettings(**TINY), progress=False)):
        with pytest.raises(ValueError, match=r"synthcity\.json: SynthCity dataset version 7 is not one"):
            call()
    path.write_text(json.dumps({"version": 2} | manifest))   # settings say 1 (no key), top level says 2
    with pytest.raises(ValueError, match=r"synthcity\.json: its version \(2\) and the version in its settings \(1\)"):
        read_manifest(root)
    with pytest.raises(ValueError, match="version must be one of"):
        SynthCitySettings(version=3).validate()


def test_a_folder_of_another_version_is_refused_by_ensure_and_replaced_only_on_purpose(tmp_path):
    root = tmp_path / "data"
    ensure_dataset(root, SynthCitySettings(**TINY), progress=False)
    before = _digest(root)
    with pytest.raises(ValueError, match=r"holds SynthCity version 1, but version 2 is configured"):
        ensure_dataset(root, SynthCitySettings(**TINY, version=2), progress=False)
    from gageo.synthcity.__main__ import main

    with pytest.raises(SystemExit, match=r"holds SynthCity version 1, but version 2 is configured.*force=true"):
        main(["generate", f"out={root}", "version=2", *(f"{k}={v}" for k, v in TINY.items())])
    assert _digest(root) == before   # nothing removed (other settings of the same version: test_synthcity)
    # generate (force=true) replaces it: exactly the files of the new version remain, all listed
    generate(root, SynthCitySettings(**TINY, version=2), progress=False)
    manifest = read_manifest(root)
    assert manifest["version"] == 2 and set(manifest["files"]) == present_files(root)
    with pytest.raises(ValueError, match=r"holds SynthCity version 2, but version 1 is configured"):
        ensure_dataset(root, SynthCitySettings(**TINY), progress=False)
    assert ensure_dataset(root, SynthCitySettings(**TINY, version=2), progress=False) == root   # reused


@pytest.fixture(scope="module")
def cities():
    """City 0 of the tiny settings, version 1 and version 2."""
    return {v: city_context(SynthCitySettings(**TINY, version=v), 0) for v in (1, 2)}


def test_version_2_keeps_version_1_layout_sun_and_footprints(cities):
    a, b = cities[1].city, cities[2].city
    assert len(a.buildings) == len(b.buildings) > 10 and len(a.trees) == len(b.trees)
    assert np.array_equal(a.light.sun_dir, b.light.sun_dir)
    for x, y in zip(a.buildings, b.buildings):
        assert np.array_equal(x.outline, y.outline) and x.height == y.height
        assert x.cues is None and y.cues is not None
    # the satellite masks (instance ids) are the same: the cues lie inside the footprints
    assert np.array_equal(cities[1].sat.instance, cities[2].sat.instance)


def test_version_2_cues_tell_the_four_sides_apart(cities):
    city = cities[2].city
    for b in city.buildings:
        cues = b.cues
        edge = np.roll(b.outline, -1, axis=0) - b.outline
        # the side of an edge is its direction in the building frame: side k = edge 0 turned by k * 90 deg
        for i, k in enumerate(cues.edge_side):
            angle = math.radians(90.0 * k)
            e0 = edge[0] / np.linalg.norm(edge[0])
            expected = np.array([e0[0] * math.cos(angle) - e0[1] * math.sin(angle),
                                 e0[0] * math.sin(angle) + e0[1] * math.cos(angle)])
            assert np.allclose(edge[i] / np.linalg.norm(edge[i]), expected, atol=1e-9)
        assert set(cues.edge_side.tolist()) == {0, 1, 2, 3}
        distinct = min(np.abs(cues.side_rgb[i] - cues.side_rgb[j]).max() for i in range(4) for j in range(i))
        assert distinct > 0.05, (b.id, cues.side_rgb)
        # the roof structure stands off the centroid of its piece, inside the roof and clear of the trim
        main = b.rects[0]
        box_centre = cues.roof_box.mean(0)
        u, v = main[1] - main[0], main[3] - main[0]
        rel = box_centre - main.mean(0)
        assert abs(rel @ u) / (u @ u) == pytest.approx(0.22) and abs(rel @ v) / (v @ v) == pytest.approx(0.22)
        for corner in cues.roof_box:
            fu, fv = (corner - main[0]) @ u / (u @ u), (corner - main[0]) @ v / (v @ v)
            assert 0.1 < fu < 0.9 and 0.1 < fv < 0.9
        # the door lies on its edge, on the drawn side
        length = float(np.linalg.norm(edge[cues.door_edge]))
        assert 0 <= cues.door_span[0] < cues.door_span[1] <= length


def test_walls_take_their_sides_colour_in_the_mesh(cities):
    city = cities[2].city
    mesh = city.mesh
    b = city.buildings[0]
    walls = (mesh.instance == b.id) & (mesh.material == 1)
    # wall triangles come first, per edge, twice (two triangles per wall)
    expected = np.tile(b.cues.side_rgb[b.cues.edge_side], (2, 1))
    assert np.array_equal(mesh.albedo[walls], expected.astype(np.float32))


def test_version_1_roofs_hide_the_heading_and_version_2_roofs_show_it(cities):
    symmetric = 0
    for bid in sorted(cities[1].sat_boxes):
        if cities[1].sat_visible.get(bid, 0) < 0.9:
            continue
        one, two = building_symmetry(cities[1], bid), building_symmetry(cities[2], bid)
        assert one.iou == two.iou   # the same footprints
        turns = one.symmetric_turns(0.9)
        if cities[1].city.building_index[bid].shape == "rect":
            assert 180 in turns, (bid, one.iou)   # a rectangle maps onto itself under a half turn
        for turn in turns:
            symmetric += 1
            assert one.roof_diff[turn] == 0.0      # a flat roof of one colour
            assert two.roof_diff[turn] > 8.0, (bid, turn, two.roof_diff)
    assert symmetric >= 5


def test_config_selects_the_version_and_its_own_default_folder():
    from gageo.config import compose_config

    for version, folder in ((1, "synthcity"), (2, "synthcity_v2")):
        cfg = compose_config("train", ["print_config=false", f"data.synthcity.version={version}"])
        assert Path(cfg.data.root).name == folder
        assert SynthCitySettings.from_any(dict(cfg.data.synthcity)).version == version
    assert default_folder(1) == "synthcity" and default_folder("2") == "synthcity_v2"
    for bad in (3, "2.5", True, "x"):
        with pytest.raises(ValueError, match="SynthCity dataset versions are"):
            default_folder(bad)


def test_symmetry_script_prints_both_versions(capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "synthcity_symmetry", Path(__file__).resolve().parents[1] / "scripts" / "synthcity_symmetry.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    settings = [f"{k}={v}" for k, v in TINY.items() if k in ("city_size_m", "tile_extent_m", "raw_size", "cities",
                                                              "unseen_cities")]
    assert script.main(["--city-indices", "0", *settings]) == 0
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in capsys.readouterr().out.splitlines()[2:]}
    assert set(rows) == {"1", "2"} and rows["1"][0] == rows["2"][0]     # same buildings
    assert rows["1"][1] == rows["2"][1] != "0.0%"                       # same symmetric footprints
    assert rows["1"][2] == rows["1"][1] and rows["2"][2] == "0.0%"      # identical roofs: all in v1, none in v2
