"""Converting an official GAGeo checkpoint into gageo's own format, and the settings read off its weights.

``infer_gageo_settings`` reads the network's flat settings (``build_gageo``'s) off a canonical state dict
(shapes and key presence only; the backbone's network names come from its entry in
``gageo.weights.sources.SOURCES``). No weight shape tells how the task tokens split into object and position
tokens: ``task_token_split_from_config`` reads it from a training config, and the split is otherwise taken
from the caller, or from the weights where only one split exists. ``convert_gageo_checkpoint`` writes a
directory with ``model.safetensors`` (the canonical state dict, fp32, no aliases) and ``gageo_config.json``
(those settings plus the conversion notes); ``python -m gageo.models.convert SRC DST`` is its command line.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from gageo.weights.checked import load_mapped_state_dict
from gageo.weights.errors import WeightsError
from gageo.weights.official import OFFICIAL_RUN_CONFIG_NAME, find_official_run_config, read_gageo_checkpoint
from gageo.weights.sources import BACKBONE_SOURCES

__all__ = [
    "CONVERTED_CONFIG_NAME",
    "CONVERTED_WEIGHTS_NAME",
    "convert_gageo_checkpoint",
    "infer_gageo_settings",
    "task_token_split_from_config",
]

CONVERTED_WEIGHTS_NAME = "model.safetensors"
CONVERTED_CONFIG_NAME = "gageo_config.json"
# GAGeo's own names in the backbone (not in any backbone file): the task tokens, the deep-supervision taps
TASK_TOKENS_KEY = "backbone.learnable_queries"
SUPERVISION_PREFIX = "backbone.intermediate_projs."


def task_token_split_from_config(config: Mapping[str, Any] | str | Path) -> tuple[int, int] | None:
    """``(num_object_tokens, num_position_tokens)`` named by a training config, or None if it names none.

    Accepts the official run config (``model.num_bbox_mask_queries`` / ``num_heatmap_queries`` /
    ``num_learnable_tokens``, read as the official ``train.py`` reads them: a missing
    ``num_bbox_mask_queries`` means 1, a null one the model's legacy rule ``max(num_learnable_tokens - Qh,
    1)``; a missing ``num_heatmap_queries`` means 1), gageo's resolved config (``model.net.settings.num_object_tokens``
    / ``num_position_tokens``, or ``model.net.*`` in an earlier gageo's flat node, as embedded under
    ``gageo_config`` in a gageo checkpoint) or either ``model``
    node alone. A path is read as YAML (JSON is YAML too).
    """
    if not isinstance(config, Mapping):
        import yaml

        file = Path(config)
        try:
            config = yaml.safe_load(file.read_text())
        except (OSError, yaml.YAMLError) as err:
            raise WeightsError(f"cannot read the run config {file}: {err}") from err
        if not isinstance(config, Mapping):
            raise WeightsError(f"run config {file}: top level is {type(config).__name__}, expected a mapping")
    model = config.get("model", config)
    if not isinstance(model, Mapping):
        return None
    net = model.get("net")
    if isinstance(net, Mapping) and isinstance(net.get("settings"), Mapping):
        net = net["settings"]  # today's node: the parts read the flat settings from there
    if isinstance(net, Mapping) and ("num_object_tokens" in net or "num_position_tokens" in net):
        return int(net.get("num_object_tokens", 1)), int(net.get("num_position_tokens", 1))
    if "num_object_tokens" in model or "num_position_tokens" in model:
        return int(model.get("num_object_tokens", 1)), int(model.get("num_position_tokens", 1))
    official = ("num_bbox_mask_queries", "num_heatmap_queries", "num_learnable_tokens")
    if not any(k in model for k in official):
        return None
    n_position = int(model.get("num_heatmap_queries") or 1)
    n_object = model.get("num_bbox_mask_queries", 1)
    if n_object is None:
        n_object = max(int(model.get("num_learnable_tokens", 2)) - n_position, 1)
    return int(n_object), n_position


def _task_token_split(
    n_task: int,
    num_object_tokens: int | None,
    num_position_tokens: int | None,
    run_config: Mapping[str, Any] | str | Path | None,
    source: str,
) -> tuple[int, int, str]:
    """Split the ``n_task`` task tokens of ``backbone.learnable_queries`` into object + position tokens.

    No weight shape depends on the split (official ``CrossViewLocalizer``: ``learnable_queries`` is
    (1, Qb + Qh, D); the box / mask heads take any number of object tokens and the heatmap head averages
    the position tokens into one query before its ``query_to_weight`` Linear(C, 1)), so the split comes
    from the caller, else from the run config, else from the weights only where one split is possible
    (2 tokens: 1 + 1, since both kinds need at least one token).
    """
    if n_task < 2:
        raise WeightsError(f"{source}: backbone.learnable_queries holds {n_task} task token(s); GAGeo needs at "
                           "least one object and one position token")
    where = "given"
    if num_object_tokens is None and num_position_tokens is None and run_config is not None:
        split = task_token_split_from_config(run_config)
        if split is not None:
            num_object_tokens, num_position_tokens = split
            where = f"run config {run_config}" if not isinstance(run_config, Mapping) else "run config"
    if num_object_tokens is None and num_position_tokens is None:
        if n_task == 2:
            return 1, 1, "weights (2 task tokens can only be 1 object + 1 position token)"
        options = ", ".join(f"{b} + {n_task - b}" for b in range(1, n_task))
        silent = "" if run_config is None else (
            f"; the run config {'given' if isinstance(run_config, Mapping) else run_config} names no split")
        raise WeightsError(
            f"{source}: backbone.learnable_queries holds {n_task} task tokens, and nothing in the weights tells "
            f"how many are object (box / mask) tokens and how many position (heatmap) tokens ({options} all "
            f"fit the same weights{silent}). Give the split: num_object_tokens=Qb and num_position_tokens=Qh "
            "(python: infer_gageo_settings / convert_gageo_checkpoint(..., num_object_tokens=Qb, "
            "num_position_tokens=Qh) or load_network(path, {'num_object_tokens': Qb, "
            "'num_position_tokens': Qh}); predict: +net.num_object_tokens=Qb +net.num_position_tokens=Qh; "
            "python -m gageo.models.convert SRC DST --num-object-tokens Qb --num-position-tokens Qh), "
            f"or put the training run's {OFFICIAL_RUN_CONFIG_NAME} (official train.py writes it to its "
            "output_dir) beside the checkpoint"
        )
    if num_object_tokens is None:
        num_object_tokens = n_task - int(num_position_tokens)
    if num_position_tokens is None:
        num_position_tokens = n_task - int(num_object_tokens)
    n_object, n_position = int(num_object_tokens), int(num_position_tokens)
    if n_object < 1 or n_position < 1 or n_object + n_position != n_task:
        raise WeightsError(
            f"{source}: the {where} task-token split {n_object} object + {n_position} position tokens does not "
            f"fit the weights: backbone.learnable_queries holds {n_task} task tokens (both kinds need at least one)"
        )
    return n_object, n_position, where


def infer_gageo_settings(
    state: Mapping[str, Tensor],
    *,
    num_object_tokens: int | None = None,
    num_position_tokens: int | None = None,
    run_config: Mapping[str, Any] | str | Path | None = None,
    source: str | Path | None = None,
) -> dict[str, Any]:
    """Model settings read off a canonical GAGeo state dict (``pi3`` backbone; shapes and key presence only).

    Returns ``{"format", "backbone", "gageo_kwargs", "task_tokens", "undetermined"}``. ``gageo_kwargs`` are
    flat settings (``gageo.models.presets.SETTINGS``) that rebuild a network this state dict loads into
    strictly (``build_gageo(**upgrade_settings(settings["gageo_kwargs"]))``: without ``size``, what no shape
    tells takes the defaults of ``gageo.models.presets.SETTINGS``, the official layout).

    The weights fix the number of task tokens (``backbone.learnable_queries`` is (1, Qb + Qh, D)) but not
    their split into ``num_object_tokens`` Qb and ``num_position_tokens`` Qh: no tensor's shape depends on
    it. The split is taken, in this order, from the arguments (one of them is enough), from ``run_config``
    (a training config or its path; see ``task_token_split_from_config``), or from the weights where only
    one split exists (2 tokens: 1 + 1, the official default and the released checkpoint); otherwise this
    raises ``WeightsError`` saying what to pass. ``task_tokens`` records the split and where it came from.
    ``source`` names the file in error messages.

    ``undetermined`` lists the other settings that no shape tells, with the value used: the encoder /
    camera-decoder head counts (64-wide heads are assumed, the official value) and the image size (any
    multiple of the patch size fits the weights; the official 518 = 37 patches of 14 is used where the
    stored ``pos_embed`` grid allows it).
    """
    where = str(source) if source is not None else "state dict"
    spec = BACKBONE_SOURCES["pi3"]  # the one backbone read here; where the parts of its file sit in the network
    enc, dec, cam = (spec.network_prefix(role) for role in ("encoder", "decoder", "camera_decoder"))

    def shape(key: str) -> tuple[int, ...]:
        if key not in state:
            raise WeightsError(f"{where}: not a GAGeo state dict with a {spec.backbone} backbone: missing {key}")
        return tuple(state[key].shape)

    def indices(prefix: str) -> list[int]:
        return sorted({int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))})

    def heads_for(dim: int) -> int:
        return max(1, dim // 64) if dim % max(1, dim // 64) == 0 else 1

    patch_w = shape(f"{enc}patch_embed.proj.weight")
    encoder_dim, patch = patch_w[0], patch_w[-1]
    grid = math.isqrt(shape(f"{enc}pos_embed")[1] - 1)
    qkv, q_norm = shape(f"{dec}0.attn.qkv.weight"), shape(f"{dec}0.attn.q_norm.weight")
    embed_dim = qkv[1]
    n_task = shape(TASK_TOKENS_KEY)[1]
    n_object, n_position, split_source = _task_token_split(
        n_task, num_object_tokens, num_position_tokens, run_config, where)
    camera_out = shape(f"{cam}linear_out.weight")
    camera_width = shape(f"{cam}projects.weight")[0]
    sam = "prompt_encoder.sparse_proj.0.weight" in state
    layers = indices(SUPERVISION_PREFIX)
    kwargs: dict[str, Any] = {
        "backbone": spec.backbone,
        "image_size": patch * grid,
        "patch_size": patch,
        "encoder_dim": encoder_dim,
        "encoder_depth": len(indices(f"{enc}blocks.")),
        "encoder_heads": heads_for(encoder_dim),
        "pos_embed_grid": grid,
        "embed_dim": embed_dim,
        "depth": len(indices(dec)),
        "num_heads": embed_dim // q_norm[0],
        "head_dim": shape("bbox_head.bbox_embed.layers.0.weight")[0],
        "num_object_tokens": n_object,
        "num_position_tokens": n_position,
        "supervision_layers": layers,  # empty: no deep supervision (no intermediate heads)
        "camera_out_dim": camera_out[0],
        "camera_depth": len(indices(f"{cam}blocks.")),
        "camera_heads": heads_for(camera_width),
        "sam_embed_dim": shape("prompt_encoder.no_mask_embed.weight")[1] if sam else None,
        "mask_in_chans": shape("prompt_encoder.mask_downscaling.3.weight")[0],
        "contrastive": "contrastive_head.encoder_q.0.weight" in state,
    }
    if kwargs["contrastive"]:
        kwargs["contrastive_proj_dim"] = shape("contrastive_head.encoder_q.2.weight")[0]
        kwargs["contrastive_queue_size"] = shape("contrastive_head.queue")[1]
    task_tokens = {"num_object_tokens": n_object, "num_position_tokens": n_position, "from": split_source}
    undetermined = {
        "encoder_heads": kwargs["encoder_heads"],
        "camera_heads": kwargs["camera_heads"],
        "image_size": kwargs["image_size"],
    }
    return {"format": "gageo-converted-v1", "backbone": spec.backbone, "gageo_kwargs": kwargs, "task_tokens": task_tokens,
            "undetermined": undetermined}


def convert_gageo_checkpoint(
    src: str | Path,
    dst: str | Path,
    *,
    allow_pickle: bool = False,
    model_factory: Callable[[dict[str, Any]], nn.Module] | None = None,
    overwrite: bool = False,
    num_object_tokens: int | None = None,
    num_position_tokens: int | None = None,
    run_config: Mapping[str, Any] | str | Path | None = None,
) -> dict[str, Any]:
    """Convert an official GAGeo checkpoint into our format: ``dst/model.safetensors`` (canonical state
    dict, fp32, contiguous, no aliases) and ``dst/gageo_config.json`` (``infer_gageo_settings`` plus the
    conversion notes). ``dst`` is then itself a valid input of ``load_gageo_checkpoint`` (the official
    directory order ends with ``model.safetensors``).

    The task-token split (which no weight shape tells) comes from ``num_object_tokens`` /
    ``num_position_tokens``, else from ``run_config``, else from the official run's ``config.yaml`` found
    beside ``src`` (``find_official_run_config``); see ``infer_gageo_settings``.

    ``model_factory(settings)`` may build the target network (e.g. ``build_gageo(**settings["gageo_kwargs"])``
    on the meta device); the converted state is then checked against it with a dry-run strict load
    before anything is written.
    Returns the settings dict written to the JSON.
    """
    from safetensors.torch import save_file

    dst = Path(dst)
    out_weights, out_config = dst / CONVERTED_WEIGHTS_NAME, dst / CONVERTED_CONFIG_NAME
    if not overwrite and (out_weights.exists() or out_config.exists()):
        raise WeightsError(f"{dst} already holds a converted checkpoint (pass overwrite=True / --overwrite)")
    state, notes = read_gageo_checkpoint(src, allow_pickle=allow_pickle)
    if run_config is None and num_object_tokens is None and num_position_tokens is None \
            and isinstance(src, (str, Path)):
        run_config = find_official_run_config(src)
    settings = infer_gageo_settings(state, num_object_tokens=num_object_tokens,
                                    num_position_tokens=num_position_tokens, run_config=run_config,
                                    source=notes[0].removeprefix("file "))
    if model_factory is not None:
        report = load_mapped_state_dict(
            model_factory(settings), state, key_map=None, scope=None, dry_run=True, source=str(src), kind="gageo"
        )
        notes.append(f"checked against the network: {len(report.loaded)} tensors, strict")
    dst.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(out_weights), metadata={"format": "gageo"})
    settings = dict(settings, source=str(Path(src)), conversion_notes=notes, num_tensors=len(state))
    out_config.write_text(json.dumps(settings, indent=1) + "\n")
    return settings
