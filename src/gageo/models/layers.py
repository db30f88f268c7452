"""Shared transformer building blocks for every GAGeo backbone variant (π³, VGGT, WorldMirror) and head.

The blocks reproduce π³'s / DINOv2's parameter names so that official checkpoints load strictly:
a :class:`Block` has ``norm1``, ``attn.qkv``, ``attn.q_norm``, ``attn.k_norm``, ``attn.proj``, ``ls1.gamma``,
``norm2``, ``mlp.fc1``, ``mlp.fc2``, ``ls2.gamma`` (q/k norms and LayerScales only when enabled). The same
block serves as π³ decoder block (qk-norm, LayerScale 0.01, RoPE 100), DINOv2 encoder block (no qk-norm,
LayerScale 1.0, no RoPE), and π³ camera-decoder block (neither). Attention always goes through
``F.scaled_dot_product_attention``; an optional boolean *keep-mask* (True = may attend; rows are queries,
columns keys) and an optional separate key/value input implement GAGeo's masked, "decoupled" global form.

Public API (stable; other modules import it):

* ``RoPE2D(base=100.0)``: ``forward(x [B,H,N,D], positions [B|1,N,2] int64) -> [B,H,N,D]``.
* ``Attention(dim, num_heads, qkv_bias=True, proj_bias=True, qk_norm=False, qk_norm_eps=1e-5, rope=None)``:
  ``forward(x [B,N,C], pos=None, attn_mask=None, kv=None) -> [B,N,C]``.
* ``Mlp(in_features, hidden_features=None, out_features=None, bias=True)``: fc1 -> GELU -> fc2.
* ``LayerScale(dim, init_values)``: ``x * gamma``.
* ``Block(dim, num_heads, mlp_ratio=4.0, qkv_bias=True, proj_bias=True, ffn_bias=True, init_values=None,
  qk_norm=False, norm_eps=1e-6, rope=None)``: ``forward(x, pos=None, attn_mask=None, kv_input=None)``.
* ``MLP(input_dim, hidden_dim, output_dim, num_layers, sigmoid_output=False)``: SAM / DETR-style stack
  ``layers.{i}`` with ReLU between layers.
* ``LayerNorm2d(num_channels, eps=1e-6)``: LayerNorm over the channel axis of [B,C,H,W].
* ``patch_positions(h, w, offset=1, device=None) -> [h*w,2] int64`` (row, col) + offset, row-major.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "RoPE2D",
    "Attention",
    "Mlp",
    "LayerScale",
    "Block",
    "MLP",
    "LayerNorm2d",
    "patch_positions",
    "rotate_half",
]


def rotate_half(x: Tensor) -> Tensor:
    """GPT-NeoX style rotation of the last axis: (a, b) -> (-b, a) on its two halves."""
    first, second = x.chunk(2, dim=-1)
    return torch.cat((-second, first), dim=-1)


class RoPE2D(nn.Module):
    """2-D rotary position embedding (π³ / VGGT / CroCo ``RoPE2D``).

    The head dimension D is split in two halves: the first half is rotated by ``positions[..., 0]`` (the row
    for patches), the second by ``positions[..., 1]`` (the column). Each half of size D/2 uses
    ``inv_freq = base ** (-arange(0, D/2, 2) / (D/2))`` duplicated (non-interleaved) and rotate-half.
    cos/sin tables are built up to ``max(positions) + 1`` and looked up by integer index, so positions must
    be integers (int64); this is why the same position always gets bit-identical angles.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)

    def _cos_sin(self, half_dim: int, length: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half_dim, 2, device=device).float() / half_dim))
        steps = torch.arange(length, device=device, dtype=inv_freq.dtype)
        freqs = torch.einsum("i,j->ij", steps, inv_freq).to(dtype)
        freqs = torch.cat((freqs, freqs), dim=-1)
        return freqs.cos(), freqs.sin()

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """Rotate ``x`` [B,H,N,D] by integer ``positions`` [B,N,2] (or [1,N,2], broadcast over B)."""
        if positions.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"RoPE2D positions must be integer (int64), got {positions.dtype}")
        if positions.ndim != 3 or positions.shape[-1] != 2 or positions.shape[1] != x.shape[2]:
            raise ValueError(f"RoPE2D positions must be [B,N,2] with N={x.shape[2]}, got {tuple(positions.shape)}")
        if x.shape[-1] % 4 != 0:
            raise ValueError(f"RoPE2D needs head_dim divisible by 4, got {x.shape[-1]}")
        half_dim = x.shape[-1] // 2
        first, second = x.chunk(2, dim=-1)
        if positions.is_meta:  # shape propagation only: no data for a table length
            return torch.cat((first, second), dim=-1)
        if torch.compiler.is_compiling():  # a traced graph (torch.export, ONNX) has no data-dependent table size
            return torch.cat((self._rotate_direct(first, positions[..., 0]),
                              self._rotate_direct(second, positions[..., 1])), dim=-1)
        length = int(positions.max()) + 1 if positions.numel() else 1
        cos, sin = self._cos_sin(half_dim, length, x.device, x.dtype)
        return torch.cat(
            (self._rotate(first, positions[..., 0], cos, sin), self._rotate(second, positions[..., 1], cos, sin)),
            dim=-1,
        )

    def _rotate_direct(self, t: Tensor, pos1d: Tensor) -> Tensor:
        """The same rotation with cos / sin computed per position instead of looked up in a table (equal:
        the table row of p is cos / sin of the same float product p * inv_freq)."""
        half_dim = t.shape[-1]
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half_dim, 2, device=t.device).float() / half_dim))
        freqs = (pos1d.to(inv_freq.dtype)[..., None] * inv_freq).to(t.dtype)
        freqs = torch.cat((freqs, freqs), dim=-1)
        return t * freqs.cos()[:, None] + rotate_half(t) * freqs.sin()[:, None]

    @staticmethod
    def _rotate(t: Tensor, pos1d: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        cos_p = F.embedding(pos1d, cos)[:, None]  # [B,1,N,D/2]
        sin_p = F.embedding(pos1d, sin)[:, None]
        return t * cos_p + rotate_half(t) * sin_p


class Attention(nn.Module):
    """Multi-head attention with fused ``qkv``, optional per-head q/k LayerNorm and optional 2-D RoPE.

    ``kv`` (same shape as ``x``) selects the decoupled form used by GAGeo's global blocks with a mask prompt:
    queries come from ``x``, keys **and** values from ``kv`` (both through the same ``qkv`` weights, with the
    same RoPE positions). ``attn_mask`` is a boolean keep-mask broadcastable to [B,heads,N,N]
    (True = may attend) or an additive float mask; it is passed to SDPA unchanged.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        qk_norm_eps: float = 1e-5,
        rope: RoPE2D | None = None,
    ) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"Attention dim {dim} is not divisible by num_heads {num_heads}")
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def _heads(self, t: Tensor) -> Tensor:
        b, n, _ = t.shape
        return t.reshape(b, n, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(
        self, x: Tensor, pos: Tensor | None = None, attn_mask: Tensor | None = None, kv: Tensor | None = None
    ) -> Tensor:
        b, n, c = x.shape
        if kv is None:
            qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
            q, k, v = qkv.unbind(0)
        else:
            if kv.shape != x.shape:
                raise ValueError(f"Attention kv input must match x {tuple(x.shape)}, got {tuple(kv.shape)}")
            weight, bias = self.qkv.weight, self.qkv.bias
            q = self._heads(F.linear(x, weight[:c], None if bias is None else bias[:c]))
            k_v = F.linear(kv, weight[c:], None if bias is None else bias[c:])
            k_v = k_v.reshape(b, n, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
            k, v = k_v.unbind(0)
        # back to v's dtype: under bf16 autocast the q/k LayerNorms return float32, and the official blocks
        # cast q and k back so that RoPE and attention run in bf16 (a no-op in float32)
        q = self.q_norm(q).to(v.dtype)
        k = self.k_norm(k).to(v.dtype)
        if self.rope is not None and pos is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    """Transformer feed-forward: ``fc1`` -> GELU (exact) -> ``fc2``."""

    def __init__(
        self, in_features: int, hidden_features: int | None = None, out_features: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual scale ``x * gamma`` (DINOv2 / π³ ``ls1`` / ``ls2``)."""

    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``.

    ``init_values=None`` gives no LayerScale (``ls1``/``ls2`` are identities without parameters).
    ``kv_input`` (same shape as ``x``) is the decoupled form: keys/values come from ``norm1(kv_input)`` while
    queries and the residual use ``x`` (GAGeo adds the dense mask embedding to the query patches there).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        init_values: float | None = None,
        qk_norm: bool = False,
        norm_eps: float = 1e-6,
        rope: RoPE2D | None = None,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        attn_mask: Tensor | None = None,
        kv_input: Tensor | None = None,
    ) -> Tensor:
        kv = None if kv_input is None else self.norm1(kv_input)
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask, kv=kv))
        return x + self.ls2(self.mlp(self.norm2(x)))


class MLP(nn.Module):
    """SAM / DETR-style MLP ``layers.{0..num_layers-1}`` with ReLU between layers, optional sigmoid output."""

    def __init__(
        self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int, sigmoid_output: bool = False
    ) -> None:
        super().__init__()
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims_in, dims_out, strict=True))
        self.sigmoid_output = sigmoid_output

    def forward(self, x: Tensor) -> Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = F.relu(x)
        return torch.sigmoid(x) if self.sigmoid_output else x


class LayerNorm2d(nn.Module):
    """LayerNorm over channels of a [B,C,H,W] map (SAM's ``LayerNorm2d``; eps 1e-6)."""

    def __init__(self, num_channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        mean = x.mean(1, keepdim=True)
        var = (x - mean).pow(2).mean(1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


def patch_positions(h: int, w: int, offset: int = 1, device: torch.device | str | None = None) -> Tensor:
    """Integer (row, col) + ``offset`` of an h x w patch grid in row-major order, [h*w, 2] int64.

    π³ uses ``offset=1`` so that position (0, 0) is reserved for its special (register) tokens.
    """
    rows = torch.arange(h, device=device, dtype=torch.int64)
    cols = torch.arange(w, device=device, dtype=torch.int64)
    grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(h * w, 2)
    return grid + offset
