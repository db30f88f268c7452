"""SAM2-style prompt encoder with projections to the backbone width (GAGeo's ``GeometryPromptEncoder``).

SAM2 parts (names as ``sam_prompt_encoder.*`` in SAM2.1 checkpoints): ``pe_layer`` (random-Fourier
positional encoding, buffer ``positional_encoding_gaussian_matrix`` [2, E_sam/2]), ``point_embeddings.{0..3}``
(negative, positive, box top-left, box bottom-right), ``not_a_point_embed`` (padding), ``mask_downscaling``
(Conv 1->c/4 k2s2, LN2d, GELU, Conv c/4->c k2s2, LN2d, GELU, Conv c->E_sam k1) and ``no_mask_embed``.
GAGeo adds ``sparse_proj`` (Linear + LayerNorm) and ``dense_proj`` (Conv1x1 + LayerNorm2d) to width E.

``forward(points=None, boxes=None, masks=None) -> (sparse [B,K,E], dense [B,E,P,P])``

* ``points``: (coords [B,N,2] pixel (x, y) in the S x S query image, labels [B,N]; 1 = positive, 0 = negative,
  -1 = padding). Without a box a padding token is appended (K = N + 1).
* ``boxes``: [B,M,4] pixel **xywh**; each box gives two corner tokens (K += 2M).
* ``masks``: [B,1,H,W] float {0,1}; resized bilinearly to 4P x 4P (antialias off by default: the official
  quirk; ``mask_resize_antialias=True`` is SAM2's own behaviour), then downscaled to the dense embedding.
  Without a mask the dense output is the projected ``no_mask_embed`` (spatially constant).

``freeze_sam_parts`` keeps the SAM parts out of training (the projections still train).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.models.layers import LayerNorm2d

__all__ = ["PositionEmbeddingRandom", "PromptEncoder"]


class PositionEmbeddingRandom(nn.Module):
    """Random-Fourier positional encoding of normalised coordinates (SAM's ``PositionEmbeddingRandom``)."""

    def __init__(self, num_pos_feats: int = 128, scale: float = 1.0) -> None:
        super().__init__()
        self.register_buffer("positional_encoding_gaussian_matrix", scale * torch.randn(2, num_pos_feats))

    def _encode(self, coords: Tensor) -> Tensor:
        coords = 2 * coords - 1
        coords = coords @ self.positional_encoding_gaussian_matrix
        coords = 2 * math.pi * coords
        return torch.cat([torch.sin(coords), torch.cos(coords)], dim=-1)

    def forward_with_coords(self, coords: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Encode pixel coords [B,N,2] (x, y) of an image of size (H, W) -> [B,N,2*num_pos_feats]."""
        x = coords[..., 0] / image_size[1]
        y = coords[..., 1] / image_size[0]
        # normalised in float32, encoded in the Gaussian matrix's dtype (bf16 under DeepSpeed), as SAM2
        matrix = self.positional_encoding_gaussian_matrix
        return self._encode(torch.stack((x, y), dim=-1).float().to(matrix.dtype))


class PromptEncoder(nn.Module):
    """Point / box / mask prompts -> sparse tokens [B,K,E] and dense embedding [B,E,P,P]."""

    def __init__(
        self,
        embed_dim: int,
        image_embedding_size: tuple[int, int],
        input_image_size: tuple[int, int],
        mask_in_chans: int = 16,
        sam_embed_dim: int | None = 256,
        mask_resize_antialias: bool = False,
        freeze_sam_parts: bool = False,
    ) -> None:
        super().__init__()
        inner = sam_embed_dim if sam_embed_dim is not None else embed_dim
        self.embed_dim = embed_dim
        self.inner_dim = inner
        self.image_embedding_size = tuple(image_embedding_size)
        self.input_image_size = tuple(input_image_size)
        self.mask_input_size = (4 * image_embedding_size[0], 4 * image_embedding_size[1])
        self.mask_resize_antialias = mask_resize_antialias
        self.pe_layer = PositionEmbeddingRandom(inner // 2)
        self.point_embeddings = nn.ModuleList(nn.Embedding(1, inner) for _ in range(4))
        self.not_a_point_embed = nn.Embedding(1, inner)
        self.mask_downscaling = nn.Sequential(
            nn.Conv2d(1, mask_in_chans // 4, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans // 4),
            nn.GELU(),
            nn.Conv2d(mask_in_chans // 4, mask_in_chans, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans),
            nn.GELU(),
            nn.Conv2d(mask_in_chans, inner, kernel_size=1),
        )
        self.no_mask_embed = nn.Embedding(1, inner)
        if sam_embed_dim is not None:
            self.sparse_proj = nn.Sequential(nn.Linear(inner, embed_dim), nn.LayerNorm(embed_dim))
            self.dense_proj = nn.Sequential(nn.Conv2d(inner, embed_dim, kernel_size=1), LayerNorm2d(embed_dim))
        else:
            self.sparse_proj = nn.Identity()
            self.dense_proj = nn.Identity()
        # the SAM parts stay as pretrained (the paper's recipe freezes them with the image encoder)
        self.freeze_sam_parts = freeze_sam_parts
        if freeze_sam_parts:
            for name in self.SAM_PARTS:
                getattr(self, name).requires_grad_(False)

    @classmethod
    def for_image(cls, embed_dim: int, image_size: int, patch_size: int, mask_in_chans: int = 16,
                  sam_embed_dim: int | None = 256, official_mask_resize: bool = True,
                  freeze_sam_parts: bool = False) -> PromptEncoder:
        """The prompt encoder of square ``image_size`` images cut into ``patch_size`` patches (the dense
        embedding on the ``image_size // patch_size`` grid), in GAGeo's terms: ``official_mask_resize`` is the
        quirk of that name (True: resize the mask prompt without antialias)."""
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} must be a multiple of patch_size {patch_size}")
        grid = image_size // patch_size
        return cls(embed_dim, (grid, grid), (image_size, image_size), mask_in_chans=mask_in_chans,
                   sam_embed_dim=sam_embed_dim, mask_resize_antialias=not official_mask_resize,
                   freeze_sam_parts=freeze_sam_parts)

    # SAM parts (pretrained at paper scale) vs GAGeo's new projections; used for freezing and LR groups.
    SAM_PARTS: tuple[str, ...] = ("pe_layer", "point_embeddings", "not_a_point_embed", "mask_downscaling",
                                  "no_mask_embed")

    def _embed_points(self, coords: Tensor, labels: Tensor, pad: bool) -> Tensor:
        coords = coords + 0.5  # pixel centres
        if pad:
            coords = torch.cat([coords, coords.new_zeros(coords.shape[0], 1, 2)], dim=1)
            labels = torch.cat([labels, -labels.new_ones(labels.shape[0], 1)], dim=1)
        emb = self.pe_layer.forward_with_coords(coords, self.input_image_size)
        labels = labels[..., None]
        emb = torch.where(labels == -1, torch.zeros_like(emb) + self.not_a_point_embed.weight, emb)
        for i in range(2):
            emb = torch.where(labels == i, emb + self.point_embeddings[i].weight, emb)
        for i in (2, 3):
            emb = torch.where(labels == i, emb + self.point_embeddings[i].weight, emb)
        return emb

    def _embed_boxes(self, boxes_xywh: Tensor) -> Tensor:
        x, y, w, h = boxes_xywh.unbind(-1)
        corners = torch.stack((x, y, x + w, y + h), dim=-1) + 0.5
        corners = corners.reshape(-1, 2, 2)
        emb = self.pe_layer.forward_with_coords(corners, self.input_image_size)
        corner_type = torch.stack((self.point_embeddings[2].weight[0], self.point_embeddings[3].weight[0]))
        emb = emb + corner_type
        return emb.reshape(boxes_xywh.shape[0], -1, emb.shape[-1])

    def embed_masks(self, masks: Tensor) -> Tensor:
        """Mask [B,1,H,W] -> SAM-width dense embedding [B,E_sam,P,P] (before ``dense_proj``); the resize
        in float32, the convolutions in their weights' dtype."""
        return self.mask_downscaling(self.resize_mask(masks).to(self.mask_downscaling[0].weight.dtype))

    def resize_mask(self, masks: Tensor) -> Tensor:
        if masks.ndim != 4 or masks.shape[1] != 1:
            raise ValueError(f"mask prompt must be [B,1,H,W], got {tuple(masks.shape)}")
        masks = masks.float()
        if tuple(masks.shape[-2:]) != self.mask_input_size:
            masks = F.interpolate(
                masks, size=self.mask_input_size, mode="bilinear", align_corners=False,
                antialias=self.mask_resize_antialias,
            )
        return masks

    def forward(
        self,
        points: tuple[Tensor, Tensor] | None = None,
        boxes: Tensor | None = None,
        masks: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        given = [t for t in (points[0] if points is not None else None, boxes, masks) if t is not None]
        if not given:
            raise ValueError("PromptEncoder needs at least one of points, boxes, masks")
        batch = given[0].shape[0]
        ref = given[0]
        dtype = self.no_mask_embed.weight.dtype  # the SAM parts' dtype (bf16 weights under DeepSpeed)
        sparse = ref.new_zeros(batch, 0, self.inner_dim, dtype=dtype)
        if points is not None:
            coords, labels = points
            sparse = torch.cat([sparse, self._embed_points(coords, labels, pad=boxes is None)], dim=1)
        if boxes is not None:
            sparse = torch.cat([sparse, self._embed_boxes(boxes)], dim=1)
        if masks is not None:
            dense = self.embed_masks(masks)
        else:
            dense = self.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(batch, -1, *self.image_embedding_size)
        # the projections get their weights' dtype (a float32 Gaussian-matrix buffer beside bf16 weights
        # promotes the tokens to float32); with float32 weights nothing is cast
        sparse_dtype = next(self.sparse_proj.parameters(), self.no_mask_embed.weight).dtype
        dense_dtype = next(self.dense_proj.parameters(), self.no_mask_embed.weight).dtype
        return self.sparse_proj(sparse.to(sparse_dtype)), self.dense_proj(dense.to(dense_dtype))
