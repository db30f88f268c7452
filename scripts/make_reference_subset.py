#!/usr/bin/env python
"""Write the reduced official reference set that ships in ``tests/reference`` (a dev tool; tests never run it).

    python scripts/make_reference_subset.py --src /work/shared/reference --dst tests/reference \
        --official /work/shared/official

``--src`` is a full reference folder (``*_state_dict.tsv`` at the top, ``vectors/`` below, see its README);
``--dst`` gets the same layout, file names, tensor keys and JSON fields, at reduced sizes:

* the ``*_state_dict.tsv`` manifests and ``tiny_model_state_dict.tsv``-style text files: copied unchanged;
* ``metrics.*``: the samples named in ``edge_cases`` plus the fewest others that keep every group
  (task, size, shape, task x size, task x shape) present; per-sample tensors are sliced (each is a function of
  its own sample); the aggregate ``expected_summary`` is recomputed by running the official
  ``evaluate_cmaloc.evaluate_split`` on the retained samples (after checking that the same harness
  reproduces the source's summary on all of its samples);
* ``losses.*``: every mask is subsampled 3x per side (``[..., ::3, ::3]``: 168^2 -> 56^2, 84^2 -> 28^2; empty
  masks stay empty); boxes, logits, heatmaps, rotations, positions and the contrastive head's weights and
  features are unchanged; every expected value (criterion keys, contrastive pooling / q / k / logits / queue /
  EMA weights / loss) is recomputed by running the official ``DETRCriterion`` and
  ``CrossViewContrastiveHead`` on the new inputs (after checking that the same harness reproduces the source's
  values on the source's inputs);
* ``units.*``: RoPE, prompt positions and the decoder block are copied; the prompt encoder is re-run by the
  official ``GeometryPromptEncoder`` at a smaller size (``--prompt-embed-dim``, ``--prompt-image-size``), with its
  weights sliced from the source's and its point / box / mask inputs rescaled to the new image size;
* ``tiny_model*``: the official model re-built at a smaller size with new seeded random weights, inputs subsampled;
* ``dataset_val.*``, ``fake_cmaloc/``: the fake CMA-Loc split re-made at ``--dataset-image-size`` (518^2 images ->
  that size, the others scaled by the same factor, PIL bilinear; segmentations resized nearest and re-encoded) and
  every tensor re-made by the official ``CrossViewDataset`` / ``EvalDataset`` (after checking that the same harness
  reproduces the source's tensors from the source's split). ``--dataset-image-size 0`` copies it unchanged.

Every safetensors file is written from C-contiguous arrays and read back to check it (``save_np`` / ``save_pt``).

The official code is imported only here, from ``--official`` (the unmodified release; nothing of it is copied into
gageo). ``torchvision`` is replaced by a stand-in (``__version__`` and ``transforms.functional.to_tensor``) as
``README_GAGEO_COPY.md`` suggests. Every other file of ``--dst`` (the VGGT / WorldMirror vectors of
``scripts/make_backbone_reference.py``, this set's README) is left alone.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file as _save_np_raw
from safetensors.torch import load_file as load_pt
from safetensors.torch import save_file as _save_pt_raw

GROUP_KEYS = ("task_type", "size_category", "shape_category")


def save_np(tensors: dict, filename: str) -> None:
    """``safetensors.numpy.save_file`` of C-contiguous copies, checked by reading the file back.

    ``save_file`` writes an array's raw memory buffer: an array in Fortran order (pycocotools ``decode``
    returns one, and the official loader hands an unresized mask on as it is, so ``np.packbits`` of it is
    Fortran-ordered too) would be stored with its elements scrambled (safetensors 0.8.0 neither refuses
    nor reorders it).
    """
    tensors = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    _save_np_raw(tensors, filename)
    back = load_np(filename)
    assert set(back) == set(tensors), filename
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape and np.array_equal(back[k], v, equal_nan=v.dtype.kind == "f"), (filename, k)


def save_pt(tensors: dict, filename: str) -> None:
    """``safetensors.torch.save_file``, checked by reading the file back (same reason as ``save_np``)."""
    _save_pt_raw(tensors, filename)
    back = load_pt(filename)
    assert set(back) == set(tensors), filename
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape and torch.equal(
            torch.nan_to_num(back[k]) if v.is_floating_point() else back[k],
            torch.nan_to_num(v) if v.is_floating_point() else v), (filename, k)


# ------------------------------------------------------------------------------------------------------
# the official code, imported from the given folder


def import_official(official: Path) -> None:
    import os

    os.environ.setdefault("XFORMERS_DISABLED", "1")  # plain attention, as in the source set
    if "torchvision" not in sys.modules:  # stand-in: only to_tensor is used by the classes run here
        tv = types.ModuleType("torchvision")
        tv.__version__ = "0.9"
        transforms = types.ModuleType("torchvision.transforms")
        functional = types.ModuleType("torchvision.transforms.functional")

        def to_tensor(pic):
            arr = np.asarray(pic)
            if arr.ndim == 2:
                arr = arr[:, :, None]
            return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1))).float().div(255)

        functional.to_tensor = to_tensor
        transforms.functional = functional
        tv.transforms = transforms
        sys.modules.update({"torchvision": tv, "torchvision.transforms": transforms,
                            "torchvision.transforms.functional": functional})
    if str(official) not in sys.path:
        sys.path.insert(0, str(official))


def close(a, b, what: str, atol: float = 0.0, rtol: float = 0.0) -> None:
    a, b = torch.as_tensor(np.asarray(a) if not torch.is_tensor(a) else a), torch.as_tensor(
        np.asarray(b) if not torch.is_tensor(b) else b)
    torch.testing.assert_close(a.double(), b.double(), atol=atol, rtol=rtol, equal_nan=True,
                               msg=lambda m: f"harness check failed for {what}: {m}")


# ------------------------------------------------------------------------------------------------------
# metrics


def official_summary(tensors: dict, groups: dict, img_size: int, batch_size: int) -> OrderedDict:
    import evaluate_cmaloc as ev

    n = len(tensors["pred_boxes_cxcywh"])
    fg = np.unpackbits(tensors["pred_mask_bits"], axis=-1, count=img_size).astype(bool)
    prob = np.where(fg, tensors["pred_prob_hi"][:, None, None], tensors["pred_prob_lo"][:, None, None])
    prob = prob.astype(np.float32)
    gt_mask = np.unpackbits(tensors["gt_mask_bits"], axis=-1, count=img_size)

    batches, preds = [], []
    for start in range(0, n, batch_size):
        s = slice(start, min(start + batch_size, n))
        b = s.stop - s.start
        batches.append({
            "front_view": torch.zeros(b, 3, 1, 1), "sat_view": torch.zeros(b, 3, 1, 1),
            "mono_point": torch.zeros(b, 2), "mono_bbox": torch.zeros(b, 4),
            "mono_mask": torch.zeros(b, 1, 1),
            "gt_bbox_xyxy": torch.from_numpy(tensors["gt_boxes_xyxy"][s]),
            "gt_mask": torch.from_numpy(gt_mask[s]),
            "gt_rotation_matrix": torch.from_numpy(tensors["gt_R"][s]),
            "gt_position": torch.from_numpy(tensors["gt_pos"][s]),
            "has_rotation": [bool(x) for x in tensors["has_rotation"][s]],
            "has_pose": [bool(x) for x in tensors["has_pose"][s]],
            **{k: list(groups[k][s]) for k in GROUP_KEYS},
        })
        preds.append({"pred_boxes": torch.from_numpy(tensors["pred_boxes_cxcywh"][s])[:, None],
                      "mask_pred": torch.from_numpy(prob[s])[:, None],
                      "rotation_matrix": torch.from_numpy(tensors["pred_R"][s]),
                      "position": torch.from_numpy(tensors["pred_pos"][s])})
    it = iter(preds)

    def model(**_):
        return next(it)

    return ev.evaluate_split(model, None, batches, img_size, torch.device("cpu"), False, "point")


def choose_metric_samples(spec: dict) -> list[int]:
    keep = sorted(int(k) for k in spec["edge_cases"])
    labels = list(zip(*(spec[k] for k in GROUP_KEYS)))

    def groups_of(i):
        t, s, h = labels[i]
        return {("task", t), ("size", s), ("shape", h), ("ts", t, s), ("th", t, h)}

    wanted = set().union(*(groups_of(i) for i in range(len(labels))))
    have = set().union(*(groups_of(i) for i in keep))
    while wanted - have:  # greedy: the sample adding most missing groups, lowest index first
        best = max((i for i in range(len(labels)) if i not in keep),
                   key=lambda i: (len(groups_of(i) - have), -i))
        keep.append(best)
        have |= groups_of(best)
    return sorted(keep)


def reduce_metrics(src: Path, dst: Path) -> None:
    tensors = load_np(str(src / "metrics.safetensors"))
    spec = json.loads((src / "metrics.json").read_text())
    groups = {k: np.asarray(spec[k]) for k in GROUP_KEYS}
    size, bs = spec["img_size"], spec["eval_batch_size"]
    # harness check: the official code on all source samples gives the stored summary
    full = official_summary(tensors, groups, size, bs)
    assert list(full) == list(spec["expected_summary"])
    for g, entries in spec["expected_summary"].items():
        for k, v in entries.items():
            if k != "latency_ms":
                assert full[g][k] == v, (g, k, full[g][k], v)
    keep = choose_metric_samples(spec)
    idx = np.asarray(keep)
    out_t = {k: np.ascontiguousarray(v[idx]) for k, v in tensors.items()}
    out = dict(spec)
    out["num_samples"] = len(keep)
    for k in GROUP_KEYS:
        out[k] = [spec[k][i] for i in keep]
    remap = {old: new for new, old in enumerate(keep)}
    out["edge_cases"] = {str(remap[int(k)]): v for k, v in spec["edge_cases"].items()}
    out["expected_summary"] = official_summary(out_t, {k: groups[k][idx] for k in GROUP_KEYS}, size, bs)
    out["reduced_from"] = {"num_samples": spec["num_samples"], "kept_source_indices": keep,
                           "expected_summary": "re-run of the official evaluate_split on the kept samples"}
    save_np(out_t, str(dst / "metrics.safetensors"))
    (dst / "metrics.json").write_text(json.dumps(out, indent=1))
    print(f"metrics: kept {len(keep)} of {spec['num_samples']} samples")


# ------------------------------------------------------------------------------------------------------
# losses


def official_criterion(kwargs: dict):
    from utils.losses import DETRCriterion

    return DETRCriterion(**kwargs)


def criterion_case(t: dict, case: str, with_contrastive: torch.Tensor | None) -> tuple[dict, dict]:
    pred, stages = {}, {}
    for name, value in t.items():
        if name.startswith(f"{case}.pred."):
            rest = name[len(f"{case}.pred."):]
            if rest.startswith("inter."):
                _, layer, key = rest.split(".", 2)
                stages.setdefault(int(layer), {})[key] = value.clone()
            elif rest != "contrastive_loss":
                pred[rest] = value.clone()
    if with_contrastive is not None:
        pred["contrastive_loss"] = with_contrastive.clone()
    pred["intermediate_preds"] = stages
    target = {k[len(f"{case}.target."):]: v.clone() for k, v in t.items() if k.startswith(f"{case}.target.")}
    target["sat_mask"] = target["sat_mask"].float()
    return pred, target


def run_criterion(t: dict, case: str, kwargs: dict) -> dict:
    contrastive = t.get(f"{case}.pred.contrastive_loss")
    pred, target = criterion_case(t, case, contrastive)
    with torch.no_grad():
        result = official_criterion(kwargs)(pred, target)
    return {k: float(v) for k, v in result.items()}


def run_contrastive(t: dict, cfg: dict) -> tuple[dict, float]:
    from models.heads.contrastive_head import CrossViewContrastiveHead

    head = CrossViewContrastiveHead(cfg["in_dim"], cfg["proj_dim"], cfg["queue_size"], cfg["momentum"],
                                    cfg["temperature"])
    state = {k[len("contrastive.weights_before."):]: v for k, v in t.items()
             if k.startswith("contrastive.weights_before.")}
    head.load_state_dict(state, strict=True)
    seen = {}
    head.encoder_q.register_forward_hook(lambda m, i, o: seen.__setitem__("q", (i[0].clone(), o.clone())))
    head.encoder_k.register_forward_hook(lambda m, i, o: seen.__setitem__("k", (i[0].clone(), o.clone())))
    queue_before = head.queue.clone()
    with torch.no_grad():
        loss = head(t["contrastive.in.mono_features"], t["contrastive.in.sat_features"],
                    t["contrastive.in.mono_mask"].float(), t["contrastive.in.sat_mask"].float())
    q, k = F.normalize(seen["q"][1], dim=-1), F.normalize(seen["k"][1], dim=-1)
    logits = torch.cat([torch.einsum("nc,nc->n", q, k)[:, None], q @ queue_before], 1) / cfg["temperature"]
    out = {"contrastive.out.sat_pooled": seen["q"][0], "contrastive.out.mono_pooled": seen["k"][0],
           "contrastive.out.q": q, "contrastive.out.k": k, "contrastive.out.logits": logits,
           "contrastive.out.queue_after": head.queue.clone(), "contrastive.out.queue_ptr_after": head.queue_ptr.clone()}
    for name, value in head.encoder_k.state_dict().items():
        out[f"contrastive.out.weights_after.encoder_k.{name}"] = value.clone()
    return out, float(loss)


def check_contrastive(t: dict, cfg: dict) -> None:
    out, loss = run_contrastive(t, cfg)
    for key, value in out.items():
        close(value, t[key], key, atol=1e-6, rtol=1e-6)
    assert abs(loss - cfg["loss"]) <= 1e-6 * abs(cfg["loss"]), (loss, cfg["loss"])


def reduce_losses(src: Path, dst: Path, step: int) -> None:
    t = load_pt(str(src / "losses.safetensors"))
    spec = json.loads((src / "losses.json").read_text())
    kwargs = spec["criterion_kwargs"]
    check_contrastive(t, spec["contrastive"])  # harness checks
    for case in spec["cases"]:
        got = run_criterion(t, case, kwargs)
        expected = spec["cases"][case]["expected"]
        assert set(got) == set(expected), case
        for key, value in expected.items():
            assert abs(got[key] - value) <= 1e-5 * abs(value) + 1e-6, (case, key, got[key], value)

    new = {}
    for key, value in t.items():
        if key.endswith(("mask_logits", "sat_mask", "mono_mask")) and value.dim() == 4:
            sub = value[..., ::step, ::step].contiguous()
            if value.dtype == torch.uint8:  # an empty mask stays empty, a non-empty one must stay non-empty
                assert ((sub.flatten(1).amax(1) > 0) == (value.flatten(1).amax(1) > 0)).all(), key
            new[key] = sub
        else:
            new[key] = value.clone()
    cfg = dict(spec["contrastive"])
    outs, loss = run_contrastive(new, cfg)
    new.update(outs)
    cfg.update(loss=loss, infonce_from_q_k_queue_before=float(F.cross_entropy(
        outs["contrastive.out.logits"], torch.zeros(len(outs["contrastive.out.logits"]), dtype=torch.long))),
        queue_ptr_after=int(outs["contrastive.out.queue_ptr_after"]))
    for key in [k for k in new if k.endswith(".pred.contrastive_loss")]:
        new[key] = torch.tensor(loss, dtype=new[key].dtype).reshape(new[key].shape)
    out = copy.deepcopy(spec)
    out["contrastive"] = cfg
    for case, entry in out["cases"].items():
        entry["expected"] = run_criterion(new, case, kwargs)
        for field in ("mask_size", "mask_size_pred", "mask_size_gt"):
            if field in entry:
                entry[field] = -(-entry[field] // step)
        gt = new[f"{case}.target.sat_mask"].shape[-1]
        pr = new[f"{case}.pred.mask_logits"].shape[-1]
        assert pr == entry.get("mask_size", entry.get("mask_size_pred")), case
        assert gt == entry.get("mask_size", entry.get("mask_size_gt")), case
    out["reduced_from"] = {"mask_subsampling": f"[..., ::{step}, ::{step}] of every mask and mask-logit tensor",
                           "expected": "re-run of the official DETRCriterion / CrossViewContrastiveHead"}
    save_pt(new, str(dst / "losses.safetensors"))
    (dst / "losses.json").write_text(json.dumps(out, indent=1))
    print("losses: masks subsampled", step, "x; expected values re-run")


# ------------------------------------------------------------------------------------------------------
# units: the prompt encoder at a smaller size


def run_prompt_encoder(t: dict, pe: dict) -> dict:
    from models.encoder.prompt_encoder import GeometryPromptEncoder

    enc = GeometryPromptEncoder(embed_dim=pe["embed_dim"], image_embedding_size=tuple(pe["image_embedding_size"]),
                                input_image_size=tuple(pe["input_image_size"]), mask_in_chans=pe["mask_in_chans"],
                                sam_embed_dim=pe["sam_embed_dim"])
    prefix = "prompt_encoder.weights."
    enc_state = enc.state_dict()
    state = {}
    for k, v in t.items():
        if k.startswith(prefix):
            name = k[len(prefix):].removeprefix("prompt_encoder.")
            target = enc_state[name].shape
            state[name] = v[tuple(slice(0, s) for s in target)].clone() if v.shape != target else v.clone()
    enc.load_state_dict(state, strict=True)
    enc.eval()
    assert tuple(enc.mask_input_size) == tuple(pe["mask_input_size"])
    g = {k[len("prompt_encoder."):]: v for k, v in t.items() if k.startswith("prompt_encoder.in.")}
    out = {}
    with torch.no_grad():
        pts = (g["in.point_coords"], g["in.point_labels"])
        sparse, dense = enc(points=pts)
        out["out.point.sparse"], out["out.point.dense_nomask_at_0_0"] = sparse, dense[:, :, 0, 0].contiguous()
        out["out.points2.sparse"] = enc(points=(g["in.points2_coords"], g["in.points2_labels"]))[0]
        out["out.box.sparse"] = enc(boxes=g["in.boxes_xywh"])[0]
        out["out.point_and_box.sparse"] = enc(points=pts, boxes=g["in.boxes_xywh"])[0]
        mask = g["in.mask"].float()
        out["out.mask.resized_input"] = F.interpolate(mask, size=tuple(enc.mask_input_size), mode="bilinear",
                                                      align_corners=False)
        out["out.mask.dense_sam256_before_proj"] = enc._embed_masks(mask)
        sparse, dense = enc(masks=mask)
        out["out.mask.sparse"] = sparse
        out["out.mask.dense_first256ch"] = dense[:, :256].contiguous()
        dense = enc(masks=g["in.mask_at_mask_input_size"].float())[1]
        out["out.mask_at_mask_input_size.dense_first128ch"] = dense[:, :128].contiguous()
    weights = {prefix + "prompt_encoder." + k: v.clone() for k, v in enc.state_dict().items()}
    return {**{"prompt_encoder." + k: v for k, v in out.items()}, **weights}


def reduce_units(src: Path, dst: Path, embed_dim: int, image_size: int) -> None:
    t = load_pt(str(src / "units.safetensors"))
    spec = json.loads((src / "units.json").read_text())
    pe = spec["prompt_encoder"]
    got = run_prompt_encoder(t, pe)  # harness check at the source's size (README tolerance)
    for key, value in got.items():
        close(value, t[key], key, atol=1e-5, rtol=1e-5)

    old_size = pe["input_image_size"][0]
    patch = old_size // pe["image_embedding_size"][0]
    grid = image_size // patch
    assert grid * patch == image_size, "the image size must be a multiple of the patch size"
    new_pe = dict(pe, embed_dim=embed_dim, image_embedding_size=[grid, grid], input_image_size=[image_size] * 2,
                  mask_input_size=[4 * grid, 4 * grid])
    new = {k: v for k, v in t.items() if not k.startswith("prompt_encoder.")}
    scale = np.float32(image_size) / np.float32(old_size)
    for k, v in t.items():
        if not k.startswith("prompt_encoder.in."):
            continue
        if k.endswith(("point_coords", "points2_coords", "boxes_xywh")):
            new[k] = (v * scale).to(v.dtype)
        elif k.endswith("in.mask"):
            new[k] = F.interpolate(v.float(), size=(image_size, image_size), mode="nearest").to(v.dtype)
        elif k.endswith("in.mask_at_mask_input_size"):
            new[k] = F.interpolate(v.float(), size=(4 * grid, 4 * grid), mode="nearest").to(v.dtype)
        else:
            new[k] = v.clone()
    for k in ("in.mask", "in.mask_at_mask_input_size"):
        assert new["prompt_encoder." + k].any(), k
    new.update({k: v for k, v in t.items() if k.startswith("prompt_encoder.weights.")})  # sliced in the run
    outs = run_prompt_encoder(new, new_pe)
    new = {k: v for k, v in new.items() if not k.startswith("prompt_encoder.weights.")}
    new.update(outs)
    out = copy.deepcopy(spec)
    out["prompt_encoder"] = new_pe
    out["reduced_from"] = {
        "prompt_encoder": f"re-run of the official GeometryPromptEncoder at embed_dim {embed_dim}, image {image_size} "
                          f"(source: {pe['embed_dim']}, {old_size}); weights = the source's sliced to the new "
                          f"shapes; point / box inputs scaled by {image_size}/{old_size} (float32), masks resized "
                          "nearest", "other groups": "copied unchanged"}
    save_pt({k: v.contiguous() for k, v in new.items()}, str(dst / "units.safetensors"))
    (dst / "units.json").write_text(json.dumps(out, indent=1))
    print(f"units: prompt encoder at embed_dim {embed_dim}, image {image_size}")


# ------------------------------------------------------------------------------------------------------
# tiny model: the reduced official model re-run at a smaller size


def patched_official_tree(official: Path, scratch: Path) -> Path:
    """A scratch copy of the release with the ``decoder_size='tiny'`` branch that the source set's
    ``official_tree_patch`` describes (its sizes come from ``pi3_backbone.TINY_DECODER``)."""
    tree = scratch / "official_tiny"
    if tree.exists():
        shutil.rmtree(tree)
    shutil.copytree(official, tree, ignore=shutil.ignore_patterns("data", "*.pyc", "__pycache__"))
    path = tree / "models" / "backbone" / "pi3_backbone.py"
    text = path.read_text()
    anchor = "        else:\n            raise NotImplementedError(f\"Decoder size"
    assert text.count(anchor) == 1, "the decoder-size branch was not found"
    branch = ("        elif decoder_size == 'tiny':\n"
              "            dec_embed_dim, dec_num_heads, mlp_ratio, dec_depth = TINY_DECODER\n")
    path.write_text(text.replace(anchor, branch + anchor))
    return tree


def build_official_tiny(spec: dict):
    import functools

    import models.backbone.pi3_backbone as pb
    import models.cross_view_localizer as cvl
    from models.dinov2.layers import MemEffAttention
    from models.dinov2.layers.block import NestedTensorBlock
    from models.dinov2.models.vision_transformer import DinoVisionTransformer

    dims = spec["tiny_cfg"]
    pb.TINY_DECODER = (dims["dim"], dims["dec_heads"], 4, dims["dec_depth"])

    def encoder(pretrained=False, **_):
        return DinoVisionTransformer(
            img_size=518, patch_size=14, embed_dim=dims["dim"], depth=dims["enc_depth"], num_heads=dims["enc_heads"],
            mlp_ratio=4, init_values=1.0, ffn_layer="mlp", block_chunks=0, num_register_tokens=4,
            interpolate_antialias=True, interpolate_offset=0.0,
            block_fn=functools.partial(NestedTensorBlock, attn_class=MemEffAttention))

    pb.dinov2_vitl14_reg = encoder
    camera = getattr(cvl, "_gageo_original_camera_head", cvl.Pi3CameraHead)
    cvl._gageo_original_camera_head = camera
    cvl.Pi3CameraHead = lambda **kw: camera(**{**kw, "out_dim": spec["camera_head_out_dim"]})
    return cvl.CrossViewLocalizer(**spec["model_kwargs"])


def random_init(model: torch.nn.Module, seed: int) -> None:
    """Seeded random weights in the spirit of the source set (see its README): matrices / convs
    N(0, 1/fan_in), norm weights 1 + 0.2 N, biases 0.1 N, LayerScale U(0.3, 0.7), tokens / embeddings 0.5 N;
    ``image_mean`` / ``image_std`` and the MoCo queue pointer kept; the queue column-normalised N(0, 1);
    ``encoder_k`` independent of ``encoder_q``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if "gamma" in leaf or name.endswith((".ls1.gamma", ".ls2.gamma")):
                p.copy_(torch.rand(p.shape, generator=g) * 0.4 + 0.3)
            elif p.dim() >= 2 and leaf == "weight":
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) / fan_in ** 0.5)
            elif leaf == "weight":
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=g))
            elif leaf == "bias":
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
            elif "gaussian" in name:
                p.copy_(torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
        for name, b in model.named_buffers():
            if "gaussian" in name:
                b.copy_(torch.randn(b.shape, generator=g))
            elif name.endswith("contrastive_head.queue"):
                b.copy_(F.normalize(torch.randn(b.shape, generator=g), dim=0))


def run_official_tiny(model, io: dict, queue_ptr: int) -> dict:
    captured = {}
    model.backbone.register_forward_hook(lambda m, i, o: captured.__setitem__("bb", o))
    model.backbone.encoder.register_forward_hook(lambda m, i, o: captured.__setitem__("enc", o))
    front, sat = io["in.front_u8"].float() / 255, io["in.sat_u8"].float() / 255
    prompts = {"point": {"points": (io["in.point_coords"], io["in.point_labels"])},
               "bbox": {"boxes": io["in.boxes_xywh"]}, "mask": {"masks": io["in.masks"].float()}}
    drop_final = {"mask_pred", "front_features", "sat_features", "intermediate_preds"}
    out = {}
    model.eval()
    with torch.no_grad():
        for p, kw in prompts.items():
            res = model(front_view=front, satellite_view=sat, mono_mask=None, sat_mask=None, **kw)
            for k, v in res.items():
                if k in drop_final or (k == "heatmap" and p != "point") or not torch.is_tensor(v):
                    continue
                out[f"out.{p}.{k}"] = v
            for layer, inter in res["intermediate_preds"].items():
                for k, v in inter.items():
                    if k not in ("mask_pred", "heatmap") and torch.is_tensor(v):
                        out[f"out.{p}.inter.{layer}.{k}"] = v
            out[f"out.{p}.backbone.features_with_registers"] = captured["bb"]["features"]
            out[f"out.{p}.backbone.learnable_out"] = captured["bb"]["learnable_out"]
            out["out.encoder_patch_tokens"] = captured["enc"]["x_norm_patchtokens"]
        head = model.contrastive_head
        head.queue_ptr[0] = queue_ptr
        res = model(front_view=front, satellite_view=sat, mono_mask=io["in.contrastive.mono_mask"].float(),
                    sat_mask=io["in.contrastive.sat_mask"].float(), **prompts["point"])
        out["out.contrastive.contrastive_loss"] = res["contrastive_loss"].reshape(1)
        out["out.contrastive.queue_after"] = head.queue.clone()
        out["out.contrastive.queue_ptr_after"] = head.queue_ptr.clone()
        for k, v in head.encoder_k.state_dict().items():
            out[f"out.contrastive.encoder_k_after.{k}"] = v.clone()
    return {k: v.contiguous().clone() for k, v in out.items()}


def reduce_tiny(src: Path, dst: Path, args) -> None:
    import tempfile

    spec = json.loads((src / "tiny_model.json").read_text())
    weights = load_pt(str(src / "tiny_model_weights.safetensors"))
    io = load_pt(str(src / "tiny_model_io.safetensors"))
    scratch = Path(tempfile.mkdtemp(prefix="gageo-official-tiny-"))
    tree = patched_official_tree(args.official.resolve(), scratch)
    for name in [m for m in sys.modules if m == "models" or m.startswith(("models.", "utils."))]:
        del sys.modules[name]
    sys.path.insert(0, str(tree))
    torch.manual_seed(0)
    # harness check: the source model with the source weights reproduces the source outputs
    model = build_official_tiny(spec)
    missing, unexpected = model.load_state_dict(weights, strict=False)
    assert not unexpected and all(k.startswith("backbone.masked_blocks.") for k in missing), (missing, unexpected)
    got = run_official_tiny(model, io, spec["queue_ptr_initial"])
    assert set(got) == {k for k in io if k.startswith("out.")}, set(got) ^ {k for k in io if k.startswith("out.")}
    for k, v in got.items():
        tol = 5e-4 if "heatmap_logits" in k else 1e-4
        close(v, io[k], k, atol=tol, rtol=1e-4)

    new_spec = copy.deepcopy(spec)
    dim, scale = args.tiny_dim, args.tiny_image_size / spec["model_kwargs"]["img_size"]
    assert args.tiny_image_size % spec["model_kwargs"]["patch_size"] == 0
    new_spec["tiny_cfg"] = dict(spec["tiny_cfg"], dim=dim, enc_heads=args.tiny_heads, dec_heads=args.tiny_heads)
    new_spec["camera_head_out_dim"] = dim
    new_spec["camera_decoder_heads"] = max(dim // 64, 1)
    new_spec["model_kwargs"] = dict(spec["model_kwargs"], img_size=args.tiny_image_size)
    new_spec["seed"] = args.tiny_seed
    torch.manual_seed(new_spec["seed"])
    model = build_official_tiny(new_spec)
    random_init(model, new_spec["seed"])
    model.contrastive_head.queue_ptr[0] = spec["queue_ptr_initial"]  # stored with the weights, as in the source
    state = model.state_dict()
    aliases = [k for k in state if k.startswith("backbone.masked_blocks.")]
    canonical = {k: v.clone().contiguous() for k, v in state.items() if k not in aliases}

    size = args.tiny_image_size
    step = round(1 / scale)
    assert step * size == spec["model_kwargs"]["img_size"], "the image size must divide the source's"
    new_io = {}
    for k, v in io.items():
        if not k.startswith("in."):
            continue
        if v.dim() == 4:  # images and masks: every step-th pixel
            new_io[k] = v[..., ::step, ::step].contiguous()
        elif k in ("in.point_coords", "in.boxes_xywh"):
            new_io[k] = (v / step).to(v.dtype)
        else:
            new_io[k] = v.clone()
    for k in ("in.masks", "in.contrastive.mono_mask", "in.contrastive.sat_mask"):
        assert (new_io[k].flatten(1).amax(1) > 0).all(), k
    outs = run_official_tiny(model, new_io, spec["queue_ptr_initial"])
    # the forward mutated the contrastive state: the stored weights are the state before the call
    new_io.update(outs)
    assert set(new_io) == set(io)
    rerun = build_official_tiny(new_spec)
    rerun.load_state_dict(canonical, strict=False)
    again = run_official_tiny(rerun, new_io, spec["queue_ptr_initial"])
    new_spec["checks"] = {"rerun_maxabs_all_outputs": max(float((again[k] - outs[k]).abs().max()) for k in outs
                                                          if outs[k].numel()),
                          "note": "only the re-run check was repeated for the reduced model; the source set's "
                                  "thread / fp64 / train-vs-eval checks are in reduced_from"}
    new_spec["unique_params"] = sum(p.numel() for p in model.parameters())
    new_spec["weights_file_keys"] = len(canonical)
    new_spec["state_dict_entries_incl_aliases"] = len(state)
    new_spec.pop("timing_s", None)
    new_spec["reduced_from"] = {
        "what": f"the same official model re-built at dim {dim}, {args.tiny_heads} heads, image {size}, camera "
                f"out_dim {dim}, with new seeded random weights (seed {new_spec['seed']}); inputs = the source's "
                f"inputs subsampled [..., ::{step}, ::{step}], prompt coordinates / {step}",
        "source": {k: spec[k] for k in ("seed", "tiny_cfg", "camera_head_out_dim", "camera_decoder_heads",
                                        "unique_params", "checks")} | {"img_size": spec["model_kwargs"]["img_size"]},
    }
    save_pt(canonical, str(dst / "tiny_model_weights.safetensors"))
    save_pt(new_io, str(dst / "tiny_model_io.safetensors"))
    rows = ["name\tshape\tdtype"] + [f"{k}\t{tuple(v.shape)}\t{str(v.dtype).removeprefix('torch.')}"
                                     for k, v in state.items()]
    (dst / "tiny_model_state_dict.tsv").write_text("\n".join(rows) + "\n")
    (dst / "tiny_model.json").write_text(json.dumps(new_spec, indent=1))
    shutil.rmtree(scratch, ignore_errors=True)
    print(f"tiny: dim {dim}, image {size}, {new_spec['unique_params']} parameters")


# ------------------------------------------------------------------------------------------------------
# dataset: the fake CMA-Loc split at a smaller size


def _scaled_records(src_root: Path, dst_root: Path, records: list, factor: float, size: int) -> list:
    from PIL import Image
    from pycocotools import mask as mask_utils

    def rle_resized(seg: dict, w: int, h: int) -> dict:
        m = mask_utils.decode(seg)
        small = np.asarray(Image.fromarray(m).resize((w, h), Image.NEAREST))
        assert small.any() == m.any(), "a mask vanished in the resize"
        rle = mask_utils.encode(np.asfortranarray(small))
        return {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}

    out = []
    for rec in records:
        rec = copy.deepcopy(rec)
        scales = {}
        for kind, sub, name in (("mono", "mono", rec["mono_filename"]), ("sate", "crop_sate", rec["sat_filename"])):
            src_img = src_root / rec["city"] / sub / name
            img = Image.open(src_img)
            w, h = img.size
            nw, nh = (size, size) if (w, h) == (518, 518) else (max(1, round(w * factor)), max(1, round(h * factor)))
            target = dst_root / rec["city"] / sub / name
            target.parent.mkdir(parents=True, exist_ok=True)
            img.resize((nw, nh), Image.BILINEAR).save(target)
            scales[kind] = (nw / w, nh / h, nw, nh)
        sx, sy, mw, mh = scales["mono"]
        rec["mono_point"] = [rec["mono_point"][0] * sx, rec["mono_point"][1] * sy]
        b = rec["mono_bbox"]
        rec["mono_bbox"] = [b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy]
        rec["mono_segmentation"] = rle_resized(rec["mono_segmentation"], mw, mh)
        tx, ty, cw, ch = scales["sate"]
        if "sate_point" in rec:
            rec["sate_point"] = [rec["sate_point"][0] * tx, rec["sate_point"][1] * ty]
        b = rec["sate_bbox"]
        rec["sate_bbox"] = [b[0] * tx, b[1] * ty, b[2] * tx, b[3] * ty]
        rec["sate_segmentation"] = rle_resized(rec["sate_segmentation"], cw, ch)
        if rec.get("camera_position") is not None:
            rec["camera_position"] = [rec["camera_position"][0] * tx, rec["camera_position"][1] * ty]
        out.append(rec)
    return out


def run_official_datasets(vectors: Path, info: dict) -> tuple[dict, list, int]:
    import evaluate_cmaloc as ev
    from datasets.cmaloc import CrossViewDataset

    kw = dict(info["CrossViewDataset_kwargs"])
    cv = CrossViewDataset(str(vectors / info["json"]), data_root=str(vectors / info["data_root"]), **kw)
    records = json.loads((vectors / info["json"]).read_text())
    evd = ev.EvalDataset(records, str(vectors / info["data_root"]), **info["EvalDataset_kwargs"])
    t, same = {}, []
    for i in range(len(cv)):
        s, e = cv[i], evd[i]
        p = f"crossview.{i}."
        for key in ("front_view", "satellite_view"):
            t[p + key + "_u8"] = (s[key] * 255).round().to(torch.uint8).numpy()
        for key in ("mono_mask", "sat_mask"):
            t[p + key + "_bits"] = np.packbits(s[key].numpy() > 0, axis=-1)
        for key in ("mono_point", "mono_bbox", "sat_bbox", "camera_position", "rotation_matrix", "yaw", "pitch",
                    "roll", "crop_offset"):
            t[p + key] = np.asarray(s[key].numpy() if torch.is_tensor(s[key]) else s[key])
        q = f"evalds.{i}."
        for key in ("mono_point", "mono_bbox", "gt_bbox_xyxy", "gt_rotation_matrix", "gt_position"):
            t[q + key] = np.asarray(e[key].numpy() if torch.is_tensor(e[key]) else e[key])
        flags = {}
        for key, ref in (("front_view", p + "front_view_u8"), ("sat_view", p + "satellite_view_u8")):
            u8 = (e[key] * 255).round().to(torch.uint8).numpy()
            flags[key] = np.array_equal(u8, t[ref])
            if not flags[key]:
                t[q + key + "_u8"] = u8
        same.append(flags)
    subsets = {name: len(CrossViewDataset(str(vectors / info["json"]), data_root=str(vectors / info["data_root"]),
                                          **{**kw, "view_subset": name})) for name in ("all", "d2s", "g2s")}
    return t, same, subsets


def _resize_meta(obj, old: int, new: int):
    if isinstance(obj, dict):
        return {k: ([new if x == old else x for x in v] if k in ("shape", "numpy_shape") and isinstance(v, list)
                    else _resize_meta(v, old, new)) for k, v in obj.items()}
    if isinstance(obj, list):
        if obj and all(isinstance(x, int) for x in obj):
            return [new if x == old else x for x in obj]
        return [_resize_meta(x, old, new) for x in obj]
    return obj


def reduce_dataset(src: Path, dst: Path, args) -> None:
    if not args.dataset_image_size:
        if (dst / "fake_cmaloc").exists():
            shutil.rmtree(dst / "fake_cmaloc")
        shutil.copytree(src / "fake_cmaloc", dst / "fake_cmaloc")
        for name in ("dataset_val.json", "dataset_val.safetensors"):
            shutil.copyfile(src / name, dst / name)
        print("dataset: copied unchanged")
        return
    info = json.loads((src / "dataset_val.json").read_text())
    tensors = load_np(str(src / "dataset_val.safetensors"))
    got, same, subsets = run_official_datasets(src, info)  # harness check at the source's size
    assert set(got) == set(tensors), set(got) ^ set(tensors)
    for k, v in got.items():
        assert v.dtype == tensors[k].dtype and np.array_equal(v, tensors[k]), k
    assert subsets == info["view_subset_counts"], subsets

    old, new = info["CrossViewDataset_kwargs"]["mono_size"], args.dataset_image_size
    assert info["CrossViewDataset_kwargs"]["crop_size"] == old == info["EvalDataset_kwargs"]["img_size"]
    factor = new / old
    root = dst / info["data_root"]
    if (dst / "fake_cmaloc").exists():
        shutil.rmtree(dst / "fake_cmaloc")
    records = json.loads((src / info["json"]).read_text())
    scaled = _scaled_records(src / info["data_root"], root, records, factor, new)
    (dst / info["json"]).parent.mkdir(parents=True, exist_ok=True)
    (dst / info["json"]).write_text(json.dumps(scaled, indent=1))
    out = _resize_meta(copy.deepcopy(info), old, new)
    out["CrossViewDataset_kwargs"] = dict(info["CrossViewDataset_kwargs"], mono_size=new, crop_size=new,
                                          sat_size=round(info["CrossViewDataset_kwargs"]["sat_size"] * factor))
    out["EvalDataset_kwargs"] = dict(info["EvalDataset_kwargs"], img_size=new)
    t, same, subsets = run_official_datasets(dst, out)
    assert subsets == info["view_subset_counts"]
    for i, flags in enumerate(same):  # the same images differ between the two loaders as in the source
        for key in ("front_view", "sat_view"):
            assert flags[key] == ("same_as" in info["EvalDataset_samples"][i][key]), (i, key)
        assert t[f"crossview.{i}.mono_point"].dtype == tensors[f"crossview.{i}.mono_point"].dtype, i
    assert set(t) == set(tensors)
    out["reduced_from"] = {
        "what": f"the source's fake split re-made at 1/{old / new:g} scale: 518^2 images -> {new}^2 (so they are "
                f"still not resized), others scaled by {new}/{old} (PIL bilinear); pixel fields scaled by each "
                "image's own factor; segmentations resized nearest and re-encoded (COCO RLE, string counts); "
                "every tensor re-made by the official CrossViewDataset / EvalDataset",
        "source": {"mono_size": old, "sat_size": info["CrossViewDataset_kwargs"]["sat_size"], "seed": info["seed"]}}
    save_np(t, str(dst / "dataset_val.safetensors"))
    (dst / "dataset_val.json").write_text(json.dumps(out, indent=1))
    print(f"dataset: fake split at {new} px")


# ------------------------------------------------------------------------------------------------------


COPIED = ("INVENTORY.tsv",)  # rewritten below


def write_inventory(dst: Path) -> None:
    rows = ["file\ttensor\tshape\tdtype"]
    for f in sorted(dst.glob("*.safetensors")):
        for k, v in sorted(load_np(str(f)).items()):
            rows.append(f"{f.name}\t{k}\t{tuple(v.shape)}\t{str(v.dtype).upper().replace('FLOAT', 'F').replace('UINT', 'U').replace('INT', 'I')}")
    (dst / "INVENTORY.tsv").write_text("\n".join(rows) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--src", type=Path, required=True, help="full reference folder (manifests + vectors/)")
    p.add_argument("--dst", type=Path, required=True, help="output folder, e.g. tests/reference")
    p.add_argument("--official", type=Path, default=Path("/work/shared/official"),
                   help="the unmodified official GAGeo release (imported here only)")
    p.add_argument("--loss-mask-step", type=int, default=3)
    p.add_argument("--prompt-embed-dim", type=int, default=128,
                   help="must differ from sam_embed_dim (256), else the official encoder has no projections")
    p.add_argument("--prompt-image-size", type=int, default=112)
    p.add_argument("--tiny-dim", type=int, default=32)
    p.add_argument("--tiny-heads", type=int, default=2)
    p.add_argument("--tiny-image-size", type=int, default=112)
    p.add_argument("--tiny-seed", type=int, default=4006,
                   help="4005 gave an inter-stage yaw of sample 1 that fp32 re-implementations match only to "
                        "2e-5 (atan2 of small entries), above the 1e-5 tolerance; see the README")
    p.add_argument("--dataset-image-size", type=int, default=128,
                   help="re-make the fake CMA-Loc split at this size (0: copy it unchanged)")
    p.add_argument("--only", nargs="*", default=None,
                   help="parts to write (manifests metrics losses units tiny dataset); default all")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import_official(args.official.resolve())
    src_v, dst_v = args.src / "vectors", args.dst / "vectors"
    dst_v.mkdir(parents=True, exist_ok=True)
    parts = args.only or ["manifests", "metrics", "losses", "units", "tiny", "dataset"]
    if "manifests" in parts:
        for f in sorted(args.src.glob("*_state_dict.tsv")):
            shutil.copyfile(f, args.dst / f.name)
    if "metrics" in parts:
        reduce_metrics(src_v, dst_v)
    if "losses" in parts:
        reduce_losses(src_v, dst_v, args.loss_mask_step)
    if "units" in parts:
        reduce_units(src_v, dst_v, args.prompt_embed_dim, args.prompt_image_size)
    if "tiny" in parts:
        reduce_tiny(src_v, dst_v, args)
    if "dataset" in parts:
        reduce_dataset(src_v, dst_v, args)
    write_inventory(dst_v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
