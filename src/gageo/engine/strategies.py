"""Lightning strategies of our own: DeepSpeed with the loss divided once per accumulation, and its CPU
rehearsal twin.

``DeepSpeedStrategy`` (this module's) is Lightning's strategy of the same name less one double count. Under
automatic optimization Lightning divides each micro-batch loss by ``accumulate_grad_batches`` before
``backward``, and Lightning's DeepSpeed backward is ``engine.backward(loss)``, which divides again by
``gradient_accumulation_steps`` (Lightning writes the same number there): with accumulation 4 every
micro-batch reached backward divided by 16, and the accumulated gradient was a quarter of the DDP one and of
the official loop's (official ``train.py``: Accelerate leaves the one division to DeepSpeed). Here the engine
is told not to divide (``scale_wrt_gas=False``), so the loss is divided once, by Lightning, as under DDP;
``tests/test_deepspeed_gradient_scale.py`` and ``tests/test_official_training_step.py`` hold both recipes to it.
It also leaves the batch in float32 (``BatchKeepingDeepSpeedPrecision``): Lightning's DeepSpeed precision casts
every floating tensor of the batch to bf16, the targets too (boxes, camera positions, rotations, masks), where
the official loop hands fp32 batches to a bf16 model that casts its own inputs (``CrossViewLocalizer.forward``,
``image_mean.dtype``) and to a criterion that meets fp32 targets. The GAGeo network casts its inputs to its
weights' dtype the same way, so only the targets change: they stay exact.

``CPUDeepSpeedStrategy`` is Lightning's ``DeepSpeedStrategy`` (the ``trainer=deepspeed`` recipe: ZeRO-2, bf16
weights) made to run on CPU processes talking gloo, so that the whole DeepSpeed path (engine set-up, bf16
forward / backward, ZeRO-2 gradient partitioning and step, checkpoint folders, the fp32 test phase) can be
rehearsed on a machine without GPUs. It is **not a production path**: DeepSpeed's CPU accelerator is slow and
Lightning supports DeepSpeed on CUDA only; real runs use ``gageo.engine.strategies.DeepSpeedStrategy``
as ``conf/trainer/deepspeed.yaml`` does. Use it only by overriding the target of that config, e.g.::

    DS_ACCELERATOR=cpu python src/train.py scale=paper trainer=deepspeed trainer.accelerator=cpu \\
        trainer.devices=2 trainer.strategy._target_=gageo.engine.strategies.CPUDeepSpeedStrategy \\
        +trainer.strategy.process_group_backend=gloo

``DS_ACCELERATOR=cpu`` makes DeepSpeed pick its CPU accelerator (without it DeepSpeed looks for CUDA);
DeepSpeed's communication then falls back to torch.distributed with gloo. Importing this module does not
import ``deepspeed`` (Lightning's ``DeepSpeedStrategy`` imports it lazily); building the strategy needs it.
"""

from __future__ import annotations

import torch
from lightning.fabric.utilities.seed import reset_seed
from lightning.pytorch.plugins.precision import DeepSpeedPrecision, Precision
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.strategies import DeepSpeedStrategy as LightningDeepSpeedStrategy

from gageo.extras import require

__all__ = ["BatchKeepingDeepSpeedPrecision", "CPUDeepSpeedStrategy", "DeepSpeedStrategy"]


class BatchKeepingDeepSpeedPrecision(DeepSpeedPrecision):
    """Lightning's DeepSpeed precision less its cast of the batch: the network casts what it consumes."""

    def convert_input(self, data):
        return data


class DeepSpeedStrategy(LightningDeepSpeedStrategy):
    """Lightning's ``DeepSpeedStrategy`` whose backward does not divide the (already divided) loss again
    and whose precision plugin leaves the batch's dtypes alone."""

    def __init__(self, *args, **kwargs) -> None:
        require("deepspeed", "trainer=deepspeed")
        super().__init__(*args, **kwargs)

    @property
    def precision_plugin(self) -> Precision:
        return super().precision_plugin

    @precision_plugin.setter
    def precision_plugin(self, plugin: Precision | None) -> None:
        # the trainer's connector sets Lightning's DeepSpeedPrecision; keep its precision, not its batch cast
        if type(plugin) is DeepSpeedPrecision:
            plugin = BatchKeepingDeepSpeedPrecision(plugin.precision)
        self._precision_plugin = plugin

    def backward(self, closure_loss: torch.Tensor, optimizer, *args, **kwargs) -> torch.Tensor:
        # Lightning's closure has divided the loss by accumulate_grad_batches; the engine must not divide it
        # by gradient_accumulation_steps a second time (its default, scale_wrt_gas=True)
        kwargs.setdefault("scale_wrt_gas", False)
        return super().backward(closure_loss, optimizer, *args, **kwargs)


class CPUDeepSpeedStrategy(DeepSpeedStrategy):
    """``DeepSpeedStrategy`` on CPU processes (rehearsals only); three overrides, nothing else."""

    def setup_environment(self) -> None:
        # DeepSpeedStrategy.setup_environment refuses every accelerator but CUDA and then runs the DDP
        # set-up (accelerator, launcher, process group); run that set-up without the CUDA check
        DDPStrategy.setup_environment(self)

    def setup_distributed(self) -> None:
        # DeepSpeedStrategy.setup_distributed less its first line, _validate_device_index_selection, which
        # compares each device's index with its local rank (CPU devices have no index)
        reset_seed()
        self.set_world_ranks()
        self._init_deepspeed_distributed()

    @property
    def root_device(self) -> torch.device:
        # deepspeed.initialize gets args.device_rank = root_device.index and needs an integer there; the CPU
        # device has none (torch.device("cpu").index is None), so give every rank cpu:0
        return torch.device("cpu", 0)
