"""Unit vectors of the official code (``reference/vectors/units.*``): RoPE2D, prompt RoPE positions, the
SAM2-style prompt encoder and one π³ decoder block in its local, masked-global and dense-K/V forms."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from gageo.models.backbones.base import directional_keep_mask
from gageo.models.gageo import prompt_coords, prompt_rope_positions
from gageo.models.layers import Block, RoPE2D, patch_positions
from gageo.models.prompt_encoder import PromptEncoder

ATOL = 1e-5


@pytest.fixture(scope="module")
def units(vectors_dir):
    return load_file(vectors_dir / "units.safetensors"), json.loads((vectors_dir / "units.json").read_text())


def _sub(tensors: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def test_rope2d_matches_official(units):
    t, cfg = units
    rope = RoPE2D(cfg["rope"]["freq"])
    torch.testing.assert_close(rope(t["rope.in.q"], t["rope.in.positions"]), t["rope.out"], atol=1e-6, rtol=0)


def test_rope2d_base_is_configurable(units):
    t, _ = units
    out = RoPE2D(10.0)(t["rope.in.q_freq10"], t["rope.in.positions"])
    torch.testing.assert_close(out, t["rope.out_freq10"], atol=1e-6, rtol=0)
    assert not torch.allclose(RoPE2D(100.0)(t["rope.in.q_freq10"], t["rope.in.positions"]), out)


def test_rope2d_rejects_float_positions(units):
    t, _ = units
    with pytest.raises(TypeError, match="integer"):
        RoPE2D()(t["rope.in.q"], t["rope.in.positions"].float())


def test_prompt_positions_match_official(units):
    t, cfg = units
    size, grid = cfg["prompt_pos"]["img_size"], cfg["prompt_pos"]["patches_per_side"]
    points, boxes = t["prompt_pos.in.points"][:, 0], t["prompt_pos.in.boxes_xywh"][:, 0]
    torch.testing.assert_close(prompt_coords("point", points, size), t["prompt_pos.out.point_coords_norm"], atol=0, rtol=0)
    torch.testing.assert_close(prompt_coords("box", boxes, size), t["prompt_pos.out.box_coords_norm"], atol=0, rtol=0)
    assert torch.equal(prompt_rope_positions("point", points, size, grid), t["prompt_pos.out.point_rope_pos"])
    assert torch.equal(prompt_rope_positions("box", boxes, size, grid), t["prompt_pos.out.box_rope_pos"])


def test_corrected_prompt_positions_are_the_patch_under_the_prompt(units):
    t, cfg = units
    size, grid = cfg["prompt_pos"]["img_size"], cfg["prompt_pos"]["patches_per_side"]
    points = t["prompt_pos.in.points"][:, 0]
    pos = prompt_rope_positions("point", points, size, grid, official=False)
    patch = size // grid
    expected_row = (points[:, 1] // patch).long().clamp(0, grid - 1) + 1
    expected_col = (points[:, 0] // patch).long().clamp(0, grid - 1) + 1
    assert torch.equal(pos[:, 0, 0], expected_row) and torch.equal(pos[:, 0, 1], expected_col)
    assert torch.equal(pos[:, 1], torch.zeros_like(pos[:, 1]))  # padding token keeps (0, 0)


def test_patch_positions_with_registers(units):
    t, cfg = units
    grid = cfg["prompt_pos"]["patches_per_side"]
    expected = t["prompt_pos.out.patch_rope_pos_with_registers"][0]
    n_reg = expected.shape[0] - grid * grid
    ours = torch.cat([torch.zeros(n_reg, 2, dtype=torch.int64), patch_positions(grid, grid, offset=1)])
    assert torch.equal(ours, expected)


@pytest.fixture(scope="module")
def prompt_encoder(units):
    t, cfg = units
    pe_cfg = cfg["prompt_encoder"]
    encoder = PromptEncoder(
        pe_cfg["embed_dim"], tuple(pe_cfg["image_embedding_size"]), tuple(pe_cfg["input_image_size"]),
        mask_in_chans=pe_cfg["mask_in_chans"], sam_embed_dim=pe_cfg["sam_embed_dim"],
    )
    encoder.load_state_dict(_sub(t, "prompt_encoder.weights.prompt_encoder."), strict=True)
    assert encoder.mask_input_size == tuple(pe_cfg["mask_input_size"])
    return encoder.eval()


@torch.no_grad()
def test_prompt_encoder_points_and_boxes(units, prompt_encoder):
    t, _ = units
    g = _sub(t, "prompt_encoder.")
    point = (g["in.point_coords"], g["in.point_labels"])
    sparse, dense = prompt_encoder(points=point)
    torch.testing.assert_close(sparse, g["out.point.sparse"], atol=ATOL, rtol=ATOL)
    torch.testing.assert_close(dense[:, :, 0, 0], g["out.point.dense_nomask_at_0_0"], atol=ATOL, rtol=ATOL)
    assert torch.equal(dense, dense[:, :, :1, :1].expand_as(dense))  # no-mask dense is spatially constant
    sparse, _ = prompt_encoder(points=(g["in.points2_coords"], g["in.points2_labels"]))
    torch.testing.assert_close(sparse, g["out.points2.sparse"], atol=ATOL, rtol=ATOL)
    sparse, _ = prompt_encoder(boxes=g["in.boxes_xywh"])
    torch.testing.assert_close(sparse, g["out.box.sparse"], atol=ATOL, rtol=ATOL)
    sparse, _ = prompt_encoder(points=point, boxes=g["in.boxes_xywh"])
    torch.testing.assert_close(sparse, g["out.point_and_box.sparse"], atol=ATOL, rtol=ATOL)


@torch.no_grad()
def test_prompt_encoder_mask(units, prompt_encoder):
    t, _ = units
    g = _sub(t, "prompt_encoder.")
    mask = g["in.mask"].float()
    torch.testing.assert_close(prompt_encoder.resize_mask(mask), g["out.mask.resized_input"], atol=ATOL, rtol=ATOL)
    torch.testing.assert_close(prompt_encoder.embed_masks(mask), g["out.mask.dense_sam256_before_proj"],
                               atol=ATOL, rtol=ATOL)
    sparse, dense = prompt_encoder(masks=mask)
    assert sparse.shape == g["out.mask.sparse"].shape
    channels = g["out.mask.dense_first256ch"].shape[1]
    torch.testing.assert_close(dense[:, :channels], g["out.mask.dense_first256ch"], atol=ATOL, rtol=ATOL)
    _, dense = prompt_encoder(masks=g["in.mask_at_mask_input_size"].float())
    channels = g["out.mask_at_mask_input_size.dense_first128ch"].shape[1]
    torch.testing.assert_close(dense[:, :channels], g["out.mask_at_mask_input_size.dense_first128ch"],
                               atol=ATOL, rtol=ATOL)


def test_mask_resize_antialias_option_changes_the_resize(units, prompt_encoder):
    t, _ = units
    mask = t["prompt_encoder.in.mask"].float()
    prompt_encoder.mask_resize_antialias = True
    try:
        corrected = prompt_encoder.resize_mask(mask)
    finally:
        prompt_encoder.mask_resize_antialias = False
    assert not torch.allclose(corrected, t["prompt_encoder.out.mask.resized_input"])


@pytest.fixture(scope="module")
def block_case(units):
    t, cfg = units
    c = cfg["block"]
    block = Block(c["dim"], c["num_heads"], mlp_ratio=c["mlp_ratio"], init_values=0.01, qk_norm=True,
                  norm_eps=c["ln_eps"], rope=RoPE2D(c["rope_freq"]))
    block.load_state_dict(_sub(t, "block.weights."), strict=True)
    return block.eval(), _sub(t, "block."), c


@torch.no_grad()
def test_block_local_streams(block_case):
    block, b, _ = block_case
    ref = block(torch.cat([b["in.sate"], b["in.learnable"]], 1), torch.cat([b["in.base_pos"], b["in.learnable_pos"]], 1))
    torch.testing.assert_close(ref, b["out.local_sate_stream"], atol=ATOL, rtol=ATOL)
    qry = block(torch.cat([b["in.front"], b["in.prompt"]], 1), torch.cat([b["in.base_pos"], b["in.prompt_pos"]], 1))
    torch.testing.assert_close(qry, b["out.local_front_stream"], atol=ATOL, rtol=ATOL)


@torch.no_grad()
def test_block_global_with_keep_mask(block_case):
    block, b, c = block_case
    keep = directional_keep_mask(c["N_sate"], c["N_front"], c["N_learn"], c["N_prompt"])
    assert torch.equal(keep, b["out.global_attn_keep_mask"].bool())
    x = torch.cat([b["in.sate"], b["in.front"], b["in.learnable"], b["in.prompt"]], 1)
    pos = torch.cat([b["in.base_pos"], b["in.base_pos"], b["in.learnable_pos"], b["in.prompt_pos"]], 1)
    torch.testing.assert_close(block(x, pos, attn_mask=keep), b["out.global_with_prompt"], atol=ATOL, rtol=ATOL)
    # the mask matters: without it the prompt rows differ
    assert not torch.allclose(block(x, pos), b["out.global_with_prompt"], atol=1e-3)


@torch.no_grad()
def test_block_global_with_dense_kv(block_case):
    block, b, c = block_case
    x = torch.cat([b["in.sate"], b["in.front"], b["in.learnable"]], 1)
    pos = torch.cat([b["in.base_pos"], b["in.base_pos"], b["in.learnable_pos"]], 1)
    start = c["N_sate"] + (c["N_front"] - c["grid"][0] * c["grid"][1])
    kv = x.clone()
    kv[:, start : start + b["in.dense_flat"].shape[1]] += b["in.dense_flat"]
    out = block(x, pos, kv_input=kv)
    torch.testing.assert_close(out, b["out.global_mask_prompt_dense_kv"], atol=ATOL, rtol=ATOL)
