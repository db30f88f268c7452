"""The reduced official model (``reference/vectors/tiny_model_*``): build GAGeo from ``tiny_model.json``, load
the canonical weights strictly and compare every output of every prompt type, the deep-supervision outputs,
the backbone features / task tokens, the encoder patch tokens and the MoCo call with its state update."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from gageo.models import GAGeo, build_gageo

# README tolerances for the reduced model.
TOL = {"default": (1e-4, 1e-4), "heatmap_logits": (5e-4, 1e-4)}
TIGHT = ("pred_boxes", "bbox_scores", "position", "rotation_matrix", "yaw", "pitch", "roll")
PROMPTS = {"point": "prompt_point", "bbox": "prompt_box", "mask": "prompt_mask"}


def _tol(key: str) -> tuple[float, float]:
    if key in TIGHT:
        return 1e-5, 0.0
    return TOL.get(key, TOL["default"])


def build_from_reference(cfg: dict) -> GAGeo:
    """GAGeo with the hyper-parameters recorded in ``tiny_model.json``."""
    tiny, kw = cfg["tiny_cfg"], cfg["model_kwargs"]
    return build_gageo(
        "large", image_size=kw["img_size"], patch_size=kw["patch_size"],
        encoder_dim=tiny["dim"], encoder_depth=tiny["enc_depth"], encoder_heads=tiny["enc_heads"],
        embed_dim=tiny["dim"], depth=tiny["dec_depth"], num_heads=tiny["dec_heads"],
        num_object_tokens=kw["num_bbox_mask_queries"], num_position_tokens=kw["num_heatmap_queries"],
        supervision_layers=kw["supervision_layers"], mask_inject_mode=kw["mask_inject_mode"],
        use_global_attn_mask=kw["use_global_attn_mask"], contrastive=kw["contrastive"],
        contrastive_proj_dim=kw["contrastive_proj_dim"], contrastive_queue_size=kw["contrastive_queue_size"],
        contrastive_momentum=kw["contrastive_momentum"], contrastive_temperature=kw["contrastive_temperature"],
        sam_embed_dim=kw["sam_embed_dim"], camera_out_dim=cfg["camera_head_out_dim"],
        camera_heads=cfg["camera_decoder_heads"],
    )


@pytest.fixture(scope="module")
def reference(vectors_dir):
    cfg = json.loads((vectors_dir / "tiny_model.json").read_text())
    weights = load_file(vectors_dir / "tiny_model_weights.safetensors")
    io = load_file(vectors_dir / "tiny_model_io.safetensors")
    return cfg, weights, io


@pytest.fixture()
def model(reference):
    cfg, weights, _ = reference
    torch.manual_seed(0)
    net = build_from_reference(cfg)
    net.load_state_dict(weights, strict=True)
    assert len(weights) == cfg["weights_file_keys"]
    return net.eval()


def _inputs(io: dict, prompt: str) -> dict:
    inputs = {"query_image": io["in.front_u8"].float() / 255, "reference_image": io["in.sat_u8"].float() / 255,
              "prompt_type": prompt}
    if prompt == "point":
        inputs["prompt_point"] = io["in.point_coords"][:, 0]
    elif prompt == "bbox":
        inputs["prompt_box"] = io["in.boxes_xywh"][:, 0]
    else:
        inputs["prompt_mask"] = io["in.masks"].float()
    return inputs


def _compare(ours: dict, io: dict, prefix: str) -> int:
    compared = 0
    for key, value in ours.items():
        name = f"{prefix}.{key}"
        if name not in io or not isinstance(value, torch.Tensor):
            continue
        atol, rtol = _tol(key)
        torch.testing.assert_close(value, io[name], atol=atol, rtol=rtol, msg=lambda m, n=name: f"{n}: {m}")
        compared += 1
    return compared


def test_unique_parameter_count(model, reference):
    cfg, _, _ = reference
    assert sum(p.numel() for p in model.parameters()) == cfg["unique_params"]


def test_state_dict_names_match_reference_manifest(model, vectors_dir):
    rows = (vectors_dir / "tiny_model_state_dict.tsv").read_text().strip().splitlines()[1:]
    manifest = {r.split("\t")[0]: r.split("\t")[1] for r in rows if not r.startswith("backbone.masked_blocks.")}
    ours = {k: str(tuple(v.shape)) for k, v in model.state_dict().items()}
    assert ours == manifest


@torch.no_grad()
def test_encoder_patch_tokens(model, reference):
    _, _, io = reference
    inputs = _inputs(io, "point")
    enc = model.encode(inputs["query_image"], inputs["reference_image"])
    expected = io["out.encoder_patch_tokens"]  # views interleaved [b0-ref, b0-query, b1-ref, ...]
    torch.testing.assert_close(enc["reference_tokens"], expected[0::2], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(enc["query_tokens"], expected[1::2], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("prompt", list(PROMPTS))
@torch.no_grad()
def test_outputs_match_official(model, reference, prompt):
    _, _, io = reference
    out = model(_inputs(io, prompt), return_aux=True)
    expected_final = {k.split(".")[2] for k in io if k.startswith(f"out.{prompt}.") and k.count(".") == 2}
    assert _compare(out, io, f"out.{prompt}") == len(expected_final)
    assert out["sparse_embeddings"].shape == io[f"out.{prompt}.sparse_embeddings"].shape
    layers = sorted({int(k.split(".")[3]) for k in io if k.startswith(f"out.{prompt}.inter.")})
    assert [a["layer"] for a in out["aux_outputs"]] == layers
    for aux in out["aux_outputs"]:
        expected = {k for k in io if k.startswith(f"out.{prompt}.inter.{aux['layer']}.")}
        assert _compare(aux, io, f"out.{prompt}.inter.{aux['layer']}") == len(expected)


@pytest.mark.parametrize("prompt", list(PROMPTS))
@torch.no_grad()
def test_backbone_features_and_task_tokens(model, reference, prompt):
    _, _, io = reference
    inputs = _inputs(io, prompt)
    sparse, positions, dense = model.encode_prompt(inputs)
    features = model.encode(inputs["query_image"], inputs["reference_image"])
    bb = model.backbone(features, sparse, positions, dense)
    torch.testing.assert_close(bb["features_with_special"], io[f"out.{prompt}.backbone.features_with_registers"],
                               atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(bb["task_tokens"], io[f"out.{prompt}.backbone.learnable_out"], atol=1e-4, rtol=1e-4)


@torch.no_grad()
def test_encoder_features_can_be_reused_across_prompts(model, reference):
    _, _, io = reference
    inputs = _inputs(io, "bbox")
    direct = model(inputs, return_aux=False)
    features = model.encode(inputs["query_image"], inputs["reference_image"])
    reused = model({**inputs, "encoder_features": features}, return_aux=False)
    for key in ("pred_boxes", "mask_logits", "heatmap_logits", "rotation_matrix"):
        assert torch.equal(direct[key], reused[key])
    assert "aux_outputs" not in direct


@torch.no_grad()
def test_train_and_eval_forward_agree(model, reference):
    _, _, io = reference
    inputs = _inputs(io, "point")
    evaluated = model(inputs, return_aux=True)
    model.train()
    trained = model(inputs)
    assert "aux_outputs" in trained  # return_aux defaults to self.training
    for key in ("pred_boxes", "mask_logits", "heatmap_logits", "rotation_matrix"):
        torch.testing.assert_close(trained[key], evaluated[key], atol=1e-6, rtol=0)


@torch.no_grad()
def test_contrastive_call_and_state_update(model, reference):
    cfg, _, io = reference
    head = model.contrastive_head
    assert int(head.queue_ptr) == cfg["queue_ptr_initial"]
    inputs = _inputs(io, "point")
    for prompt in PROMPTS:  # the official runs without masks first: they must not touch the state
        model(_inputs(io, prompt), return_aux=False)
    assert int(head.queue_ptr) == cfg["queue_ptr_initial"]
    inputs["contrastive_query_mask"] = io["in.contrastive.mono_mask"].float()
    inputs["contrastive_reference_mask"] = io["in.contrastive.sat_mask"].float()
    out = model(inputs, return_aux=False)
    torch.testing.assert_close(out["contrastive_loss"].reshape(1), io["out.contrastive.contrastive_loss"],
                               atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(head.queue, io["out.contrastive.queue_after"], atol=1e-5, rtol=1e-5)
    assert torch.equal(head.queue_ptr, io["out.contrastive.queue_ptr_after"])
    for name, value in head.encoder_k.state_dict().items():
        torch.testing.assert_close(value, io[f"out.contrastive.encoder_k_after.{name}"], atol=1e-6, rtol=1e-6)


@torch.no_grad()
def test_corrected_contrastive_leaves_state_alone_in_eval(reference):
    cfg, weights, io = reference
    net = build_from_reference(cfg)
    net.load_state_dict(weights, strict=True)
    net.official_contrastive_eval_update = False
    net.eval()
    queue = net.contrastive_head.queue.clone()
    inputs = _inputs(io, "point")
    inputs["contrastive_query_mask"] = io["in.contrastive.mono_mask"].float()
    inputs["contrastive_reference_mask"] = io["in.contrastive.sat_mask"].float()
    out = net(inputs, return_aux=False)
    assert torch.equal(net.contrastive_head.queue, queue)
    assert int(net.contrastive_head.queue_ptr) == cfg["queue_ptr_initial"]
    assert torch.isfinite(out["contrastive_loss"])
