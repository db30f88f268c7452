"""π³ camera head run on both views: relative rotation of the query camera w.r.t. the reference camera.

Names follow π³ (``camera_decoder.{projects, blocks.{i}, linear_out}``, ``camera_head.{res_conv.{0,1},
more_mlps.{0,2}, fc_t, fc_rot}``) so π³'s pretrained camera weights load strictly.

``forward(reference_features [B,P²,D_in], query_features [B,P²,D_in]) -> {"rotation_matrix" [B,3,3]
(R_refᵀ·R_query), "yaw", "pitch", "roll" [B] radians (ZYX: R = Rz(yaw)·Ry(pitch)·Rx(roll))}``.
Each view goes separately through the transformer decoder (RoPE on the patch grid) and the camera head;
the 9-D rotation is row-normalised and projected onto SO(3) by SVD in float32.

With ``distance_output`` (the geometric camera read-out, ``conf/camera_readout/geometric.yaml``; off in
the official head) a small MLP on the decoded query-view tokens also predicts ``camera_distance`` [B], the
ground distance from the camera to the target in tile sides (softplus: positive), and
:func:`geometric_camera_position` places the camera from it, the target box centre and the heading.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.models.layers import Block, RoPE2D, patch_positions

__all__ = ["CameraDecoder", "Pi3CameraHead", "CameraRegressor", "geometric_camera_position", "svd_orthogonalize",
           "rotation_to_euler_zyx"]

# the distance output starts near a typical camera-to-target ground distance (0.2 tile sides):
# softplus(bias) = 0.2, so the first steps do not throw the camera off the tile
INITIAL_DISTANCE = 0.2


def _no_autocast(t: Tensor) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext() if t.is_meta else torch.autocast(t.device.type, enabled=False)


def svd_orthogonalize(m: Tensor) -> Tensor:
    """9-D -> SO(3): rows L2-normalised, A = Mᵀ = U Σ Vᵀ, R = V·diag(1,1,det(V Uᵀ))·Uᵀ (π³). [N,3,3]."""
    a = F.normalize(m.float(), p=2, dim=-1).transpose(-1, -2)
    u, _, vh = torch.linalg.svd(a)
    v = vh.transpose(-1, -2)
    det = torch.det(v @ u.transpose(-1, -2))
    v = torch.cat([v[..., :-1], v[..., -1:] * det[..., None, None]], dim=-1)
    return v @ u.transpose(-1, -2)


def rotation_to_euler_zyx(r: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(yaw, pitch, roll) in radians of R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    yaw = torch.atan2(r[..., 1, 0], r[..., 0, 0])
    pitch = -torch.asin(r[..., 2, 0].clamp(-1.0, 1.0))
    roll = torch.atan2(r[..., 2, 1], r[..., 2, 2])
    return yaw, pitch, roll


def geometric_camera_position(target_centre: Tensor, rotation: Tensor, distance: Tensor, eps: float = 1e-6) -> Tensor:
    """The camera placed from the target: ``target_centre`` [B,2] (normalised image x, y), the relative
    rotation [B,3,3] (the query camera in the reference camera's frame: x image-right, y image-down, as
    SynthCity and CMA-Loc define it) and the ground distance [B] (tile sides) -> [B,2] normalised.

    The camera looks at the target: it stands ``distance`` behind the target centre along the optical
    axis' direction on the ground, ``R·(0, 0, 1)`` projected on the image plane (x, y) and normalised (the
    heading; defined at every pitch but straight down). float32, autocast off."""
    with _no_autocast(rotation):
        axis = rotation.float()[..., :2, 2]  # [B,2]: the optical axis' image-plane part
        direction = axis / axis.norm(dim=-1, keepdim=True).clamp_min(eps)
        return target_centre.float() - distance.float()[..., None] * direction


class DistanceHead(nn.Module):
    """Ground distance camera -> target (tile sides) from the decoded query-view tokens: mean over the
    patches, Linear + ReLU + Linear, softplus (positive)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))
        with torch.no_grad():
            self.mlp[2].bias.fill_(math.log(math.expm1(INITIAL_DISTANCE)))

    def forward(self, tokens: Tensor) -> Tensor:
        """tokens [B,P²,dim] -> distance [B] float32."""
        return F.softplus(self.mlp(tokens.mean(dim=1)).float()).squeeze(-1)


class CameraDecoder(nn.Module):
    """π³ ``TransformerDecoder``: Linear in_dim->dim, ``depth`` RoPE blocks (no LayerScale / qk-norm), Linear out."""

    def __init__(self, in_dim: int, dim: int, num_heads: int, out_dim: int, depth: int = 5,
                 mlp_ratio: float = 4.0, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList(
            Block(dim, num_heads, mlp_ratio=mlp_ratio, init_values=None, qk_norm=False, rope=rope)
            for _ in range(depth)
        )
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        x = self.projects(x)
        for block in self.blocks:
            x = block(x, pos)
        return self.linear_out(x)


class ResConvBlock(nn.Module):
    """Three token-wise Linear+ReLU layers with an identity skip (π³ ``ResConvBlock``)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.res_conv1(x))
        y = F.relu(self.res_conv2(y))
        y = F.relu(self.res_conv3(y))
        return x + y


class CameraRegressor(nn.Module):
    """π³ ``CameraHead``: residual MLPs per token, mean over patches, MLPs, ``fc_t`` (3) and ``fc_rot`` (9)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv = nn.ModuleList(ResConvBlock(dim) for _ in range(2))
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)
        # fc_t / fc_rot run with autocast off: a bf16 inference path keeps their weights float32
        self.float32_submodules = ("fc_t", "fc_rot")
        # 9-D -> SO(3); an attribute so that an ONNX export (no SVD operator) can take the raw matrix out of
        # the graph and finish it outside (gageo.export)
        self.orthogonalize = svd_orthogonalize

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """tokens [N,P²,dim] -> (rotation [N,3,3], translation [N,3])."""
        for block in self.res_conv:
            tokens = block(tokens)
        feat = self.more_mlps(tokens.mean(dim=1))
        # the pose regression runs with autocast off (in float32 with float32 weights, as in π³; in the
        # weights' dtype when they are bf16, as the official head under DeepSpeed), the SVD in float32
        with _no_autocast(feat):
            feat = feat.to(self.fc_rot.weight.dtype)
            translation = self.fc_t(feat)
            rotation = self.orthogonalize(self.fc_rot(feat).reshape(-1, 3, 3))
        return rotation, translation


class Pi3CameraHead(nn.Module):
    """Camera decoder + regressor on both views; relative rotation R_refᵀ·R_query and its ZYX Euler angles.

    ``official_positions`` (the quirk ``official_camera_positions``): True, the official GAGeo behaviour, puts
    the patch grid at RoPE (row, col) without π³'s +1 (``position_offset`` 0) and the network feeds patches
    only; False is π³'s own layout (offset 1). RoPE is relative, so a uniform shift alone changes nothing
    beyond rounding: what differs is that π³ also feeds its ``num_special`` register tokens at position
    (0, 0) through the decoder (pass ``num_special`` > 0 with features that include them; only the patch
    tokens reach the regressor). ``distance_output`` adds ``distance_head`` (:class:`DistanceHead`) and the
    ``camera_distance`` output; without it the head is the official one, parameter for parameter.
    """

    def __init__(self, in_dim: int, dim: int, num_heads: int, out_dim: int = 512, depth: int = 5,
                 rope_base: float = 100.0, official_positions: bool = True, distance_output: bool = False) -> None:
        super().__init__()
        self.rope = RoPE2D(rope_base)
        self.official_positions = official_positions
        self.position_offset = 0 if official_positions else 1
        self.camera_decoder = CameraDecoder(in_dim, dim, num_heads, out_dim, depth, rope=self.rope)
        self.camera_head = CameraRegressor(out_dim)
        self.distance_output = bool(distance_output)
        if self.distance_output:
            self.distance_head = DistanceHead(out_dim)

    def forward(self, reference_features: Tensor, query_features: Tensor, num_special: int = 0) -> dict[str, Tensor]:
        """Features [B,num_special+P²,D_in] of both views -> relative rotation and Euler angles."""
        b, n, _ = reference_features.shape
        grid = int(round((n - num_special) ** 0.5))
        device = reference_features.device
        pos = patch_positions(grid, grid, offset=self.position_offset, device=device)[None]
        if num_special:
            pos = torch.cat([torch.zeros(1, num_special, 2, dtype=torch.int64, device=device), pos], dim=1)
        tokens = torch.cat([reference_features, query_features], dim=0)  # both views in one batched pass
        decoded = self.camera_decoder(tokens, pos.expand(2 * b, -1, -1))
        rotation, _ = self.camera_head(decoded[:, num_special:])
        r_ref, r_query = rotation[:b], rotation[b:]
        with _no_autocast(rotation):
            relative = r_ref.transpose(-1, -2) @ r_query
            yaw, pitch, roll = rotation_to_euler_zyx(relative)
        out = {"rotation_matrix": relative, "yaw": yaw, "pitch": pitch, "roll": roll}
        if self.distance_output:
            out["camera_distance"] = self.distance_head(decoded[b:, num_special:])
        return out
