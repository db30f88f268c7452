"""MoCo state under a real DDP wrapper (2 gloo processes), with the DDP arguments of ``trainer=ddp``.

The official ``train_ddp.py`` wraps the model with ``broadcast_buffers=False``: each rank keeps its own MoCo
queue and pointer. With DDP's default (``True``), rank 0's buffers overwrite the others' at every forward,
so a rank's enqueued keys vanish at its next step. Here each rank runs three training steps of the tiny
GAGeo network on its own inputs; the queues must differ between ranks and keep every step's keys
(per-process queues), or be identical when the keys are all-gathered (``contrastive_all_gather``).
"""

from __future__ import annotations

from pathlib import Path

import hydra
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.nn.parallel import DistributedDataParallel

from gageo.config import compose_config
from gageo.models import build_gageo
from helpers.tiny import free_port

SIZE, BATCH, STEPS, QUEUE = 56, 2, 3, 64


def configured_ddp_kwargs(tmp_path: Path) -> dict:
    """The keyword arguments ``trainer=ddp`` hands to torch's DistributedDataParallel."""
    cfg = compose_config("train", ["trainer=ddp"], output_dir=tmp_path)
    strategy = hydra.utils.instantiate(cfg.trainer.strategy)
    return dict(strategy._ddp_kwargs)


def _batch(rank: int, step: int) -> dict:
    gen = torch.Generator().manual_seed(1000 * rank + step)
    query, reference = torch.rand(2, BATCH, 3, SIZE, SIZE, generator=gen)
    masks = (torch.rand(2, BATCH, 1, SIZE, SIZE, generator=gen) > 0.4).float()
    return {"query_image": query, "reference_image": reference, "prompt_type": "point",
            "prompt_point": torch.rand(BATCH, 2, generator=gen) * SIZE,
            "contrastive_query_mask": masks[0], "contrastive_reference_mask": masks[1]}


def _worker(rank: int, world: int, port: int, out_dir: str, ddp_kwargs: dict, all_gather: bool) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)  # the same initial weights and queue on both ranks
        net = build_gageo("tiny", image_size=SIZE, contrastive_queue_size=QUEUE, contrastive_all_gather=all_gather)
        model = DistributedDataParallel(net, **ddp_kwargs)
        optimizer = torch.optim.SGD([p for p in net.parameters() if p.requires_grad], lr=1e-3)
        states = []
        for step in range(STEPS):
            out = model(_batch(rank, step))
            loss = out["contrastive_loss"] + out["pred_boxes"].sum() + out["mask_logits"].mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            head = net.contrastive_head
            states.append({"queue": head.queue.clone(), "ptr": int(head.queue_ptr)})
        torch.save(states, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _run(tmp_path: Path, ddp_kwargs: dict, all_gather: bool) -> list[list[dict]]:
    mp.spawn(_worker, args=(2, free_port(), str(tmp_path), ddp_kwargs, all_gather), nprocs=2, join=True)
    return [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]


@pytest.fixture(scope="module")
def ddp_kwargs(tmp_path_factory) -> dict:
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    return configured_ddp_kwargs(tmp_path_factory.mktemp("cfg"))


def test_trainer_ddp_keeps_buffers_per_rank(ddp_kwargs):
    assert ddp_kwargs["broadcast_buffers"] is False  # official train_ddp.py


def test_moco_queues_differ_per_rank_and_persist_across_steps(tmp_path, ddp_kwargs):
    ranks = _run(tmp_path, ddp_kwargs, all_gather=False)
    for states in ranks:
        assert [s["ptr"] for s in states] == [BATCH * (k + 1) for k in range(STEPS)]
        first = states[0]["queue"][:, :BATCH]
        for later in states[1:]:  # the keys of step 1 are still there at steps 2 and 3
            assert torch.equal(later["queue"][:, :BATCH], first)
    for k in range(STEPS):
        written = slice(BATCH * k, BATCH * (k + 1))
        assert not torch.allclose(ranks[0][k]["queue"][:, written], ranks[1][k]["queue"][:, written])


def test_moco_queues_are_equal_when_keys_are_all_gathered(tmp_path, ddp_kwargs):
    ranks = _run(tmp_path, ddp_kwargs, all_gather=True)
    for k in range(STEPS):
        assert ranks[0][k]["ptr"] == ranks[1][k]["ptr"] == 2 * BATCH * (k + 1)
        assert torch.equal(ranks[0][k]["queue"], ranks[1][k]["queue"])


def test_broadcast_buffers_would_overwrite_rank_queues(tmp_path, ddp_kwargs):
    """What the setting prevents (DDP's default): rank 1's keys of step 1 are gone at step 2, replaced by
    rank 0's queue."""
    ranks = _run(tmp_path, {**ddp_kwargs, "broadcast_buffers": True}, all_gather=False)
    assert torch.equal(ranks[1][1]["queue"][:, :BATCH], ranks[0][1]["queue"][:, :BATCH])
    assert not torch.equal(ranks[1][1]["queue"][:, :BATCH], ranks[1][0]["queue"][:, :BATCH])
