"""GeoLocMetrics under 2-process CPU DDP (gloo, loopback) equals the single-process result on the same samples.

Each rank updates with its own (uneven) share of the batches; ``compute()`` syncs the sum / count
states. Integer-valued metrics (counts, accuracies, AAE) must agree exactly, the others up to float64
summation order (rel 1e-12); group slots seen on one rank only are reported too.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gageo.metrics import GeoLocMetrics
from helpers.tiny import free_port

SIZE = 20
NUM_BATCHES = 5
EXACT = ("count", "acc50", "acc75", "aae")


def make_batch(index: int, num: int = 6):
    """Deterministic batch ``index``: network-like outputs and a batch dict with group labels."""
    gen = torch.Generator().manual_seed(1234 + index)
    target = torch.rand(num, 4, generator=gen) * torch.tensor([0.5, 0.5, 0.3, 0.3]) + torch.tensor(
        [0.25, 0.25, 0.1, 0.1])
    noise = (torch.rand(num, 1, 4, generator=gen) - 0.5) * 0.2
    outputs = {
        "pred_boxes": target[:, None, :] + noise,
        "mask_logits": torch.randn(num, 1, SIZE, SIZE, generator=gen),
        "rotation_matrix": torch.linalg.qr(torch.randn(num, 3, 3, generator=gen))[0],
        "position": torch.rand(num, 2, generator=gen),
    }
    labels = torch.randint(0, 12, (num,), generator=gen).tolist()
    batch = {
        "target_box": target,
        "target_mask": (torch.rand(num, 1, SIZE, SIZE, generator=gen) > 0.6).float(),
        "rotation": torch.linalg.qr(torch.randn(num, 3, 3, generator=gen))[0],
        "camera_position": torch.rand(num, 2, generator=gen),
        "has_rotation": torch.rand(num, generator=gen) > 0.3,
        "has_pose": torch.rand(num, generator=gen) > 0.3,
        "meta": {
            "task_type": [("drone", "ground")[v % 2] for v in labels],
            # batch 4 alone (rank 1 only) holds the "large" samples
            "size_category": ["large" if index == 4 else ("small", "medium")[v % 2] for v in labels],
            "shape_category": [("regular", "irregular")[v // 6] for v in labels],
        },
    }
    return outputs, batch


RANK_BATCHES = {0: [0, 1, 2], 1: [3, 4]}


def _worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        metric = GeoLocMetrics(SIZE)
        for index in RANK_BATCHES[rank]:
            metric.update(*make_batch(index))
        result = metric.compute()  # syncs the states over the process group
        local_count = int(metric.counts[0, 0])  # states are un-synced again after compute()
        (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps({"result": result, "local_count": local_count}))
    finally:
        dist.destroy_process_group()


def test_ddp_sync_equals_single_process(tmp_path):
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    mp.spawn(_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    single = GeoLocMetrics(SIZE)
    for index in range(NUM_BATCHES):
        single.update(*make_batch(index))
    expected = single.compute()
    assert expected["size/large/count"] > 0
    for rank in (0, 1):
        saved = json.loads((tmp_path / f"rank{rank}.json").read_text())
        synced = saved["result"]
        assert saved["local_count"] < expected["count"]  # each rank really saw only its share
        assert set(synced) == set(expected)
        for key, value in expected.items():
            if key.rsplit("/", 1)[-1] in EXACT:
                assert synced[key] == value, key
            elif math.isnan(value):
                assert math.isnan(synced[key]), key
            else:
                assert synced[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
