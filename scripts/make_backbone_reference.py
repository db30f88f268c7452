"""Write the VGGT / WorldMirror aggregator reference vectors (``tests/reference/vectors/*_aggregator*``).

Run this **outside** the project's environment, in a scratch virtual environment that can import the
official code (torch, numpy, safetensors, einops, huggingface_hub, lightning-utilities), with the
working trees of the two official repositories given on the command line::

    python scripts/make_backbone_reference.py \
        --vggt-repo /tmp/scratch_official/vggt --vggt-commit <sha> \
        --worldmirror-repo /tmp/scratch_official/worldmirror --worldmirror-commit <sha> \
        --out tests/reference/vectors

Nothing from the official code is copied here: the script imports the official classes from those
paths, builds them at a reduced size, randomises their weights with a fixed seed, runs them on fixed
inputs and saves the weights (official key layout), the inputs and the outputs. The tests
(``tests/test_backbone_official_vectors.py``) never run it; they only read what it wrote.

What it builds:

* VGGT: ``vggt.models.aggregator.Aggregator`` with the reduced sizes below; its patch embed is the
  official ``DinoVisionTransformer`` (the class behind ``vit_small`` / ``vit_large``, built with the same
  arguments ``Aggregator`` passes: registers, bicubic antialiased position interpolation by size, no block
  chunks, LayerScale 1.0) at the reduced width and depth, put in place of the full-size one.
* WorldMirror: ``src.models.models.visual_transformer.VisualGeometryTransformer`` with the released
  prior layout (``enable_cond=True``), run (a) without priors (``cond_flags=[0,0,0]``: zero pose /
  intrinsics tokens, ``patch_start_idx`` 7), (b) with all three priors, prepared by the official
  ``normalize_poses`` / ``extrinsics_to_vector`` / ``normalize_depth`` as ``WorldMirror.extract_priors``
  does, and (c) with ``enable_cond=False`` (VGGT layout) on the same weights.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

# Reduced sizes (the released models: width 1024, 16 heads, 24 pairs, encoder 24 blocks, 518 px). img_size is
# the official constructor argument (the DINOv2 position-embedding grid is img_size / patch_size); input_size
# is the side of the images fed in: VGGT's differ, so the position embedding is interpolated (bicubic,
# antialiased, by size), WorldMirror's are equal (no interpolation). depth counts pair-layers (frame +
# global blocks), as in the official code.
VGGT_CFG = dict(img_size=70, input_size=56, patch_size=14, embed_dim=32, depth=3, num_heads=2, mlp_ratio=4.0,
                num_register_tokens=4, encoder_depth=2, encoder_heads=2, batch=2, views=2)
WM_CFG = dict(img_size=56, input_size=56, patch_size=14, embed_dim=32, depth=2, num_heads=2, mlp_ratio=4.0,
              num_register_tokens=4, encoder_depth=2, encoder_heads=2, batch=2, views=2)
TOLERANCES = {"atol": 1e-5, "rtol": 1e-5}
INIT_NOTE = ("random weights (seeded): Linear / Conv weights ~ N(0, 1/fan_in); biases 0.1*N(0,1); LayerNorm "
             "weights 1 + 0.2*N(0,1); LayerScale gamma ~ U(0.3, 0.7); free parameters (tokens, pos_embed, "
             "mask_token) 0.5*N(0,1). Images: uniform uint8, fed as u8/255.")


def randomise(module: nn.Module, gen: torch.Generator) -> None:
    """Overwrite every parameter with seeded values far from the official init (whose LayerScale 0.01
    and token std 1e-6 would hide mistakes in the comparison)."""
    done: set[int] = set()
    with torch.no_grad():
        for mod in module.modules():
            for name, p in mod.named_parameters(recurse=False):
                if id(p) in done:
                    continue
                done.add(id(p))
                if isinstance(mod, nn.LayerNorm):
                    if name == "weight":
                        p.copy_(1 + 0.2 * torch.randn(p.shape, generator=gen))
                    else:
                        p.copy_(0.1 * torch.randn(p.shape, generator=gen))
                elif name == "gamma":
                    p.copy_(0.3 + 0.4 * torch.rand(p.shape, generator=gen))
                elif isinstance(mod, (nn.Linear, nn.Conv2d)) and name == "weight":
                    fan_in = math.prod(p.shape[1:])
                    p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
                elif name == "bias":
                    p.copy_(0.1 * torch.randn(p.shape, generator=gen))
                else:
                    p.copy_(0.5 * torch.randn(p.shape, generator=gen))


def reduced_dino(vit_module, block_module, attention_module, cfg: dict) -> nn.Module:
    """The official DINOv2 ViT class at a reduced size, with the arguments the aggregators pass."""
    vit = vit_module.DinoVisionTransformer(
        img_size=cfg["img_size"], patch_size=cfg["patch_size"], embed_dim=cfg["embed_dim"],
        depth=cfg["encoder_depth"], num_heads=cfg["encoder_heads"], mlp_ratio=4,
        block_fn=partial(block_module.Block, attn_class=attention_module.MemEffAttention),
        num_register_tokens=cfg["num_register_tokens"], interpolate_antialias=True, interpolate_offset=0.0,
        block_chunks=0, init_values=1.0,
    )
    vit.mask_token.requires_grad_(False)
    return vit


def official_facts(agg: nn.Module, rope_attr: str = "rope") -> dict:
    """Numerical settings read off the built official modules (not assumed)."""
    block = agg.frame_blocks[0]
    rope = getattr(agg, rope_attr)
    return {
        "block_norm_eps": block.norm1.eps,
        "qk_norm_eps": block.attn.q_norm.eps,
        "encoder_norm_eps": agg.patch_embed.norm.eps,
        "rope_frequency": float(rope.base_frequency),
        "patch_start_idx": int(agg.patch_start_idx),
    }


def images_u8(cfg: dict, gen: torch.Generator) -> torch.Tensor:
    s = cfg["input_size"]
    return torch.randint(0, 256, (cfg["batch"], cfg["views"], 3, s, s), generator=gen, dtype=torch.uint8)


def make_vggt(repo: str, commit: str, note: str, out: Path) -> None:
    sys.path.insert(0, repo)
    from vggt.layers import attention, block, vision_transformer
    from vggt.models.aggregator import Aggregator

    cfg = VGGT_CFG
    torch.manual_seed(0)
    agg = Aggregator(img_size=cfg["img_size"], patch_size=cfg["patch_size"], embed_dim=cfg["embed_dim"],
                     depth=cfg["depth"], num_heads=cfg["num_heads"], mlp_ratio=cfg["mlp_ratio"],
                     num_register_tokens=cfg["num_register_tokens"], patch_embed="conv")
    agg.patch_embed = reduced_dino(vision_transformer, block, attention, cfg)
    gen = torch.Generator().manual_seed(1401)
    randomise(agg, gen)
    agg.eval()
    u8 = images_u8(cfg, gen)
    images = u8.float() / 255
    with torch.no_grad():
        b, s = images.shape[:2]
        normed = (images - agg._resnet_mean) / agg._resnet_std
        patch = agg.patch_embed(normed.view(b * s, *images.shape[2:]))["x_norm_patchtokens"]
        layers, start = agg(images)
    io = {"in.images_u8": u8, "out.patch_tokens": patch.reshape(b, s, *patch.shape[1:])}
    io.update({f"out.layer.{i}": t for i, t in enumerate(layers)})
    weights = {f"aggregator.{k}": v.contiguous() for k, v in agg.state_dict().items()}
    save_file(weights, str(out / "vggt_aggregator_weights.safetensors"))
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vggt_aggregator_io.safetensors"))
    meta = {
        "official": {"repo": "facebookresearch/vggt", "commit": commit, "note": note,
                     "class": "vggt.models.aggregator.Aggregator",
                     "patch_embed": "vggt.layers.vision_transformer.DinoVisionTransformer (reduced size)"},
        "config": cfg, "facts": official_facts(agg), "patch_start_idx": int(start),
        "num_layers": len(layers), "seed": 1401, "init": INIT_NOTE, "tolerances": TOLERANCES,
        "torch": torch.__version__, "numpy": np.__version__,
        "files": {"weights": "vggt_aggregator_weights.safetensors", "io": "vggt_aggregator_io.safetensors"},
        "tensors": {"in.images_u8": "[B,S,3,H,W] uint8; the official input is u8/255",
                    "out.patch_tokens": "[B,S,P,C] DINOv2 x_norm_patchtokens",
                    "out.layer.{i}": "[B,S,patch_start_idx+P,2C] = cat(frame block i, global block i), "
                                     "the Aggregator's output list"},
    }
    (out / "vggt_aggregator.json").write_text(json.dumps(meta, indent=2) + "\n")
    print("vggt:", start, [tuple(t.shape) for t in layers])


def make_worldmirror(repo: str, commit: str, note: str, out: Path) -> None:
    sys.path.insert(0, repo)
    from src.models.layers import attention, block, vision_transformer
    from src.models.models.visual_transformer import VisualGeometryTransformer
    from src.models.utils.camera_utils import extrinsics_to_vector
    from src.models.utils.priors import normalize_depth, normalize_poses

    cfg = WM_CFG
    idxs = list(range(cfg["depth"]))

    def build(enable_cond: bool) -> nn.Module:
        torch.manual_seed(0)
        vgt = VisualGeometryTransformer(
            img_size=cfg["img_size"], patch_size=cfg["patch_size"], embed_dim=cfg["embed_dim"],
            depth=cfg["depth"], num_heads=cfg["num_heads"], mlp_ratio=cfg["mlp_ratio"],
            num_register_tokens=cfg["num_register_tokens"], patch_embed="conv", enable_cond=enable_cond,
            intermediate_idxs=idxs,
        )
        vgt.patch_embed = reduced_dino(vision_transformer, block, attention, cfg)
        return vgt.eval()

    vgt = build(True)
    gen = torch.Generator().manual_seed(1402)
    randomise(vgt, gen)
    u8 = images_u8(cfg, gen)
    images = u8.float() / 255
    b, s, _, h, w = images.shape

    # priors: random c2w poses, pinhole intrinsics, positive depth with some invalid (zero) pixels
    q = torch.randn(b, s, 4, generator=gen)
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, r = q.unbind(-1)
    rot = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - r * z), 2 * (x * z + r * y),
        2 * (x * y + r * z), 1 - 2 * (x * x + z * z), 2 * (y * z - r * x),
        2 * (x * z - r * y), 2 * (y * z + r * x), 1 - 2 * (x * x + y * y)], dim=-1).reshape(b, s, 3, 3)
    poses = torch.eye(4).repeat(b, s, 1, 1)
    poses[..., :3, :3] = rot
    poses[..., :3, 3] = 3 * torch.randn(b, s, 3, generator=gen)
    intrs = torch.zeros(b, s, 3, 3)
    intrs[..., 0, 0] = 40 + 20 * torch.rand(b, s, generator=gen)
    intrs[..., 1, 1] = 40 + 20 * torch.rand(b, s, generator=gen)
    intrs[..., 0, 2] = w / 2 + 3 * torch.randn(b, s, generator=gen)
    intrs[..., 1, 2] = h / 2 + 3 * torch.randn(b, s, generator=gen)
    intrs[..., 2, 2] = 1
    depth = 0.5 + 10 * torch.rand(b, s, h, w, generator=gen)
    depth[torch.rand(b, s, h, w, generator=gen) < 0.1] = 0

    # official prior preparation (as WorldMirror.extract_priors, same calls and order)
    pose_vec = extrinsics_to_vector(normalize_poses(poses[:, :, :3].clone()))[:, :, :7]
    depth_n = normalize_depth(depth.clone())
    rays = torch.stack([intrs[:, :, 0, 0] / w, intrs[:, :, 1, 1] / h, intrs[:, :, 0, 2] / w,
                        intrs[:, :, 1, 2] / h], dim=-1)

    with torch.no_grad():
        normed = (images - vgt._resnet_mean) / vgt._resnet_std
        patch = vgt.patch_embed(normed.reshape(b * s, 3, h, w))["x_norm_patchtokens"]
        plain, start = vgt(images)
        primed, start_p = vgt(images, (depth_n, rays, pose_vec), cond_flags=[1, 1, 1])
        vggt_layout = build(False)
        missing, unexpected = vggt_layout.load_state_dict(vgt.state_dict(), strict=False)
        assert not missing and all(k.split(".")[0] in ("pose_embed", "ray_embed", "depth_embed") for k in unexpected)
        plain5, start5 = vggt_layout(images)

    io = {"in.images_u8": u8, "in.camera_poses_c2w": poses, "in.camera_intrs": intrs, "in.depthmap": depth,
          "prior.pose": pose_vec, "prior.rays": rays, "prior.depth_normalized": depth_n,
          "out.patch_tokens": patch.reshape(b, s, *patch.shape[1:])}
    io.update({f"out.no_priors.layer.{i}": t for i, t in enumerate(plain)})
    io.update({f"out.priors.layer.{i}": t for i, t in enumerate(primed)})
    io.update({f"out.vggt_layout.layer.{i}": t for i, t in enumerate(plain5)})
    weights = {f"visual_geometry_transformer.{k}": v.contiguous() for k, v in vgt.state_dict().items()}
    save_file(weights, str(out / "worldmirror_aggregator_weights.safetensors"))
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "worldmirror_aggregator_io.safetensors"))
    meta = {
        "official": {"repo": "Tencent-Hunyuan/HunyuanWorld-Mirror", "commit": commit, "note": note,
                     "class": "src.models.models.visual_transformer.VisualGeometryTransformer",
                     "patch_embed": "src.models.layers.vision_transformer.DinoVisionTransformer (reduced size)"},
        "config": cfg, "facts": official_facts(vgt), "seed": 1402, "init": INIT_NOTE, "tolerances": TOLERANCES,
        "intermediate_idxs": idxs, "num_layers": len(plain),
        "cases": {
            "no_priors": {"enable_cond": True, "cond_flags": [0, 0, 0], "patch_start_idx": int(start)},
            "priors": {"enable_cond": True, "cond_flags": [1, 1, 1], "patch_start_idx": int(start_p)},
            "vggt_layout": {"enable_cond": False, "patch_start_idx": int(start5),
                            "note": "same weights without the prior embedders"},
        },
        "torch": torch.__version__, "numpy": np.__version__,
        "files": {"weights": "worldmirror_aggregator_weights.safetensors",
                  "io": "worldmirror_aggregator_io.safetensors"},
        "tensors": {
            "in.images_u8": "[B,S,3,H,W] uint8; the official input is u8/255",
            "in.camera_poses_c2w / in.camera_intrs / in.depthmap": "raw priors (views['camera_poses'], "
            "views['camera_intrs'], views['depthmap']); depth 0 = invalid pixel",
            "prior.pose": "[B,S,7] official normalize_poses + extrinsics_to_vector ([t, quaternion])",
            "prior.rays": "[B,S,4] [fx/W, fy/H, cx/W, cy/H]",
            "prior.depth_normalized": "[B,S,H,W] official normalize_depth",
            "out.patch_tokens": "[B,S,P,C] DINOv2 x_norm_patchtokens",
            "out.<case>.layer.{i}": "[B,S,patch_start_idx+P,2C] = cat(frame block i, global block i)",
        },
    }
    (out / "worldmirror_aggregator.json").write_text(json.dumps(meta, indent=2) + "\n")
    print("worldmirror:", start, start_p, start5, [tuple(t.shape) for t in plain])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vggt-repo", required=True)
    parser.add_argument("--vggt-commit", required=True)
    parser.add_argument("--worldmirror-repo", required=True)
    parser.add_argument("--worldmirror-commit", required=True)
    parser.add_argument("--vggt-note", default="", help="where the VGGT tree came from (stored in the JSON)")
    parser.add_argument("--worldmirror-note", default="", help="the same for WorldMirror")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "tests/reference/vectors"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    make_vggt(args.vggt_repo, args.vggt_commit, args.vggt_note, out)
    make_worldmirror(args.worldmirror_repo, args.worldmirror_commit, args.worldmirror_note, out)


if __name__ == "__main__":
    main()
