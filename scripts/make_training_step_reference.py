"""Write the official training-step reference vectors (``tests/reference/training_step/``), issue 31.

Run this **outside** the project's environment, in a scratch virtual environment that can import the
official release (torch, numpy, scipy, pycocotools, opencv, PyYAML, tqdm, transformers, accelerate,
safetensors), from the repository root::

    python -m venv /tmp/official-env && /tmp/official-env/bin/pip install torch numpy scipy pycocotools \\
        opencv-python-headless pyyaml tqdm transformers accelerate safetensors pillow
    /tmp/official-env/bin/python scripts/make_training_step_reference.py \\
        --official ../shared/official --out tests/reference/training_step

The official code is imported from ``--official`` at run time; nothing of it is copied here. The network is
the reduced official model of ``tests/reference/vectors/tiny_model.json``: the official classes, with the
three size changes that file's ``official_tree_patch`` records made in memory before the classes are built
(a ``decoder_size='tiny'`` branch of ``Pi3Backbone``, the DINOv2 builder at the reduced width, the camera
head's output width), and the weights of ``tiny_model_weights.safetensors``. The rest is the official
training recipe as its scripts build it: the freezing of ``train.py::main`` (visual encoder, SAM prompt
encoder but its projections, mask down-scaling convs), ``DETRCriterion`` with ``configs/default.yaml``'s
weights, ``get_param_groups`` + ``torch.optim.AdamW``, ``transformers.get_scheduler("cosine")`` sized as
``train.py`` sizes it, and the official epoch loops themselves, fed fixed batches:

* ``accelerate_world1``: ``train.py::train_one_epoch`` under ``accelerate.Accelerator`` (one CPU process,
  fp32, ``gradient_accumulation_steps`` = 4): the loop that ``scripts/train.sh`` runs with DeepSpeed;
* ``ddp_world1``: ``train_ddp.py::train_one_epoch`` in one process (no DDP wrapper, as its ``main``);
* ``ddp_world2``: the same loop in two gloo processes, the model wrapped in DDP as ``train_ddp.py::main``
  wraps it (``find_unused_parameters=True``, ``broadcast_buffers=False``), each rank with its own batches.

The two one-process loops must agree (checked here, and their largest difference is recorded). What is
recorded, per micro-batch: the prompt type the official draw chose and every loss entry the criterion
returned (final terms, each deep-supervision layer's weighted terms, the contrastive term), the MoCo queue
pointer after the forward; per optimizer step: the learning rate of each parameter group, the L2 norm of
each group's gradient and the global norm before clipping, the clip coefficient, the update of a few named
tensors, a slice of the MoCo queue and how far the key encoder moved. Dropout: the official constructor's
``dropout`` argument is used by no module, and no other part of the training forward draws random numbers,
so the run is deterministic.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import math
import os
import random
import sys
import types
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
TINY_JSON = REPO / "tests" / "reference" / "vectors" / "tiny_model.json"
TINY_WEIGHTS = REPO / "tests" / "reference" / "vectors" / "tiny_model_weights.safetensors"
SEED = 3103
MICRO_BATCH = 2  # per process at world size 1; world size 2 gives each rank one sample of each micro-batch
ACCUMULATION = 4
OPTIMIZER_STEPS = 2
NUM_EPOCHS = 2  # the schedule's length in epochs (the run stops after OPTIMIZER_STEPS steps)
WARMUP_EPOCHS = 0.5  # one warm-up step: the first step at lr 0 (moments still updated), the second at full lr
GRAD_CLIP = 1.0
# the seed of Python's random before the loop (the official prompt draw's stream; train.py seeds 42): chosen so
# that each of the two optimizer steps sees all three prompt types
PROMPT_SEED = 6
# configs/default.yaml, training section
CRITERION = dict(weight_bbox=5.0, weight_giou=2.0, weight_mask_bce=2.0, weight_mask_dice=5.0, weight_heatmap=0.1,
                 weight_rotation=0.1, weight_contrastive=0.1, weight_class=2.0, matcher_cost_class=1.0,
                 matcher_cost_bbox=5.0, matcher_cost_giou=2.0, smooth_rotation=True)
LRS = dict(lr_backbone=1e-5, lr_new_tokens=5e-4, lr_heads=1e-4, weight_decay=1e-4)
GROUP_NAMES = ("backbone", "new_tokens", "heads")
# named tensors whose update is recorded: one per LR group, the heads, the MoCo query encoder
TRACKED = ("backbone.decoder.0.attn.qkv.weight", "backbone.decoder.7.mlp.fc2.weight", "backbone.learnable_queries",
           "backbone.intermediate_projs.1.weight", "prompt_encoder.sparse_proj.0.weight",
           "bbox_head.bbox_embed.layers.0.weight", "mask_head.output_upscaling.0.weight",
           "heatmap_head.query_to_weight.weight", "camera_head.camera_decoder.blocks.0.attn.qkv.weight",
           "contrastive_head.encoder_q.0.weight", "inter_bbox_heads.1.class_embed.weight")
IMAGE_BLOCK = 4  # images drawn at 1/4 of the model size (the stored file stays small)
QUEUE_SLICE = 6  # queue columns recorded around the pointer


# ---------------------------------------------------------------------------------------- official tree
def _stand_ins() -> None:
    """Stand-ins where the scratch environment lacks them: ``utils/misc.py`` imports torchvision for one
    helper, ``utils/tensorboard.py`` imports ``torch.utils.tensorboard`` (unused by the loops run here)."""
    try:
        import torch.utils.tensorboard  # noqa: F401
    except Exception:
        board = types.ModuleType("torch.utils.tensorboard")
        board.SummaryWriter = type("SummaryWriter", (), {})
        sys.modules["torch.utils.tensorboard"] = board
    try:
        import torchvision  # noqa: F401
        return
    except Exception:
        pass
    tv = types.ModuleType("torchvision")
    tv.__version__ = "0.9"
    transforms = types.ModuleType("torchvision.transforms")
    functional = types.ModuleType("torchvision.transforms.functional")
    functional.to_tensor = lambda pic: torch.as_tensor(pic).permute(2, 0, 1).float() / 255.0
    transforms.functional, tv.transforms = functional, transforms
    sys.modules.update({"torchvision": tv, "torchvision.transforms": transforms,
                        "torchvision.transforms.functional": functional})


def _reexec(module: types.ModuleType, edits: list[tuple[str, str]]) -> None:
    """Run ``module``'s own source again in its namespace with ``edits`` (old, new) applied once each."""
    source = inspect.getsource(module)
    for old, new in edits:
        if source.count(old) != 1:
            raise RuntimeError(f"{module.__file__}: expected one {old!r}; the official tree is not the known release")
        source = source.replace(old, new)
    exec(compile(source, module.__file__, "exec"), module.__dict__)  # noqa: S102 - the official source


def import_official(official: Path, tiny: dict) -> dict:
    """The official classes and functions, the reduced sizes of ``tiny`` applied in memory."""
    # transformers probes for torchvision when imported: import it (and accelerate) before any stand-in
    import accelerate  # noqa: F401
    from transformers import get_scheduler  # noqa: F401

    _stand_ins()
    sys.path.insert(0, str(official))
    import models.backbone.pi3_backbone as pi3_backbone
    import models.cross_view_localizer as cvl
    from models.dinov2.layers import MemEffAttention
    from models.dinov2.layers.block import Block
    from models.dinov2.models.vision_transformer import DinoVisionTransformer

    cfg = tiny["tiny_cfg"]
    _reexec(pi3_backbone, [("        elif decoder_size == 'small':",
                            "        elif decoder_size == 'tiny':\n"
                            f"            dec_embed_dim, dec_num_heads, mlp_ratio, dec_depth = "
                            f"{cfg['dim']}, {cfg['dec_heads']}, 4, {cfg['dec_depth']}\n"
                            "        elif decoder_size == 'small':")])

    def reduced_dinov2(pretrained: bool = False, **_):
        # dinov2_vitl14_reg's settings (hub/backbones.py) at the reduced width and depth
        from functools import partial
        return DinoVisionTransformer(img_size=518, patch_size=14, embed_dim=cfg["dim"], depth=cfg["enc_depth"],
                                     num_heads=cfg["enc_heads"], mlp_ratio=4, init_values=1.0, ffn_layer="mlp",
                                     block_chunks=0, num_register_tokens=4, interpolate_antialias=True,
                                     interpolate_offset=0.0, block_fn=partial(Block, attn_class=MemEffAttention))

    pi3_backbone.dinov2_vitl14_reg = reduced_dinov2
    _reexec(cvl, [("            out_dim=512,", f"            out_dim={int(tiny['camera_head_out_dim'])},")])
    cvl.Pi3Backbone = pi3_backbone.Pi3Backbone
    import train_ddp
    from utils import DETRCriterion, get_param_groups
    from utils.prompt_utils import _get_bbox_prompt

    import train as train_accelerate
    return dict(CrossViewLocalizer=cvl.CrossViewLocalizer, DETRCriterion=DETRCriterion,
                get_param_groups=get_param_groups, bbox_prompt=_get_bbox_prompt,
                train_accelerate=train_accelerate, train_ddp=train_ddp)


def build_model(off: dict, tiny: dict):
    from safetensors.torch import load_file

    kw = dict(tiny["model_kwargs"])
    kw["decoder_size"] = "tiny"
    model = off["CrossViewLocalizer"](**kw)
    missing, unexpected = model.load_state_dict(load_file(TINY_WEIGHTS), strict=False)
    # the file holds each weight once; backbone.masked_blocks.* are aliases of backbone.decoder.*
    if unexpected or any(not k.startswith("backbone.masked_blocks.") for k in missing):
        raise RuntimeError(f"tiny weights do not fit: missing {missing[:5]}, unexpected {unexpected[:5]}")
    # train.py::main's freezing (configs/default.yaml: freeze_encoder, freeze_prompt_encoder, freeze_mask_conv)
    for p in model.backbone.encoder.parameters():
        p.requires_grad = False
    model._freeze_prompt_encoder()
    for name, p in model.prompt_encoder.named_parameters():
        if "mask_downscaling" in name:
            p.requires_grad = False
    return model


# ---------------------------------------------------------------------------------------- fixed batches
def make_batches(off: dict, tiny: dict) -> list[dict]:
    """``ACCUMULATION * OPTIMIZER_STEPS`` micro-batches of ``MICRO_BATCH`` samples in the official format."""
    s = int(tiny["model_kwargs"]["img_size"])
    g = torch.Generator().manual_seed(SEED)
    batches = []
    for _ in range(ACCUMULATION * OPTIMIZER_STEPS):
        b = MICRO_BATCH
        yaw, pitch, roll = (torch.rand(b, generator=g) * 2 - 1) * math.pi, torch.rand(b, generator=g), \
            (torch.rand(b, generator=g) - 0.5) * 0.2
        rot = _rz(yaw) @ _ry(pitch) @ _rx(roll)
        cxcy = 0.3 + 0.4 * torch.rand(b, 2, generator=g)
        wh = 0.15 + 0.2 * torch.rand(b, 2, generator=g)
        mono_cxcy = 0.35 + 0.3 * torch.rand(b, 2, generator=g)
        mono_wh = 0.2 + 0.2 * torch.rand(b, 2, generator=g)
        batch = {
            "front_view": upsample_image(torch.randint(0, 256, (b, 3, s // IMAGE_BLOCK, s // IMAGE_BLOCK),
                                                       generator=g, dtype=torch.uint8)),
            "satellite_view": upsample_image(torch.randint(0, 256, (b, 3, s // IMAGE_BLOCK, s // IMAGE_BLOCK),
                                                           generator=g, dtype=torch.uint8)),
            "sat_bbox": torch.cat([cxcy, wh], 1),
            "mono_bbox": torch.cat([mono_cxcy, mono_wh], 1),
            "rotation_matrix": rot,
            "camera_position": torch.rand(b, 2, generator=g),
            "sat_mask": _box_mask(torch.cat([cxcy, wh], 1), s),
            "mono_mask": _box_mask(torch.cat([mono_cxcy, mono_wh], 1), s),
        }
        batch["mono_point"] = mono_cxcy * s
        # the pixel xywh box prompt the official training draw builds from mono_bbox (utils/prompt_utils.py)
        batch["prompt_box_xywh"] = off["bbox_prompt"](batch, torch.device("cpu"))[:, 0]
        batches.append(batch)
    return batches


def upsample_image(u8: torch.Tensor) -> torch.Tensor:
    """The model-size float image of a stored low-resolution u8 image: each pixel repeated IMAGE_BLOCK^2 times."""
    return u8.repeat_interleave(IMAGE_BLOCK, -1).repeat_interleave(IMAGE_BLOCK, -2).float() / 255


def _box_mask(cxcywh: torch.Tensor, s: int) -> torch.Tensor:
    grid = (torch.arange(s, dtype=torch.float32) + 0.5) / s
    x0, x1 = cxcywh[:, 0] - cxcywh[:, 2] / 2, cxcywh[:, 0] + cxcywh[:, 2] / 2
    y0, y1 = cxcywh[:, 1] - cxcywh[:, 3] / 2, cxcywh[:, 1] + cxcywh[:, 3] / 2
    inx = (grid[None] >= x0[:, None]) & (grid[None] < x1[:, None])
    iny = (grid[None] >= y0[:, None]) & (grid[None] < y1[:, None])
    return (iny[:, :, None] & inx[:, None, :]).float()[:, None]


def _rz(a):
    c, s, z, o = torch.cos(a), torch.sin(a), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(-1, 3, 3)


def _ry(a):
    c, s, z, o = torch.cos(a), torch.sin(a), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).view(-1, 3, 3)


def _rx(a):
    c, s, z, o = torch.cos(a), torch.sin(a), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).view(-1, 3, 3)


def rank_batches(batches: list[dict], rank: int, world: int) -> list[dict]:
    """Rank ``rank``'s share of each micro-batch (its samples ``rank::world``)."""
    return [{k: v[rank::world] for k, v in b.items()} for b in batches]


# ---------------------------------------------------------------------------------------- recording
class Recorder:
    """Instruments one official run: criterion outputs, prompt draws, clipping and optimizer steps."""

    def __init__(self, model, optimizer, off: dict) -> None:
        self.model, self.optimizer, self.off = model, optimizer, off
        self.micro: list[dict] = []
        self.steps: list[dict] = []
        self.names = {id(p): n for n, p in model.named_parameters()}
        self.head = model.contrastive_head
        self.key0 = [p.detach().clone() for p in self.head.encoder_k.parameters()]
        self.pending_norms: dict | None = None

    def criterion(self, criterion):
        def recorded(outputs, targets):
            losses = criterion(outputs, targets)
            self.micro.append({"losses": {k: float(v.detach()) if torch.is_tensor(v) else float(v)
                                          for k, v in losses.items()},
                               "queue_ptr_after": int(self.head.queue_ptr)})
            return losses
        return recorded

    def prompt_draw(self, draw):
        def recorded(batch, device, *args, **kwargs):
            points, boxes, masks = draw(batch, device, *args, **kwargs)
            kind = "point" if points is not None else "box" if boxes is not None else "mask"
            self.micro_prompt.append(kind)
            return points, boxes, masks
        self.micro_prompt: list[str] = []
        return recorded

    def clip(self, clip_grad_norm):
        def recorded(parameters, max_norm, *args, **kwargs):
            params = [p for p in parameters if p.grad is not None]
            groups = {}
            for name, group in zip(GROUP_NAMES, self.optimizer.param_groups):
                grads = [p.grad.detach().float().flatten() for p in group["params"] if p.grad is not None]
                groups[name] = float(torch.cat(grads).norm()) if grads else 0.0
            total = clip_grad_norm(params, max_norm, *args, **kwargs)
            self.pending_norms = {"grad_norm": groups, "grad_norm_total": float(total),
                                  "clip_coef": min(1.0, float(max_norm) / (float(total) + 1e-6))}
            return total
        return recorded

    def optimizer_step(self, step):
        def recorded(*args, **kwargs):
            tracked = dict(self.model.named_parameters())
            before = {n: tracked[n].detach().clone() for n in TRACKED}
            lrs = {name: float(g["lr"]) for name, g in zip(GROUP_NAMES, self.optimizer.param_groups)}
            out = step(*args, **kwargs)
            ptr = int(self.head.queue_ptr)
            cols = [(ptr + i) % self.head.queue.shape[1] for i in range(-QUEUE_SLICE // 2, QUEUE_SLICE // 2)]
            record = {"lr": lrs, **(self.pending_norms or {}),
                      "update": {n: (tracked[n].detach() - before[n]) for n in TRACKED},
                      "queue_ptr": ptr, "queue_columns": cols, "queue_slice": self.head.queue[:, cols].clone(),
                      "key_encoder_change": float(torch.cat([(p.detach() - p0).flatten() for p, p0 in
                                                             zip(self.head.encoder_k.parameters(), self.key0)]).norm())}
            self.pending_norms = None
            self.steps.append(record)
            return out
        return recorded


def _schedule(optimizer, steps_per_epoch: int):
    from transformers import get_scheduler
    return get_scheduler(name="cosine", optimizer=optimizer, num_warmup_steps=steps_per_epoch * WARMUP_EPOCHS,
                         num_training_steps=steps_per_epoch * NUM_EPOCHS)


def _cfg(tiny: dict) -> dict:
    return {"logging": {"log_freq": 10**9}, "data": {"img_size": int(tiny["model_kwargs"]["img_size"])},
            "model": {"supervision_layers": tiny["model_kwargs"]["supervision_layers"], "decoder_size": "tiny"},
            "training": {"grad_clip": GRAD_CLIP, "gradient_accumulation_steps": ACCUMULATION, "use_amp": False}}


def _setup(off: dict, tiny: dict):
    torch.manual_seed(0)
    model = build_model(off, tiny)
    s = int(tiny["model_kwargs"]["img_size"])
    kw = tiny["model_kwargs"]
    criterion = off["DETRCriterion"](**CRITERION, img_size=s, supervision_layers=kw["supervision_layers"],
                                     supervision_weights=kw["supervision_weights"], use_deep_supervision=True,
                                     use_contrastive_loss=True, use_rot_pos_supervision=True, use_heatmap_loss=True)
    groups = off["get_param_groups"](model, **LRS)
    if len(groups) != 3:
        raise RuntimeError(f"expected the three official LR groups, got {len(groups)}")
    return model, criterion, torch.optim.AdamW(groups)


@contextlib.contextmanager
def _patched(obj, name, wrapper):
    original = getattr(obj, name)
    setattr(obj, name, wrapper(original))
    try:
        yield
    finally:
        setattr(obj, name, original)


def run_accelerate(off: dict, tiny: dict, batches: list[dict]) -> Recorder:
    """train.py's loop: Accelerator(gradient_accumulation_steps=4), fp32, one CPU process."""
    from accelerate import Accelerator

    mod = off["train_accelerate"]
    accelerator = Accelerator(gradient_accumulation_steps=ACCUMULATION, mixed_precision="no", cpu=True)
    model, criterion, optimizer = _setup(off, tiny)
    model, optimizer = accelerator.prepare(model, optimizer)
    scheduler = _schedule(optimizer, len(batches) // ACCUMULATION)
    rec = Recorder(model, optimizer.optimizer, off)
    random.seed(PROMPT_SEED)
    with _patched(mod, "prepare_random_prompt", rec.prompt_draw), \
            _patched(accelerator, "clip_grad_norm_", rec.clip), \
            _patched(optimizer.optimizer, "step", rec.optimizer_step):
        mod.train_one_epoch(model, batches, rec.criterion(criterion), optimizer, scheduler, accelerator, 0, _cfg(tiny))
    return rec


def run_ddp(off: dict, tiny: dict, batches: list[dict], rank: int = 0, world: int = 1) -> Recorder:
    """train_ddp.py's loop in this process (rank ``rank`` of ``world``)."""
    mod = off["train_ddp"]
    model, criterion, optimizer = _setup(off, tiny)
    inner = model
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True, broadcast_buffers=False)
    scheduler = _schedule(optimizer, len(batches) // ACCUMULATION)
    rec = Recorder(inner, optimizer, off)
    random.seed(PROMPT_SEED)  # every rank draws the same prompt types (as train.py's set_seed in every process)
    with _patched(mod, "prepare_random_prompt", rec.prompt_draw), \
            _patched(torch.nn.utils, "clip_grad_norm_", rec.clip), \
            _patched(optimizer, "step", rec.optimizer_step):
        mod.train_one_epoch(model, batches, rec.criterion(criterion), optimizer, scheduler, None,
                            torch.device("cpu"), 0, _cfg(tiny), 0, None, rank == 0, world, world > 1)
    return rec


def _ddp_worker(rank: int, world: int, official: str, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    tiny = json.loads(TINY_JSON.read_text())
    off = import_official(Path(official), tiny)
    rec = run_ddp(off, tiny, rank_batches(make_batches(off, tiny), rank, world), rank, world)
    torch.save(_as_record(rec), Path(out) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def _as_record(rec: Recorder) -> dict:
    micro = [dict(m, prompt=p) for m, p in zip(rec.micro, rec.micro_prompt)]
    return {"micro": micro, "steps": rec.steps}


# ---------------------------------------------------------------------------------------- writing
def _flatten(name: str, record: dict, tensors: dict) -> dict:
    """JSON part of one run's record; its tensors go into ``tensors`` under ``name.*``."""
    steps = []
    for i, step in enumerate(record["steps"]):
        for tname, value in step["update"].items():
            tensors[f"{name}.step{i}.update.{tname}"] = value.contiguous()
        tensors[f"{name}.step{i}.queue_slice"] = step["queue_slice"].contiguous()
        steps.append({k: v for k, v in step.items() if k not in ("update", "queue_slice")})
    return {"micro": record["micro"], "steps": steps}


def _max_difference(a: dict, b: dict) -> float:
    worst = 0.0
    for ma, mb in zip(a["micro"], b["micro"]):
        assert ma["prompt"] == mb["prompt"] and ma["losses"].keys() == mb["losses"].keys()
        worst = max([worst, *(abs(ma["losses"][k] - mb["losses"][k]) for k in ma["losses"])])
    for sa, sb in zip(a["steps"], b["steps"]):
        worst = max([worst, *(float((sa["update"][n] - sb["update"][n]).abs().max()) for n in TRACKED)])
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--official", type=Path, default=REPO.parent / "shared" / "official")
    parser.add_argument("--out", type=Path, default=REPO / "tests" / "reference" / "training_step")
    args = parser.parse_args()
    torch.set_num_threads(1)
    import tempfile

    import torch.multiprocessing as mp
    from safetensors.torch import save_file

    tiny = json.loads(TINY_JSON.read_text())
    off = import_official(args.official.resolve(), tiny)
    batches = make_batches(off, tiny)
    runs = {"accelerate_world1": _as_record(run_accelerate(off, tiny, batches)),
            "ddp_world1": _as_record(run_ddp(off, tiny, batches))}
    agreement = _max_difference(runs["accelerate_world1"], runs["ddp_world1"])
    if agreement > 1e-6:
        raise RuntimeError(f"the official train.py and train_ddp.py loops disagree by {agreement}")
    with tempfile.TemporaryDirectory() as tmp:
        import socket
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        mp.spawn(_ddp_worker, args=(2, str(args.official.resolve()), port, tmp), nprocs=2, join=True)
        ranks = [torch.load(Path(tmp) / f"rank{r}.pt", weights_only=False) for r in range(2)]

    args.out.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for i, batch in enumerate(batches):
        for k, v in batch.items():
            if k in ("front_view", "satellite_view"):  # back to the drawn u8 pixels
                v = (v[..., ::IMAGE_BLOCK, ::IMAGE_BLOCK] * 255).round().to(torch.uint8)
            elif k in ("sat_mask", "mono_mask"):
                v = torch.from_numpy(np.packbits(v.numpy().astype(bool), axis=-1))
            tensors[f"batch{i}.{k}"] = v.contiguous()
    meta = {
        "what": "official training steps of the reduced official model (see scripts/make_training_step_reference.py)",
        "official_commit": "f6585cb (buaa-colalab/GAGeo)",
        "model": "tests/reference/vectors/tiny_model.json + tiny_model_weights.safetensors (official key layout)",
        "torch": torch.__version__, "seed": SEED, "micro_batch": MICRO_BATCH, "accumulation": ACCUMULATION,
        "optimizer_steps": OPTIMIZER_STEPS, "num_epochs": NUM_EPOCHS, "warmup_epochs": WARMUP_EPOCHS,
        "grad_clip": GRAD_CLIP, "criterion": CRITERION, "optimizer": LRS, "groups": list(GROUP_NAMES),
        "tracked": list(TRACKED), "images": f"batch{{i}}.front_view / satellite_view: u8 at 1/{IMAGE_BLOCK} size; the model's float input "
                  f"repeats each pixel {IMAGE_BLOCK}x{IMAGE_BLOCK} and divides by 255",
        "masks": "batch{i}.sat_mask / mono_mask: numpy.packbits(mask, axis=-1); unpack with count = image size",
        "image_block": IMAGE_BLOCK, "image_size": int(tiny["model_kwargs"]["img_size"]),
        "batch_keys": sorted(batches[0]), "official_loops_max_difference": agreement,
        "runs": {"world1": _flatten("world1", runs["accelerate_world1"], tensors),
                 "world2": {f"rank{r}": _flatten(f"world2.rank{r}", ranks[r], tensors) for r in range(2)}},
    }
    save_file(tensors, args.out / "training_step.safetensors")
    (args.out / "training_step.json").write_text(json.dumps(meta, indent=1) + "\n")
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(f"wrote {args.out} ({size / 1e6:.2f} MB); official loops agree to {agreement:.2e}")


if __name__ == "__main__":
    main()
