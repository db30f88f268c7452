"""The pose bounds: exact on constructed samples, and the script's trivial rows equal the official metrics
of the mean-box baseline's camera on the same validation loaders."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gageo.engine.baseline import mean_box_outputs
from gageo.metrics import GeoLocMetrics
from gageo.metrics.pose_bounds import heading_of, pose_bounds, rotation_from_heading_pitch
from helpers.tiny import tiny_dataset, tiny_overrides

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "pose_bounds.py"


def _script():
    spec = importlib.util.spec_from_file_location("pose_bounds_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_heading_and_rotation_round_trip_at_every_pitch():
    heading = np.linspace(-3.0, 3.0, 7)
    for pitch in (math.radians(45), math.radians(90), math.radians(100)):
        rot = rotation_from_heading_pitch(heading, pitch)
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
        np.testing.assert_allclose(heading_of(rot), heading, atol=1e-6)


def test_a_camera_fixed_by_target_and_heading_is_found_exactly():
    rng = np.random.default_rng(0)
    n, size, pitch = 64, 112, math.radians(45)
    heading = rng.uniform(-math.pi, math.pi, n)
    target = rng.uniform(0.35, 0.65, (n, 2))
    # the camera 0.2 tiles behind the target, opposite the heading, in image axes (y down)
    camera = target - 0.2 * np.stack([np.cos(heading), -np.sin(heading)], 1)
    boxes = np.concatenate([target, np.full((n, 2), 0.1)], 1)
    out = pose_bounds(camera, boxes, rotation_from_heading_pitch(heading, pitch), size)
    assert out["count"] == n
    assert out["pos_given_target_heading"] == pytest.approx(0.0, abs=1e-3)
    assert out["offset_px"] == pytest.approx(0.2 * size, rel=1e-4)
    assert out["rot_given_heading"] < 0.05  # the official clamp: acos(1 - 1e-7) = 0.026 deg
    # uniform headings: no single rotation does better than about 90 deg (the heading error's mean)
    assert 85.0 < out["rot_best_constant"] < out["rot_identity"]
    assert out["pos_given_target"] > 0.1 * size and out["pos_tile_centre"] > 0.1 * size


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="2 cameras, 3 boxes"):
        pose_bounds(np.zeros((2, 2)), np.zeros((3, 4)), np.zeros((2, 3, 3)), 112)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def test_script_rows_agree_with_the_metrics_of_the_trivial_camera(data_root):
    from gageo.config import compose_config
    from gageo.engine.run import build_datamodule

    overrides = tiny_overrides(data_root)
    script = _script()
    bounds = script.loader_bounds(overrides, "val")
    dm = build_datamodule(compose_config("train", ["print_config=false", *overrides]))
    dm.setup("fit")
    assert sorted(bounds) == sorted(dm.val_loader_names)
    for name, loader in zip(dm.val_loader_names, dm.val_dataloader(), strict=True):
        metric = GeoLocMetrics(image_size=dm.image_size)
        for batch in loader:
            metric.update(mean_box_outputs(torch.tensor([0.5, 0.5, 0.2, 0.2]), batch, dm.image_size), batch)
        expected = metric.compute()
        assert bounds[name]["count"] == expected["count"]
        assert bounds[name]["pos_tile_centre"] == pytest.approx(expected["pos_err"], rel=1e-9)
        assert bounds[name]["rot_identity"] == pytest.approx(expected["rot_err"], rel=1e-9)
    table = script.markdown(bounds)
    assert table.count("\n") == 1 + len(bounds) and "given target + heading" in table


def test_script_command_line_on_the_test_loaders(data_root, capsys):
    _script().main(["--stage", "test", *tiny_overrides(data_root)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| loader | n |") and lines[1].startswith("|---|")
    assert {line.split(" | ")[0].lstrip("| ") for line in lines[2:]} == {
        "seen/d2s", "seen/g2s", "unseen/d2s", "unseen/g2s"}
