"""Each DDP rank's MoCo queue in a checkpoint, and back on resume.

Under DDP each rank keeps its own MoCo queue and pointer (``broadcast_buffers=False``, official
``train_ddp.py``); a Lightning checkpoint's state dict holds rank 0's only. ``gather_rank_queues`` collects
every rank's queue and pointer beside it (the save hook runs on all ranks before rank 0 writes), and
``restore_rank_queue`` gives each rank its own back when the run resumes with the same number of ranks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from gageo.utils.logging import get_logger

log = get_logger(__name__)

__all__ = ["MOCO_PER_RANK_KEY", "gather_rank_queues", "restore_rank_queue"]

MOCO_PER_RANK_KEY = "gageo_moco_per_rank"


def gather_rank_queues(module: Any, head: nn.Module) -> dict[str, Tensor]:
    """Every rank's queue and pointer, stacked by rank (``module.all_gather``; a collective: all ranks call it)."""
    gathered = module.all_gather({"queue": head.queue, "queue_ptr": head.queue_ptr})
    return {k: v.detach().cpu() for k, v in gathered.items()}


def restore_rank_queue(head: nn.Module | None, per_rank: Mapping[str, Tensor], rank: int, world_size: int) -> None:
    """Put rank ``rank``'s saved queue and pointer into ``head``; a checkpoint of another world size keeps
    rank 0's queue on every rank, with a warning."""
    if head is None:
        return
    saved = int(per_rank["queue"].shape[0])
    if saved != world_size:
        log.warning(f"the checkpoint holds the MoCo queues of {saved} ranks, this run has {world_size}: "
                    "every rank resumes with rank 0's queue")
        return
    head.load_rank_queue(per_rank, rank)
