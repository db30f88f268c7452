"""GAGeo heads: the MoCo contrastive head against the official vectors (``losses.*``: pooling, q / k, logits,
EMA-then-key-then-enqueue with wrap-around), SO(3) projection, Euler extraction and the heatmap soft-argmax."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from gageo.models.heads import (
    ContrastiveHead,
    HeatmapHead,
    masked_average_pool,
    rotation_to_euler_zyx,
    svd_orthogonalize,
)


@pytest.fixture(scope="module")
def contrastive(vectors_dir):
    tensors = load_file(vectors_dir / "losses.safetensors")
    cfg = json.loads((vectors_dir / "losses.json").read_text())["contrastive"]
    return {k[len("contrastive."):]: v for k, v in tensors.items() if k.startswith("contrastive.")}, cfg


def _head(t: dict, cfg: dict) -> ContrastiveHead:
    head = ContrastiveHead(cfg["in_dim"], cfg["proj_dim"], cfg["queue_size"], cfg["momentum"], cfg["temperature"])
    state = {k[len("weights_before."):]: v for k, v in t.items() if k.startswith("weights_before.")}
    head.load_state_dict(state, strict=True)
    assert int(head.queue_ptr) == cfg["queue_ptr_before"]
    return head


def test_masked_average_pool(contrastive):
    t, _ = contrastive
    sat = masked_average_pool(t["in.sat_features"], t["in.sat_mask"].float())
    mono = masked_average_pool(t["in.mono_features"], t["in.mono_mask"].float())
    torch.testing.assert_close(sat, t["out.sat_pooled"], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(mono, t["out.mono_pooled"], atol=1e-6, rtol=1e-5)
    empty = [i for i in range(sat.shape[0]) if not t["in.sat_mask"][i].any()]
    assert empty and all(torch.equal(sat[i], torch.zeros_like(sat[i])) for i in empty)


def test_contrastive_call_matches_official(contrastive):
    t, cfg = contrastive
    head = _head(t, cfg)
    queue_before = head.queue.clone()
    loss = head(t["in.sat_features"], t["in.mono_features"], t["in.sat_mask"].float(), t["in.mono_mask"].float())
    assert loss.item() == pytest.approx(cfg["loss"], rel=1e-5, abs=1e-6)
    # recompute the logits from the stored q / k and the queue before the call
    logits = torch.cat([(t["out.q"] * t["out.k"]).sum(1, keepdim=True), t["out.q"] @ queue_before], 1) / cfg["temperature"]
    torch.testing.assert_close(logits, t["out.logits"], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(head.queue, t["out.queue_after"], atol=1e-6, rtol=1e-5)
    assert int(head.queue_ptr) == cfg["queue_ptr_after"] == int(t["out.queue_ptr_after"])
    for name, value in head.encoder_k.state_dict().items():
        torch.testing.assert_close(value, t[f"out.weights_after.encoder_k.{name}"], atol=1e-7, rtol=1e-6)


def test_contrastive_gradient_reaches_encoder_q_only(contrastive):
    t, cfg = contrastive
    head = _head(t, cfg)
    sat = t["in.sat_features"].clone().requires_grad_(True)
    mono = t["in.mono_features"].clone().requires_grad_(True)
    head(sat, mono, t["in.sat_mask"].float(), t["in.mono_mask"].float()).backward()
    assert all(p.grad is not None for p in head.encoder_q.parameters())
    assert all(p.grad is None for p in head.encoder_k.parameters())
    assert sat.grad is not None and mono.grad is None  # the key branch is detached


def test_contrastive_without_update_keeps_state(contrastive):
    t, cfg = contrastive
    head = _head(t, cfg)
    state = {k: v.clone() for k, v in head.state_dict().items()}
    head(t["in.sat_features"], t["in.mono_features"], t["in.sat_mask"].float(), t["in.mono_mask"].float(),
         update=False)
    assert all(torch.equal(v, head.state_dict()[k]) for k, v in state.items())


class _FeaturesAndContrastive(torch.nn.Module):
    """A feature layer in front of the MoCo head: what ``model.compile=true`` compiles around the head."""

    def __init__(self, head: ContrastiveHead, dim: int):
        super().__init__()
        self.features = torch.nn.Linear(dim, dim)
        self.head = head

    def forward(self, sat, mono, sat_mask, mono_mask):
        return self.head(self.features(sat), self.features(mono), sat_mask, mono_mask)


def test_contrastive_trains_under_torch_compile(contrastive):
    # the head updates its queue in place in every call; compiled into the graph, the saved queue changes
    # under autograd's feet ("modified by an inplace operation"), so it runs eagerly (torch.compiler.disable)
    t, cfg = contrastive
    args = (t["in.sat_features"], t["in.mono_features"], t["in.sat_mask"].float(), t["in.mono_mask"].float())
    torch.manual_seed(0)
    eager = _FeaturesAndContrastive(_head(t, cfg), cfg["in_dim"])
    compiled = _FeaturesAndContrastive(_head(t, cfg), cfg["in_dim"])
    compiled.load_state_dict(eager.state_dict())
    compiled.compile()  # inductor: the default backend, and the one whose graph saved the queue
    for _ in range(2):  # the second call sees the queue the first one changed
        losses = []
        for model in (eager, compiled):
            model.zero_grad()
            loss = model(*args)
            loss.backward()
            losses.append(loss.detach())
        torch.testing.assert_close(losses[1], losses[0])
        torch.testing.assert_close(compiled.features.weight.grad, eager.features.weight.grad)
        torch.testing.assert_close(compiled.head.queue, eager.head.queue)


def _rot(yaw: float, pitch: float, roll: float) -> torch.Tensor:
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll),
                              math.sin(roll))
    rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = torch.tensor([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = torch.tensor([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def test_euler_zyx_inverts_the_rotation_builder():
    angles = [(0.3, -0.4, 1.2), (-2.5, 1.0, -0.7), (1.5, 0.1, 3.0)]
    rotations = torch.stack([_rot(*a) for a in angles])
    yaw, pitch, roll = rotation_to_euler_zyx(rotations)
    torch.testing.assert_close(torch.stack([yaw, pitch, roll], 1), torch.tensor(angles), atol=1e-5, rtol=0)


def test_svd_orthogonalize_gives_rotations_and_fixes_proper_ones():
    m = torch.randn(64, 3, 3, generator=torch.Generator().manual_seed(0))
    r = svd_orthogonalize(m)
    torch.testing.assert_close(r @ r.transpose(1, 2), torch.eye(3).expand(64, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.det(r), torch.ones(64), atol=1e-5, rtol=0)
    proper = torch.stack([_rot(0.2, 0.3, -0.1), _rot(-1.0, 0.5, 2.0)])
    torch.testing.assert_close(svd_orthogonalize(proper * 3.0), proper, atol=1e-5, rtol=0)


def test_heatmap_soft_argmax_finds_a_peak():
    head = HeatmapHead(8)
    grid, size = 6, 61
    feats = torch.zeros(1, grid * grid, 8)
    feats[0, 2 * grid + 4, 0] = 60.0  # row 2, col 4
    query = F.one_hot(torch.tensor([[0]]), 8).float()
    out = head(query, feats, size)
    assert out["heatmap_logits"].shape == (1, grid, grid) and out["heatmap_logits"][0, 2, 4] == 60.0
    torch.testing.assert_close(out["heatmap"].sum(), torch.tensor(1.0), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["position"], torch.tensor([[4 / (grid - 1), 2 / (grid - 1)]]), atol=2e-3, rtol=0)
