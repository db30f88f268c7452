"""GAGeoCriterion against the official DETRCriterion vectors (``reference/vectors/losses.*``), plus its switches.

Cases A (one query, 168^2 masks) and B (two queries with non-trivial matching, 84^2 predictions vs 168^2
targets, stage 11 absent) must reproduce every key the official criterion returns, to rtol 1e-5 /
atol 1e-6. The toggle tests check that a switched-off term is neither computed nor returned and that the
four loss-ablation configs in ``conf/loss/`` build exactly the intended objective.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import load_file

from gageo.losses import GAGeoCriterion, HungarianMatcher, rotation_geodesic_angle
from gageo.losses.criterion import TERMS

RTOL, ATOL = 1e-5, 1e-6
# Official criterion kwargs that are ours too, under the same name.
SHARED_KWARGS = ("matcher_cost_class", "matcher_cost_bbox", "matcher_cost_giou", "smooth_rotation")
GROUNDING = ["loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice"]


@pytest.fixture(scope="module")
def loss_vectors(vectors_dir: Path):
    return load_file(vectors_dir / "losses.safetensors"), json.loads((vectors_dir / "losses.json").read_text())


def official_kwargs(spec: dict) -> dict:
    """The official criterion's settings as ours: its switches become the list of terms, its weight_* the
    weight per term, its (supervision_layers, supervision_weights) the weight per layer."""
    k = spec["criterion_kwargs"]
    terms = list(GROUNDING)
    if k["use_rot_pos_supervision"]:
        terms += (["loss_heatmap"] if k["use_heatmap_loss"] else []) + ["loss_rotation"]
    if k["use_contrastive_loss"]:
        terms.append("loss_contrastive")
    layers = k["supervision_layers"] if k["use_deep_supervision"] else []
    return {"terms": terms, "weights": {f"loss_{t[5:]}": k[f"weight_{t[5:]}"] for t in TERMS},
            "supervision_weights": dict(zip(layers, k["supervision_weights"])),
            **{name: k[name] for name in SHARED_KWARGS}}


def without(terms: set[str]) -> dict:
    return {"terms": [t for t in TERMS if t not in terms]}


def case_inputs(tensors: dict, case: str) -> tuple[dict, dict]:
    """Official vector names -> our output dict (``aux_outputs`` list) and batch (``gageo.data.schema``)."""
    prefix = f"{case}.pred."
    outputs: dict = {}
    stages: dict[int, dict] = {}
    for name, value in tensors.items():
        if not name.startswith(prefix):
            continue
        rest = name[len(prefix):]
        if rest.startswith("inter."):
            _, layer, key = rest.split(".", 2)
            stages.setdefault(int(layer), {"layer": int(layer)})[key] = value.clone()
        else:
            outputs[rest] = value.clone()
    outputs["aux_outputs"] = [stages[layer] for layer in sorted(stages)]
    target = f"{case}.target."
    batch = {
        "target_box": tensors[target + "sat_bbox"].clone(),
        "target_mask": tensors[target + "sat_mask"].float(),
        "camera_position": tensors[target + "camera_position"].clone(),
        "rotation": tensors[target + "rotation_matrix"].clone(),
    }
    batch["has_pose"] = torch.ones(batch["target_box"].shape[0], dtype=torch.bool)
    batch["has_rotation"] = batch["has_pose"].clone()
    return outputs, batch


@pytest.mark.parametrize("case", ["A", "B"])
def test_matches_official_criterion(loss_vectors, case):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, case)
    expected = spec["cases"][case]["expected"]
    result = GAGeoCriterion(**official_kwargs(spec))(outputs, batch)
    assert set(result) == set(expected), f"keys differ: {sorted(set(result) ^ set(expected))}"
    for key, value in expected.items():
        assert float(result[key]) == pytest.approx(value, rel=RTOL, abs=ATOL), key


def test_case_shapes_are_the_documented_ones(loss_vectors):
    """The vectors exercise what the README says: Q=2 in B, 84^2 predictions vs 168^2 targets, stage 11 absent."""
    tensors, spec = loss_vectors
    b = spec["cases"]["B"]
    outputs, batch = case_inputs(tensors, "B")
    assert outputs["pred_boxes"].shape[1] == b["Q"] > 1
    assert outputs["mask_logits"].shape[-1] == b["mask_size_pred"] != batch["target_mask"].shape[-1]
    assert [aux["layer"] for aux in outputs["aux_outputs"]] == b["intermediate_stages"]
    assert set(spec["criterion_kwargs"]["supervision_layers"]) - set(b["intermediate_stages"])


def test_hungarian_matching_picks_official_queries(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "B")
    kw = spec["criterion_kwargs"]
    matcher = HungarianMatcher(kw["matcher_cost_class"], kw["matcher_cost_bbox"], kw["matcher_cost_giou"])
    matched = matcher(outputs["pred_boxes"], outputs["class_logits"], batch["target_box"])
    assert matched.tolist() == spec["cases"]["B"]["matched_query_per_sample"]
    # Non-trivial: the matched query is not simply the one with the highest objectness everywhere.
    assert len(set(matched.tolist())) > 1


def test_total_is_the_weighted_sum_and_contrastive_is_taken_from_the_outputs(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    criterion = GAGeoCriterion(**official_kwargs(spec))
    result = criterion(outputs, batch)
    weight = spec["criterion_kwargs"]["weight_contrastive"]
    assert torch.equal(result["loss_contrastive"], outputs["contrastive_loss"])
    weighted = criterion.weighted_terms(result)
    assert float(weighted["loss_contrastive"]) == pytest.approx(weight * float(outputs["contrastive_loss"]))
    assert float(sum(weighted.values())) == pytest.approx(float(result["loss"]), rel=1e-6)
    # Stage values already carry w_l: their contribution is lambda_term * value.
    first = f"inter_{outputs['aux_outputs'][0]['layer']}_loss_bbox"  # the first stage present in the data
    assert float(weighted[first]) == pytest.approx(spec["criterion_kwargs"]["weight_bbox"] * float(result[first]))
    del outputs["contrastive_loss"]
    without = criterion(outputs, batch)
    assert "loss_contrastive" not in without
    assert float(result["loss"] - without["loss"]) == pytest.approx(
        weight * spec["contrastive"]["loss"], rel=1e-4)


def test_loss_backpropagates_to_every_prediction(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    leaves = [outputs["pred_boxes"], outputs["class_logits"], outputs["mask_logits"],
              outputs["heatmap_logits"], outputs["rotation_matrix"], outputs["aux_outputs"][0]["heatmap_logits"]]
    for leaf in leaves:
        leaf.requires_grad_(True)
    GAGeoCriterion(**official_kwargs(spec))(outputs, batch)["loss"].backward()
    for leaf in leaves:
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all() and leaf.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("switch", "gone"),
    [
        (without({"loss_heatmap", "loss_rotation"}), {"loss_heatmap", "loss_rotation"}),
        (without({"loss_heatmap"}), {"loss_heatmap"}),
        (without({"loss_contrastive"}), {"loss_contrastive"}),
        ({"weights": {"loss_giou": 0.0}}, {"loss_giou"}),
        ({"weights": {"loss_class": 0.0}}, {"loss_class"}),
        ({"weights": {"loss_mask_dice": 0.0, "loss_mask_bce": 0.0}}, {"loss_mask_dice", "loss_mask_bce"}),
        ({"weights": {"loss_rotation": 0.0}}, {"loss_rotation"}),
    ],
)
def test_switched_off_term_is_not_computed_nor_returned(loss_vectors, switch, gone):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    reference = GAGeoCriterion(**official_kwargs(spec))
    full = reference(outputs, batch)
    kwargs = official_kwargs(spec)
    criterion = GAGeoCriterion(**{**kwargs, **switch, "weights": {**kwargs["weights"], **switch.get("weights", {})}})
    result = criterion(outputs, batch)
    dropped = {k for k in full if criterion.term_of(k) in gone}
    assert dropped and not dropped & set(result)
    assert set(result) == set(full) - dropped
    # The remaining terms are unchanged and the total is exactly what is left.
    for key in set(result) - {"loss"}:
        assert torch.allclose(result[key], full[key]), key
    assert float(result["loss"]) == pytest.approx(
        float(full["loss"]) - sum(float(v) for k, v in reference.weighted_terms(full).items() if k in dropped),
        rel=1e-5)


def test_deep_supervision_off_and_unknown_layers(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    # No deep supervision = a network that returns no intermediate outputs.
    off = GAGeoCriterion(**official_kwargs(spec))({k: v for k, v in outputs.items() if k != "aux_outputs"}, batch)
    assert not [k for k in off if k.startswith("inter_")]
    # A layer the outputs carry but the weights do not name is an error, not silently skipped.
    with pytest.raises(ValueError, match=r"no weight for layer\(s\) \[11\]"):
        GAGeoCriterion(**{**official_kwargs(spec), "supervision_weights": {4: 0.5, 17: 1.0}})(outputs, batch)
    # The supervised layers are the network's; pose terms skip the last one.
    outputs["aux_outputs"] = [aux for aux in outputs["aux_outputs"] if aux["layer"] in (4, 17)]
    criterion = GAGeoCriterion(**{**official_kwargs(spec), "supervision_weights": [0.5, 1.0]})
    result = criterion(outputs, batch)
    assert {k.split("_")[1] for k in result if k.startswith("inter_")} == {"4", "17"}
    assert "inter_17_loss_heatmap" not in result and "inter_4_loss_heatmap" in result
    official = GAGeoCriterion(**official_kwargs(spec))(outputs, batch)
    assert float(result["inter_4_loss_bbox"]) == pytest.approx(float(official["inter_4_loss_bbox"]) / 0.1 * 0.5)


def test_samples_without_pose_contribute_nothing_and_stay_connected(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    criterion = GAGeoCriterion(**official_kwargs(spec))
    keep = torch.tensor([True, False, True, False])
    batch["has_pose"], batch["has_rotation"] = keep.clone(), keep.clone()
    masked = criterion(outputs, batch)
    # Equal to the loss of the sub-batch of valid samples.
    sub_out = {k: v[keep] for k, v in outputs.items() if k not in ("aux_outputs", "contrastive_loss")}
    sub_batch = {k: v[keep] for k, v in batch.items()}
    sub = criterion(sub_out, sub_batch)
    for key in ("loss_heatmap", "loss_rotation", "pos_error", "rotation_error_deg", "heatmap_center_prob"):
        assert float(masked[key]) == pytest.approx(float(sub[key]), rel=1e-6), key
    # ...while the grounding terms still use every sample.
    assert float(masked["loss_bbox"]) != pytest.approx(float(sub["loss_bbox"]))
    # No sample with pose: exactly zero, still part of the graph, zero gradient.
    batch["has_pose"] = torch.zeros(4, dtype=torch.bool)
    batch["has_rotation"] = torch.zeros(4, dtype=torch.bool)
    outputs["heatmap_logits"].requires_grad_(True)
    outputs["rotation_matrix"].requires_grad_(True)
    result = criterion(outputs, batch)
    for key in ("loss_heatmap", "loss_rotation"):
        assert float(result[key].detach()) == 0.0 and result[key].requires_grad, key
    (result["loss_heatmap"] + result["loss_rotation"]).backward()
    assert torch.count_nonzero(outputs["heatmap_logits"].grad) == 0
    assert torch.count_nonzero(outputs["rotation_matrix"].grad) == 0


def test_bad_target_box_names_the_field(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    batch["target_box"][2, 2] = 0.0
    with pytest.raises(ValueError, match=r"target_box'\]\[2\]"):
        GAGeoCriterion(**official_kwargs(spec))(outputs, batch)


def test_missing_output_for_an_enabled_term_is_a_clear_error(loss_vectors):
    tensors, spec = loss_vectors
    outputs, batch = case_inputs(tensors, "A")
    del outputs["heatmap_logits"]
    with pytest.raises(KeyError, match="heatmap_logits"):
        GAGeoCriterion(**official_kwargs(spec))(outputs, batch)
    with pytest.raises(ValueError, match="one weight per supervised layer of the network"):
        GAGeoCriterion(supervision_weights=[0.1, 0.3, 0.6]).bind_network(SimpleNamespace(supervision_layers=[1, 2]))
    with pytest.raises(ValueError, match="unknown loss term"):
        GAGeoCriterion(terms=["loss_bbox", "loss_boxes"])


def test_rotation_geodesic_angle():
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    angle = math.radians(30.0)
    rz = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                       [0.0, 0.0, 1.0]], dtype=torch.float64)
    result = rotation_geodesic_angle(eye, torch.stack([eye[0], rz]))
    assert float(result[0]) == pytest.approx(math.acos(1 - 1e-7), rel=1e-9)  # clamp, as officially
    assert float(result[1]) == pytest.approx(angle, rel=1e-9)
    # In float32 the clamp bound rounds to 1 - 2^-23, as in the official training logs.
    assert float(rotation_geodesic_angle(eye.float(), eye.float())[0]) == pytest.approx(
        math.acos(1 - 2.0**-23), rel=1e-3)


# ---------------------------------------------------------------- the four ablation configs
ABLATION_ROWS = {
    "grounding": ({"loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice"}, False, False),
    "deep_supervision": ({"loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice"}, True, False),
    "contrastive": ({"loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice",
                     "loss_contrastive"}, True, True),
    "full": (set(TERMS), True, True),
}


def compose_loss_config(tmp_path: Path, row: str) -> dict:
    """The model node of the training config with loss-ablation row ``row``."""
    from omegaconf import OmegaConf

    from gageo.config import compose_config

    cfg = compose_config("train", [f"+loss_ablation={row}", "size=large"], output_dir=tmp_path)
    return OmegaConf.to_container(cfg.model, resolve=True)


@pytest.mark.parametrize("row", list(ABLATION_ROWS))
def test_loss_ablation_configs_build_the_intended_objective(loss_vectors, tmp_path, row):
    from hydra.utils import instantiate

    tensors, spec = loss_vectors
    layers = spec["criterion_kwargs"]["supervision_layers"]
    model = compose_loss_config(tmp_path, row)  # the large preset's layers are the official ones
    terms, deep, contrastive = ABLATION_ROWS[row]
    criterion = instantiate(model["criterion"])
    assert isinstance(criterion, GAGeoCriterion)
    assert model["net"]["settings"]["supervision_layers"] == (layers if deep else [])
    assert model["net"]["settings"]["contrastive"] is contrastive
    assert criterion.uses_contrastive is contrastive
    criterion.bind_network(SimpleNamespace(supervision_layers=model["net"]["settings"]["supervision_layers"]))
    outputs, batch = case_inputs(tensors, "A")
    if not deep:  # the network builds no intermediate heads for this row
        outputs.pop("aux_outputs")
    result = criterion(outputs, batch)
    final = {k for k in result if k in TERMS}
    assert final == terms
    inter = {k for k in result if k.startswith("inter_")}
    if deep:
        pose_layers = [layer for layer in layers if layer != max(layers)]
        expected_inter = {f"inter_{layer}_{t}" for layer in layers for t in terms & {
            "loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice"}}
        expected_inter |= {f"inter_{layer}_{t}" for layer in pose_layers for t in terms & {
            "loss_heatmap", "loss_rotation"}}
        assert inter == expected_inter
    else:
        assert not inter
    assert set(result) - {"loss"} - final - inter <= set(spec["cases"]["A"]["expected"])
    assert criterion.expected_keys(layers if deep else ()) == final | inter | {"loss"}
    if row == "full":
        for key, value in spec["cases"]["A"]["expected"].items():
            assert float(result[key]) == pytest.approx(value, rel=RTOL, abs=ATOL), key
