"""Oracles of the camera read-out loss terms (issue 34; issue 32's mutation tests): ``loss_position_l1``,
``loss_position_smooth_l1`` and ``loss_heatmap_ce`` on values worked out by hand — the functions alone
(clipped targets on both sides, the smooth-L1 branches, non-square maps, dtypes, flags) and through
``GAGeoCriterion`` (their default weights, the beta setting, a pose-supervised layer, the named refusals).
Binary fractions and softmaxes of small integers keep every expected value exact or a short formula."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from gageo.losses import GAGeoCriterion
from gageo.losses.criterion import ALL_TERMS, READOUT_WEIGHTS
from gageo.losses.functional import (
    heatmap_cross_entropy_layers,
    heatmap_target_cell,
    position_l1_loss_layers,
    position_smooth_l1_loss_layers,
)
from gageo.losses.stages import READOUT_TERMS

# GT camera (x, y), clipped by the terms to (0.9, 1.0) and (0.0, 0.4)
GT = [[0.9, 1.6], [-0.5, 0.4]]
FINAL = [[0.4, 0.5], [0.25, 0.4]]  # errors (-0.5, -0.5) and (0.25, 0)
AUX = [[0.9, 1.0], [0.5, 0.9]]  # errors (0, 0) and (0.5, 0.5)


# ------------------------------------------------------------------------------------------ functions
def test_position_l1_sums_both_coordinates_against_the_clipped_target():
    position = torch.tensor([FINAL, AUX])  # [L=2, B=2, 2]
    target = torch.tensor(GT)
    assert position_l1_loss_layers(position, target).tolist() == pytest.approx([(1.0 + 0.25) / 2, 0.5])
    # only the valid sample counts; none valid: zero
    assert position_l1_loss_layers(position, target, torch.tensor([False, True])).tolist() == pytest.approx([0.25, 1.0])
    assert position_l1_loss_layers(position, target, torch.tensor([False, False])).tolist() == [0.0, 0.0]
    # float32 whatever the inputs' precision
    assert position_l1_loss_layers(position.double(), target).dtype == torch.float32
    assert position_l1_loss_layers(position, target.double()).dtype == torch.float32


def test_position_smooth_l1_quadratic_within_beta_linear_beyond():
    position = torch.tensor([FINAL, AUX])
    target = torch.tensor(GT)
    # beta 0.4: |d| = 0.5 -> 0.5 - 0.2; |d| = 0.25 -> 0.25^2 / (2 * 0.4); d = 0 -> 0
    first, second = 2 * 0.3, 0.0625 / 0.8
    out = position_smooth_l1_loss_layers(position, target, beta=0.4)
    assert out.tolist() == pytest.approx([(first + second) / 2, (0.0 + 2 * 0.3) / 2])
    # the default beta 0.05: every non-zero error is linear, |d| - 0.025
    default = position_smooth_l1_loss_layers(position, target)
    assert default.tolist() == pytest.approx([(2 * 0.475 + 0.225) / 2, (2 * 0.475) / 2])
    assert position_smooth_l1_loss_layers(position, target, torch.tensor([True, False]), beta=0.4).tolist() == (
        pytest.approx([first, 0.0]))
    assert position_smooth_l1_loss_layers(position.double(), target.double()).dtype == torch.float32
    # the target is broadcast to the layers explicitly (torch warns on a size mismatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        position_smooth_l1_loss_layers(position, target)


def test_target_cell_rounds_to_the_nearest_grid_point_and_clamps():
    """3 rows x 5 columns: x on linspace(0, 1, 5) (step 1/4), y on linspace(0, 1, 3) (step 1/2)."""
    position = torch.tensor([[0.3, 0.8], [1.2, -0.3], [0.55, 0.26], [-0.4, 1.4]], dtype=torch.float64)
    row, col = heatmap_target_cell(position, 3, 5)
    assert col.tolist() == [1, 4, 2, 0]  # round(1.2), round(4.8) -> clamp 4, round(2.2), round(-1.6) -> 0
    assert row.tolist() == [2, 0, 1, 2]  # round(1.6), round(-0.6) -> 0, round(0.52), round(2.8) -> 2
    assert row.dtype == col.dtype == torch.int64


def ce_logits() -> torch.Tensor:
    """[L=2, B=2, H=2, W=3]. Final layer: sample 0 log(1,1,1,1,1,3) (probability 3/8 at cell 5 = row 1,
    col 2), sample 1 log(4,1,1,1,1,1) (4/9 at cell 0). Aux layer: flat, 1/6 everywhere."""
    final = torch.log(torch.tensor([[1.0, 1, 1, 1, 1, 3], [4.0, 1, 1, 1, 1, 1]])).reshape(2, 2, 3)
    return torch.stack([final, torch.zeros(2, 2, 3)])


def test_spatial_cross_entropy_on_a_non_square_map():
    # GT (0.9, 1.6) -> col round(1.8) = 2, row round(1.6) = 2 -> clamp 1: cell 5; (-0.5, 0.4) -> cell 0
    logits = ce_logits()
    out = heatmap_cross_entropy_layers(logits, torch.tensor(GT))
    assert out.tolist() == pytest.approx([(math.log(8 / 3) + math.log(9 / 4)) / 2, math.log(6.0)], rel=1e-6)
    valid = torch.tensor([False, True])
    assert heatmap_cross_entropy_layers(logits, torch.tensor(GT), valid).tolist() == pytest.approx(
        [math.log(9 / 4), math.log(6.0)], rel=1e-6)
    assert heatmap_cross_entropy_layers(logits.double(), torch.tensor(GT)).dtype == torch.float32
    with pytest.raises(ValueError) as info:
        heatmap_cross_entropy_layers(logits[0], torch.tensor(GT))
    assert str(info.value) == "heatmap_logits must be [L,B,H,W]; got (2, 2, 3)"


# ------------------------------------------------------------------------------------------ criterion
def readout_outputs() -> dict:
    logits = ce_logits()
    return {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]] * 2), "class_logits": torch.zeros(2, 1, 1),
            "position": torch.tensor(FINAL), "heatmap_logits": logits[0],
            "aux_outputs": [{"layer": 3, "position": torch.tensor(AUX), "heatmap_logits": logits[1]},
                            {"layer": 5}]}


def final_only(**replace) -> dict:
    return {**{k: v for k, v in readout_outputs().items() if k != "aux_outputs"}, **replace}


def loss_keys(losses: dict) -> set[str]:
    """The loss entries (the final stage also reports metrics: bbox_iou, pos_error, ...)."""
    return {k for k in losses if k == "loss" or GAGeoCriterion.term_of(k)}


def readout_batch(**extra) -> dict:
    return {"target_box": torch.tensor([[0.5, 0.5, 0.2, 0.2]] * 2), "camera_position": torch.tensor(GT), **extra}


def test_the_criterion_computes_each_readout_term_per_layer_with_its_weight():
    """Layer 3 has pose heads (5, the table's last, has none) and weight 0.5; lambdas 1, 1, 0.1."""
    crit = GAGeoCriterion(terms=READOUT_TERMS, supervision_weights={3: 0.5, 5: 1.0}, position_smooth_l1_beta=0.4)
    losses = crit(readout_outputs(), readout_batch())
    ce_final = (math.log(8 / 3) + math.log(9 / 4)) / 2
    expected = {
        "loss_position_l1": 0.625, "loss_position_smooth_l1": (0.6 + 0.0625 / 0.8) / 2, "loss_heatmap_ce": ce_final,
        "inter_3_loss_position_l1": 0.5 * 0.5, "inter_3_loss_position_smooth_l1": 0.5 * 0.3,
        "inter_3_loss_heatmap_ce": 0.5 * math.log(6.0),
    }
    assert loss_keys(losses) == {*expected, "loss"}
    assert {k: losses[k].item() for k in expected} == pytest.approx(expected, rel=1e-6)
    total = sum(v * (0.1 if k.endswith("heatmap_ce") else 1.0) for k, v in expected.items())
    assert losses["loss"].item() == pytest.approx(total, rel=1e-6)
    assert crit.expected_keys([3, 5]) == loss_keys(losses)

    # has_pose: only sample 0 counts, at every layer
    flagged = crit(readout_outputs(), readout_batch(has_pose=torch.tensor([True, False])))
    assert flagged["loss_position_l1"].item() == pytest.approx(1.0)
    assert flagged["loss_position_smooth_l1"].item() == pytest.approx(0.6)
    assert flagged["loss_heatmap_ce"].item() == pytest.approx(math.log(8 / 3), rel=1e-6)
    assert flagged["inter_3_loss_position_l1"].item() == 0.0
    assert flagged["inter_3_loss_heatmap_ce"].item() == pytest.approx(0.5 * math.log(6.0), rel=1e-6)


def test_one_readout_term_alone_and_beside_the_official_heatmap():
    alone = GAGeoCriterion(terms=("loss_position_l1",), supervision_weights={3: 0.5, 5: 1.0})
    losses = alone(readout_outputs(), readout_batch())
    assert loss_keys(losses) == {"loss", "loss_position_l1", "inter_3_loss_position_l1"}
    assert losses["loss"].item() == pytest.approx(0.625 + 0.25)
    smooth = GAGeoCriterion(terms=("loss_position_smooth_l1",))  # default beta 0.05
    out = smooth(final_only(), readout_batch())
    assert out["loss_position_smooth_l1"].item() == pytest.approx((2 * 0.475 + 0.225) / 2, rel=1e-6)
    ce = GAGeoCriterion(terms=("loss_heatmap_ce",), weights={"loss_heatmap_ce": 2.0})
    out = ce(final_only(), readout_batch())
    assert loss_keys(out) == {"loss", "loss_heatmap_ce"}
    assert out["loss"].item() == pytest.approx(2.0 * (math.log(8 / 3) + math.log(9 / 4)) / 2, rel=1e-6)
    # beside the official heatmap term (which fills the has_pose cache first): the same values
    both = GAGeoCriterion(terms=("loss_heatmap", "loss_position_l1"))
    out = both(final_only(),
               readout_batch(has_pose=torch.tensor([False, True])))
    assert out["loss_position_l1"].item() == pytest.approx(0.25)


def test_readout_weights_apply_only_to_listed_terms_and_yield_to_given_ones():
    assert READOUT_WEIGHTS == {"loss_position_l1": 1.0, "loss_position_smooth_l1": 1.0, "loss_heatmap_ce": 0.1}
    assert not set(READOUT_TERMS) & set(GAGeoCriterion().weights)
    crit = GAGeoCriterion(terms=("loss_bbox", "loss_heatmap_ce"))
    assert crit.weights["loss_heatmap_ce"] == 0.1 and "loss_position_l1" not in crit.weights
    assert GAGeoCriterion(terms=("loss_heatmap_ce",), weights={"loss_heatmap_ce": 0.7}).weights["loss_heatmap_ce"] == 0.7
    # the terms in ALL_TERMS order whatever the order given; read-outs at pose layers only
    mixed = GAGeoCriterion(terms=("loss_heatmap_ce", "loss_bbox", "loss_position_l1"))
    assert mixed.terms == mixed.active_terms == ("loss_bbox", "loss_position_l1", "loss_heatmap_ce")
    assert mixed.layer_terms(pose=True) == ("loss_bbox", "loss_position_l1", "loss_heatmap_ce")
    assert mixed.layer_terms(pose=False) == ("loss_bbox",)
    assert GAGeoCriterion.term_of("inter_3_loss_heatmap_ce") == "loss_heatmap_ce"
    assert GAGeoCriterion.term_of("loss_position_smooth_l1") == "loss_position_smooth_l1"
    assert ALL_TERMS[-3:] == READOUT_TERMS == ("loss_position_l1", "loss_position_smooth_l1", "loss_heatmap_ce")


def raised(exc_type, fn, *args, **kwargs) -> str:
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    return info.value.args[0]


def test_bad_beta_and_readout_inputs_are_refused_by_name():
    for beta in (0.0, -0.1, float("nan")):
        assert raised(ValueError, GAGeoCriterion, position_smooth_l1_beta=beta) == (
            f"position_smooth_l1_beta must be > 0; got {beta}")
    assert GAGeoCriterion(position_smooth_l1_beta=1e-3).position_smooth_l1_beta == 1e-3
    crit = GAGeoCriterion(terms=("loss_position_l1", "loss_heatmap_ce"))
    final = final_only()
    wanted = "['loss_position_l1', 'loss_heatmap_ce']"
    no_position = {k: v for k, v in final.items() if k != "position"}
    no_logits = {k: v for k, v in final.items() if k != "heatmap_logits"}
    assert raised(KeyError, crit, no_position, readout_batch()) == (
        f"outputs has no 'position', needed by the read-out term(s) {wanted}")
    assert raised(KeyError, crit, no_logits, readout_batch()) == (
        f"outputs has no 'heatmap_logits', needed by the read-out term(s) {wanted}")
    assert raised(KeyError, crit, final, {"target_box": readout_batch()["target_box"]}) == (
        f"batch has no 'camera_position', needed by the read-out term(s) {wanted}")
    assert raised(ValueError, crit, {**final, "position": torch.zeros(2, 3)}, readout_batch()) == (
        "outputs['position'] must be [B,2]; got (2, 3)")
    assert raised(ValueError, crit, {**final, "position": torch.zeros(2, 1, 2)}, readout_batch()) == (
        "outputs['position'] must be [B,2]; got (2, 1, 2)")
    assert raised(ValueError, crit, {**final, "heatmap_logits": torch.zeros(2, 1, 2, 3)}, readout_batch()) == (
        "heatmap_logits must be [B,H,W]; got (2, 1, 2, 3)")
    assert raised(ValueError, crit, final, readout_batch(has_pose=torch.tensor([True, True, False]))) == (
        "batch['has_pose'] has 3 entries for a batch of 2")
    layered = GAGeoCriterion(terms=("loss_position_l1",), supervision_weights={3: 0.5, 5: 1.0})
    aux = {**final, "aux_outputs": [{"layer": 3, "heatmap_logits": final["heatmap_logits"]}]}
    assert raised(KeyError, layered, aux, readout_batch()) == (
        "outputs['aux_outputs'][0] (layer 3) has no 'position', needed by the read-out term(s) ['loss_position_l1']")
    # a criterion without read-out terms reads neither key
    boxes_only = {k: final[k] for k in ("pred_boxes", "class_logits")}
    assert loss_keys(GAGeoCriterion(terms=("loss_bbox",))(boxes_only, readout_batch())) == {"loss", "loss_bbox"}
