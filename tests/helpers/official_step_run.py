"""gageo's paper recipe on the official training-step reference batches, recorded (run as a script).

Run by ``tests/test_official_training_step.py`` in a child process, because Lightning's DDP launcher starts
the other ranks by running the same command again. It composes ``scale=paper`` with the reduced official
network of ``tests/reference/vectors/tiny_model.json`` (its weights loaded strictly), the criterion, the
three AdamW groups, the warm-up + cosine schedule, accumulation 4 and clipping 1.0 as the paper config
has them, and fits on the reference's fixed micro-batches (each rank its share, each micro-batch with the
prompt type the official draw chose), under one of the project's strategies:

* ``ddp1`` / ``ddp2``: ``trainer=ddp`` (the ``scale=paper`` default) on 1 or 2 CPU processes (gloo);
* ``deepspeed``: ``trainer=deepspeed`` (ZeRO-2) on 1 CPU process through ``CPUDeepSpeedStrategy``, fp32.

Everything the reference records is recorded the same way (``tests/reference/training_step``) and written
as ``rank<r>.pt`` into the output folder. Usage: ``python official_step_run.py STRATEGY OUT_DIR``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "tests" / "reference" / "training_step"
TINY = REPO / "tests" / "reference" / "vectors"
CPU_DEEPSPEED = "gageo.engine.strategies.CPUDeepSpeedStrategy"
STRATEGIES: dict[str, list[str]] = {
    "ddp1": ["trainer.devices=1", "+trainer.strategy.process_group_backend=gloo"],
    "ddp2": ["trainer.devices=2", "+trainer.strategy.process_group_backend=gloo"],
    "deepspeed": ["trainer=deepspeed", "trainer.devices=1", f"trainer.strategy._target_={CPU_DEEPSPEED}",
                  "+trainer.strategy.process_group_backend=gloo", "trainer.strategy.config.bf16.enabled=false",
                  "trainer.strategy.config.data_types.buffer_dtype=fp32"],
}


def reference() -> tuple[dict, dict]:
    return json.loads((REFERENCE / "training_step.json").read_text()), load_file(REFERENCE / "training_step.safetensors")


def reference_batches(meta: dict, tensors: dict) -> list[dict]:
    """The reference micro-batches in gageo's batch format (``gageo.data.schema``)."""
    s, block = int(meta["image_size"]), int(meta["image_block"])
    prompts = [m["prompt"] for m in meta["runs"]["world1"]["micro"]]
    batches = []
    for i, prompt in enumerate(prompts):
        t = {k.split(".", 1)[1]: v for k, v in tensors.items() if k.startswith(f"batch{i}.")}

        def image(u8: torch.Tensor) -> torch.Tensor:
            return u8.repeat_interleave(block, -1).repeat_interleave(block, -2).float() / 255

        def mask(bits: torch.Tensor) -> torch.Tensor:
            return torch.from_numpy(np.unpackbits(bits.numpy(), axis=-1, count=s).astype(np.float32))

        b = t["front_view"].shape[0]
        batches.append({
            "query_image": image(t["front_view"]), "reference_image": image(t["satellite_view"]),
            "prompt_point": t["mono_point"], "prompt_box": t["prompt_box_xywh"], "prompt_mask": mask(t["mono_mask"]),
            "target_box": t["sat_bbox"], "target_mask": mask(t["sat_mask"]), "camera_position": t["camera_position"],
            "rotation": t["rotation_matrix"], "has_pose": torch.ones(b, dtype=torch.bool),
            "has_rotation": torch.ones(b, dtype=torch.bool), "prompt_type": prompt, "setup": ["d2s"] * b,
        })
    return batches


def _rank_share(batch: dict, rank: int, world: int) -> dict:
    return {k: (v[rank::world] if isinstance(v, torch.Tensor) else v[rank::world] if isinstance(v, list) else v)
            for k, v in batch.items()}


def _first(items: list):
    return items[0]


class ReferenceData(pl.LightningDataModule):
    """Each rank's share of the reference micro-batches, in order (no sampler, no shuffling)."""

    def __init__(self, batches: list[dict]) -> None:
        super().__init__()
        self.batches = batches

    def train_dataloader(self):
        rank, world = self.trainer.global_rank, self.trainer.world_size
        # batch_size=1 with an unwrapping collate: each item is a whole micro-batch (DeepSpeed reads the
        # loader's batch_sampler for its logging batch size)
        return torch.utils.data.DataLoader([_rank_share(b, rank, world) for b in self.batches], batch_size=1,
                                           collate_fn=_first)


class Recorder(pl.Callback):
    """Records what the reference records, at the same points of the step."""

    def __init__(self, meta: dict) -> None:
        self.meta = meta
        self.micro: list[dict] = []
        self.steps: list[dict] = []
        self._pending: dict = {}

    def attach(self, lit) -> None:
        criterion_forward = lit.criterion.forward
        head = lit.net.contrastive_head

        def recorded(outputs, batch):
            losses = criterion_forward(outputs, batch)
            self.micro.append({"prompt": batch["prompt_type"], "queue_ptr_after": int(head.queue_ptr),
                               "losses": {k: float(v.detach()) for k, v in losses.items()
                                          if isinstance(v, torch.Tensor) and v.numel() == 1}})
            return losses

        lit.criterion.forward = recorded
        self.key0 = [p.detach().clone() for p in head.encoder_k.parameters()]
        clip = torch.nn.utils.clip_grad_norm_

        def recorded_clip(parameters, max_norm, *args, **kwargs):
            total = clip(parameters, max_norm, *args, **kwargs)
            self._pending.update(grad_norm_total=float(total), clip_coef=min(1.0, float(max_norm) / (float(total) + 1e-6)))
            return total

        torch.nn.utils.clip_grad_norm_ = recorded_clip

    def on_before_optimizer_step(self, trainer, lit, optimizer) -> None:
        groups = [g.get("name", str(i)) for i, g in enumerate(optimizer.param_groups)]
        self._pending = {"groups": groups, "lr": {n: float(g["lr"]) for n, g in zip(groups, optimizer.param_groups)}}
        named = dict(lit.net.named_parameters())
        grads = {n: [p.grad.detach().float().flatten() for p in g["params"] if p.grad is not None]
                 for n, g in zip(groups, optimizer.param_groups)}
        if any(grads.values()):  # DDP: gradients in p.grad (ZeRO keeps them in its own partitions)
            self._pending["grad_norm"] = {n: float(torch.cat(v).norm()) if v else 0.0 for n, v in grads.items()}
        self._before = {n: named[n].detach().clone() for n in self.meta["tracked"]}
        self._step = trainer.global_step

    def on_train_batch_end(self, trainer, lit, outputs, batch, batch_idx) -> None:
        if trainer.global_step == getattr(self, "_step", trainer.global_step) or not self._pending:
            return
        head, named = lit.net.contrastive_head, dict(lit.net.named_parameters())
        engine = getattr(trainer.strategy, "deepspeed_engine", None)
        if engine is not None:  # ZeRO-2 clips inside its step: its norm of the accumulated gradient
            total = float(engine.get_global_grad_norm())
            self._pending.update(grad_norm_total=total, clip_coef=min(1.0, 1.0 / (total + 1e-6)))
        ptr = int(head.queue_ptr)
        cols = [(ptr + i) % head.queue.shape[1] for i in range(-3, 3)]
        self._pending.update(
            update={n: (named[n].detach().float() - self._before[n].float()) for n in self.meta["tracked"]},
            queue_ptr=ptr, queue_columns=cols, queue_slice=head.queue[:, cols].detach().float().clone(),
            key_encoder_change=float(torch.cat([(p.detach().float() - p0.float()).flatten()
                                                for p, p0 in zip(head.encoder_k.parameters(), self.key0)]).norm()))
        self.steps.append(self._pending)
        self._pending = {}
        if len(self.steps) == int(self.meta["optimizer_steps"]):
            trainer.should_stop = True


def main(strategy: str, out: Path) -> None:
    from gageo.config import compose_config
    from gageo.engine.run import build_lit_module, build_trainer

    torch.set_num_threads(1)
    meta, tensors = reference()
    tiny = json.loads((TINY / "tiny_model.json").read_text())
    kw = tiny["model_kwargs"]
    net = [f"++model.net.settings.{k}={v}" for k, v in dict(
        encoder_dim=tiny["tiny_cfg"]["dim"], encoder_depth=tiny["tiny_cfg"]["enc_depth"],
        encoder_heads=tiny["tiny_cfg"]["enc_heads"], embed_dim=tiny["tiny_cfg"]["dim"],
        depth=tiny["tiny_cfg"]["dec_depth"], num_heads=tiny["tiny_cfg"]["dec_heads"],
        camera_out_dim=tiny["camera_head_out_dim"], camera_heads=tiny["camera_decoder_heads"], camera_depth=5,
        contrastive_proj_dim=kw["contrastive_proj_dim"], contrastive_queue_size=kw["contrastive_queue_size"],
        contrastive_momentum=kw["contrastive_momentum"], contrastive_temperature=kw["contrastive_temperature"],
        sam_embed_dim=kw["sam_embed_dim"], freeze_encoder=True).items()]
    # the heads' feature width 2C is written once in the size file (box_head.in_dim; no arithmetic in a config)
    net.append(f"model.net.box_head.in_dim={2 * tiny['tiny_cfg']['dim']}")
    overrides = [
        "scale=paper", "size=tiny", f"data.image_size={kw['img_size']}", *net,
        f"model.net.settings.supervision_layers=[{','.join(str(x) for x in kw['supervision_layers'])}]",
        f"model.net.settings.num_object_tokens={kw['num_bbox_mask_queries']}",
        f"model.scheduler.warmup_epochs={meta['warmup_epochs']}", f"trainer.max_epochs={meta['num_epochs']}",
        f"trainer.accumulate_grad_batches={meta['accumulation']}", f"trainer.gradient_clip_val={meta['grad_clip']}",
        "trainer.accelerator=cpu", "trainer.precision=32-true", "++trainer.use_distributed_sampler=false",
        "++trainer.limit_val_batches=0", "++trainer.num_sanity_val_steps=0", "++trainer.enable_progress_bar=false",
        "++trainer.enable_model_summary=false", "callbacks=none", "logger=none", "print_config=false",
        *STRATEGIES[strategy],
    ]
    cfg = compose_config("train", overrides, output_dir=out / "run")
    lit = build_lit_module(cfg.model)
    lit.net.load_state_dict(load_file(TINY / "tiny_model_weights.safetensors"), strict=True)
    recorder = Recorder(meta)
    recorder.attach(lit)
    trainer = build_trainer(cfg, callbacks=[recorder])
    trainer.fit(lit, datamodule=ReferenceData(reference_batches(meta, tensors)))
    torch.save({"micro": recorder.micro, "steps": recorder.steps, "world": trainer.world_size},
               out / f"rank{trainer.global_rank}.pt")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
