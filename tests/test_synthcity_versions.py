"""SynthCity dataset versions: version 1 is written bit for bit as before versions existed and version 2 as
before version 3 existed (file hashes from the older generators); versions 2 and 3 keep version 1's layout
and cameras and add cues that break the footprints' rotation symmetry in the satellite image (version 3 with
one marked side, so that the roof keeps its façades' colour); the manifest records the version, unknown
versions and a folder of another version are refused naming the file, and the config picks the version
with one value."""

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
V2_REFERENCE = Path(__file__).parent / "reference" / "synthcity_v2_hashes.json"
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


def test_version_2_is_written_bit_for_bit_as_before_version_3_existed(tmp_path):
    reference = json.loads(V2_REFERENCE.read_text())
    settings = SynthCitySettings.from_any(reference["settings"])
    assert settings.version == 2
    digest = _digest(generate(tmp_path / "v2", settings, progress=False))
    assert sorted(digest) == sorted(reference["files"])
    changed = [name for name in digest if digest[name] != reference["files"][name]]
    assert not changed, f"version 2 output changed: {changed[:5]} (of {len(changed)})"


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
        SynthCitySettings(version=4).validate()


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
    """City 0 of the tiny settings, versions 1, 2 and 3."""
    return {v: city_context(SynthCitySettings(**TINY, version=v), 0) for v in (1, 2, 3)}


@pytest.mark.parametrize("version", [2, 3])
def test_versions_2_and_3_keep_version_1_layout_sun_and_footprints(cities, version):
    a, b = cities[1].city, cities[version].city
    assert len(a.buildings) == len(b.buildings) > 10 and len(a.trees) == len(b.trees)
    assert np.array_equal(a.light.sun_dir, b.light.sun_dir)
    for x, y in zip(a.buildings, b.buildings):
        assert np.array_equal(x.outline, y.outline) and x.height == y.height
        assert np.array_equal(x.facade_rgb, y.facade_rgb) and np.array_equal(x.roof_rgb, y.roof_rgb)
        assert x.cues is None and y.cues is not None
    # the satellite masks (instance ids) are the same: the cues lie inside the footprints
    assert np.array_equal(cities[1].sat.instance, cities[version].sat.instance)


def test_version_3_marks_one_side_and_keeps_the_facade_colour_on_the_others(cities):
    city = cities[3].city
    marked_sides = set()
    for b in city.buildings:
        cues = b.cues
        assert cues.marked_side in (0, 1, 2, 3)
        marked_sides.add(cues.marked_side)
        others = [k for k in range(4) if k != cues.marked_side]
        assert np.array_equal(cues.side_rgb[others], np.tile(b.facade_rgb, (3, 1)))
        assert np.abs(cues.side_rgb[cues.marked_side] - b.facade_rgb).max() > 0.1, (b.id, cues.side_rgb)
        # the marked side's roof band is wider than version 2's trim, and within its bounds
        thinnest = min(float(min(np.linalg.norm(r[1] - r[0]), np.linalg.norm(r[3] - r[0]))) for r in b.rects)
        assert min(max(1.2, 0.22 * thinnest), 0.3 * thinnest) == pytest.approx(cues.trim_m)
        # only the marked side's edges carry a band: its quads are coloured with the accent, none other
        marked_edges = int((cues.edge_side == cues.marked_side).sum())
        flat = (city.mesh.instance == b.id) & (city.mesh.material == 0)
        accent = np.all(city.mesh.albedo[flat] == cues.side_rgb[cues.marked_side], axis=1)
        assert int(accent.sum()) == 2 * marked_edges   # two triangles per band quad
    assert marked_sides == {0, 1, 2, 3}
    from gageo.synthcity.buildings import draw_cues

    with pytest.raises(ValueError, match="dataset version 4 has no cues"):
        draw_cues(city.buildings[0], np.random.default_rng(0), np.zeros(2), version=4)
    # the roof structure and the door are drawn as version 2 draws them (after the marked side)
    for two, three in zip(cities[2].city.buildings, city.buildings):
        assert two.cues.marked_side is None
        assert three.cues.roof_box.shape == two.cues.roof_box.shape == (4, 2)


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


def test_version_1_roofs_hide_the_heading_and_versions_2_and_3_roofs_show_it(cities):
    symmetric = 0
    for bid in sorted(cities[1].sat_boxes):
        if cities[1].sat_visible.get(bid, 0) < 0.9:
            continue
        one, two, three = (building_symmetry(cities[v], bid) for v in (1, 2, 3))
        assert one.iou == two.iou == three.iou   # the same footprints
        turns = one.symmetric_turns(0.9)
        if cities[1].city.building_index[bid].shape == "rect":
            assert 180 in turns, (bid, one.iou)   # a rectangle maps onto itself under a half turn
        for turn in turns:
            symmetric += 1
            assert one.roof_diff[turn] == 0.0      # a flat roof of one colour
            assert two.roof_diff[turn] > 8.0, (bid, turn, two.roof_diff)
            assert three.roof_diff[turn] > 8.0, (bid, turn, three.roof_diff)
    assert symmetric >= 5


def test_config_selects_the_version_and_its_own_default_folder():
    from gageo.config import compose_config

    for version, folder in ((1, "synthcity"), (2, "synthcity_v2"), (3, "synthcity_v3")):
        cfg = compose_config("train", ["print_config=false", f"data.synthcity.version={version}"])
        assert Path(cfg.data.root).name == folder
        assert SynthCitySettings.from_any(dict(cfg.data.synthcity)).version == version
    assert default_folder(1) == "synthcity" and default_folder("2") == "synthcity_v2"
    for bad in (4, "2.5", True, "x"):
        with pytest.raises(ValueError, match="SynthCity dataset versions are"):
            default_folder(bad)


def test_symmetry_script_prints_every_version(capsys):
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
    assert set(rows) == {"1", "2", "3"} and rows["1"][0] == rows["2"][0] == rows["3"][0]   # same buildings
    assert rows["1"][1] == rows["2"][1] == rows["3"][1] != "0.0%"       # same symmetric footprints
    # identical roofs: all in v1, none in v2 or v3
    assert rows["1"][2] == rows["1"][1] and rows["2"][2] == rows["3"][2] == "0.0%"
