"""Prepared GPU check (run by hand on a CUDA machine; never part of the tests): the GAGeo ``large``
forward at 518² in bf16 autocast with the flash SDPA path, batch 1 and batch 8, for each prompt type,
reporting latency and peak GPU memory, plus one bf16 training step at batch 1 with and without
activation checkpointing. Takes a few minutes on one H100 / H200.

    python benchmarks/gpu_check.py                # writes outputs/benchmarks/gpu_check.{md,csv}

The roofline header (``roofline.py``: the host CPU) comes first. Without a CUDA device it says so and
exits 0 (nothing to measure is not a failure: the tests run it that way).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_table  # noqa: E402
from roofline import print_header  # noqa: E402

NO_GPU = "no CUDA device on this machine: gpu_check.py measured nothing (it needs an H100 / H200 class GPU)"


def _inputs(batch: int, s: int, prompt: str, device):
    import torch

    x = {
        "query_image": torch.rand(batch, 3, s, s, device=device),
        "reference_image": torch.rand(batch, 3, s, s, device=device),
        "prompt_type": prompt,
        "prompt_point": torch.full((batch, 2), s * 0.4, device=device),
        "prompt_box": torch.tensor([[s * 0.3, s * 0.3, s * 0.25, s * 0.2]], device=device).repeat(batch, 1),
        "prompt_mask": torch.zeros(batch, 1, s, s, device=device),
    }
    x["prompt_mask"][:, :, s // 3 : s // 2, s // 3 : s // 2] = 1
    return x


def main() -> None:
    import torch
    from torch.nn.attention import SDPBackend, sdpa_kernel

    from gageo.models import build_gageo

    print_header(torch.get_num_threads())
    if not torch.cuda.is_available():
        print(NO_GPU, flush=True)
        return
    device = torch.device("cuda")
    torch.backends.cuda.matmul.allow_tf32 = True
    s = 518
    net = build_gageo("large", image_size=s).to(device).eval()
    rows = []
    for batch in (1, 8):
        for prompt in ("point", "box", "mask"):
            x = _inputs(batch, s, prompt, device)
            # the boolean keep-mask (point / box prompts) rules out the flash kernel; efficient takes it
            backends = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]
            with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16), sdpa_kernel(backends):
                for _ in range(2):
                    net(x)
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                t0 = time.perf_counter()
                n = 5
                for _ in range(n):
                    net(x)
                torch.cuda.synchronize()
                dt = (time.perf_counter() - t0) / n
            rows.append({"case": f"forward bf16 batch {batch}", "prompt": prompt, "latency_ms": dt * 1e3,
                         "per_pair_ms": dt * 1e3 / batch,
                         "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20})
    net.train()
    for ckpt in (False, True):
        net.backbone.activation_checkpointing = ckpt
        x = _inputs(1, s, "mask", device)
        torch.cuda.reset_peak_memory_stats()
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = net(x)
            loss = out["pred_boxes"].float().sum() + out["mask_logits"].float().mean()
        loss.backward()
        torch.cuda.synchronize()
        rows.append({"case": f"train step bf16 batch 1, activation checkpointing {ckpt}", "prompt": "mask",
                     "latency_ms": (time.perf_counter() - t0) * 1e3,
                     "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20})
        net.zero_grad(set_to_none=True)
    write_table("gpu_check", rows, ["case", "prompt", "latency_ms", "per_pair_ms", "peak_gpu_mb"],
                f"GAGeo large 518², {torch.cuda.get_device_name()}")


if __name__ == "__main__":
    main()
