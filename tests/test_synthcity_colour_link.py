"""The colour link between the views (``gageo.synthcity.colour_link``): the share of tile blocks nearer in
colour to the query's target than the tile's target, worked out on planted images; bad input named; read
from a generated folder; version 2's hue per side weakens the link that version 1 has (the finding
``docs/synthcity.md`` reports at full size); the script prints a row per folder and setup."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from gageo.synthcity import SynthCitySettings, generate
from gageo.synthcity.colour_link import colour_link_samples, nearer_share, summarize

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs numpy 2

TINY = dict(cities=1, unseen_cities=1, ground_pairs_per_city=6, drone_pairs_per_city=6, unseen_pairs_per_city=4,
            city_size_m=260.0, tile_extent_m=160.0, raw_size=214, workers=1)


def _planted():
    """A 4 x 4-block tile (block 2 px): the target block red, three blocks pink, the rest grey."""
    tile = np.full((8, 8, 3), 0.5, np.float32)
    tile[0:2, 0:2] = (1.0, 0.0, 0.0)                         # the target
    for r, c in ((2, 2), (4, 4), (6, 0)):
        tile[r:r + 2, c:c + 2] = (0.9, 0.3, 0.3)             # pink decoys
    tile_mask = np.zeros((8, 8), bool)
    tile_mask[0:2, 0:2] = True
    query = np.zeros((4, 4, 3), np.float32)
    query_mask = np.zeros((4, 4), bool)
    query_mask[1:3, 1:3] = True
    return tile, tile_mask, query, query_mask


def test_nearer_share_counts_the_blocks_closer_than_the_target():
    tile, tile_mask, query, query_mask = _planted()
    query[query_mask] = (1.0, 0.0, 0.0)           # the query's target looks exactly like the tile's
    distance, share = nearer_share(query, query_mask, tile, tile_mask, block=2)
    assert distance == 0.0 and share == 0.0
    query[query_mask] = (0.9, 0.3, 0.3)           # now it looks like the decoys: 3 of 16 blocks are nearer
    distance, share = nearer_share(query, query_mask, tile, tile_mask, block=2)
    assert distance == pytest.approx(np.linalg.norm([0.1, 0.3, 0.3]), rel=1e-6)
    assert share == pytest.approx(3 / 16)
    query[query_mask] = (0.5, 0.5, 0.5)           # grey: the 12 grey blocks and the 3 decoys are all nearer
    distance, share = nearer_share(query, query_mask, tile, tile_mask, block=2)
    decoy = np.linalg.norm(np.array([0.9, 0.3, 0.3]) - 0.5)
    assert decoy < distance and share == pytest.approx(15 / 16)


def test_nearer_share_names_bad_input():
    tile, tile_mask, query, query_mask = _planted()
    with pytest.raises(ValueError, match="query: the target mask is empty"):
        nearer_share(query, np.zeros_like(query_mask), tile, tile_mask)
    with pytest.raises(ValueError, match=r"tile: image \(8, 8, 3\) and mask \(4, 4\) do not match"):
        nearer_share(query, query_mask, tile, query_mask)
    with pytest.raises(ValueError, match="smaller than one 16 px block"):
        nearer_share(query, query_mask, tile, tile_mask, block=16)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("colour_link")
    return {v: generate(base / f"v{v}", SynthCitySettings(**TINY, version=v), progress=False) for v in (1, 2)}


def test_samples_are_read_from_a_generated_folder_and_version_2_weakens_the_link(folders):
    means = {}
    for version, root in folders.items():
        samples = list(colour_link_samples(root, "train_all"))
        records = json.loads((root / "json" / "train_all.json").read_text())
        assert len(samples) == len(records) > 10
        assert {s.setup for s in samples} == {"drone", "ground"}
        assert all(0.0 <= s.nearer_share <= 1.0 and s.colour_distance >= 0.0 for s in samples)
        summary = summarize(samples)
        assert sum(row["records"] for row in summary.values()) == len(samples)
        means[version] = {setup: row["nearer_share_mean"] for setup, row in summary.items()}
    # the same records and cameras: version 2's other hues on three façades of four point to other roofs
    for setup in ("drone", "ground"):
        assert means[2][setup] > means[1][setup], means


def test_a_record_whose_mask_does_not_fit_is_named(folders, tmp_path):
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(folders[1], root)
    path = root / "json" / "train_all.json"
    records = json.loads(path.read_text())
    records[2]["sate_segmentation"] = {"size": [5, 5], "counts": "04"}   # a 5 x 5 mask for a larger tile
    path.write_text(json.dumps(records))
    with pytest.raises(ValueError, match=r"train_all\.json record 2 \(.*\): tile: image .* and mask \(5, 5\) do not match"):
        list(colour_link_samples(root, "train_all"))


def test_script_prints_a_row_per_folder_and_setup(folders, capsys):
    spec = importlib.util.spec_from_file_location(
        "synthcity_colour_link", Path(__file__).resolve().parents[1] / "scripts" / "synthcity_colour_link.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main([str(folders[1]), str(folders[2]), "--split", "train_all"]) == 0
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert [(r[1].strip(), r[2].strip()) for r in rows] == [("1", "drone"), ("1", "ground"), ("2", "drone"),
                                                             ("2", "ground")]
