"""How many MoCo momentum (EMA) steps a validation epoch makes, and where: ``val_moco_updates``.

The official ``validate()`` (``train.py:316-359``, ``train_ddp.py:405-452``) calls the model once per batch of
its single ``val_loader``, under ``model.eval()`` and with both contrastive masks, and the contrastive branch
has no ``self.training`` condition (``models/cross_view_localizer.py:297-305``). So each validation batch makes
one EMA step of the key encoder and enqueues its keys. That loader's batch size is the training batch size
(``train.py:533-541``, ``train_ddp.py:606-608``: ``cfg['training']['batch_size']``, 3 per GPU in the paper's
recipe), and it holds D->S and G->S samples together. There is no sanity-check pass before training.

Ours validates with one loader per setup (``seen/d2s``, ``seen/g2s``) at ``data.eval_batch_size`` (8 at
paper scale). Stepping once per batch of ours makes 8/3, about 2.7 times fewer EMA steps than the official
run over the same samples, plus one step for each extra partial batch. Lightning's sanity check
(``num_sanity_val_steps``: 2 batches per loader by Lightning's default, 0 in ``conf/trainer/default.yaml``)
would add steps and keys that the official loop never makes. The number of keys enqueued is the same:
one per sample.

``official`` (default): the epoch's validation samples on this rank are counted across all its validation
loaders, and the key encoder steps before every ``batch_size``-th one (``batch_size`` = the official
loader's, our ``data.batch_size``). A validation epoch then makes exactly ``ceil(N / batch_size)`` EMA steps
and enqueues N keys, as the official loop does over the same N samples, and each key is computed by the
key encoder as stepped for its official batch. The sanity check runs the contrastive loss without touching
the MoCo state. ``per_batch``: one step per validation batch of ours, the sanity check included. ``official`` without a
known training batch size (no ``val_moco_batch_size`` and a data module without ``batch_size``) steps once
per batch too.

Left different (``docs/moco_ema.md``): the order of the samples (ours setup by setup, the official one in the
annotation file's order), so which keys sit in the queue when; the negatives of an official batch that
straddles two of ours include the keys of its first part; under DDP the official loaders pad the shards
(Accelerate's ``even_batches``, ``DistributedSampler``), ours do not (``EvalShardSampler``).
"""

from __future__ import annotations

VAL_MOCO_UPDATES: tuple[str, ...] = ("official", "per_batch")


class ValidationMoCoSchedule:
    """The MoCo update inputs (``contrastive_update``, ``contrastive_ema_at``) of each validation batch."""

    def __init__(self, mode: str = "official", batch_size: int | None = None) -> None:
        if mode not in VAL_MOCO_UPDATES:
            raise ValueError(f"model.val_moco_updates={mode!r}: expected one of {VAL_MOCO_UPDATES}")
        if batch_size is not None and int(batch_size) < 1:
            raise ValueError(f"model.val_moco_batch_size must be >= 1, got {batch_size}")
        self.mode = mode
        self.batch_size = None if batch_size is None else int(batch_size)
        self.seen = 0

    def reset(self, batch_size: int | None = None) -> None:
        """At the start of a validation epoch (the official loop starts a new loader). ``batch_size``: the
        training batch size of the data module, used when none was configured."""
        self.seen = 0
        if self.batch_size is None and batch_size is not None:
            self.batch_size = int(batch_size)

    def inputs(self, size: int, sanity_checking: bool = False) -> dict:
        """Network inputs that place the EMA steps of a validation batch of ``size`` samples."""
        if self.mode == "per_batch":
            return {}
        if sanity_checking:  # the official loop has no sanity check: leave the MoCo state alone
            return {"contrastive_update": False}
        if self.batch_size is None:  # no training batch size known (loaders without a GeoLocDataModule)
            return {}
        first = (-self.seen) % self.batch_size  # the first sample of ours that starts an official batch
        self.seen += size
        return {"contrastive_ema_at": list(range(first, size, self.batch_size))}
