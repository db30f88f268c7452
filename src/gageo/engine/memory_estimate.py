"""Per-rank GPU memory of a training run, estimated from a composed config without a GPU.

``scripts/estimate_memory.py`` prints it (default: the paper run, ``+experiment=paper trainer=deepspeed``);
``tests/test_memory_estimate.py`` checks the activation model and the total against allocator peaks measured
on a CPU. The estimate of one training step's peak on one rank is the sum of

* **weights**: every parameter and buffer (trainable and frozen; counted on the meta device, exactly) in
  the strategy's weight dtype: fp32 under DDP ``bf16-mixed`` (plus autocast's bf16 copy of the trainable
  weights, cached for the forward), bf16 under DeepSpeed (``bf16.enabled``; ``buffer_dtype: bf16``
  casts the buffers too);
* **gradients** of the trainable parameters: DDP holds them in fp32 and once more in its all-reduce buckets
  (``gradient_as_bucket_view`` off, Lightning's default); ZeRO-2 keeps its 1/N partition (bf16, and an fp32
  copy of it for the step) and one reduce bucket of ``reduce_bucket_size`` elements (DeepSpeed's 5e8);
* **optimizer state**: AdamW's fp32 ``exp_avg`` and ``exp_avg_sq`` (8 B per trainable parameter) on every
  DDP rank; under ZeRO-2 those and the fp32 master weights (12 B) split N ways;
* **activations**: what autograd keeps from the forward for the backward (plus what a recomputed block
  keeps: its inputs), measured, not modelled op by op: the same network is built at full width and at the
  run's image size but with 1 or 2 decoder pair-layers, 1 or 2 supervised layers (and 1 or 2 encoder blocks
  when the encoder trains) and run forward + criterion at batch 1 on the CPU, recording the bytes of every
  distinct saved tensor storage still held when the forward ends that is not a parameter or buffer (``torch.autograd.graph.saved_tensors_hooks``;
  a mask prompt, the largest: its dense embedding enters every global block). The differences between the
  builds give one pair-layer, one supervised layer and one encoder block; the remainder is everything
  else. Saved bytes are exactly linear in each of these counts and in the batch (checked by
  ``tests/test_memory_estimate.py``), so the full network is ``remainder + (L - 1) pair + ...`` times the
  batch. ``activation_checkpointing`` uses the same measurement with the blocks recomputed (then their
  inputs are what is counted) and adds one pair-layer's full activations (the recomputation in the
  backward). The run's precision changes the bytes by a ratio measured on the same reduced build at a small
  image size (bf16 weights for DeepSpeed, bf16 autocast for DDP ``bf16-mixed``);
* **workspace**: the reduce / all-gather buckets named above; kernel workspaces, the CUDA context and the
  caching allocator's fragmentation are not modelled (the table says so).

Attention is measured on the CPU's fused SDPA kernel, which, like the flash / memory-efficient CUDA
kernels, keeps q, k, v, the output and the log-sum-exp, not the N x N attention matrix.
"""

from __future__ import annotations

import contextlib
import gc
import weakref
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["ActivationProfile", "activation_profile", "estimate_rank_memory", "measure_step_peak",
           "parameter_counts", "saved_activation_bytes", "synthetic_training_batch"]

GiB = 2**30
DEEPSPEED_REDUCE_BUCKET = 500_000_000  # elements; DeepSpeed's default reduce_bucket_size / allgather_bucket_size


def synthetic_training_batch(batch: int, image_size: int, prompt_type: str = "mask", seed: int = 0,
                             dtype: torch.dtype = torch.float32) -> dict[str, Any]:
    """A training batch (inputs and every target the criterion reads) of random images and fixed targets."""
    s = image_size
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(batch, 1, s, s)
    mask[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1.0
    out = {
        "query_image": torch.rand(batch, 3, s, s, generator=g),
        "reference_image": torch.rand(batch, 3, s, s, generator=g),
        "prompt_type": prompt_type, "prompt_point": torch.full((batch, 2), s * 0.4),
        "prompt_box": torch.tensor([[s * 0.3, s * 0.3, s * 0.2, s * 0.2]]).repeat(batch, 1),
        "prompt_mask": mask.clone(),
        "contrastive_query_mask": mask, "contrastive_reference_mask": mask,
        "target_box": torch.tensor([[0.4, 0.4, 0.2, 0.2]]).repeat(batch, 1), "target_mask": mask.clone(),
        "camera_position": torch.rand(batch, 2, generator=g), "rotation": torch.eye(3).repeat(batch, 1, 1),
        "has_pose": torch.ones(batch, dtype=torch.bool), "has_rotation": torch.ones(batch, dtype=torch.bool),
    }
    return {k: v.to(dtype) if isinstance(v, Tensor) and v.is_floating_point() else v for k, v in out.items()}


def parameter_counts(net: nn.Module) -> dict[str, int]:
    """Elements of the trainable and frozen parameters and of the floating buffers (works on the meta device)."""
    trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in net.parameters() if not p.requires_grad)
    buffers = sum(b.numel() for b in net.buffers() if b.is_floating_point())
    return {"trainable": trainable, "frozen": frozen, "buffers": buffers}


class _Saved:
    """What the pack hook hands autograd: autograd owns it for as long as it keeps the tensor, so a weak
    reference to it tells whether the tensor is still held when the forward ends."""

    __slots__ = ("tensor", "__weakref__")

    def __init__(self, tensor: Tensor) -> None:
        self.tensor = tensor


class _SavedBytes:
    """Bytes of the distinct tensor storages autograd still holds when the forward ends (and recomputed
    blocks keep as inputs), parameters and buffers left out. Only what is still held counts: a tensor
    saved by a graph branch that is dropped during the forward (a detached statistic) is freed, and its
    address may be reused by a later tensor, so counting by address alone depended on allocation order."""

    def __init__(self, net: nn.Module, blocks: Sequence[nn.Module]) -> None:
        self.net = net
        self.held: list[weakref.ref] = []  # to a _Saved, or to a block input tensor
        self.kept: list[Tensor] = []  # held here for the count (the loss)
        self.blocks = blocks

    def add(self, t: Tensor) -> None:
        """Count ``t`` for as long as this meter lives (the loss)."""
        if isinstance(t, Tensor):
            self.kept.append(t)

    @property
    def total(self) -> int:
        # a dropped branch held in a reference cycle lives until the cycle collector runs, whose timing
        # depends on the allocation history: collect first, so it never counts
        gc.collect()
        # the parameters and buffers of now, not of the start: a buffer the forward reassigns frees an
        # address that a saved tensor may then take
        skip = {t.untyped_storage().data_ptr() for t in [*self.net.parameters(), *self.net.buffers()]}
        seen: dict[int, int] = {}
        alive = [r() for r in self.held]
        tensors = [a.tensor if isinstance(a, _Saved) else a for a in alive if a is not None] + self.kept
        for t in tensors:
            if not isinstance(t, Tensor) or t.device.type == "meta":
                continue
            storage = t.untyped_storage()
            ptr = storage.data_ptr()
            if ptr and ptr not in skip:
                seen[ptr] = max(seen.get(ptr, 0), storage.nbytes())
        return sum(seen.values())

    @contextlib.contextmanager
    def recording(self) -> Iterator[_SavedBytes]:
        def pack(t: Tensor) -> _Saved:
            saved = _Saved(t)
            self.held.append(weakref.ref(saved))
            return saved

        def block_inputs(_module: nn.Module, args: tuple, kwargs: dict) -> None:
            # a recomputed block keeps its inputs for the recomputation (the checkpoint's own saved
            # tensors are hidden from outer hooks); a block that is not recomputed saves them anyway
            if torch.is_grad_enabled():
                self.held.extend(weakref.ref(v) for v in [*args, *kwargs.values()] if isinstance(v, Tensor))

        handles = [b.register_forward_pre_hook(block_inputs, with_kwargs=True) for b in self.blocks]
        try:
            with torch.autograd.graph.saved_tensors_hooks(pack, lambda saved: saved.tensor):
                yield self
        finally:
            for h in handles:
                h.remove()


def _blocks(net: nn.Module) -> list[nn.Module]:
    backbone = net.backbone
    blocks = [b for p in range(backbone.num_pair_layers) for b in backbone.block_pair(p)]
    return blocks + list(backbone.encoder.blocks)


def _precision_context(precision: str) -> contextlib.AbstractContextManager:
    if precision == "bf16-autocast":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def saved_activation_bytes(net: nn.Module, criterion: nn.Module, batch: Mapping[str, Any],
                           precision: str = "fp32") -> int:
    """Bytes kept for the backward by one training forward + criterion of ``net`` on ``batch``
    (``precision``: ``fp32``, ``bf16-autocast``, or ``bf16-weights`` for a network already cast)."""
    meter = _SavedBytes(net, _blocks(net))
    with meter.recording(), _precision_context(precision):
        losses = criterion(net(dict(batch)), batch)
    meter.add(losses["loss"])
    total = meter.total  # while the graph is alive: what the backward would start with
    del losses
    return total


@dataclass(frozen=True)
class ActivationProfile:
    """Activation bytes per sample of each part, measured at one image size in one precision."""

    rest: float  # everything but the parts below: holds one pair-layer, one encoder block, the last supervised layer
    pair: float  # one more pair-layer (frame + global block)
    supervised_layer: float  # one more supervised layer (with pose terms: every supervised layer but the last)
    encoder_block: float  # one more encoder block (0 for a frozen encoder)

    def bytes(self, *, batch: int, pairs: int, supervised: int, encoder_blocks: int) -> float:
        """Activation bytes of ``batch`` samples for the full depth: ``pairs`` pair-layers, ``supervised``
        supervised layers, ``encoder_blocks`` encoder blocks (``rest`` holds one of each)."""
        return batch * (self.rest + (pairs - 1) * self.pair + max(0, supervised - 1) * self.supervised_layer
                        + (encoder_blocks - 1) * self.encoder_block)


def activation_profile(settings: Mapping[str, Any], criterion: Any, *, precision: str = "fp32",
                       checkpointing: bool = False, image_size: int | None = None, prompt_type: str = "mask",
                       seed: int = 0) -> ActivationProfile:
    """Measure :class:`ActivationProfile` (module docstring) for the network of flat ``settings``
    (``build_gageo``'s; full width, depth reduced here) at ``image_size`` (default: the settings'), batch 1,
    with every block of the reduced builds recomputed (``checkpointing=True``) or none. ``criterion``: the
    run's criterion (its per-layer supervision weights are replaced for each reduced build)."""
    from gageo.models import build_gageo

    trains_encoder = not settings["freeze_encoder"]
    image_size = int(image_size or settings["image_size"])
    # (pair-layers, supervised layers, encoder blocks) of each reduced build; the supervised layers are the
    # last ones (as in every preset, whose last pair-layer is supervised: its heads read the same tensors as
    # the final heads); with deep supervision the remainder holds one supervised layer (the last, without
    # pose terms) and "supervised_layer" is one more (with them: every supervised layer but the last has them)
    sup = 1 if settings["supervision_layers"] else 0
    layout = {"rest": (1, sup, 1), "pair": (2, sup, 1), "supervised_layer": (1 + sup, 2 * sup, 1)}
    if trains_encoder:
        layout["encoder_block"] = (1, sup, 2)
    measured: dict[str, float] = {}
    for name, (pairs, supervised, encoder_depth) in layout.items():
        if name == "supervised_layer" and not sup:
            continue
        layers = list(range(pairs - supervised, pairs))
        torch.manual_seed(seed)
        net = build_gageo(**{**dict(settings), "image_size": image_size, "depth": 2 * pairs,
                             "supervision_layers": layers, "encoder_depth": encoder_depth,
                             "activation_checkpointing": bool(checkpointing),
                             # the queue's logits are [B, queue] per sample: kept, but small at any size
                             "contrastive_queue_size": int(settings["contrastive_queue_size"])}).train()
        # one weight per supervised layer of this build (the values do not change what is kept)
        criterion.supervision_weights = {layer: 1.0 for layer in layers}
        dtype = torch.float32
        if precision == "bf16-weights":
            net, dtype = net.to(torch.bfloat16), torch.bfloat16
        batch = synthetic_training_batch(1, image_size, prompt_type, seed=seed, dtype=dtype)
        measured[name] = float(saved_activation_bytes(net, criterion, batch, precision))
        del net
    rest = measured["rest"]
    return ActivationProfile(
        rest=rest, pair=measured["pair"] - rest,
        supervised_layer=measured["supervised_layer"] - measured["pair"] if sup else 0.0,
        encoder_block=measured["encoder_block"] - rest if trains_encoder else 0.0,
    )


def estimate_rank_memory(counts: Mapping[str, int], profiles: Mapping[bool, ActivationProfile], *,
                         strategy: str, ranks: int, batch: int, pairs: int, supervised: int,
                         encoder_blocks: int, checkpointed_pairs: int, checkpoint_encoder: bool = False,
                         mixed_precision: bool = True) -> dict[str, float]:
    """Bytes per rank of each part (module docstring). ``profiles[False]`` / ``[True]``: activations without
    / with every block recomputed (in the run's precision); ``checkpointed_pairs`` of the ``pairs``
    recompute; ``mixed_precision`` False: a DDP run in fp32 (no autocast weight copies). ``total`` is the
    held parts plus the larger of (activations + one recomputed block) and the growing .grad tensors."""
    t, f, buf = counts["trainable"], counts["frozen"], counts["buffers"]
    # gradients: (held for the whole step, .grad tensors that grow during the backward as the activations
    # are freed); the peak is at the start of the backward unless the .grad tensors outgrow the activations
    if strategy == "deepspeed":
        weights = 2.0 * (t + f + buf)
        # the bf16 partition, its fp32 copy for the step, one reduce bucket
        grads_held = 2.0 * t / ranks + 4.0 * t / ranks + 2.0 * min(t, DEEPSPEED_REDUCE_BUCKET)
        grads_growing = 0.0  # reduced bucket by bucket into the partition
        optimizer = 12.0 * t / ranks
        workspace = 2.0 * min(t + f, DEEPSPEED_REDUCE_BUCKET)  # the all-gather bucket after the step
    elif strategy == "ddp":
        weights = 4.0 * (t + f + buf) + (2.0 * t if mixed_precision else 0.0)
        grads_held, grads_growing = 4.0 * t, 4.0 * t  # the all-reduce buckets, the .grad tensors
        optimizer = 8.0 * t
        workspace = 0.0
    elif strategy == "single":  # one process, no buckets: what the CPU validation measures
        weights = 4.0 * (t + f + buf)
        grads_held, grads_growing = 0.0, 4.0 * t
        optimizer = 8.0 * t
        workspace = 0.0
    else:
        raise ValueError(f"strategy must be ddp, deepspeed or single, got {strategy!r}")
    plain, kept = profiles[False], profiles[True]
    activations = plain.bytes(batch=batch, pairs=pairs, supervised=supervised, encoder_blocks=encoder_blocks)
    # each recomputed block keeps its inputs instead of its activations
    activations -= batch * checkpointed_pairs * (plain.pair - kept.pair)
    if checkpoint_encoder and encoder_blocks:
        activations -= batch * encoder_blocks * (plain.encoder_block - kept.encoder_block)
    # the backward recomputes one block at a time, whose activations then exist once more
    recompute = batch * (plain.pair if checkpointed_pairs else (plain.encoder_block if checkpoint_encoder else 0.0))
    total = weights + optimizer + grads_held + workspace + max(activations + recompute, grads_growing)
    return {"weights": weights, "gradients": grads_held + grads_growing, "optimizer": optimizer,
            "activations": activations, "recompute": recompute, "workspace": workspace, "total": total}


def measure_step_peak(step: Any, live_before: int) -> int:
    """Peak allocator bytes of ``step()`` on the CPU: ``live_before`` (what exists when it starts, e.g.
    weights and optimizer state) plus the highest running sum of the allocations and frees the profiler
    records during the call (``profile_memory=True``; the CPU allocator reports each one)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        step()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU)
    running = peak = 0
    for _, nbytes in events:
        running += nbytes
        peak = max(peak, running)
    return live_before + peak
