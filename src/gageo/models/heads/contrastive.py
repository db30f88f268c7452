"""MoCo-style cross-view contrastive head (GAGeo's ``CrossViewContrastiveHead``).

The reference object's masked-average-pooled features go through ``encoder_q`` (Linear-ReLU-Linear) to the
query q; the query-view object's pooled features through the momentum copy ``encoder_k`` to the key k.
One call, in the official order: (1) q; (2) EMA ``θ_k <- m·θ_k + (1-m)·θ_q``; (3) k (no grad); (4) InfoNCE
over ``[q·k, q·queue] / T`` with target 0, mean over the batch; (5) FIFO enqueue of k into ``queue``
[proj_dim, queue_size] at ``queue_ptr`` (wrap-around). State mutates in every call, train or eval.

``forward(reference_features [B,N,D], query_features [B,N,D], reference_mask [B,1,H,W], query_mask
[B,1,H,W]) -> scalar loss``. Pooling: masks are average-pooled to the √N x √N patch grid and thresholded at
0.5; an empty mask pools to the zero vector. With ``all_gather=True`` (and an initialised process group)
keys of all ranks are enqueued in training (the official env var ``GAGEO_CONTRASTIVE_ALL_GATHER``); the
unpadded evaluation shards of gageo may differ in size between ranks, so evaluation enqueues local keys.

``key_encoder_ema`` chooses the arithmetic of step (2) (``docs/moco_ema.md``): ``official`` is the official
``param_k.data = param_k.data * m + param_q.data * (1 - m)`` in the weights' dtype, which under the DeepSpeed
recipe's bf16 weights rounds back to ``θ_k`` for most weights at m = 0.999 (the key encoder barely moves);
``fp32_master`` keeps a float32 copy of ``encoder_k``, does the same expression on it in float32 and writes
the rounded result into ``encoder_k`` (with float32 weights both are bit-identical).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["KEY_ENCODER_EMA", "ContrastiveHead", "masked_average_pool"]

KEY_ENCODER_EMA: tuple[str, ...] = ("official", "fp32_master")
# the float32 copy of encoder_k (fp32_master), stored as int32 bits: see ContrastiveHead.__init__
MASTER_BUFFER = "encoder_k_fp32_bits"


def masked_average_pool(features: Tensor, mask: Tensor) -> Tensor:
    """features [B,N,D], mask [B,1,H,W] -> [B,D]; mask pooled to the patch grid, > 0.5, normalised by max(Σ,1)."""
    b, n, _ = features.shape
    grid = int(round(n**0.5))
    weights = (F.adaptive_avg_pool2d(mask.float(), (grid, grid)) > 0.5).to(features.dtype).reshape(b, n)
    weights = weights / weights.sum(dim=1, keepdim=True).clamp(min=1.0)
    return (weights[..., None] * features).sum(dim=1)


class ContrastiveHead(nn.Module):
    def __init__(self, in_dim: int, proj_dim: int = 256, queue_size: int = 16384, momentum: float = 0.999,
                 temperature: float = 0.07, all_gather: bool = False, key_encoder_ema: str = "official") -> None:
        super().__init__()
        if key_encoder_ema not in KEY_ENCODER_EMA:
            raise ValueError(f"contrastive key_encoder_ema={key_encoder_ema!r}: expected one of {KEY_ENCODER_EMA}")
        self.key_encoder_ema = key_encoder_ema
        self.momentum = momentum
        self.temperature = temperature
        self.all_gather = all_gather
        self.encoder_q = nn.Sequential(nn.Linear(in_dim, in_dim), nn.ReLU(), nn.Linear(in_dim, proj_dim))
        self.encoder_k = copy.deepcopy(self.encoder_q)
        self.encoder_k.requires_grad_(False)
        self.register_buffer("queue", F.normalize(torch.randn(proj_dim, queue_size), dim=0))
        self.register_buffer("queue_ptr", torch.zeros(1, dtype=torch.long))
        if key_encoder_ema == "fp32_master":
            # The float32 master of encoder_k, flat, held as the *bits* of its float32 values in an int32
            # buffer: a buffer, so it moves with the module, is in state_dict (checkpoints, resume) and in
            # DDP's buffer set; an integer one, so no floating-point cast reaches it -- module.bfloat16() /
            # .to(torch.bfloat16) (DeepSpeed 0.18, Lightning's true precisions) and DeepSpeed 0.20's
            # data_types.buffer_dtype cast floating buffers only. A float32 buffer would be rounded to bf16
            # with everything else, which is the very loss of precision this option exists to avoid.
            flat = torch.cat([p.detach().float().reshape(-1) for p in self.encoder_k.parameters()])
            self.register_buffer(MASTER_BUFFER, flat.view(torch.int32))
            self.register_load_state_dict_pre_hook(self._master_from_encoder_k)

    def _master_from_encoder_k(self, module: nn.Module, state_dict: dict, prefix: str, *args: object) -> None:
        """A state dict without the master (an official checkpoint, a run without this option) gets one
        from its own encoder_k weights, so loading stays strict and the master equals encoder_k."""
        key = prefix + MASTER_BUFFER
        names = [prefix + "encoder_k." + name for name, _ in self.encoder_k.named_parameters()]
        if key not in state_dict and all(name in state_dict for name in names):
            flat = torch.cat([state_dict[name].detach().float().reshape(-1) for name in names])
            state_dict[key] = flat.view(torch.int32)

    @torch.no_grad()
    def key_encoder_master(self) -> list[Tensor]:
        """fp32_master: the float32 master of each encoder_k parameter (views into the int32 buffer)."""
        flat = getattr(self, MASTER_BUFFER).view(torch.float32)
        views, offset = [], 0
        for p_k in self.encoder_k.parameters():
            views.append(flat[offset:offset + p_k.numel()].view(p_k.shape))
            offset += p_k.numel()
        return views

    @torch.no_grad()
    def _momentum_update(self) -> None:
        m = self.momentum
        pairs = list(zip(self.encoder_q.parameters(), self.encoder_k.parameters(), strict=True))
        if self.key_encoder_ema == "official":
            # official arithmetic in the weights' dtype: each product and the sum rounded to it (bf16 under
            # DeepSpeed: a change below half a bf16 step of k is lost)
            for p_q, p_k in pairs:
                p_k.data = p_k.data * m + p_q.data * (1.0 - m)
            return
        for (p_q, p_k), k32 in zip(pairs, self.key_encoder_master(), strict=True):
            if not torch.equal(k32.to(p_k.dtype), p_k.data):
                # encoder_k was written from outside (weights copied in place, a cast down from float32):
                # it is the truth, the master follows it
                k32.copy_(p_k.data)
            # the official expression, in float32; encoder_k gets it rounded to its dtype
            new = k32 * m + p_q.data.float() * (1.0 - m)
            k32.copy_(new)
            p_k.data.copy_(new)

    @torch.no_grad()
    def _enqueue(self, keys: Tensor) -> None:
        # gathered in training only: evaluation shards are unpadded, so ranks may see different batch sizes
        # (or no batch) there and a collective would fail or hang; validation enqueues each rank's own keys
        if (self.all_gather and self.training and dist.is_available() and dist.is_initialized()
                and dist.get_world_size() > 1):
            keys = _gather_keys(keys)
        size = self.queue.shape[1]
        ptr = int(self.queue_ptr)
        idx = (ptr + torch.arange(keys.shape[0], device=keys.device)) % size
        self.queue[:, idx] = keys.T.to(self.queue.dtype)
        self.queue_ptr[0] = (ptr + keys.shape[0]) % size

    def load_rank_queue(self, per_rank: dict[str, Tensor], rank: int) -> None:
        """Put rank ``rank``'s queue and pointer from per-rank stacks (``queue`` [R,D,K], ``queue_ptr``
        [R,1], as gathered over the ranks of a DDP run) back into this head."""
        self.queue.copy_(per_rank["queue"][rank].to(self.queue.device, self.queue.dtype))
        self.queue_ptr.copy_(per_rank["queue_ptr"][rank].to(self.queue_ptr.device))

    # eager under torch.compile: the call updates encoder_k and the queue in place, and a compiled graph
    # that saved the queue for backward would see it changed by its own epilogue (autograd version error)
    @torch.compiler.disable
    def forward(self, reference_features: Tensor, query_features: Tensor, reference_mask: Tensor,
                query_mask: Tensor, update: bool = True, ema_at: Sequence[int] | None = None,
                samples: Tensor | None = None) -> Tensor:
        """InfoNCE loss; ``update=False`` computes it without touching encoder_k / queue.

        ``ema_at``: the sample positions in this batch before whose keys encoder_k takes one EMA step (the
        keys from there on use the stepped encoder); default ``[0]``, one step before the whole batch (the
        official call). ``[]`` makes no step but still enqueues. Validation uses it to step once per official
        validation batch, whose boundaries need not fall on ours (``gageo.engine.moco_validation``).

        ``samples`` (bool [B], optional): the samples whose reference shows the object (``has_target``); the
        others (target-free training windows, ``gageo.data.presence``) have no object to pool, so they give
        no query, no key and no loss: the loss is the mean over ``samples``, only their keys are enqueued,
        and with none a zero connected to ``encoder_q`` is returned (the EMA step is taken all the same).
        All True (or None) is the call without it, bit for bit.
        """
        if samples is not None:
            keep = torch.as_tensor(samples, device=reference_features.device).bool().reshape(-1)
            if keep.shape[0] != reference_features.shape[0]:
                raise ValueError(f"samples has {keep.shape[0]} entries for a batch of {reference_features.shape[0]}")
            if not bool(keep.all()):
                if ema_at is not None:
                    raise ValueError("ema_at (validation's EMA schedule) and samples (target-free training "
                                     "windows) are not used together")
                index = keep.nonzero().squeeze(1)
                reference_features, query_features = reference_features[index], query_features[index]
                reference_mask, query_mask = reference_mask[index], query_mask[index]
                if index.numel() == 0:
                    if update:
                        self._momentum_update()
                        self._enqueue(query_features.new_zeros((0, self.queue.shape[0])))
                    return sum(p.sum() for p in self.encoder_q.parameters()) * 0.0
        q = F.normalize(self.encoder_q(masked_average_pool(reference_features, reference_mask)), dim=1)
        n = q.shape[0]
        steps = [0] if ema_at is None else sorted({int(i) for i in ema_at})
        if steps and not 0 <= steps[0] <= steps[-1] < max(n, 1):
            raise ValueError(f"ema_at {steps} must be positions in the batch of {n}")
        with torch.no_grad():
            pooled = masked_average_pool(query_features.detach(), query_mask)
            bounds = sorted({0, *steps, n}) if update else [0, n]
            parts = []
            for start, end in zip(bounds[:-1], bounds[1:], strict=True):
                if update and start in steps:
                    self._momentum_update()
                parts.append(self.encoder_k(pooled[start:end]))
            k = F.normalize(torch.cat(parts) if len(parts) > 1 else parts[0], dim=1)
        positive = (q * k).sum(dim=1, keepdim=True)
        negative = q @ self.queue.clone().detach().to(q.dtype)  # a float32 queue beside bf16 weights
        logits = torch.cat([positive, negative], dim=1) / self.temperature
        loss = F.cross_entropy(logits, torch.zeros(q.shape[0], dtype=torch.long, device=q.device))
        if update:
            self._enqueue(k)
        return loss


def _gather_keys(keys: Tensor) -> Tensor:
    """Every rank's keys, in rank order. Ranks hold as many keys as their batch has samples, or fewer
    where target-free samples gave none: equal counts are gathered as they are (the official all_gather),
    unequal ones padded to the largest count for the collective and cut back after."""
    world = dist.get_world_size()
    count = torch.tensor([keys.shape[0]], device=keys.device)
    counts = [torch.zeros_like(count) for _ in range(world)]
    dist.all_gather(counts, count)
    sizes = [int(c) for c in counts]
    longest = max(sizes)
    padded = keys if keys.shape[0] == longest else torch.cat(
        [keys, keys.new_zeros((longest - keys.shape[0], *keys.shape[1:]))])
    gathered = [torch.zeros_like(padded) for _ in range(world)]
    dist.all_gather(gathered, padded.contiguous())
    return torch.cat([g[:n] for g, n in zip(gathered, sizes, strict=True)], dim=0)
