"""The official GAGeo release, run beside gageo in the same benchmark (never imported by the project).

The official code is looked for at ``$GAGEO_OFFICIAL_DIR``, else at ``../shared/official`` next to the
repository; when it is absent the benchmarks print only gageo's column. Each official case runs in its own
spawned child process (``common.run_isolated``), so its imports, threads and peak memory stay apart from
gageo's. The release imports ``torchvision`` only for one helper; where torchvision is not installed (this
project's CPU environment) a stand-in module with ``__version__`` and ``transforms.functional.to_tensor`` is
put in ``sys.modules`` of the child before the official package is imported. Nothing from the release is
copied here: the model is built through its public constructor with random weights and called as its
evaluation script calls it.
"""

from __future__ import annotations

import os
import sys
import types
from pathlib import Path

from common import REPO_ROOT, time_call, train_autocast


def official_dir() -> Path | None:
    """The official release's folder, or None when it is not on this machine."""
    env = os.environ.get("GAGEO_OFFICIAL_DIR")
    path = Path(env) if env else REPO_ROOT.parent / "shared" / "official"
    return path if (path / "models" / "cross_view_localizer.py").is_file() else None


def _torchvision_stand_in() -> None:
    try:
        import torchvision  # noqa: F401

        return
    except Exception:  # missing, or built for another torch
        pass
    import numpy as np
    import torch

    def to_tensor(pic):
        arr = np.asarray(pic)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        t = torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))
        return t.float().div(255.0) if t.dtype == torch.uint8 else t.float()

    tv = types.ModuleType("torchvision")
    tv.__version__ = "0.9"
    transforms = types.ModuleType("torchvision.transforms")
    functional = types.ModuleType("torchvision.transforms.functional")
    functional.to_tensor = to_tensor
    transforms.functional = functional
    tv.transforms = transforms
    sys.modules.update({"torchvision": tv, "torchvision.transforms": transforms,
                        "torchvision.transforms.functional": functional})


def _import_official(path: str):
    _torchvision_stand_in()
    if path not in sys.path:
        sys.path.insert(0, path)
    from models.cross_view_localizer import CrossViewLocalizer

    return CrossViewLocalizer


def _official_prompt(prompt: str, batch: int, s: int):
    """The official call's prompt arguments for the benchmark prompt of ``bench_model._inputs``."""
    import torch

    points = boxes = masks = None
    if prompt == "point":
        points = (torch.full((batch, 1, 2), s * 0.4), torch.ones(batch, 1))
    elif prompt == "box":
        boxes = torch.tensor([[[s * 0.3, s * 0.3, s * 0.25, s * 0.2]]]).repeat(batch, 1, 1)
    else:
        masks = torch.zeros(batch, 1, s, s)
        masks[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1.0
    return {"points": points, "boxes": boxes, "masks": masks}


def _build(path: str, image_size: int):
    import torch

    cls = _import_official(path)
    torch.manual_seed(0)
    # the released configuration (configs/default.yaml): large decoder, 1 object + 1 position query,
    # deep supervision at pair-layers 4, 11, 17, contrastive head on, mask injected into global keys,
    # SAM prompt encoder at its own width 256 with the projections to the decoder's 1024
    return cls(img_size=image_size, decoder_size="large", num_bbox_mask_queries=1, num_heatmap_queries=1,
               supervision_layers=[4, 11, 17], supervision_weights=[0.1, 0.3, 0.6], contrastive=True,
               mask_inject_mode="global_kv", use_global_attn_mask=True, sam_embed_dim=256)


def official_forward_case(path: str, image_size: int, prompt: str, batch: int = 1, repeats: int = 2,
                          precision: str = "fp32", count_flops: bool = True, profile: bool = False) -> dict:
    """Official forward, inference mode, random weights: min wall time over ``repeats`` after one warm-up;
    with ``count_flops`` the FLOPs of one more call, with ``profile`` its time by op group (``roofline``)."""
    import contextlib

    import torch
    from roofline import count_flops as flops_of
    from roofline import peak_rss_mb, profile_groups

    net = _build(path, image_size).eval()
    g = torch.Generator().manual_seed(0)
    front = torch.rand(batch, 3, image_size, image_size, generator=g)
    sat = torch.rand(batch, 3, image_size, image_size, generator=g)
    kwargs = _official_prompt(prompt, batch, image_size)
    ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext())

    def call():
        return net(front_view=front, satellite_view=sat, **kwargs)

    with torch.inference_mode(), ctx:
        timing = time_call(call, repeats=repeats, warmup=1)
        flops = flops_of(call) if count_flops else None
        rss = peak_rss_mb()
        prof = profile_groups(call) if profile else None
    return {"latency_s": timing["min_s"], "params_m": sum(p.numel() for p in net.parameters()) / 1e6,
            "flops": flops, "profile": prof, "peak_rss_mb": rss}


def official_train_step_case(path: str, image_size: int = 224, batch: int = 1, steps: int = 2,
                             count_flops: bool = True, profile: bool = False, precision: str = "fp32") -> dict:
    """Official forward + DETRCriterion + backward + AdamW step with the release's frozen / trainable split
    (DINOv2 encoder and SAM prompt encoder frozen, mask down-scaling convs frozen, decoder and heads trained;
    three learning-rate groups), point prompt. Min wall time over ``steps`` after one warm-up step; FLOPs and
    the profile (``roofline``) of one more step each."""
    import torch

    net = _build(path, image_size).train()
    for p in net.backbone.encoder.parameters():
        p.requires_grad = False
    net._freeze_prompt_encoder()
    for name, p in net.prompt_encoder.named_parameters():
        if "mask_downscaling" in name:
            p.requires_grad = False
    from utils.losses import DETRCriterion
    from utils.misc import get_param_groups

    # the weights of the release's configs/default.yaml (training section)
    criterion = DETRCriterion(weight_bbox=5.0, weight_giou=2.0, weight_mask_bce=2.0, weight_mask_dice=5.0,
                              weight_heatmap=0.1, weight_rotation=0.1, weight_contrastive=0.1, weight_class=2.0,
                              img_size=image_size, supervision_layers=[4, 11, 17],
                              supervision_weights=[0.1, 0.3, 0.6])
    opt = torch.optim.AdamW(get_param_groups(net, lr_backbone=1e-5, lr_heads=1e-4, weight_decay=1e-4,
                                             lr_new_tokens=5e-4))
    g = torch.Generator().manual_seed(0)
    s = image_size
    mask = torch.zeros(batch, 1, s, s)
    mask[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1.0
    front = torch.rand(batch, 3, s, s, generator=g)
    sat = torch.rand(batch, 3, s, s, generator=g)
    targets = {"sat_bbox": torch.tensor([[0.4, 0.4, 0.2, 0.2]]).repeat(batch, 1),
               "rotation_matrix": torch.eye(3).repeat(batch, 1, 1),
               "camera_position": torch.rand(batch, 2, generator=g), "sat_mask": mask.clone()}
    prompt = _official_prompt("point", batch, s)

    autocast = train_autocast(precision)

    def step():
        with autocast():
            out = net(front_view=front, satellite_view=sat, mono_mask=mask, sat_mask=mask, **prompt)
            loss = criterion(out, targets)["loss"]
        # the release's train.py order: backward, step, then zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    from roofline import count_flops as flops_of
    from roofline import peak_rss_mb, profile_groups

    timing = time_call(step, repeats=steps, warmup=1)
    flops = flops_of(step) if count_flops else None
    rss = peak_rss_mb()
    prof = profile_groups(step) if profile else None
    trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
    return {"step_s": timing["min_s"], "trainable_m": trainable / 1e6, "flops": flops, "profile": prof,
            "peak_rss_mb": rss}
