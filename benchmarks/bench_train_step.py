"""Training-step throughput of the tiny preset (laptop scale) against the data loader's rate.

Runs forward + criterion + backward + AdamW step of the tiny GAGeo at the laptop resolution on random
batches (all three prompt types in turn, contrastive on, deep supervision on), and prints steps/s and
samples/s. ``bench_dataloader.py`` measures the loader alone; ``run_all.py`` prints both side by side.

    python benchmarks/bench_train_step.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402


def train_step_case(size: str = "tiny", image_size: int = 112, batch: int = 8, steps: int = 6) -> dict:
    import torch

    from gageo.losses import GAGeoCriterion
    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo(size=size, image_size=image_size).train()
    criterion = GAGeoCriterion(supervision_layers=net.supervision_layers)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4)
    s = image_size
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(batch, 1, s, s)
    mask[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1
    batch_dict = {
        "query_image": torch.rand(batch, 3, s, s, generator=g),
        "reference_image": torch.rand(batch, 3, s, s, generator=g),
        "prompt_point": torch.full((batch, 2), s * 0.4),
        "prompt_box": torch.tensor([[s / 3, s / 3, s / 6, s / 6]]).repeat(batch, 1),
        "prompt_mask": mask,
        "target_box": torch.tensor([[0.4, 0.4, 0.2, 0.2]]).repeat(batch, 1),
        "target_mask": mask.clone(),
        "camera_position": torch.rand(batch, 2, generator=g),
        "rotation": torch.eye(3).repeat(batch, 1, 1),
        "has_pose": torch.ones(batch, dtype=torch.bool),
        "has_rotation": torch.ones(batch, dtype=torch.bool),
    }
    prompts = ["point", "box", "mask"]
    state = {"i": 0}

    def step():
        p = prompts[state["i"] % 3]
        state["i"] += 1
        inputs = {**batch_dict, "prompt_type": p, "contrastive_query_mask": mask,
                  "contrastive_reference_mask": mask}
        out = net(inputs)
        loss = criterion(out, batch_dict)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t = time_call(step, repeats=steps, warmup=3)["median_s"]
    return {"step_s": t, "samples_per_s": batch / t}


def main() -> None:
    rows = []
    for batch in (8, 16):
        r = run_isolated(train_step_case, threads=2, batch=batch)
        rows.append({"case": f"tiny 112 batch {batch}", **r})
    write_table("train_step", rows, ["case", "step_s", "samples_per_s", "peak_rss_mb", "error"],
                f"Tiny GAGeo training step ({machine_note()})")


if __name__ == "__main__":
    main()
