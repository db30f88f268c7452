"""Backbone variants ``vggt`` and ``worldmirror`` (and the π³ comparison): shapes, view-order behaviour,
gradients, priors, official-weight round trips at tiny size and full-size manifest parity on the meta device.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gageo.models import build_gageo
from gageo.models.backbones import get_backbone_class
from gageo.models.backbones.vggt import VGGT_PAIR_LAYERS, VGGTBackbone
from gageo.models.backbones.worldmirror import (
    WorldMirrorBackbone,
    normalize_depth_prior,
    pose_prior_vector,
)
from gageo.weights import (
    VGGT_KEY_MAP,
    WORLDMIRROR_KEY_MAP,
    WeightsError,
    load_pi3_weights,
    load_pretrained,
    load_vggt_weights,
    load_worldmirror_weights,
)

IMAGE = 56  # 4 x 4 patches: every test stays well under a second
B = 2


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These networks are tiny: one intra-op thread is fastest on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def read_manifest(path: Path) -> dict[str, tuple[int, ...]]:
    rows = path.read_text().splitlines()[1:]
    return {n: tuple(int(x) for x in re.findall(r"\d+", s)) for n, s, _ in (r.split("\t") for r in rows)}


def meta_state(manifest: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    return {k: torch.empty(shape, device="meta") for k, shape in manifest.items()}


def tiny(backbone: str, **overrides):
    torch.manual_seed(0)
    return build_gageo("tiny", backbone, image_size=IMAGE, **overrides).eval()


def inputs(prompt_type: str = "point") -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "query_image": torch.rand(B, 3, IMAGE, IMAGE, generator=g),
        "reference_image": torch.rand(B, 3, IMAGE, IMAGE, generator=g),
        "prompt_type": prompt_type,
        "prompt_point": torch.tensor([[10.0, 20.0], [40.0, 30.0]]),
        "prompt_box": torch.tensor([[5.0, 5.0, 20.0, 30.0], [0.0, 10.0, 50.0, 40.0]]),
        "prompt_mask": (torch.rand(B, 1, IMAGE, IMAGE, generator=g) > 0.5).float(),
    }


def randomise_special_tokens(backbone: VGGTBackbone) -> None:
    """Trained VGGT tokens differ clearly between the first-frame and other-frame slots; at init (std 1e-6)
    they are nearly equal, so the tests make them O(1)."""
    with torch.no_grad():
        backbone.camera_token.normal_()
        backbone.register_token.normal_()


# ------------------------------------------------------------------------------------------------------
# registry, shapes, gradients


@pytest.mark.parametrize("name,cls", [("vggt", VGGTBackbone), ("worldmirror", WorldMirrorBackbone)])
def test_registry_resolves_the_variants(name, cls):
    assert get_backbone_class(name) is cls


@pytest.mark.parametrize("backbone,n_special", [("vggt", 5), ("worldmirror", 7)])
@pytest.mark.parametrize("prompt_type", ["point", "box", "mask"])
def test_forward_shapes_at_tiny_size(backbone, n_special, prompt_type):
    model = tiny(backbone)
    c = model.embed_dim
    p2 = (IMAGE // 14) ** 2
    assert model.backbone.num_special_tokens == n_special
    assert model.backbone.num_pair_layers == len(model.backbone.frame_blocks) == len(model.backbone.global_blocks)
    feats = model.encode(inputs()["query_image"], inputs()["reference_image"])
    bb = model.backbone(feats, torch.zeros(B, 0, c), torch.zeros(B, 0, 2, dtype=torch.int64),
                        return_layers=model.supervision_layers)
    assert bb["features_with_special"].shape == (B, 2, n_special + p2, 2 * c)
    assert bb["reference_features"].shape == bb["query_features"].shape == (B, p2, 2 * c)
    assert bb["task_tokens"].shape == (B, model.backbone.num_task_tokens, 2 * c)
    assert sorted(bb["intermediates"]) == model.supervision_layers
    out = model(inputs(prompt_type), return_aux=True)
    assert out["pred_boxes"].shape == (B, 1, 4)
    assert out["mask_logits"].shape == (B, 1, IMAGE, IMAGE)
    assert out["heatmap_logits"].shape == (B, IMAGE // 14, IMAGE // 14)
    assert out["rotation_matrix"].shape == (B, 3, 3)
    assert out["reference_features"].shape == (B, p2, 2 * c)
    assert out["sparse_embeddings"].shape[1] == (0 if prompt_type == "mask" else 2)
    assert [a["layer"] for a in out["aux_outputs"]] == model.supervision_layers
    assert all(torch.isfinite(v).all() for k, v in out.items() if isinstance(v, torch.Tensor))


@pytest.mark.parametrize("backbone", ["vggt", "worldmirror"])
def test_gradients_reach_blocks_tokens_and_task_queries(backbone):
    model = tiny(backbone).train()
    out = model(inputs("mask"), return_aux=True)
    loss = out["pred_boxes"].sum() + out["mask_logits"].mean() + out["heatmap_logits"].mean()
    loss = loss + sum(a["pred_boxes"].sum() for a in out["aux_outputs"])
    loss.backward()
    bb = model.backbone
    for name in ("camera_token", "register_token", "learnable_queries", "final_proj.weight",
                 "frame_blocks.0.attn.qkv.weight", "global_blocks.0.attn.qkv.weight",
                 f"global_blocks.{bb.num_pair_layers - 1}.mlp.fc2.weight",
                 f"intermediate_projs.{model.supervision_layers[0]}.weight"):
        grad = bb.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, f"no gradient for backbone.{name}"
    assert model.prompt_encoder.dense_proj[0].weight.grad.abs().sum() > 0  # the K/V mask injection


def test_frozen_encoder_gets_no_gradient():
    model = tiny("vggt", freeze_encoder=True).train()
    model(inputs())["pred_boxes"].sum().backward()
    assert all(p.grad is None for p in model.backbone.encoder.parameters())
    assert model.backbone.frame_blocks[0].attn.qkv.weight.grad is not None


# ------------------------------------------------------------------------------------------------------
# view order: π³ is permutation-equivariant, VGGT is not (first-frame tokens)


def swapped_views(model, feats, **kwargs):
    """Backbone features for (reference, query) and for the swapped pair, without task / prompt tokens
    (these are view-specific by design; the question is what the special tokens do)."""
    c = model.embed_dim
    none = torch.zeros(B, 0, c)
    no_pos = torch.zeros(B, 0, 2, dtype=torch.int64)
    run = {"prompt_tokens": none, "prompt_positions": no_pos, "task_tokens": none, **kwargs}
    straight = model.backbone(feats, **run)["features_with_special"]
    swapped = {"reference_tokens": feats["query_tokens"], "query_tokens": feats["reference_tokens"]}
    crossed = model.backbone(swapped, **run)["features_with_special"]
    return straight, crossed.flip(1)


def test_pi3_is_permutation_equivariant_and_vggt_is_not():
    x = inputs()
    pi3 = tiny("pi3")
    feats = pi3.encode(x["query_image"], x["reference_image"])
    a, b = swapped_views(pi3, feats)
    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-5)

    vggt = tiny("vggt")
    randomise_special_tokens(vggt.backbone)
    feats = vggt.encode(x["query_image"], x["reference_image"])
    a, b = swapped_views(vggt, feats)
    assert (a - b).abs().max() > 1e-2, "swapping the views must change VGGT's outputs"
    # ... and the first-frame tokens are the only reason: with equal slots VGGT is equivariant too
    with torch.no_grad():
        vggt.backbone.camera_token[:, 1] = vggt.backbone.camera_token[:, 0]
        vggt.backbone.register_token[:, 1] = vggt.backbone.register_token[:, 0]
    a, b = swapped_views(vggt, feats)
    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-5)


def test_reference_view_gets_the_first_frame_tokens():
    vggt = tiny("vggt")
    randomise_special_tokens(vggt.backbone)
    first, other = vggt.backbone.special_tokens(B, None, IMAGE // 14)
    assert torch.equal(first[0, 0], vggt.backbone.camera_token[0, 0, 0])
    assert torch.equal(first[0, 1:], vggt.backbone.register_token[0, 0])
    assert torch.equal(other[1, 0], vggt.backbone.camera_token[0, 1, 0])
    assert torch.equal(other[1, 1:], vggt.backbone.register_token[0, 1])


@pytest.mark.parametrize("mode", ["global_kv", "global_qkv", "pre_backbone"])
def test_mask_injection_modes_change_the_output(mode):
    model = tiny("vggt", mask_inject_mode=mode)
    x = inputs("mask")
    feats = model.encode(x["query_image"], x["reference_image"])
    _, dense = model.prompt_encoder(masks=x["prompt_mask"])
    dense = dense.flatten(2).transpose(1, 2)
    c = model.embed_dim
    args = (feats, torch.zeros(B, 0, c), torch.zeros(B, 0, 2, dtype=torch.int64))
    with_mask = model.backbone(*args, dense_kv=dense)["reference_features"]
    without = model.backbone(*args)["reference_features"]
    assert (with_mask - without).abs().max() > 1e-4


# ------------------------------------------------------------------------------------------------------
# WorldMirror priors


def priors_for(batch: int = B) -> dict:
    g = torch.Generator().manual_seed(3)
    c2w = torch.eye(4).repeat(batch, 2, 1, 1)
    c2w[:, 1, :3, 3] = torch.tensor([1.0, 2.0, 0.5])
    return {
        "pose": pose_prior_vector(c2w),
        "intrinsics": torch.tensor([0.8, 0.8, 0.5, 0.5]).repeat(batch, 2, 1),
        "depth": torch.rand(batch, 2, IMAGE, IMAGE, generator=g) * 10 + 1,
    }


def run_backbone(model, feats, priors):
    c = model.embed_dim
    return model.backbone(feats, torch.zeros(B, 0, c), torch.zeros(B, 0, 2, dtype=torch.int64),
                          priors=priors)["features_with_special"]


def test_worldmirror_priors_are_zero_when_absent_and_change_outputs_when_given():
    model = tiny("worldmirror")
    x = inputs()
    feats = model.encode(x["query_image"], x["reference_image"])
    absent = run_backbone(model, feats, None)
    invalid = dict(priors_for(), pose_valid=torch.zeros(B, 2, dtype=torch.bool),
                   intrinsics_valid=torch.zeros(B, 2, dtype=torch.bool), depth_valid=torch.zeros(B, 2, dtype=torch.bool))
    torch.testing.assert_close(run_backbone(model, feats, invalid), absent, atol=0, rtol=0)
    first, _ = model.backbone.special_tokens(B, None, IMAGE // 14)
    assert torch.count_nonzero(first[:, 5:]) == 0, "absent pose / intrinsics tokens are zero"
    for name in ("pose", "intrinsics", "depth"):
        given = run_backbone(model, feats, {name: priors_for()[name]})
        assert (given - absent).abs().max() > 1e-4, f"the {name} prior has no effect"


def test_worldmirror_prior_gradients_and_shape_errors():
    model = tiny("worldmirror").train()
    x = inputs()
    feats = model.encode(x["query_image"], x["reference_image"])
    run_backbone(model, feats, priors_for()).sum().backward()
    for name in ("pose_embed.0.weight", "intrinsics_embed.2.weight", "depth_embed.fc1.weight"):
        assert model.backbone.get_parameter(name).grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="prior 'pose' must be"):
        run_backbone(model, feats, {"pose": torch.zeros(B, 2, 6)})
    with pytest.raises(ValueError, match="prior 'depth' must be"):
        run_backbone(model, feats, {"depth": torch.zeros(B, 3, IMAGE, IMAGE)})


def test_worldmirror_without_priors_is_the_vggt_layout():
    model = tiny("worldmirror", backbone_kwargs={"priors": False})
    assert model.backbone.num_special_tokens == 5
    assert not any(k.startswith(("backbone.pose_embed", "backbone.depth_embed", "backbone.intrinsics_embed"))
                   for k in model.state_dict())
    vggt = tiny("vggt")
    assert {k: v.shape for k, v in vggt.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}


def test_prior_helpers():
    depth = torch.tensor([[[0.0, 1.0], [2.0, 3.0]]]).repeat(1, 1, 1)  # one invalid pixel
    norm = normalize_depth_prior(depth, low=0.0, high=1.0)
    torch.testing.assert_close(norm, torch.tensor([[[0.0, 0.0], [0.5, 1.0]]]))
    c2w = torch.eye(4).repeat(1, 2, 1, 1)
    c2w[0, 1, :3, 3] = torch.tensor([2.0, 0.0, 0.0])
    angle = torch.tensor(0.3)
    c2w[0, 1, :3, :3] = torch.tensor([[angle.cos(), -angle.sin(), 0], [angle.sin(), angle.cos(), 0], [0, 0, 1]])
    vec = pose_prior_vector(c2w)
    assert vec.shape == (1, 2, 7)
    torch.testing.assert_close(vec[0, :, 0], torch.tensor([0.1, 0.9]))  # padded unit cube along x
    torch.testing.assert_close(vec[0, 1, 3:], torch.tensor([0.0, 0.0, (angle / 2).sin(), (angle / 2).cos()]))


# ------------------------------------------------------------------------------------------------------
# official weights round trip at tiny size (fake official files built from a tiny network's own tensors)


def official_file_from(model, key_map, extra: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Invert ``key_map`` on the network's backbone tensors to get official names; add ``extra``."""
    state = model.state_dict()
    out = {}
    for src, dst in key_map:
        if dst is None:
            continue
        for key, value in state.items():
            if (dst.endswith(".") and key.startswith(dst)) or key == dst:
                out[src + key[len(dst):] if dst.endswith(".") else src] = value.clone()
    out.update(extra)
    return out


def test_vggt_official_file_round_trip(tmp_path):
    source = tiny("vggt")
    randomise_special_tokens(source.backbone)
    official = official_file_from(source, VGGT_KEY_MAP, {
        "aggregator.patch_embed.mask_token": torch.zeros(1, source.backbone.encoder_dim),
        "camera_head.trunk.0.norm1.weight": torch.ones(3),
        "point_head.norm.weight": torch.ones(3), "depth_head.norm.weight": torch.ones(3),
        "track_head.tracker.query_ref_token": torch.ones(1, 2),
    })
    torch.save(official, tmp_path / "model.pt")
    target = build_gageo("tiny", "vggt", image_size=IMAGE).eval()
    report = load_vggt_weights(target, tmp_path / "model.pt")
    assert report.ok and len(report.dropped) == 5
    assert not report.allowed_missing and "backbone.image_mean" not in report.loaded  # constants: out of scope
    for key in report.loaded:
        assert torch.equal(target.state_dict()[key], source.state_dict()[key]), key
    # the encoder_proj of the tiny preset (64 -> 96) is GAGeo's own: not in the scope of the VGGT file
    assert "backbone.encoder_proj.weight" not in report.loaded

    del official["aggregator.global_blocks.1.ls1.gamma"]
    official["aggregator.frame_blocks.99.ls1.gamma"] = torch.ones(96)
    save_file(official, str(tmp_path / "model.safetensors"))
    with pytest.raises(WeightsError) as err:
        load_vggt_weights(target, tmp_path / "model.safetensors")
    assert "backbone.global_blocks.1.ls1.gamma" in str(err.value)
    assert "aggregator.frame_blocks.99.ls1.gamma -> backbone.frame_blocks.99.ls1.gamma" in str(err.value)


def test_worldmirror_official_file_round_trip_and_dispatch(tmp_path):
    source = tiny("worldmirror")
    official = official_file_from(source, WORLDMIRROR_KEY_MAP, {
        "visual_geometry_transformer.patch_embed.mask_token": torch.zeros(1, source.backbone.encoder_dim),
        "cam_head.init_token": torch.zeros(1, 1, 9), "gs_renderer.gs_head.0.weight": torch.zeros(2),
        "norm_head.norm.weight": torch.ones(2),
    })
    assert "visual_geometry_transformer.depth_embed.proj.2.fc1.weight" in official
    assert "visual_geometry_transformer.ray_embed.0.weight" in official
    save_file(official, str(tmp_path / "model.safetensors"))
    target = build_gageo("tiny", "worldmirror", image_size=IMAGE).eval()
    reports = load_pretrained(target, backbone_weights=tmp_path / "model.safetensors")
    assert [r.kind for r in reports] == ["worldmirror"] and reports[0].ok
    # with GAGeo's own parts (encoder_proj, task tokens, heads) copied too, the networks are identical
    rest = {k: v for k, v in source.state_dict().items() if k not in reports[0].loaded}
    target.load_state_dict(rest, strict=False)
    x = inputs("box")
    torch.testing.assert_close(target(x)["query_features"], source(x)["query_features"], atol=0, rtol=0)

    # a network without priors drops the prior embedders, explicitly
    bare = build_gageo("tiny", "worldmirror", image_size=IMAGE, backbone_kwargs={"priors": False})
    report = load_worldmirror_weights(bare, tmp_path / "model.safetensors")
    assert report.ok
    assert sum("prior embedders" in r for _, r in report.dropped) == 12


def test_pi3_weights_do_not_fit_a_vggt_network(tmp_path):
    pi3 = tiny("pi3")
    state = {k.removeprefix("backbone."): v for k, v in pi3.state_dict().items()
             if k.startswith(("backbone.encoder.", "backbone.decoder.", "backbone.register_token"))}
    with pytest.raises(WeightsError, match="FAILED"):
        load_pi3_weights(tiny("vggt"), state, camera_head=False)


# ------------------------------------------------------------------------------------------------------
# full-size parity with the official manifests (meta device: no memory, no compute)

GAGEO_ONLY_BACKBONE = re.compile(r"backbone\.(learnable_queries|intermediate_projs\..*|final_proj\..*|image_(mean|std))")


@pytest.fixture(scope="module")
def large_models():
    with torch.device("meta"):
        return {name: build_gageo("large", name, image_size=518,
                                  **({} if name == "pi3" else {"depth": 2 * VGGT_PAIR_LAYERS}))
                for name in ("pi3", "vggt", "worldmirror")}


def test_large_pi3_matches_the_pi3_manifest(reference_dir, large_models):
    manifest = read_manifest(reference_dir / "pi3_state_dict.tsv")
    report = load_pi3_weights(large_models["pi3"], meta_state(manifest), dry_run=True)
    assert report.ok and len(report.loaded) == 994 + 84
    assert len(report.dropped) == len(manifest) - 1078
    assert not report.allowed_missing


@pytest.mark.parametrize("name,manifest_name,loader", [
    ("vggt", "vggt_state_dict.tsv", load_vggt_weights),
    ("worldmirror", "worldmirror_state_dict.tsv", load_worldmirror_weights),
])
def test_large_variant_matches_its_manifest(reference_dir, large_models, name, manifest_name, loader):
    model = large_models[name]
    manifest = read_manifest(reference_dir / manifest_name)
    prefix = "aggregator." if name == "vggt" else "visual_geometry_transformer."
    aggregator = [k for k in manifest if k.startswith(prefix) and not k.endswith("patch_embed.mask_token")]
    report = loader(model, meta_state(manifest), dry_run=True)
    assert report.ok and len(report.loaded) == len(aggregator)
    assert model.backbone.num_pair_layers == VGGT_PAIR_LAYERS
    # every backbone tensor is either official or one of GAGeo's documented additions
    rest = [k for k in model.state_dict() if k.startswith("backbone.") and k not in report.loaded]
    assert rest and all(GAGEO_ONLY_BACKBONE.fullmatch(k) for k in rest), rest
    # dropped keys are exactly the official heads plus the DINOv2 mask token
    dropped = {k for k, _ in report.dropped}
    assert dropped == set(manifest) - set(aggregator)


@pytest.mark.parametrize("size", ["tiny", "small", "base", "large"])
@pytest.mark.parametrize("backbone", ["vggt", "worldmirror"])
def test_variants_build_at_every_size(size, backbone):
    with torch.device("meta"):
        model = build_gageo(size, backbone, image_size=112)
    bb = model.backbone
    assert isinstance(bb, VGGTBackbone) and model.backbone_name == backbone
    assert len(bb.frame_blocks) == len(bb.global_blocks) == bb.num_pair_layers
    assert (bb.encoder_proj is None) == (bb.encoder_dim == bb.embed_dim)
    eps = {m.eps for m in bb.frame_blocks.modules() if isinstance(m, torch.nn.LayerNorm)}
    assert eps == {1e-5}, "VGGT / WorldMirror blocks use LayerNorm eps 1e-5 (π³: 1e-6)"


def test_load_pretrained_dispatches_on_the_backbone(tmp_path):
    source = tiny("pi3")
    pi3_file = {k.removeprefix("backbone."): v for k, v in source.state_dict().items()
                if k.startswith(("backbone.encoder.", "backbone.decoder.", "backbone.register_token",
                                 "backbone.image_"))}
    pi3_file.update({k.replace("camera_head.camera_head.", "camera_head.").replace(
        "camera_head.camera_decoder.", "camera_decoder."): v
        for k, v in source.state_dict().items() if k.startswith("camera_head.")})
    save_file(pi3_file, str(tmp_path / "pi3.safetensors"))
    sam = {"sam_" + k: v for k, v in source.state_dict().items() if re.match(
        r"prompt_encoder\.(pe_layer|point_embeddings|not_a_point_embed|mask_downscaling|no_mask_embed)\.", k)}
    torch.save({"model": sam}, tmp_path / "sam2.1_hiera_tiny.pt")
    torch.manual_seed(5)
    target = build_gageo("tiny", "pi3", image_size=IMAGE)
    reports = load_pretrained(target, backbone_weights=tmp_path / "pi3.safetensors",
                              sam2_weights=tmp_path / "sam2.1_hiera_tiny.pt")
    assert [r.kind for r in reports] == ["pi3", "sam2"] and all(r.ok for r in reports)
    assert len(reports[1].loaded) == 17
    loaded = set(reports[0].loaded) | set(reports[1].loaded)
    assert all(torch.equal(target.state_dict()[k], source.state_dict()[k]) for k in loaded)
    for key in ("backbone.learnable_queries", "backbone.encoder_proj.weight", "prompt_encoder.sparse_proj.0.weight",
                "bbox_head.bbox_embed.layers.0.weight"):  # GAGeo's own parts keep their (other) random init
        assert key not in loaded and not torch.equal(target.state_dict()[key], source.state_dict()[key]), key
    with pytest.raises(WeightsError, match="FAILED"):  # π³ weights into a VGGT network
        load_pretrained(build_gageo("tiny", "vggt", image_size=IMAGE), backbone_weights=tmp_path / "pi3.safetensors")


def pi3_state_as_vggt(pi3_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """π³ network tensors under VGGT backbone names: decoder.{2l} -> frame_blocks.{l}, decoder.{2l+1} ->
    global_blocks.{l}; the 5 shared registers fill both slots as [camera | 4 registers]."""
    out = {}
    for key, value in pi3_state.items():
        m = re.fullmatch(r"backbone\.decoder\.(\d+)\.(.+)", key)
        if m:
            idx, rest = int(m.group(1)), m.group(2)
            out[f"backbone.{'frame' if idx % 2 == 0 else 'global'}_blocks.{idx // 2}.{rest}"] = value
        elif key == "backbone.register_token":
            regs = value[0, 0]  # [5, C]
            out["backbone.camera_token"] = regs[:1].expand(2, -1)[None, :, None].clone().reshape(1, 2, 1, -1)
            out["backbone.register_token"] = regs[1:].expand(2, -1, -1)[None].clone()
        else:
            out[key] = value
    return out


@pytest.mark.parametrize("prompt_type", ["point", "box", "mask"])
def test_vggt_with_pi3_weights_and_shared_tokens_reproduces_pi3(prompt_type):
    """With π³'s LayerNorm eps, π³'s blocks and the same tokens in both slots, the VGGT backbone must compute
    exactly what the π³ backbone computes: every GAGeo extension (task / prompt tokens, keep-mask, dense
    K/V injection, intermediate projections) then agrees with the reference-tested π³ implementation."""
    pi3 = tiny("pi3")
    vggt = tiny("vggt", backbone_kwargs={"norm_eps": 1e-6})
    vggt.load_state_dict(pi3_state_as_vggt(pi3.state_dict()), strict=True)
    x = inputs(prompt_type)
    a, b = pi3(x, return_aux=True), vggt(x, return_aux=True)
    for key in ("pred_boxes", "mask_logits", "heatmap_logits", "rotation_matrix", "reference_features",
                "query_features", "task_features"):
        torch.testing.assert_close(b[key], a[key], atol=1e-5, rtol=1e-5, msg=lambda m, k=key: f"{k}: {m}")
    for aux_a, aux_b in zip(a["aux_outputs"], b["aux_outputs"], strict=True):
        torch.testing.assert_close(aux_b["pred_boxes"], aux_a["pred_boxes"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(aux_b["mask_logits"], aux_a["mask_logits"], atol=1e-5, rtol=1e-5)
