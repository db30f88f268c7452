"""GeoLocMetrics' official pose errors under the camera diagnostics' input handling (issue 34; issue 32's
mutation tests): with the diagnostics on, update() hands per_sample_metrics boolean flags, so integer
flags given through update_samples and the camera clipping with the diagnostics off are checked here on
their own, against errors worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gageo.metrics import GeoLocMetrics

S = 100


def test_integer_pose_flags_select_the_samples_of_the_position_error():
    """Errors 0, 0 and 25 px (x off by 1/4 at S = 100); has_pose 1, 0, 1 as integers: mean 12.5."""
    n = 3
    samples = {"pred_box_cxcywh": np.tile([0.5, 0.5, 0.2, 0.2], (n, 1)),
               "gt_box_xyxy": np.tile([40.0, 40.0, 60.0, 60.0], (n, 1)),
               "pred_mask_prob": np.zeros((n, S, S), np.float32), "gt_mask": np.zeros((n, S, S), np.float32)}
    for diagnostics in (True, False):
        metric = GeoLocMetrics(S, group_keys=(), camera_diagnostics=diagnostics)
        metric.update_samples(**samples, pred_position=np.array([[0.5, 0.5], [0.5, 0.5], [0.75, 0.5]], np.float32),
                              gt_position=np.full((n, 2), 0.5, np.float32), has_pose=np.array([1, 0, 1]))
        assert metric.compute()["pos_err"] == pytest.approx(12.5, rel=1e-6), diagnostics


def test_the_camera_is_clipped_with_the_diagnostics_off():
    """GT camera (-0.25, 0.5) is clipped to (0, 0.5), where the prediction is: error 0, not 25 px."""
    outputs = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]]), "mask_logits": torch.full((1, 1, S, S), -10.0),
               "position": torch.tensor([[0.0, 0.5]])}
    batch = {"target_box": torch.tensor([[0.5, 0.5, 0.2, 0.2]]), "target_mask": torch.zeros(1, 1, S, S),
             "camera_position": torch.tensor([[-0.25, 0.5]])}
    for diagnostics in (True, False):
        metric = GeoLocMetrics(S, group_keys=(), camera_diagnostics=diagnostics)
        metric.update(outputs, batch)
        assert metric.compute()["pos_err"] == 0.0, diagnostics
