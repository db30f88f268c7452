"""The ``vggt`` and ``worldmirror`` backbones against the official aggregators' outputs.

Reference vectors: ``tests/reference/vectors/{vggt,worldmirror}_aggregator*`` (see the README there),
written by ``scripts/make_backbone_reference.py`` from the official ``facebookresearch/vggt``
``Aggregator`` and ``Tencent-Hunyuan/HunyuanWorld-Mirror`` ``VisualGeometryTransformer`` at a reduced
size with seeded random weights. Each test builds our backbone from the JSON's hyper-parameters with
GAGeo's extras switched off (no task tokens, no prompt tokens, no dense mask embedding, hence no
directional keep-mask, no supervision projections), loads the official-layout weights file through the
real loader (``load_vggt_weights`` / ``load_worldmirror_weights``), runs the stored inputs and compares
the encoder patch tokens and every pair-layer output ``cat(frame block l, global block l)`` with the
official ones, fp32, with the tolerances in the JSON (``atol`` / ``rtol`` of ``torch.testing``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from gageo.models.backbones.vggt import VGGTBackbone
from gageo.models.backbones.worldmirror import WorldMirrorBackbone, normalize_depth_prior, pose_prior_vector
from gageo.weights import load_vggt_weights, load_worldmirror_weights


def read_reference(vectors: Path, name: str) -> tuple[dict, dict[str, torch.Tensor], Path]:
    """``vectors``: the ``backbone_vectors_dir`` fixture (``$GAGEO_REFERENCE_DIR/vectors`` where it holds
    these files, else the shipped ``tests/reference/vectors``)."""
    meta = json.loads((vectors / f"{name}_aggregator.json").read_text())
    io = load_file(str(vectors / meta["files"]["io"]))
    return meta, io, vectors / meta["files"]["weights"]


@pytest.fixture(scope="module")
def vggt_ref(backbone_vectors_dir):
    return read_reference(backbone_vectors_dir, "vggt")


@pytest.fixture(scope="module")
def worldmirror_ref(backbone_vectors_dir):
    return read_reference(backbone_vectors_dir, "worldmirror")


def build(cls: type[VGGTBackbone], meta: dict, **extra) -> nn.Module:
    """Our backbone at the reference's size with GAGeo's extras off, inside a holder whose ``backbone``
    attribute is where the loaders put the weights (as in a GAGeo network). Numerical settings (norm
    eps, RoPE base, LayerScale) stay at our defaults: ``test_official_settings_are_our_defaults`` ties
    them to the official ones."""
    cfg = meta["config"]
    backbone = cls(
        encoder_dim=cfg["embed_dim"], encoder_depth=cfg["encoder_depth"], encoder_heads=cfg["encoder_heads"],
        embed_dim=cfg["embed_dim"], depth=2 * cfg["depth"], num_heads=cfg["num_heads"],
        patch_size=cfg["patch_size"], pos_embed_grid=cfg["img_size"] // cfg["patch_size"],
        num_register_tokens=cfg["num_register_tokens"], mlp_ratio=cfg["mlp_ratio"],
        num_object_tokens=0, num_position_tokens=0, supervision_layers=(), **extra,
    )
    holder = nn.Module()
    holder.backbone = backbone
    return holder.eval()


def run(backbone: VGGTBackbone, io: dict[str, torch.Tensor], priors: dict | None = None):
    """(patch tokens [B,S,P,C], per-pair-layer outputs [B,S,N,2C], forward output dict).

    The per-layer outputs come from forward hooks on the frame / global blocks: a frame block sees the
    two views as one batch ``[reference rows | query rows]`` (or one call per view), a global block
    ``[B, 2N, C]`` with the reference view first."""
    images = io["in.images_u8"].float() / 255
    b, c = images.shape[0], backbone.embed_dim
    seen: dict[tuple[str, int], list[torch.Tensor]] = {}
    hooks = []
    for layer in range(backbone.num_pair_layers):
        frame, glob = backbone.block_pair(layer)
        for kind, block in (("frame", frame), ("global", glob)):
            hooks.append(block.register_forward_hook(
                lambda _m, _a, out, key=(kind, layer): seen.setdefault(key, []).append(out)))
    try:
        with torch.no_grad():
            enc = backbone.encode(reference_image=images[:, 0], query_image=images[:, 1])
            extra = {} if priors is None else {"priors": priors}
            out = backbone(enc, images.new_zeros(b, 0, c), torch.zeros(b, 0, 2, dtype=torch.int64), **extra)
    finally:
        for hook in hooks:
            hook.remove()
    layers = []
    for layer in range(backbone.num_pair_layers):
        frame = torch.cat(seen["frame", layer], dim=0)  # [2B, N, C]: reference rows, then query rows
        frame = torch.stack([frame[:b], frame[b:]], dim=1)
        (glob,) = seen["global", layer]
        layers.append(torch.cat([frame, glob.reshape(b, 2, -1, c)], dim=-1))
    patches = torch.stack([enc["reference_tokens"], enc["query_tokens"]], dim=1)
    return patches, layers, out


def assert_matches(name: str, got: torch.Tensor, expected: torch.Tensor, tol: dict) -> None:
    torch.testing.assert_close(got, expected, atol=tol["atol"], rtol=tol["rtol"], msg=lambda m: f"{name}: {m}")


def check_against(backbone, io, meta, prefix: str, patch_start_idx: int, priors: dict | None = None) -> None:
    tol = meta["tolerances"]
    assert backbone.num_special_tokens == patch_start_idx
    patches, layers, out = run(backbone, io, priors)
    assert_matches("encoder patch tokens", patches, io["out.patch_tokens"], tol)
    assert len(layers) == meta["num_layers"]
    for layer, got in enumerate(layers):
        assert_matches(f"pair-layer {layer}", got, io[f"{prefix}layer.{layer}"], tol)
    last = io[f"{prefix}layer.{meta['num_layers'] - 1}"]
    assert_matches("features_with_special", out["features_with_special"], last, tol)
    assert_matches("reference_features", out["reference_features"], last[:, 0, patch_start_idx:], tol)
    assert_matches("query_features", out["query_features"], last[:, 1, patch_start_idx:], tol)
    assert out["task_tokens"].shape[1] == 0 and out["intermediates"] == {}


@pytest.mark.parametrize("name,cls", [("vggt", VGGTBackbone), ("worldmirror", WorldMirrorBackbone)])
def test_official_settings_are_our_defaults(backbone_vectors_dir, name, cls):
    """LayerNorm eps of blocks / q-k norms / encoder and the RoPE base, as read off the official modules."""
    meta, _, _ = read_reference(backbone_vectors_dir, name)
    facts = meta["facts"]
    backbone = build(cls, meta).backbone
    block = backbone.frame_blocks[0]
    assert block.norm1.eps == block.norm2.eps == facts["block_norm_eps"]
    assert block.attn.q_norm.eps == block.attn.k_norm.eps == facts["qk_norm_eps"]
    assert backbone.encoder.norm.eps == facts["encoder_norm_eps"]
    assert backbone.rope.base == facts["rope_frequency"]


def test_vggt_matches_official_aggregator(vggt_ref):
    meta, io, weights = vggt_ref
    holder = build(VGGTBackbone, meta)
    report = load_vggt_weights(holder, weights)
    assert [key for key, _ in report.dropped] == ["aggregator.patch_embed.mask_token"]
    assert not report.allowed_missing
    check_against(holder.backbone, io, meta, "out.", meta["patch_start_idx"])


@pytest.mark.parametrize("case", ["no_priors", "priors", "vggt_layout"])
def test_worldmirror_matches_official_aggregator(worldmirror_ref, case):
    """``no_priors``: released layout (pose / intrinsics slots, zero tokens); ``priors``: all three priors
    (the pose / intrinsics vectors as the official preparation made them, the raw depth map, which our
    backbone normalises itself); ``vggt_layout``: built without priors, loading the same file."""
    meta, io, weights = worldmirror_ref
    settings = meta["cases"][case]
    holder = build(WorldMirrorBackbone, meta, priors=settings["enable_cond"])
    report = load_worldmirror_weights(holder, weights)
    dropped = {key for key, _ in report.dropped}
    assert "visual_geometry_transformer.patch_embed.mask_token" in dropped
    assert all(k.split(".")[1] in ("patch_embed", "pose_embed", "ray_embed", "depth_embed") for k in dropped)
    assert len(dropped) == (1 if settings["enable_cond"] else 13)
    priors = None
    if case == "priors":
        priors = {"pose": io["prior.pose"], "intrinsics": io["prior.rays"], "depth": io["in.depthmap"]}
    check_against(holder.backbone, io, meta, f"out.{case}.", settings["patch_start_idx"], priors)


def test_worldmirror_prior_preparation_matches_official(worldmirror_ref):
    """Our depth normalisation and pose vector against the official ``normalize_depth`` and
    ``normalize_poses`` + ``extrinsics_to_vector`` (2 views, so the official min / max branch)."""
    meta, io, _ = worldmirror_ref
    tol = meta["tolerances"]
    assert_matches("normalised depth", normalize_depth_prior(io["in.depthmap"]), io["prior.depth_normalized"], tol)
    assert_matches("pose vector", pose_prior_vector(io["in.camera_poses_c2w"]), io["prior.pose"], tol)
