"""GAGeo construction and behaviour: size presets, the official full-size manifest, LR groups, gradients,
freezing, batching, π³ permutation equivariance, quirk options and input errors."""

from __future__ import annotations

import pytest
import torch

from gageo.models import SIZES, GAGeo, build_gageo
from gageo.models.backbones import Pi3Backbone

S_TINY = 112


def _batch(b: int, s: int = S_TINY, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(b, 1, s, s)
    mask[:, :, s // 4 : s // 2, s // 3 : 2 * s // 3] = 1.0
    return {
        "query_image": torch.rand(b, 3, s, s, generator=g),
        "reference_image": torch.rand(b, 3, s, s, generator=g),
        "prompt_point": torch.rand(b, 2, generator=g) * (s - 1),
        "prompt_box": torch.tensor([[10.0, 20.0, 30.0, 25.0]]).repeat(b, 1) + torch.rand(b, 1, generator=g) * 5,
        "prompt_mask": mask,
    }


def _manifest(reference_dir) -> dict[str, tuple[str, str]]:
    rows = (reference_dir / "gageo_state_dict.tsv").read_text().strip().splitlines()[1:]
    out = {}
    for row in rows:
        name, shape, dtype = row.split("\t")[:3]
        if not name.startswith("backbone.masked_blocks."):
            out[name] = (shape, dtype)
    return out


@pytest.fixture(scope="module")
def large_meta():
    with torch.device("meta"):
        return build_gageo("large", image_size=518)


def test_large_matches_official_manifest(large_meta, reference_dir):
    manifest = _manifest(reference_dir)
    ours = {k: (str(tuple(v.shape)), str(v.dtype).removeprefix("torch.")) for k, v in large_meta.state_dict().items()}
    assert sorted(set(manifest) - set(ours)) == []
    assert sorted(set(ours) - set(manifest)) == []
    assert {k: v for k, v in ours.items() if manifest[k] != v} == {}


def test_large_parameter_count_and_lr_groups(large_meta, reference_dir):
    manifest = _manifest(reference_dir)
    buffers = {name for name, _ in large_meta.named_buffers()}
    numel = {k: eval(shape) for k, (shape, _) in manifest.items()}  # "(a, b)" -> tuple
    expected = sum(int(torch.Size(shape).numel()) for k, shape in numel.items() if k not in buffers)
    assert sum(p.numel() for p in large_meta.parameters()) == expected
    groups = large_meta.param_groups()
    names = {id(p): n for n, p in large_meta.named_parameters()}
    backbone = {names[id(p)] for p in groups["backbone"]}
    new_tokens = {names[id(p)] for p in groups["new_tokens"]}
    heads = {names[id(p)] for p in groups["heads"]}
    assert backbone == {n for n in names.values() if n.startswith(("backbone.decoder.", "backbone.final_proj."))}
    assert new_tokens == {n for n in names.values() if n.startswith(
        ("backbone.learnable_queries", "backbone.register_token", "backbone.intermediate_projs.",
         "prompt_encoder.sparse_proj.", "prompt_encoder.dense_proj."))}
    frozen = {n for n, p in large_meta.named_parameters() if not p.requires_grad}
    assert all(n.startswith(("backbone.encoder.", "prompt_encoder.", "contrastive_head.encoder_k.")) for n in frozen)
    assert any(n.startswith("backbone.encoder.") for n in frozen)
    assert heads == set(names.values()) - backbone - new_tokens - frozen
    assert "contrastive_head.encoder_q.0.weight" in heads and "camera_head.camera_head.fc_rot.weight" in heads


def test_param_groups_partition_the_trainable_parameters():
    with torch.device("meta"):
        model = build_gageo("tiny")  # laptop scale: encoder and SAM prompt parts trainable
    groups = model.param_groups()
    ids = [id(p) for group in groups.values() for p in group]
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    assert len(ids) == len(set(ids)) and set(ids) == trainable
    backbone = {id(p) for p in groups["backbone"]}
    assert {id(p) for p in model.backbone.encoder.parameters()} <= backbone
    assert id(model.backbone.encoder_proj.weight) in {id(p) for p in groups["new_tokens"]}
    assert id(model.prompt_encoder.mask_downscaling[0].weight) in {id(p) for p in groups["new_tokens"]}
    assert not {id(p) for p in model.contrastive_head.encoder_k.parameters()} & set(ids)


@pytest.mark.parametrize("size", SIZES)
def test_every_size_builds_and_runs_on_meta(size):
    with torch.device("meta"):
        model = build_gageo(size, image_size=S_TINY)
        out = model({**_batch(2), "prompt_type": "box"}, return_aux=True)
    c = model.embed_dim
    assert out["reference_features"].shape == (2, (S_TINY // 14) ** 2, 2 * c)
    assert out["mask_logits"].shape == (2, 1, S_TINY, S_TINY)
    assert [a["layer"] for a in out["aux_outputs"]] == model.supervision_layers
    has_proj = model.backbone.encoder_proj is not None
    assert has_proj == (model.backbone.encoder_dim != model.backbone.embed_dim)


def test_overrides_win_over_the_preset():
    with torch.device("meta"):
        model = build_gageo("tiny", num_object_tokens=2, supervision_layers=[0, 3], contrastive=False)
    assert model.backbone.learnable_queries.shape[1] == 3
    assert sorted(model.inter_bbox_heads) == ["0", "3"] and model.contrastive_head is None
    with pytest.raises(ValueError, match="unknown GAGeo size"):
        build_gageo("huge")
    with pytest.raises(ValueError, match="supervision layer"):
        with torch.device("meta"):
            build_gageo("tiny", supervision_layers=[4])


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_gageo("tiny", image_size=S_TINY)


def _loss(out: dict) -> torch.Tensor:
    total = 0
    for entry in [out, *out.get("aux_outputs", [])]:
        for value in entry.values():
            if isinstance(value, torch.Tensor) and value.is_floating_point() and value.requires_grad:
                total = total + value.float().mean()
    return total


def test_gradients_reach_every_trainable_parameter(tiny):
    tiny.train()
    tiny.zero_grad(set_to_none=True)
    batch = _batch(4)
    for prompt in ("point", "box", "mask"):
        inputs = {**batch, "prompt_type": prompt}
        if prompt == "mask":
            inputs["contrastive_query_mask"] = batch["prompt_mask"]
            inputs["contrastive_reference_mask"] = batch["prompt_mask"]
        out = tiny(inputs)
        (_loss(out) + out.get("contrastive_loss", 0)).backward()
    no_grad = {n for n, p in tiny.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.any(p.grad != 0))}
    # by design: GAGeo's prompts never use the negative-point label or the no-mask embedding; the heatmap
    # softmax runs over one (averaged) query; the camera translation is discarded (rotation only)
    assert no_grad == {"prompt_encoder.point_embeddings.0.weight", "prompt_encoder.no_mask_embed.weight",
                       "heatmap_head.query_to_weight.weight", "heatmap_head.query_to_weight.bias",
                       "camera_head.camera_head.fc_t.weight", "camera_head.camera_head.fc_t.bias"}
    assert all(p.grad is None for p in tiny.contrastive_head.encoder_k.parameters())
    tiny.zero_grad(set_to_none=True)


def test_frozen_encoder_gets_no_gradient_and_runs_without_autograd():
    torch.manual_seed(0)
    model = build_gageo("tiny", freeze_encoder=True, contrastive=False).train()
    batch = {**_batch(2), "prompt_type": "point"}
    features = model.encode(batch["query_image"], batch["reference_image"])
    assert not features["reference_tokens"].requires_grad
    _loss(model(batch)).backward()
    assert all(p.grad is None for p in model.backbone.encoder.parameters())
    assert all(p.grad is None for name in ("pe_layer", "point_embeddings", "mask_downscaling")
               for p in getattr(model.prompt_encoder, name).parameters())
    assert model.prompt_encoder.sparse_proj[0].weight.grad is not None
    groups = model.param_groups()
    assert not any(p is q for p in model.backbone.encoder.parameters() for g in groups.values() for q in g)


@pytest.mark.parametrize("prompt", ["point", "box", "mask"])
@torch.no_grad()
def test_batched_equals_per_sample(tiny, prompt):
    tiny.eval()
    batch = {**_batch(3, seed=1), "prompt_type": prompt}
    full = tiny(batch, return_aux=True)
    for i in range(3):
        single = {k: (v[i : i + 1] if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
        one = tiny(single, return_aux=True)
        for key in ("pred_boxes", "mask_logits", "heatmap_logits", "position", "rotation_matrix"):
            torch.testing.assert_close(one[key], full[key][i : i + 1], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(one["aux_outputs"][0]["mask_logits"], full["aux_outputs"][0]["mask_logits"][i : i + 1],
                                   atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_pi3_backbone_is_permutation_equivariant():
    torch.manual_seed(0)
    backbone = Pi3Backbone(encoder_dim=32, encoder_depth=1, encoder_heads=2, embed_dim=32, depth=4, num_heads=2,
                           pos_embed_grid=4, supervision_layers=(0,)).eval()
    with torch.no_grad():  # LayerScale 0.01 and tiny registers would hide a broken swap; make them matter
        for block in backbone.decoder:
            block.ls1.gamma.uniform_(0.3, 0.7)
            block.ls2.gamma.uniform_(0.3, 0.7)
        backbone.register_token.normal_()
    b, n, c = 2, 16, 32
    a, q = torch.randn(b, n, c), torch.randn(b, n, c)
    none_tokens = torch.zeros(b, 0, c)
    none_pos = torch.zeros(b, 0, 2, dtype=torch.int64)
    kwargs = dict(prompt_tokens=none_tokens, prompt_positions=none_pos, task_tokens=none_tokens, return_layers=(0,))
    out = backbone({"reference_tokens": a, "query_tokens": q}, **kwargs)
    swapped = backbone({"reference_tokens": q, "query_tokens": a}, **kwargs)
    torch.testing.assert_close(swapped["reference_features"], out["query_features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(swapped["query_features"], out["reference_features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(swapped["intermediates"][0]["reference_patches"],
                               out["intermediates"][0]["query_patches"], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out["reference_features"], out["query_features"], atol=1e-2)


@torch.no_grad()
def test_tiny_forward_backward_batch_of_four(tiny):
    tiny.train()
    out = tiny({**_batch(4), "prompt_type": "box"})
    assert out["pred_boxes"].shape == (4, 1, 4) and out["heatmap"].shape == (4, S_TINY, S_TINY)
    assert torch.allclose(out["heatmap"].sum(dim=(1, 2)), torch.ones(4), atol=1e-4)
    eye = torch.eye(3).expand(4, 3, 3)
    torch.testing.assert_close(out["rotation_matrix"] @ out["rotation_matrix"].transpose(1, 2), eye,
                               atol=1e-5, rtol=0)
    assert ((out["pred_boxes"] >= 0) & (out["pred_boxes"] <= 1)).all()
    with torch.enable_grad():
        out = tiny({**_batch(4), "prompt_type": "point"})
        _loss(out).backward()
    assert tiny.backbone.decoder[0].attn.qkv.weight.grad is not None
    tiny.zero_grad(set_to_none=True)


@torch.no_grad()
def test_eval_skips_aux_heads_unless_asked(tiny):
    tiny.eval()
    out = tiny({**_batch(2), "prompt_type": "point"})
    assert "aux_outputs" not in out
    out = tiny({**_batch(2), "prompt_type": "point"}, return_aux=True)
    assert len(out["aux_outputs"]) == len(tiny.supervision_layers)
    last = out["aux_outputs"][-1]
    assert "rotation_matrix" not in last and "rotation_matrix" in out["aux_outputs"][0]


def _state_copy(model: GAGeo, **overrides) -> GAGeo:
    torch.manual_seed(0)
    other = build_gageo("tiny", image_size=S_TINY, **overrides)
    other.load_state_dict(model.state_dict(), strict=True)
    return other.eval()


@pytest.mark.parametrize(
    ("overrides", "prompt", "changed"),
    [
        ({"official_prompt_rope": False}, "point", "query_features"),
        ({"official_mask_resize": False}, "mask", "query_features"),
        ({"mask_inject_mode": "global_qkv"}, "mask", "query_features"),
        ({"mask_inject_mode": "pre_backbone"}, "mask", "query_features"),
        ({"use_global_attn_mask": False}, "box", "reference_features"),
    ],
)
@torch.no_grad()
def test_quirk_and_mode_options_change_behaviour(tiny, overrides, prompt, changed):
    tiny.eval()
    batch = {**_batch(2, seed=3), "prompt_type": prompt}
    batch["prompt_mask"] = (torch.rand(2, 1, S_TINY, S_TINY, generator=torch.Generator().manual_seed(1)) > 0.7).float()
    official = tiny(batch)
    other = _state_copy(tiny, **overrides)(batch)
    assert torch.isfinite(other[changed]).all()
    assert (official[changed] - other[changed]).abs().max() > 1e-6


@torch.no_grad()
def test_camera_position_option_feeds_pi3_registers(tiny):
    tiny.eval()
    corrected = _state_copy(tiny, official_camera_positions=False)
    assert (tiny.camera_head.position_offset, corrected.camera_head.position_offset) == (0, 1)
    batch = {**_batch(2, seed=4), "prompt_type": "point"}
    official, other = tiny(batch, return_aux=True), corrected(batch, return_aux=True)
    assert (official["rotation_matrix"] - other["rotation_matrix"]).abs().max() > 1e-6
    assert not torch.equal(official["aux_outputs"][0]["rotation_matrix"], other["aux_outputs"][0]["rotation_matrix"])
    # RoPE is relative: the +1 shift alone (patches only) reproduces the official result up to rounding
    feats = official["reference_features"], official["query_features"]
    shifted = corrected.camera_head(*feats)["rotation_matrix"]
    torch.testing.assert_close(shifted, official["rotation_matrix"], atol=1e-5, rtol=0)


def test_bad_inputs_raise_clear_errors(tiny):
    batch = _batch(1)
    with pytest.raises(ValueError, match="prompt_type"):
        tiny({**batch, "prompt_type": "scribble"})
    with pytest.raises(KeyError, match="prompt_box"):
        tiny({k: v for k, v in batch.items() if k != "prompt_box"} | {"prompt_type": "box"})
    with pytest.raises(ValueError, match="image_size"):
        tiny({**_batch(1, s=56), "prompt_type": "point"})
    with pytest.raises(ValueError, match="negative"):
        tiny({**batch, "prompt_point": -batch["prompt_point"] - 1, "prompt_type": "point"})


@pytest.mark.slow
def test_small_preset_runs_for_real():
    torch.manual_seed(0)
    model = build_gageo("small", image_size=S_TINY).train()
    out = model({**_batch(1), "prompt_type": "mask"})
    _loss(out).backward()
    assert torch.isfinite(out["pred_boxes"]).all() and out["reference_features"].shape[-1] == 2 * model.embed_dim
    assert model.backbone.decoder[-1].attn.qkv.weight.grad is not None
    assert all(p.grad is None for p in model.backbone.encoder.parameters())  # frozen at this size


def test_activation_checkpointing_gives_the_same_loss_and_gradients():
    torch.manual_seed(0)
    plain = build_gageo("tiny", image_size=S_TINY, contrastive=False).train()
    recomputed = build_gageo("tiny", image_size=S_TINY, contrastive=False, activation_checkpointing=True).train()
    recomputed.load_state_dict(plain.state_dict())
    inputs = {**_batch(2), "prompt_type": "mask"}
    grads = []
    for net in (plain, recomputed):
        net.zero_grad(set_to_none=True)
        out = net(inputs)
        loss = sum(v.float().mean() for entry in [out, *out["aux_outputs"]] for v in entry.values()
                   if isinstance(v, torch.Tensor) and v.is_floating_point() and v.requires_grad and v.numel())
        loss.backward()
        grads.append((loss.detach(), {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=0, atol=0)
    assert grads[0][1].keys() == grads[1][1].keys()
    for name in grads[0][1]:
        torch.testing.assert_close(grads[0][1][name], grads[1][1][name], rtol=1e-5, atol=1e-7, msg=name)


def test_gageo_is_built_from_parts_with_few_arguments():
    import inspect

    params = inspect.signature(GAGeo).parameters
    assert len(params) <= 12, list(params)
    assert list(params)[:6] == ["backbone", "prompt_encoder", "box_head", "mask_head", "heatmap_head", "camera_head"]


def _parts(**changes):
    """The parts of a small network (``build_gageo``'s, on the meta device), with some replaced."""
    with torch.device("meta"):
        net = build_gageo("tiny", image_size=S_TINY)
    from gageo.models.heads import IntermediateHeads

    parts = dict(backbone=net.backbone, prompt_encoder=net.prompt_encoder, box_head=net.bbox_head,
                 mask_head=net.mask_head, heatmap_head=net.heatmap_head, camera_head=net.camera_head,
                 contrastive_head=net.contrastive_head,
                 intermediate_heads=IntermediateHeads(net.supervision_layers, 2 * net.embed_dim))
    parts.update(changes)
    return parts, net


def test_gageo_reads_its_sizes_from_the_parts_and_checks_they_fit():
    from gageo.models.heads import BoxHead, IntermediateHeads
    from gageo.models.prompt_encoder import PromptEncoder

    parts, built = _parts()
    with torch.device("meta"):
        net = GAGeo(**parts)
        assert (net.image_size, net.grid, net.embed_dim, net.supervision_layers, net.num_object_tokens) == \
            (S_TINY, S_TINY // 14, 96, [1, 2, 3], 1)
        assert net.settings is None and built.settings["size"] == "tiny"
        with pytest.raises(ValueError, match=r"width 2 x embed_dim = 192.*'box_head': 64"):
            GAGeo(**_parts(box_head=BoxHead(64))[0])
        with pytest.raises(ValueError, match="prompt_encoder.embed_dim 64 differs"):
            GAGeo(**_parts(prompt_encoder=PromptEncoder.for_image(64, S_TINY, 14))[0])
        with pytest.raises(ValueError, match=r"layers \[1, 2\] but the backbone supervises .*\[1, 2, 3\]"):
            GAGeo(**_parts(intermediate_heads=IntermediateHeads([1, 2], 192))[0])
        with pytest.raises(ValueError, match="settings disagree with the parts: embed_dim=128"):
            GAGeo(**parts, settings={**built.settings, "embed_dim": 128})


def test_build_gageo_refuses_unknown_settings():
    with pytest.raises(TypeError, match=r"unknown setting\(s\) \['depthh'\]"):
        build_gageo("tiny", depthh=4)
