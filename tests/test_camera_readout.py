"""Camera read-out options (issue 34, item 2): each ``camera_readout`` config composes, trains a step of
the tiny network and computes what it names (its term present, the official heatmap term absent, the
gradient reaching the parts that term reads); each new loss term and the geometric placement against
values worked out by hand; and ``scale=paper`` pinned to the official recipe."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.engine.loading import build_lit_module
from gageo.losses.functional import (
    heatmap_cross_entropy_layers,
    position_l1_loss_layers,
    position_smooth_l1_loss_layers,
)
from gageo.models.heads.camera import geometric_camera_position
from gageo.synthcity.camera import relative_rotation

S = 56
READOUTS = ("heatmap_focal", "soft_argmax_l1", "soft_argmax_smooth_l1", "spatial_ce", "geometric")
# readout -> (its position term, whether the camera head predicts a distance)
EXPECTED = {
    "heatmap_focal": ("loss_heatmap", False),
    "soft_argmax_l1": ("loss_position_l1", False),
    "soft_argmax_smooth_l1": ("loss_position_smooth_l1", False),
    "spatial_ce": ("loss_heatmap_ce", False),
    "geometric": ("loss_position_l1", True),
}
POSITION_TERMS = {"loss_heatmap", "loss_position_l1", "loss_position_smooth_l1", "loss_heatmap_ce"}
OFFICIAL_TERMS = ["loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice", "loss_heatmap",
                  "loss_rotation", "loss_contrastive"]
OFFICIAL_WEIGHTS = {"loss_bbox": 5.0, "loss_giou": 2.0, "loss_class": 2.0, "loss_mask_bce": 2.0, "loss_mask_dice": 5.0,
                    "loss_heatmap": 0.1, "loss_rotation": 0.1, "loss_contrastive": 0.1}


# ------------------------------------------------------------------------------------------ loss oracles
def test_position_l1_by_hand():
    """|dx| + |dy| against the GT clipped to [0, 1]: (0.3 + 0.2) and, against (1.2, 0) -> (1, 0), (0.1 + 0.1)."""
    pred = torch.tensor([[[0.2, 0.3], [0.9, 0.1]]], requires_grad=True)
    gt = torch.tensor([[0.5, 0.5], [1.2, 0.0]])
    assert position_l1_loss_layers(pred, gt).item() == pytest.approx((0.5 + 0.2) / 2, rel=1e-6)
    assert position_l1_loss_layers(pred, gt, torch.tensor([True, False])).item() == pytest.approx(0.5, rel=1e-6)
    none = position_l1_loss_layers(pred, gt, torch.tensor([False, False]))
    none.sum().backward()  # a connected zero: DDP sees every parameter used
    assert none.item() == 0.0 and pred.grad is not None and float(pred.grad.abs().sum()) == 0.0


def test_position_smooth_l1_by_hand():
    """Per coordinate |d| - beta/2 beyond beta, d²/(2 beta) within; beta = 0.05, summed over (x, y)."""
    pred = torch.tensor([[[0.2, 0.3], [0.52, 0.1]]])
    gt = torch.tensor([[0.5, 0.5], [0.5, 0.0]])
    first = (0.3 - 0.025) + (0.2 - 0.025)
    second = 0.5 * 0.02**2 / 0.05 + (0.1 - 0.025)
    assert position_smooth_l1_loss_layers(pred, gt, beta=0.05).item() == pytest.approx((first + second) / 2, rel=1e-5)
    # a larger beta makes the small error quadratic too
    assert position_smooth_l1_loss_layers(pred[:, 1:], gt[1:], beta=0.5).item() == pytest.approx(
        0.5 * 0.02**2 / 0.5 + 0.5 * 0.1**2 / 0.5, rel=1e-5)


def test_spatial_cross_entropy_by_hand():
    """Layer 0: logits log(1, 3, 4, 2) on a 2 x 2 map -> softmax (0.1, 0.3, 0.4, 0.2); the camera at (1, 0)
    is cell (row 0, col 1), probability 0.3. Layer 1: a flat map, probability 1/4."""
    logits = torch.stack([torch.log(torch.tensor([[1.0, 3.0], [4.0, 2.0]])), torch.zeros(2, 2)])[:, None]
    loss = heatmap_cross_entropy_layers(logits, torch.tensor([[1.0, 0.0]]))
    assert loss.tolist() == pytest.approx([-math.log(0.3), math.log(4.0)], rel=1e-6)
    # the target cell is the nearest grid point: (0.4, 0.6) -> (row 1, col 0), probability 0.4
    assert heatmap_cross_entropy_layers(logits[:1], torch.tensor([[0.4, 0.6]])).item() == pytest.approx(-math.log(0.4), rel=1e-6)
    with pytest.raises(ValueError, match=r"\[L,B,H,W\]"):
        heatmap_cross_entropy_layers(logits[0], torch.tensor([[1.0, 0.0]]))


def test_geometric_position_stands_behind_the_target_opposite_the_heading():
    """SynthCity's convention (gageo.synthcity.camera): yaw is the heading in the satellite image from
    image-right towards image-down; a camera looking along yaw at the target stands distance behind it."""
    centre = torch.tensor([[0.5, 0.5]] * 4)
    distance = torch.tensor([0.2, 0.1, 0.3, 0.25])
    yaw_pitch = [(0.0, 90.0), (90.0, 90.0), (180.0, 45.0), (-45.0, 90.0)]  # ground, ground, drone, ground
    rotation = torch.from_numpy(np.stack([relative_rotation(y, p, 0.0) for y, p in yaw_pitch])).float()
    got = geometric_camera_position(centre, rotation, distance)
    h = 0.25 / math.sqrt(2)
    expected = [[0.3, 0.5], [0.5, 0.4], [0.8, 0.5], [0.5 - h, 0.5 + h]]
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, torch.tensor(expected), atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------ configs
def _compose(readout: str, *more: str):
    return compose_config("train", [f"camera_readout={readout}", f"data.image_size={S}", "print_config=false", *more])


@pytest.mark.parametrize("readout", READOUTS)
def test_each_readout_composes_its_term_and_head(readout):
    cfg = _compose(readout)
    term, distance = EXPECTED[readout]
    terms = list(cfg.model.criterion.terms)
    assert terms == [term if t == "loss_heatmap" else t for t in OFFICIAL_TERMS]
    assert cfg.model.net.settings.camera_distance is distance
    assert cfg.model.net.camera_head.distance_output is distance
    # only the weight of its own term is added; the official weights stay
    weights = OmegaConf.to_container(cfg.model.criterion.weights)
    assert {k: v for k, v in weights.items() if k in OFFICIAL_WEIGHTS} == OFFICIAL_WEIGHTS
    assert set(weights) - set(OFFICIAL_WEIGHTS) == ({term} - {"loss_heatmap"})


def test_a_loss_without_camera_terms_drops_the_readout_term_too():
    cfg = _compose("spatial_ce", "loss=grounding")
    assert not POSITION_TERMS & set(cfg.model.criterion.terms)


def test_paper_scale_is_the_official_recipe():
    """scale=paper composes the official criterion (terms, weights, settings) and the official heads, and
    trains on tiles that show their target only (no target-free tiles: presence off)."""
    cfg = compose_config("train", ["scale=paper", "print_config=false"])
    assert cfg.hydra.runtime.choices["presence"] == "off" and cfg.data.presence.kind == "off"
    assert float(cfg.data.presence.rate) == 0.0
    criterion = OmegaConf.to_container(cfg.model.criterion, resolve=True)
    assert cfg.camera_readout.position_term == "loss_heatmap"
    assert criterion["terms"] == OFFICIAL_TERMS and criterion["weights"] == OFFICIAL_WEIGHTS
    assert criterion["supervision_weights"] == [0.1, 0.3, 0.6]
    assert {k: criterion[k] for k in ("matcher_cost_class", "matcher_cost_bbox", "matcher_cost_giou", "focal_alpha",
                                      "focal_gamma", "heatmap_sigma", "heatmap_focal_alpha", "heatmap_focal_beta",
                                      "smooth_rotation")} == {
        "matcher_cost_class": 1.0, "matcher_cost_bbox": 5.0, "matcher_cost_giou": 2.0, "focal_alpha": 0.25,
        "focal_gamma": 2.0, "heatmap_sigma": 0.05, "heatmap_focal_alpha": 2.0, "heatmap_focal_beta": 4.0,
        "smooth_rotation": True}
    assert cfg.model.net.settings.camera_distance is False and cfg.model.net.camera_head.distance_output is False
    # the official heatmap head: plain dot-product logits (the laptop recipe departs: heatmap_logits)
    assert cfg.model.net.settings.heatmap_logits == "dot" and cfg.model.net.heatmap_head.logits == "dot"
    import hydra

    built = hydra.utils.instantiate(cfg.model.criterion)
    assert built.active_terms == tuple(OFFICIAL_TERMS)
    with torch.device("meta"):
        net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    assert not hasattr(net.camera_head, "distance_head")
    assert not any("distance" in name for name, _ in net.named_parameters())
    assert net.heatmap_head.logits == "dot" and not any("logit_scale" in name for name, _ in net.named_parameters())


# ------------------------------------------------------------------------------------------ training step
def _rotation(g: torch.Generator) -> torch.Tensor:
    yaw = float(torch.rand((), generator=g)) * 360.0 - 180.0
    return torch.tensor(relative_rotation(yaw, 90.0, 0.0), dtype=torch.float32)


def make_batch(seed: int = 0, b: int = 3) -> dict:
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    batch = {
        "query_image": rnd(b, 3, S, S), "reference_image": rnd(b, 3, S, S),
        "prompt_point": 8 + rnd(b, 2) * 40, "prompt_type": "point",
        "target_box": torch.cat([0.3 + rnd(b, 2) * 0.4, 0.15 + rnd(b, 2) * 0.3], 1),
        "target_mask": torch.zeros(b, 1, S, S), "camera_position": rnd(b, 2),
        "rotation": torch.stack([_rotation(g) for _ in range(b)]),
        "has_pose": torch.ones(b, dtype=torch.bool), "has_rotation": torch.ones(b, dtype=torch.bool),
    }
    batch["target_mask"][:, 0, 10:30, 12:40] = 1
    return batch


def _grad_norm(module: torch.nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("readout", READOUTS)
def test_a_training_step_computes_the_readouts_term(readout):
    term, distance = EXPECTED[readout]
    torch.manual_seed(0)
    lit = build_lit_module(_compose(readout).model)
    assert term in lit.criterion.active_terms
    net, criterion = lit.net, lit.criterion
    net.train()
    assert hasattr(net.camera_head, "distance_head") is distance
    batch = make_batch()
    outputs = net(lit.net_inputs(batch, "point"))
    losses = criterion(outputs, batch)
    layers = sorted(net.supervision_layers)
    pose_layers = layers[:-1]  # the last supervised layer has no pose heads
    assert term in losses and not (POSITION_TERMS - {term}) & set(losses)
    assert {f"inter_{layer}_{term}" for layer in pose_layers} <= set(losses)
    assert f"inter_{layers[-1]}_{term}" not in losses
    if distance:  # the geometric position: box centre - distance x heading direction
        expected = geometric_camera_position(outputs["pred_boxes"][:, 0, :2], outputs["rotation_matrix"],
                                             outputs["camera_distance"])
        torch.testing.assert_close(outputs["position"], expected)
        assert "soft_argmax_position" in outputs
    else:
        assert "camera_distance" not in outputs and "soft_argmax_position" not in outputs
    # the term's own gradient: the parts it reads, and not the others
    net.zero_grad()
    losses[term].backward(retain_graph=True)
    assert _grad_norm(net.backbone) > 0
    if distance:
        assert _grad_norm(net.camera_head.distance_head) > 0
        assert _grad_norm(net.camera_head.camera_head.fc_rot) > 0  # the heading
        assert _grad_norm(net.bbox_head) > 0                        # the box centre
        assert _grad_norm(net.heatmap_head) == 0
    else:
        assert _grad_norm(net.bbox_head) == 0 and _grad_norm(net.camera_head) == 0
    # one optimizer step on the whole objective runs and changes the weights
    net.zero_grad()
    before = [p.detach().clone() for p in net.parameters()]
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    losses["loss"].backward()
    optimizer.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, net.parameters()))


def test_onnx_export_refuses_the_geometric_readout_by_name():
    """The ONNX graph leaves the rotation's SVD outside (finish_rotation), so a position built from the
    orthogonalised rotation cannot be in it: refused with the setting named, torch.export stays open."""
    from gageo.export.core import ExportedGAGeo
    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo("tiny", image_size=S, camera_distance=True)
    with pytest.raises(ValueError, match="camera_distance=true"):
        ExportedGAGeo(net, "point", raw_rotation=True)
    wrapper = ExportedGAGeo(net, "point")  # the torch.export form keeps the whole forward
    outputs = dict(zip(wrapper.output_names, wrapper(*wrapper.example_inputs(1)), strict=True))
    assert outputs["position"].shape == (1, 2)
