"""Camera diagnostics (issue 34, item 1) against values worked out by hand: the heatmap's cell accuracy,
calibration and argmax read-out on 3 x 3 maps whose softmax is a ratio of small integers, the rotation
split on rotations turned by known angles about the vertical, and GeoLocMetrics' accumulation of both
(flags, groups, the split bounds of pose_bounds on the kept samples, the results tables)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gageo.engine.tables import write_tables
from gageo.metrics import GeoLocMetrics
from gageo.metrics.camera_diagnostics import (
    argmax_cells,
    heatmap_diagnostics,
    rotation_split,
    split_bounds,
    target_cells,
    turned_about_vertical,
)
from gageo.metrics.pose_bounds import heading_of, pose_bounds, rotation_from_heading_pitch

S = 100
LOG4, LOG8 = math.log(4.0), math.log(8.0)


def three_maps() -> tuple[np.ndarray, np.ndarray]:
    """Three 3 x 3 logit maps (grid points 0, 0.5, 1) and their GT positions, float32.

    A: peak log 4 at (row 1, col 2), zeros elsewhere: softmax 4/12 at the peak. GT (1.0, 0.5): cell
       (round(0.5*2), round(1.0*2)) = (1, 2), the peak: cell hit, true-cell prob 1/3, argmax error 0.
    B: peak log 8 at (0, 0): softmax 8/16 = 1/2 there, 1/16 elsewhere. GT (0.9, 0.6): cell (1, 2), two
       columns away: no hit, not within one; true-cell prob 1/16; argmax (0, 0) -> error
       hypot(0.9, 0.6) * 100 = 108.17 px.
    C: peak log 4 at (0, 1). GT (-0.2, 0.3), clipped to (0, 0.3): cell (round(0.6), 0) = (1, 0), one row and
       one column away: within one cell, not a hit; softmax 1/12 at the true cell; argmax (0.5, 0) ->
       error hypot(0.5, 0.3) * 100 = 58.31 px (against the clipped GT).
    """
    maps = np.zeros((3, 3, 3), np.float32)
    maps[0, 1, 2] = LOG4
    maps[1, 0, 0] = LOG8
    maps[2, 0, 1] = LOG4
    gt = np.array([[1.0, 0.5], [0.9, 0.6], [-0.2, 0.3]], np.float32)
    return maps, gt


def test_heatmap_cells_calibration_and_argmax_readout_by_hand():
    maps, gt = three_maps()
    assert [tuple(map(int, rc)) for rc in zip(*target_cells(gt, 3))] == [(1, 2), (1, 2), (1, 0)]
    assert [tuple(map(int, rc)) for rc in zip(*argmax_cells(maps))] == [(1, 2), (0, 0), (0, 1)]
    out = heatmap_diagnostics(maps, gt, S)
    assert out["cell_acc"].tolist() == [1.0, 0.0, 0.0]
    assert out["cell_acc1"].tolist() == [1.0, 0.0, 1.0]
    assert out["peak_prob"] == pytest.approx([1 / 3, 1 / 2, 1 / 3], rel=1e-6)
    assert out["true_cell_prob"] == pytest.approx([1 / 3, 1 / 16, 1 / 12], rel=1e-6)
    assert out["pos_err_argmax"] == pytest.approx([0.0, math.hypot(0.9, 0.6) * S, math.hypot(0.5, 0.3) * S], rel=1e-6)


def test_heatmap_diagnostics_refuse_bad_shapes():
    with pytest.raises(ValueError, match=r"\[N,P,P\]"):
        heatmap_diagnostics(np.zeros((2, 3, 4), np.float32), np.zeros((2, 2)), S)
    with pytest.raises(ValueError, match="3 maps but 2 positions"):
        heatmap_diagnostics(np.zeros((3, 3, 3), np.float32), np.zeros((2, 2)), S)


def test_a_turn_about_the_vertical_moves_the_heading_only():
    rot = rotation_from_heading_pitch(np.array([0.3, -2.0]), math.radians(60.0))
    turned = turned_about_vertical(rot, 90.0)
    assert turned.dtype == np.float32
    np.testing.assert_allclose(heading_of(turned), np.array([0.3, -2.0]) + math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(turned[:, 2, 2], rot[:, 2, 2], atol=1e-7)  # the pitch (axis vs vertical) stays


def test_rotation_split_by_hand():
    """The geodesic angle between Rz(t)·R and R is |t|, so each prediction's distance to the truth and to
    its 90 / 180 degree turns is known: within 15 deg of exactly one of them, or of none."""
    gt = rotation_from_heading_pitch(np.full(7, 0.3), math.radians(90.0))
    turns = [10.0, 85.0, -95.0, 170.0, 45.0, 20.0, 0.0]  # degrees about the vertical
    pred = np.stack([turned_about_vertical(g[None], t)[0] for g, t in zip(gt, turns)])
    # the last: the half turn and a 10 deg pitch error at once (10 deg from the 180 deg confusion)
    pred[6] = turned_about_vertical(rotation_from_heading_pitch(np.array([0.3]), math.radians(80.0)), 180.0)[0]
    out = rotation_split(pred, gt)
    assert out["rot_within15"].tolist() == [1, 0, 0, 0, 0, 0, 0]
    assert out["rot_near90"].tolist() == [0, 1, 1, 0, 0, 0, 0]
    assert out["rot_near180"].tolist() == [0, 0, 0, 1, 0, 0, 1]
    # the tolerance is the boundary: 20 deg is in at 20, out at 19.9
    assert rotation_split(pred[5:6], gt[5:6], tolerance_deg=20.5)["rot_within15"].tolist() == [1]
    assert rotation_split(pred[5:6], gt[5:6], tolerance_deg=19.9)["rot_within15"].tolist() == [0]


def test_split_bounds_are_pose_bounds_renamed():
    rng = np.random.default_rng(0)
    cam = rng.uniform(0, 1, (6, 2)).astype(np.float32)
    box = np.concatenate([rng.uniform(0.2, 0.8, (6, 2)), np.full((6, 2), 0.1)], 1)
    rot = rotation_from_heading_pitch(rng.uniform(-3, 3, 6), math.radians(90.0))
    ref = pose_bounds(cam, box, rot, S)
    got = split_bounds(cam, box, rot, S)
    assert got == {"rot_err_best_constant": ref["rot_best_constant"], "rot_err_given_heading": ref["rot_given_heading"],
                   "pos_err_given_target": ref["pos_given_target"],
                   "pos_err_given_target_heading": ref["pos_given_target_heading"]}
    assert all(math.isnan(v) for v in split_bounds(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros((0, 3, 3)), S).values())


def camera_batch():
    """The three maps of ``three_maps`` plus a fourth sample without pose GT (has_pose False), with
    rotations: A exact, B turned 90 deg, C turned 180 deg, D turned 5 deg (no rotation GT for C)."""
    maps, gt = three_maps()
    maps = np.concatenate([maps, np.zeros((1, 3, 3), np.float32)])
    gt = np.concatenate([gt, [[0.5, 0.5]]]).astype(np.float32)
    rot = rotation_from_heading_pitch(np.array([0.1, 1.0, -1.0, 2.0]), math.radians(90.0))
    pred_rot = np.stack([turned_about_vertical(r[None], t)[0] for r, t in zip(rot, (0.0, 90.0, 180.0, 5.0))])
    boxes = torch.tensor([[0.5, 0.4, 0.2, 0.2], [0.3, 0.3, 0.2, 0.2], [0.6, 0.7, 0.2, 0.2], [0.5, 0.5, 0.2, 0.2]])
    outputs = {"pred_boxes": boxes[:, None], "mask_logits": torch.full((4, 1, S, S), -10.0),
               "heatmap_logits": torch.from_numpy(maps), "rotation_matrix": torch.from_numpy(pred_rot),
               "position": torch.tensor([[0.5, 0.5]] * 4)}
    batch = {"target_box": boxes, "target_mask": torch.zeros(4, 1, S, S), "camera_position": torch.from_numpy(gt),
             "rotation": torch.from_numpy(rot), "has_pose": torch.tensor([True, True, True, False]),
             "has_rotation": torch.tensor([True, True, False, True]),
             "meta": {"task_type": ["drone", "ground", "drone", "ground"]}}
    return outputs, batch


def test_geoloc_metrics_accumulate_the_diagnostics_with_flags_and_groups():
    outputs, batch = camera_batch()
    metric = GeoLocMetrics(S, group_keys=("task_type",))
    metric.update(outputs, batch)
    result = metric.compute()
    # heatmap values over the pose samples A, B, C (D has no pose GT)
    assert result["cell_acc"] == pytest.approx(1 / 3) and result["cell_acc1"] == pytest.approx(2 / 3)
    assert result["peak_prob"] == pytest.approx((1 / 3 + 1 / 2 + 1 / 3) / 3, rel=1e-6)
    assert result["true_cell_prob"] == pytest.approx((1 / 3 + 1 / 16 + 1 / 12) / 3, rel=1e-6)
    assert result["pos_err_argmax"] == pytest.approx((math.hypot(0.9, 0.6) + math.hypot(0.5, 0.3)) * S / 3, rel=1e-6)
    # tile centre (0.5, 0.5) vs A (1, 0.5), B (0.9, 0.6), C clipped (0, 0.3)
    centre = [0.5 * S, math.hypot(0.4, 0.1) * S, math.hypot(0.5, 0.2) * S]
    assert result["pos_err_centre"] == pytest.approx(sum(centre) / 3, rel=1e-6)
    # rotation split over A, B, D (C has no rotation GT): A within, B near 90, D within (5 deg)
    assert (result["rot_within15"], result["rot_near90"], result["rot_near180"]) == pytest.approx((2 / 3, 1 / 3, 0.0))
    assert result["rot_err_identity"] > 0
    # groups: drone = A, C; ground = B, D
    assert result["task/drone/cell_acc"] == pytest.approx(1 / 2) and result["task/ground/cell_acc"] == 0.0
    assert result["task/drone/rot_within15"] == 1.0 and result["task/ground/rot_near90"] == pytest.approx(1 / 2)
    # the split bounds: pose_bounds on the samples with both flags (A, B)
    keep = [0, 1]
    ref = pose_bounds(batch["camera_position"][keep].numpy(), batch["target_box"][keep].numpy(),
                      batch["rotation"][keep].numpy(), S)
    assert result["rot_err_best_constant"] == pytest.approx(ref["rot_best_constant"], rel=1e-6)
    assert result["pos_err_given_target_heading"] == pytest.approx(ref["pos_given_target_heading"], rel=1e-5)
    assert "task/drone/rot_err_best_constant" not in result  # bounds overall only
    # batching changes nothing; reset forgets the kept samples
    split = GeoLocMetrics(S, group_keys=("task_type",))
    for part in (slice(0, 2), slice(2, 4)):
        split.update({k: v[part] for k, v in outputs.items()},
                     {k: ({m: x[part] for m, x in v.items()} if k == "meta" else v[part]) for k, v in batch.items()})
    assert split.compute() == pytest.approx(result, nan_ok=True)
    split.reset()
    assert math.isnan(split.compute()["rot_err_best_constant"])


def test_a_model_without_camera_outputs_keeps_the_trivial_columns():
    """The mean-box baseline has no heatmap or rotation: its diagnostics are NaN, the trivial predictors
    and the bounds (ground truth only) are not."""
    outputs, batch = camera_batch()
    plain = {k: outputs[k] for k in ("pred_boxes", "mask_logits")}
    metric = GeoLocMetrics(S, group_keys=())
    metric.update(plain, batch)
    result = metric.compute()
    assert math.isnan(result["cell_acc"]) and math.isnan(result["rot_within15"]) and math.isnan(result["pos_err"])
    assert result["pos_err_centre"] > 0 and result["rot_err_identity"] > 0
    assert math.isfinite(result["rot_err_best_constant"])


def test_results_tables_carry_the_diagnostics(tmp_path):
    outputs, batch = camera_batch()
    metric = GeoLocMetrics(S, group_keys=())
    metric.update(outputs, batch)
    values = metric.compute()
    rows = [{"model": "GAGeo", "split": "seen", "setup": "d2s", "prompt": "point", "metrics": values}]
    paths = write_tables(rows, tmp_path, show=False)
    text = paths["md"].read_text(encoding="utf-8")
    assert "### Camera position diagnostics" in text and "### Camera rotation diagnostics" in text
    assert f"{values['cell_acc'] * 100:.1f}" in text and f"{values['pos_err_argmax']:.1f}" in text
    stored = json.loads(paths["json"].read_text(encoding="utf-8"))["rows"][0]["metrics"]
    assert stored["rot_near90"] == pytest.approx(1 / 3) and stored["pos_err_centre"] == pytest.approx(values["pos_err_centre"])
    # rows without diagnostics (an older results.json) get no camera tables
    official = {k: v for k, v in values.items() if k in ("acc50", "pos_err", "rot_err", "count")}
    text = write_tables([{**rows[0], "metrics": official}], tmp_path, show=False)["md"].read_text(encoding="utf-8")
    assert "Camera position diagnostics" not in text


def _ddp_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        outputs, batch = camera_batch()
        if rank == 1:  # this rank keeps no bound sample (no pose GT anywhere): it gathers an empty state
            batch = {**batch, "has_pose": torch.zeros(4, dtype=torch.bool)}
        metric = GeoLocMetrics(S, group_keys=())
        metric.update(outputs, batch)
        (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(metric.compute()))
    finally:
        dist.destroy_process_group()


def test_the_split_bounds_sync_across_ranks_when_one_kept_nothing(tmp_path):
    import torch.distributed as dist
    import torch.multiprocessing as mp

    from helpers.tiny import free_port

    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    outputs, batch = camera_batch()
    single = GeoLocMetrics(S, group_keys=())
    single.update(outputs, batch)
    single.update(outputs, {**batch, "has_pose": torch.zeros(4, dtype=torch.bool)})
    expected = single.compute()
    for rank in (0, 1):
        synced = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert synced == pytest.approx(expected, rel=1e-12, nan_ok=True), rank
