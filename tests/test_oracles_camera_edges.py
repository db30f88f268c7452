"""Edge cases of the camera diagnostics and read-out terms (issue 34; issue 32's mutation tests): the target
cell of a float64 position is that of its float32 rounding (the criterion's heatmap target is float32),
the refusal messages carry the counts they name, and an aux layer's read-out inputs are checked there
(the final stage's heatmap metrics check its logits first)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gageo.losses import GAGeoCriterion
from gageo.metrics import GeoLocMetrics
from gageo.metrics.camera_diagnostics import heatmap_diagnostics, target_cells


def test_target_cells_round_the_position_to_float32_first():
    # 0.62500001 is 0.625 in float32: 0.625 * 4 = 2.5 rounds half to even, to column 2 (in float64 it
    # would be 2.50000004 -> 3); likewise for the row
    row, col = target_cells(np.array([[0.62500001, 0.62500001]], np.float64), 5)
    assert col.tolist() == [2] and row.tolist() == [2]
    maps = np.zeros((1, 5, 5), np.float32)
    maps[0, 2, 2] = 1.0
    assert heatmap_diagnostics(maps, np.array([[0.62500001, 0.62500001]]), 100)["cell_acc"].tolist() == [1.0]


def test_heatmap_diagnostics_name_both_counts():
    with pytest.raises(ValueError) as info:
        heatmap_diagnostics(np.zeros((3, 2, 2), np.float32), np.zeros((1, 2)), 100)
    assert str(info.value) == "heatmap_diagnostics: 3 maps but 1 positions"


def test_an_aux_layers_readout_logits_are_checked_at_that_layer():
    crit = GAGeoCriterion(terms=("loss_heatmap_ce",), supervision_weights={3: 0.5, 5: 1.0})
    final = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]] * 2), "class_logits": torch.zeros(2, 1, 1),
             "position": torch.zeros(2, 2), "heatmap_logits": torch.zeros(2, 2, 3)}
    aux = {"layer": 3, "position": torch.zeros(2, 2), "heatmap_logits": torch.zeros(2, 1, 2, 3)}
    batch = {"target_box": torch.tensor([[0.5, 0.5, 0.2, 0.2]] * 2), "camera_position": torch.zeros(2, 2)}
    with pytest.raises(ValueError) as info:
        crit({**final, "aux_outputs": [aux]}, batch)
    assert str(info.value) == "heatmap_logits must be [B,H,W]; got (2, 1, 2, 3)"


def raw_samples(n: int = 3, size: int = 100) -> dict:
    """Samples in the official evaluator's terms (GeoLocMetrics.update_samples): boxes, empty masks."""
    return {"pred_box_cxcywh": np.tile([0.5, 0.5, 0.2, 0.2], (n, 1)),
            "gt_box_xyxy": np.tile([40.0, 40.0, 60.0, 60.0], (n, 1)),
            "pred_mask_prob": np.zeros((n, size, size), np.float32), "gt_mask": np.zeros((n, size, size), np.float32)}


def test_raw_samples_take_integer_and_column_flags_and_count_all_without_them():
    """3 x 3 maps, GT at the centre cell (1, 1): samples 0 and 2 peak there (softmax 4/12), sample 1 at
    (0, 0). Rotations: sample 0 exact, 1 a quarter turn, 2 a half turn about the vertical."""
    maps = np.zeros((3, 3, 3), np.float32)
    maps[0, 1, 1] = maps[2, 1, 1] = np.log(4.0)
    maps[1, 0, 0] = np.log(8.0)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    half = np.diag([-1.0, -1.0, 1.0]).astype(np.float32)
    gt_rot = np.stack([np.eye(3, dtype=np.float32)] * 3)
    pose = {"heatmap_logits": maps, "gt_position": np.full((3, 2), 0.5, np.float32),
            "pred_position": np.full((3, 2), 0.5, np.float32), "gt_rotation": gt_rot,
            "pred_rotation": np.stack([np.eye(3, dtype=np.float32), quarter, half])}
    flagged = GeoLocMetrics(100, group_keys=())
    # 0 / 1 integer flags as a column: pose for samples 0 and 2, rotation for samples 1 and 2
    flagged.update_samples(**raw_samples(), **pose, has_pose=np.array([[1], [0], [1]]),
                           has_rotation=np.array([[0], [1], [1]]))
    result = flagged.compute()
    assert result["cell_acc"] == 1.0 and result["peak_prob"] == pytest.approx(1 / 3, rel=1e-6)
    assert (result["rot_within15"], result["rot_near90"], result["rot_near180"]) == (0.0, 0.5, 0.5)
    # without flags every sample has both
    everyone = GeoLocMetrics(100, group_keys=())
    everyone.update_samples(**raw_samples(), **pose)
    result = everyone.compute()
    assert result["cell_acc"] == pytest.approx(2 / 3) and result["cell_acc1"] == 1.0
    assert (result["rot_within15"], result["rot_near90"], result["rot_near180"]) == pytest.approx((1 / 3, 1 / 3, 1 / 3))
    assert result["rot_err_identity"] == pytest.approx(0.0, abs=0.05)  # float32 acos near 1


def test_kept_bound_samples_are_flat_float32_rows():
    """Each update keeps one flat float32 tensor (13 values a sample: camera x, y, box centre x, y, the
    rotation's 9), the dtype every rank gathers; an update keeping nothing adds none."""
    pose = {"gt_position": np.array([[0.25, 0.75], [0.5, 0.5]], np.float32),
            "gt_rotation": np.stack([np.eye(3, dtype=np.float32)] * 2), "has_pose": np.array([True, False])}
    metric = GeoLocMetrics(100, group_keys=())
    metric.update_samples(**raw_samples(2), **pose)
    (kept,) = metric.bound_samples
    assert kept.dtype == torch.float32 and kept.shape == (13,)
    assert kept.tolist() == [0.25, 0.75, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    metric.update_samples(**raw_samples(2), **{**pose, "has_pose": np.array([False, False])})
    assert len(metric.bound_samples) == 1
