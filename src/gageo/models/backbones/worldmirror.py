"""WorldMirror backbone extended for GAGeo: VGGT's aggregator plus optional pose / intrinsics / depth priors.

HunyuanWorld-Mirror's ``VisualGeometryTransformer`` (``research/backbones.md`` §3.3) is VGGT's aggregator
(24 frame + 24 global blocks, first-frame camera / register tokens, LN eps 1e-5) with three prior
embedders, so this class extends :class:`~gageo.models.backbones.vggt.VGGTBackbone`. With ``priors=True``
(the released layout) each view carries ``[camera | 4 registers | pose | intrinsics | patches]``
(7 special tokens, all at RoPE position (0, 0)):

* ``pose_embed`` (Linear 7 -> C, SiLU, Linear C -> C): one token from the view's pose vector
  ``[t (3), quaternion (4)]`` of the camera-to-world pose, centres normalised into the unit cube
  (:func:`pose_prior_vector` builds it from 4x4 matrices);
* ``intrinsics_embed`` (WorldMirror's ``ray_embed``; Linear 4 -> C, SiLU, Linear C -> C): one token from
  ``[fx/W, fy/H, cx/W, cy/H]``;
* ``depth_embed`` (Mlp p² -> 4C -> C on the depth map pixel-unshuffled by the patch size p): **added** to the
  view's patch tokens, after per-image normalisation (:func:`normalize_depth_prior`).

A prior that is not given (or not valid for a view) is **zero**: zero pose / intrinsics tokens, nothing
added to the patches, as in WorldMirror. Priors reach the backbone through ``forward(..., priors=...)``, a
dict with any of ``pose`` [B,2,7], ``intrinsics`` [B,2,4], ``depth`` [B,2,H,W] (views: reference, query) and
optional ``{name}_valid`` [B,2] bool. With ``priors=False`` the layout is VGGT's (5 special tokens).
Weights: ``gageo.weights.load_worldmirror_weights`` (``visual_geometry_transformer.*``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.models.backbones.vggt import VGGT_PAIR_LAYERS, VGGTBackbone
from gageo.models.layers import Mlp

__all__ = ["WorldMirrorBackbone", "BACKBONE_CLASS", "PRIOR_NAMES", "normalize_depth_prior", "pose_prior_vector"]

PRIOR_NAMES: tuple[str, ...] = ("pose", "intrinsics", "depth")
_PRIOR_WIDTH = {"pose": 7, "intrinsics": 4}


def normalize_depth_prior(
    depth: Tensor, low: float = 0.01, high: float = 0.99, eps: float = 1e-6, min_count: int = 100
) -> Tensor:
    """Per-image depth normalisation as WorldMirror's ``normalize_depth``; ``depth`` [..., H, W].

    NaN -> 0 and +inf -> 1e6 first. The ``low`` / ``high`` quantiles of the positive (valid) values map to
    0 / 1 (their min / max when there are at most ``min_count`` of them; every pixel when none is
    positive; ``hi = lo + 1`` when they coincide); the division is by ``(hi - lo) + max(eps, eps * |hi -
    lo|)``, then the result is clamped to [0, 1], so non-positive pixels become 0. Matches the official
    outputs exactly up to float rounding (``tests/test_backbone_official_vectors.py``).
    """
    flat = torch.nan_to_num(depth.flatten(-2).float(), nan=0.0, posinf=1e6, neginf=0.0)
    valid = flat > 0
    used = valid | ~valid.any(dim=-1, keepdim=True)  # every pixel when none is positive
    masked = torch.where(used, flat, torch.full_like(flat, float("nan")))
    q = torch.nanquantile(masked, torch.tensor([low, high], device=depth.device), dim=-1, keepdim=True)
    few = used.sum(dim=-1, keepdim=True) <= min_count
    lo = torch.where(few, torch.where(used, flat, torch.full_like(flat, float("inf"))).amin(-1, keepdim=True), q[0])
    hi = torch.where(few, torch.where(used, flat, torch.full_like(flat, -float("inf"))).amax(-1, keepdim=True), q[1])
    hi = torch.where(hi == lo, lo + 1, hi)
    span = hi - lo
    out = ((flat - lo) / (span + (span.abs() * eps).clamp_min(eps))).clamp(0, 1)
    return out.reshape(depth.shape).to(depth.dtype)


def _matrix_to_quaternion_xyzw(rot: Tensor) -> Tensor:
    """Unit quaternions (x, y, z, w) of rotation matrices [...,3,3] (w >= 0)."""
    m = rot.float()
    diag = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], dim=-1)
    # |q_i| from the diagonal, signs from the off-diagonal terms (numerically safe for every rotation)
    w = 0.5 * torch.sqrt((1 + diag.sum(-1)).clamp_min(0))
    x = 0.5 * torch.sqrt((1 + diag[..., 0] - diag[..., 1] - diag[..., 2]).clamp_min(0))
    y = 0.5 * torch.sqrt((1 - diag[..., 0] + diag[..., 1] - diag[..., 2]).clamp_min(0))
    z = 0.5 * torch.sqrt((1 - diag[..., 0] - diag[..., 1] + diag[..., 2]).clamp_min(0))
    x = torch.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = torch.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = torch.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    q = torch.stack([x, y, z, w], dim=-1)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def pose_prior_vector(camera_to_world: Tensor, padding: float = 0.1) -> Tensor:
    """WorldMirror-style pose prior [B,V,7] = ``[t (3), quaternion xyzw (4)]`` from c2w poses [B,V,4,4].

    The camera centres of each sample are shifted and scaled (one scale, the largest per-axis range) into
    the unit cube with ``padding`` on each side, centred at 0.5, as the official ``normalize_poses`` +
    ``extrinsics_to_vector`` do for up to 10 views (checked against their outputs to ~1e-6 in
    ``tests/test_backbone_official_vectors.py``). With more than 10 views the official code takes the 5 / 95 %
    quantiles of the centres instead of min / max; GAGeo always has 2 views.
    """
    if camera_to_world.ndim != 4 or camera_to_world.shape[-2:] != (4, 4):
        raise ValueError(f"camera_to_world must be [B,V,4,4], got {tuple(camera_to_world.shape)}")
    centres = camera_to_world[..., :3, 3].float()
    lo, hi = centres.amin(dim=1, keepdim=True), centres.amax(dim=1, keepdim=True)
    scale = (hi - lo).amax(dim=-1, keepdim=True).clamp_min(1e-6)
    t = 0.5 + (centres - 0.5 * (lo + hi)) / scale * (1 - 2 * padding)
    return torch.cat([t.clamp(0, 1), _matrix_to_quaternion_xyzw(camera_to_world[..., :3, :3])], dim=-1)


class WorldMirrorBackbone(VGGTBackbone):
    """VGGT-like backbone with WorldMirror's optional prior tokens; see the module docstring.

    Arguments: those of :class:`VGGTBackbone` plus ``priors`` (build the three prior embedders and the two
    prior token slots; the released checkpoint has them).
    """

    name = "worldmirror"

    def __init__(
        self,
        encoder_dim: int = 1024,
        encoder_depth: int = 24,
        encoder_heads: int = 16,
        embed_dim: int = 1024,
        depth: int = 2 * VGGT_PAIR_LAYERS,
        num_heads: int = 16,
        patch_size: int = 14,
        pos_embed_grid: int = 37,
        num_register_tokens: int = 4,
        num_object_tokens: int = 1,
        num_position_tokens: int = 1,
        supervision_layers: Sequence[int] = (4, 11, 17),
        mask_inject_mode: str = "global_kv",
        use_global_attn_mask: bool = True,
        rope_base: float = 100.0,
        mlp_ratio: float = 4.0,
        layerscale_init: float = 0.01,
        norm_eps: float = 1e-5,
        freeze_encoder: bool = True,
        activation_checkpointing: bool | Sequence[int] | Mapping[str, int] = False,
        priors: bool = True,
    ) -> None:
        super().__init__(
            encoder_dim=encoder_dim, encoder_depth=encoder_depth, encoder_heads=encoder_heads,
            embed_dim=embed_dim, depth=depth, num_heads=num_heads, patch_size=patch_size,
            pos_embed_grid=pos_embed_grid, num_register_tokens=num_register_tokens,
            num_object_tokens=num_object_tokens, num_position_tokens=num_position_tokens,
            supervision_layers=supervision_layers, mask_inject_mode=mask_inject_mode,
            use_global_attn_mask=use_global_attn_mask, rope_base=rope_base, mlp_ratio=mlp_ratio,
            layerscale_init=layerscale_init, norm_eps=norm_eps, freeze_encoder=freeze_encoder,
            activation_checkpointing=activation_checkpointing,
        )
        self.priors = priors
        if priors:
            self.num_special_tokens = 1 + num_register_tokens + 2  # + pose, intrinsics
            self.pose_embed = nn.Sequential(nn.Linear(7, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim))
            self.intrinsics_embed = nn.Sequential(
                nn.Linear(4, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim)
            )
            self.depth_embed = Mlp(patch_size * patch_size, int(mlp_ratio * embed_dim), embed_dim)

    # ------------------------------------------------------------------ priors
    def _prior(self, priors: dict | None, name: str, batch: int) -> tuple[Tensor | None, Tensor | None]:
        """(value, valid [B,2] bool or None) of one prior, with shape checks naming the field."""
        if not priors or priors.get(name) is None:
            return None, None
        value = priors[name]
        if not isinstance(value, Tensor) or value.shape[:2] != (batch, 2):
            shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"WorldMirror prior {name!r} must be [B={batch},2,...] (reference, query), got {shape}")
        if name in _PRIOR_WIDTH and value.shape[2:] != (_PRIOR_WIDTH[name],):
            raise ValueError(f"WorldMirror prior {name!r} must be [B,2,{_PRIOR_WIDTH[name]}], got {tuple(value.shape)}")
        if name == "depth" and value.ndim != 4:
            raise ValueError(f"WorldMirror prior 'depth' must be [B,2,H,W], got {tuple(value.shape)}")
        valid = priors.get(f"{name}_valid")
        if valid is not None:
            valid = valid.to(device=value.device, dtype=torch.bool)
            if valid.shape != (batch, 2):
                raise ValueError(f"WorldMirror prior '{name}_valid' must be [B,2] bool, got {tuple(valid.shape)}")
        return value, valid

    def _prior_token(self, embed: nn.Module, priors: dict | None, name: str, batch: int) -> Tensor:
        """[B,2,C] tokens; zeros where the prior is absent or invalid."""
        value, valid = self._prior(priors, name, batch)
        weight = self.camera_token
        if value is None:
            return weight.new_zeros(batch, 2, self.embed_dim)
        token = embed(value.to(dtype=weight.dtype, device=weight.device))
        if valid is not None:
            token = token * valid[..., None].to(token.dtype)
        return token

    def special_tokens(self, batch: int, priors: dict | None, grid: int) -> tuple[Tensor, Tensor]:
        first, other = super().special_tokens(batch, priors, grid)
        if not self.priors:
            return first, other
        pose = self._prior_token(self.pose_embed, priors, "pose", batch)
        intrinsics = self._prior_token(self.intrinsics_embed, priors, "intrinsics", batch)
        first = torch.cat([first, pose[:, :1], intrinsics[:, :1]], dim=1)
        other = torch.cat([other, pose[:, 1:], intrinsics[:, 1:]], dim=1)
        return first, other

    def patch_tokens(self, reference: Tensor, query: Tensor, priors: dict | None) -> tuple[Tensor, Tensor]:
        if not self.priors:
            return reference, query
        depth, valid = self._prior(priors, "depth", reference.shape[0])
        if depth is None:
            return reference, query
        b, n_patch, _ = reference.shape
        grid = int(round(n_patch**0.5))
        size = grid * self.patch_size
        depth = depth.float()
        if depth.shape[-2:] != (size, size):
            depth = F.interpolate(depth, size=(size, size), mode="bilinear", align_corners=False)
        depth = normalize_depth_prior(depth)
        cells = F.pixel_unshuffle(depth.reshape(b * 2, 1, size, size), self.patch_size)  # [2B,p²,P,P]
        cells = cells.flatten(2).transpose(1, 2).reshape(b, 2, n_patch, -1)
        added = self.depth_embed(cells.to(reference.dtype))
        if valid is not None:
            added = added * valid[..., None, None].to(added.dtype)
        return reference + added[:, 0], query + added[:, 1]


BACKBONE_CLASS = WorldMirrorBackbone
