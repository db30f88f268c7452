"""The MoCo queue under 2-process CPU DDP (gloo): per process by default, all-gathered by option.

Each rank enqueues keys from its own inputs. With ``all_gather=True`` both ranks' queues must hold the
keys of both ranks in rank order (and stay identical); without it each queue holds its own keys only.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gageo.models.heads.contrastive import ContrastiveHead
from helpers.tiny import free_port

DIM, PROJ, QUEUE, BATCH, GRID = 8, 4, 16, 3, 4


def _inputs(rank: int):
    gen = torch.Generator().manual_seed(100 + rank)
    features = torch.randn(2, BATCH, GRID * GRID, DIM, generator=gen)
    masks = (torch.rand(2, BATCH, 1, 8, 8, generator=gen) > 0.3).float()
    return features[0], features[1], masks[0], masks[1]


def _head(all_gather: bool) -> ContrastiveHead:
    torch.manual_seed(0)  # the same initial weights and queue on every rank (DDP broadcasts them too)
    return ContrastiveHead(DIM, PROJ, QUEUE, momentum=0.9, all_gather=all_gather)


def _worker(rank: int, world: int, port: int, out_dir: str, all_gather: bool, evaluation: bool = False) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        head = _head(all_gather)
        inputs = _inputs(rank)
        if evaluation:  # unpadded evaluation shards: rank 1 gets a smaller last batch
            head.eval()
            inputs = tuple(x[: BATCH - rank] for x in inputs)
        head(*inputs)
        torch.save({"queue": head.queue.clone(), "ptr": int(head.queue_ptr)}, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _keys_alone(rank: int) -> torch.Tensor:
    """The keys rank ``rank`` enqueues: the single-process queue slots written by one call."""
    head = _head(False)
    head(*_inputs(rank))
    return head.queue[:, :BATCH].clone()


@pytest.mark.parametrize("all_gather", [False, True])
def test_moco_queue_per_process_or_all_gathered(tmp_path, all_gather):
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    mp.spawn(_worker, args=(2, free_port(), str(tmp_path), all_gather), nprocs=2, join=True)
    initial = _head(False).queue
    saved = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    keys = [_keys_alone(r) for r in (0, 1)]
    assert not torch.allclose(keys[0], keys[1])
    for rank, state in enumerate(saved):
        if all_gather:
            assert state["ptr"] == 2 * BATCH
            torch.testing.assert_close(state["queue"][:, :BATCH], keys[0], rtol=0, atol=1e-6)
            torch.testing.assert_close(state["queue"][:, BATCH:2 * BATCH], keys[1], rtol=0, atol=1e-6)
            torch.testing.assert_close(state["queue"][:, 2 * BATCH:], initial[:, 2 * BATCH:], rtol=0, atol=0)
        else:
            assert state["ptr"] == BATCH
            torch.testing.assert_close(state["queue"][:, :BATCH], keys[rank], rtol=0, atol=1e-6)
            torch.testing.assert_close(state["queue"][:, BATCH:], initial[:, BATCH:], rtol=0, atol=0)
    if all_gather:
        assert torch.equal(saved[0]["queue"], saved[1]["queue"])


def test_evaluation_enqueues_local_keys_even_with_all_gather(tmp_path):
    """Evaluation shards are unpadded, so ranks may hold batches of different sizes: an all-gather there
    would fail (gloo) or hang (NCCL). In eval mode each rank enqueues its own keys."""
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    mp.spawn(_worker, args=(2, free_port(), str(tmp_path), True, True), nprocs=2, join=True)
    for rank in (0, 1):
        state = torch.load(tmp_path / f"rank{rank}.pt")
        assert state["ptr"] == BATCH - rank
        torch.testing.assert_close(state["queue"][:, :BATCH - rank], _keys_alone(rank)[:, :BATCH - rank],
                                   rtol=0, atol=1e-6)


# target-free training samples (gageo.data.presence) give no key: rank 0 keeps two of its three, rank 1 none
KEPT = {0: torch.tensor([True, False, True]), 1: torch.tensor([False, False, False])}


def _worker_with_target_free(rank: int, world: int, port: int, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        head = _head(True)
        head(*_inputs(rank), samples=KEPT[rank])
        torch.save({"queue": head.queue.clone(), "ptr": int(head.queue_ptr)}, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_all_gathered_queue_takes_uneven_key_counts(tmp_path):
    """Ranks whose batches hold different numbers of target-free samples enqueue different numbers of keys:
    the gathered queue holds rank 0's kept keys, then rank 1's (none), on both ranks."""
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    mp.spawn(_worker_with_target_free, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    initial = _head(False).queue
    alone = _head(False)
    features_ref, features_qry, mask_ref, mask_qry = _inputs(0)
    keep = KEPT[0]
    alone(features_ref[keep], features_qry[keep], mask_ref[keep], mask_qry[keep])
    saved = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    for state in saved:
        assert state["ptr"] == 2
        torch.testing.assert_close(state["queue"][:, :2], alone.queue[:, :2], rtol=0, atol=1e-6)
        torch.testing.assert_close(state["queue"][:, 2:], initial[:, 2:], rtol=0, atol=0)
    assert torch.equal(saved[0]["queue"], saved[1]["queue"])
