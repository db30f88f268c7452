"""One optimizer step of a small network under a named Lightning strategy, printed as JSON (run as a script).

Run by ``tests/test_deepspeed_gradient_scale.py`` in a child process (DeepSpeed's CPU accelerator is chosen
from the environment before import, and each strategy sets up its own process group). Plain SGD with lr 1,
no momentum and no weight decay makes the update equal to minus the accumulated gradient, so the gradient
that reached the optimizer is read from the weights on every strategy, ZeRO-2's partitioned gradients
included. Usage: ``python gradient_scale_run.py STRATEGY ACCUMULATION`` with STRATEGY ``ddp`` | ``deepspeed``.
"""

from __future__ import annotations

import json
import sys

import lightning.pytorch as pl
import torch
from lightning.pytorch.strategies import DDPStrategy
from torch.utils.data import DataLoader, TensorDataset


class TwoLayer(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 2))

    def training_step(self, batch, batch_idx):
        x, y = batch
        return ((self.net(x) - y) ** 2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=1.0, momentum=0.0, weight_decay=0.0)


def main(strategy_name: str, accumulation: int) -> None:
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(1)
    x, y = torch.randn(accumulation * 2, 5, generator=gen), torch.randn(accumulation * 2, 2, generator=gen)
    model = TwoLayer()
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    if strategy_name == "deepspeed":
        from gageo.engine.strategies import CPUDeepSpeedStrategy

        strategy = CPUDeepSpeedStrategy(stage=2, process_group_backend="gloo")
    else:
        strategy = DDPStrategy(process_group_backend="gloo")
    trainer = pl.Trainer(accelerator="cpu", devices=1, strategy=strategy, max_steps=1, precision="32-true",
                         accumulate_grad_batches=accumulation, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, use_distributed_sampler=False)
    trainer.fit(model, DataLoader(TensorDataset(x, y), batch_size=2, shuffle=False))
    after = model.state_dict()
    # the gradient the optimizer saw (SGD, lr 1): w_before - w_after
    grads = {k: (before[k] - after[k].detach().float().cpu()).flatten().tolist() for k in before}
    print("GRADIENTS " + json.dumps(grads))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
