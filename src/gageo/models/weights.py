"""Loading (and converting) the official checkpoints that a GAGeo network is initialised from.

Every loader maps the keys of one official file onto the parameter / buffer names of a GAGeo network,
checks the result **before** touching the model and refuses the load unless every missing, unexpected or
shape-mismatched key is on an explicit, documented allow-list (the ``*_DROPPED`` / ``*_MAY_BE_ABSENT``
tables below, plus whatever the caller adds with ``extra_allow_*``). Each load returns a ``LoadReport``
and logs its summary. Files are read with ``safetensors`` where possible, otherwise with
``torch.load(weights_only=True)``; only ``allow_pickle=True`` (an explicit opt-in, because unpickling runs
code from the file) falls back to a full unpickle. Nothing is downloaded: every path is local.

Sources handled (facts from ``research/backbones.md`` §5 and ``research/gageo_official.md`` §3.6, §8):

* π³ ``model.safetensors``: ``encoder.* / decoder.* / register_token / image_{mean,std}`` -> ``backbone.*``;
  ``camera_decoder.* / camera_head.*`` -> ``camera_head.{camera_decoder,camera_head}.*``; the point /
  confidence decoders and heads are dropped (GAGeo does not build them).
* VGGT ``model.pt`` / ``model.safetensors`` and WorldMirror ``model.safetensors``: the aggregator (DINOv2
  patch embed, frame / global blocks, camera / register tokens, WorldMirror's prior embedders) ->
  ``backbone.*`` of a ``vggt`` / ``worldmirror`` network; their own heads are dropped.
* SAM2.1 ``sam2.1_hiera_*.pt``: ``model['sam_prompt_encoder.*']`` -> ``prompt_encoder.*``.
* The official GAGeo checkpoint (DeepSpeed ``mp_rank_00_model_states.pt``, or a directory resolved in the
  official order): weights under ``module`` / ``model`` / ``state_dict`` / ``model_state_dict``, optional
  ``module.`` prefix, ``backbone.masked_blocks.*`` aliases (checked equal to the decoder, then dropped),
  the legacy mask-head name, bf16 -> fp32. Loaded strictly into the whole network.

Each ``load_*_weights`` takes a local path or an already-read state dict (meta tensors work with
``dry_run=True``, which checks without copying). ``load_pretrained`` picks the loaders from the
network's backbone name, for the ``model.weights.*`` settings of a config.

``convert_gageo_checkpoint`` writes an official checkpoint as our own format: a directory with
``model.safetensors`` (the canonical state dict, fp32, no aliases) and ``gageo_config.json`` (model
settings read off the weights); ``python -m gageo.models.convert SRC DST`` is its command line.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from gageo.utils.torch_files import CheckpointFileError, UnsafeCheckpointError, load_torch_file

log = logging.getLogger(__name__)

__all__ = [
    "KeyRule",
    "LoadReport",
    "WeightsError",
    "read_weights_file",
    "load_mapped_state_dict",
    "map_keys",
    "load_pi3_weights",
    "load_vggt_weights",
    "load_worldmirror_weights",
    "load_sam2_prompt_encoder_weights",
    "resolve_gageo_checkpoint",
    "read_gageo_checkpoint",
    "load_gageo_checkpoint",
    "infer_gageo_settings",
    "find_official_run_config",
    "task_token_split_from_config",
    "load_pretrained",
    "load_backbone_weights",
    "load_encoder_weights",
    "convert_gageo_checkpoint",
    "PI3_KEY_MAP",
    "VGGT_KEY_MAP",
    "WORLDMIRROR_KEY_MAP",
    "SAM2_KEY_MAP",
]


class WeightsError(RuntimeError):
    """A checkpoint could not be read, or does not fit the network (the message holds the report)."""


# ------------------------------------------------------------------------------------------------------
# allow-lists and reports


@dataclass(frozen=True)
class KeyRule:
    """An allow-list entry: keys that fully match ``pattern`` (a regex) are tolerated, for ``reason``."""

    pattern: str
    reason: str

    def matches(self, key: str) -> bool:
        return re.fullmatch(self.pattern, key) is not None


def _rules(items: Iterable[KeyRule | str] | None, default_reason: str) -> tuple[KeyRule, ...]:
    """Accept KeyRules or bare regex strings (given by a caller, so the reason says so)."""
    out = []
    for item in items or ():
        out.append(item if isinstance(item, KeyRule) else KeyRule(str(item), default_reason))
    return tuple(out)


def _first_rule(key: str, rules: Sequence[KeyRule]) -> KeyRule | None:
    for rule in rules:
        if rule.matches(key):
            return rule
    return None


@dataclass
class LoadReport:
    """What one load did. ``ok`` is False when any key is missing / unexpected / mismatched without
    being allow-listed; such a load raises ``WeightsError`` (unless ``strict=False``) before the model
    is modified.

    * ``loaded``: model keys that received a tensor;
    * ``missing``: model keys in the load's scope that the file does not provide;
    * ``unexpected``: file keys (after the key map) with no place in the model;
    * ``mismatched``: ``(model key, file shape, model shape)``;
    * ``allowed_missing`` / ``dropped``: the tolerated ones, as ``(key, reason)``;
    * ``notes``: conversions applied (prefix strip, renames, dtype casts, alias checks).
    """

    source: str
    kind: str
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    allowed_missing: list[tuple[str, str]] = field(default_factory=list)
    dropped: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self, max_keys: int = 20) -> str:
        def listing(title: str, keys: Sequence[Any]) -> list[str]:
            if not keys:
                return []
            rows = [f"  {title} ({len(keys)}):"]
            rows += [f"    {k}" for k in keys[:max_keys]]
            if len(keys) > max_keys:
                rows.append(f"    ... and {len(keys) - max_keys} more")
            return rows

        def grouped(title: str, pairs: Sequence[tuple[str, str]]) -> list[str]:
            if not pairs:
                return []
            counts: dict[str, int] = {}
            for _, reason in pairs:
                counts[reason] = counts.get(reason, 0) + 1
            return [f"  {title} ({len(pairs)}):"] + [f"    {n} x {r}" for r, n in counts.items()]

        status = "OK" if self.ok else "FAILED"
        lines = [f"[{self.kind}] {self.source}: {status}, {len(self.loaded)} tensors loaded"]
        lines += listing("missing (not allow-listed)", self.missing)
        lines += listing("unexpected (not allow-listed)", self.unexpected)
        lines += listing(
            "shape mismatch (key: file vs model)",
            [f"{k}: {tuple(a)} vs {tuple(b)}" for k, a, b in self.mismatched],
        )
        lines += grouped("allowed missing", self.allowed_missing)
        lines += grouped("dropped on purpose", self.dropped)
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def raise_if_failed(self) -> None:
        if not self.ok:
            raise WeightsError(
                self.summary()
                + "\n(extend the allow-list with extra_allow_missing= / extra_allow_unexpected= only if "
                "these keys are meant to stay unloaded)"
            )


# ------------------------------------------------------------------------------------------------------
# reading files


def read_weights_file(path: str | Path, *, allow_pickle: bool = False) -> Any:
    """Read a ``.safetensors`` file (tensors only) or a torch file, CPU-mapped.

    Torch files are read with ``weights_only=True`` (tensors, containers, plain Python values). A file
    that needs arbitrary classes (e.g. a DeepSpeed checkpoint with config objects) only loads with
    ``allow_pickle=True``, which runs ``pickle`` on it: use that for files you trust only.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except Exception as err:  # safetensors raises its own error types
            raise WeightsError(f"{path}: not a readable safetensors file ({err})") from err
    try:
        return load_torch_file(path, allow_pickle=allow_pickle)
    except UnsafeCheckpointError as err:
        raise WeightsError(f"{err} Or convert it once with `python -m gageo.models.convert SRC DST --allow-pickle` "
                           "and use DST.") from err
    except CheckpointFileError as err:
        raise WeightsError(str(err)) from err


WeightsSource = str | Path | Mapping[str, Tensor]


def _read_source(source: WeightsSource, allow_pickle: bool, unwrap_model: bool = False) -> tuple[dict[str, Tensor], str]:
    """(tensors, description) of a path (read from disk) or of an in-memory state dict (used as is)."""
    if isinstance(source, Mapping):
        return _tensor_dict(source, "<state dict>"), "<state dict>"
    raw = read_weights_file(source, allow_pickle=allow_pickle)
    if unwrap_model and isinstance(raw, Mapping) and isinstance(raw.get("model"), Mapping):
        raw = raw["model"]  # {'model': state_dict} wrapper (SAM2 files, some VGGT re-saves)
    return _tensor_dict(raw, source), str(source)


def _tensor_dict(obj: Any, path: str | Path, where: str = "") -> dict[str, Tensor]:
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}{where}: expected a dict of tensors, got {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise WeightsError(f"{path}{where}: entries that are not tensors: {bad[:5]}")
    return dict(obj)


# ------------------------------------------------------------------------------------------------------
# key maps and the checked load

# A key map is an ordered sequence of (source, destination). A source ending in "." (or the empty string,
# which matches every key) is a prefix (the rest of the key is kept); any other source is an exact key. The first matching entry wins; a destination of
# None drops the key on purpose (it must then also match a DROPPED rule to be reported as dropped).
KeyMap = Sequence[tuple[str, str | None]]


def map_keys(keys: Iterable[str], key_map: KeyMap) -> tuple[dict[str, str], list[str]]:
    """Apply ``key_map``: returns ``{source key: model key}`` and the source keys no entry matched."""
    mapped: dict[str, str] = {}
    unmatched: list[str] = []
    for key in keys:
        for src, dst in key_map:
            is_prefix = src == "" or src.endswith(".")
            if (is_prefix and key.startswith(src)) or key == src:
                if dst is not None:
                    mapped[key] = dst + key[len(src) :] if is_prefix else dst
                else:
                    unmatched.append(key)
                break
        else:
            unmatched.append(key)
    return mapped, unmatched


def load_mapped_state_dict(
    model: nn.Module,
    state: Mapping[str, Tensor],
    *,
    key_map: KeyMap | None,
    scope: Sequence[str] | None,
    dropped: Sequence[KeyRule] = (),
    may_be_absent: Sequence[KeyRule] = (),
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
    strict: bool = True,
    dry_run: bool = False,
    source: str = "<state dict>",
    kind: str = "weights",
    notes: Sequence[str] = (),
) -> LoadReport:
    """Map ``state`` onto ``model``'s state dict, check it, then copy the tensors in.

    ``key_map``: see ``KeyMap`` (None = identity). ``scope``: regexes of the model keys this file is meant
    to cover (None = every key); those not provided are *missing*. ``dropped``: file keys tolerated without
    a destination; ``may_be_absent``: model keys in scope that the file may lack. Shapes must match
    exactly; dtypes are cast to the model's (e.g. bf16 -> fp32, noted in the report). With ``strict`` a
    failed check raises ``WeightsError`` and leaves the model untouched; ``dry_run`` only checks (works on
    a meta-device model).
    """
    dropped_rules = tuple(dropped) + _rules(extra_allow_unexpected, "allowed by the caller")
    absent_rules = tuple(may_be_absent) + _rules(extra_allow_missing, "allowed by the caller")
    report = LoadReport(source=str(source), kind=kind, notes=list(notes))
    target = model.state_dict(keep_vars=True)

    if key_map is None:
        mapped, unmatched = {k: k for k in state}, []
    else:
        mapped, unmatched = map_keys(state.keys(), key_map)
    for key in unmatched:
        rule = _first_rule(key, dropped_rules)
        if rule is None:
            report.unexpected.append(key)
        else:
            report.dropped.append((key, rule.reason))

    to_copy: dict[str, Tensor] = {}
    casts: dict[tuple[torch.dtype, torch.dtype], int] = {}
    for src_key, dst_key in mapped.items():
        value = state[src_key]
        if dst_key not in target:
            rule = _first_rule(src_key, dropped_rules)
            if rule is None:
                report.unexpected.append(src_key if src_key == dst_key else f"{src_key} -> {dst_key}")
            else:
                report.dropped.append((src_key, rule.reason))
            continue
        have = target[dst_key]
        if tuple(value.shape) != tuple(have.shape):
            report.mismatched.append((dst_key, tuple(value.shape), tuple(have.shape)))
            continue
        if value.dtype != have.dtype:
            if value.is_floating_point() != have.is_floating_point():
                report.mismatched.append((dst_key, tuple(value.shape), tuple(have.shape)))
                report.notes.append(f"{dst_key}: dtype {value.dtype} cannot go into {have.dtype}")
                continue
            casts[(value.dtype, have.dtype)] = casts.get((value.dtype, have.dtype), 0) + 1
        if dst_key in to_copy:
            raise WeightsError(f"{source}: two file keys map onto {dst_key} (check the key map)")
        to_copy[dst_key] = value

    scope_rules = None if scope is None else [re.compile(p) for p in scope]
    for key in target:
        if key in to_copy:
            continue
        if scope_rules is not None and not any(r.fullmatch(key) for r in scope_rules):
            continue
        if any(m[0] == key for m in report.mismatched):
            continue
        rule = _first_rule(key, absent_rules)
        if rule is None:
            report.missing.append(key)
        else:
            report.allowed_missing.append((key, rule.reason))

    for (src_dtype, dst_dtype), n in casts.items():
        report.notes.append(f"cast {n} tensors {src_dtype} -> {dst_dtype}")
    report.loaded = sorted(to_copy)

    if strict:
        report.raise_if_failed()
    if not dry_run:
        with torch.no_grad():
            for key, value in to_copy.items():
                dest = target[key]
                if dest.is_meta:
                    raise WeightsError(f"{kind}: {key} is on the meta device; use dry_run=True to check only")
                dest.copy_(value.to(dtype=dest.dtype))
    log.info("%s", report.summary())
    return report


# ------------------------------------------------------------------------------------------------------
# π³


# π³ attribute -> GAGeo network attribute (research/gageo_official.md §3.6, §8.1).
PI3_KEY_MAP: KeyMap = (
    ("encoder.", "backbone.encoder."),
    ("decoder.", "backbone.decoder."),
    ("register_token", "backbone.register_token"),
    ("image_mean", "backbone.image_mean"),
    ("image_std", "backbone.image_std"),
    ("camera_decoder.", "camera_head.camera_decoder."),
    ("camera_head.", "camera_head.camera_head."),
)
PI3_DROPPED: tuple[KeyRule, ...] = (
    KeyRule(r"(point|conf)_decoder\..*", "π³ point / confidence decoders: GAGeo does not build them"),
    KeyRule(r"(point|conf)_head\..*", "π³ point / confidence heads: GAGeo does not build them"),
)
PI3_MAY_BE_ABSENT: tuple[KeyRule, ...] = (
    KeyRule(r"backbone\.image_(mean|std)", "ImageNet constants; some π³ files omit them"),
)
_PI3_BACKBONE_SCOPE = (r"backbone\.encoder\..*", r"backbone\.decoder\..*", r"backbone\.register_token",
                       r"backbone\.image_(mean|std)")
_PI3_CAMERA_SCOPE = (r"camera_head\.camera_decoder\..*", r"camera_head\.camera_head\..*")


def load_pi3_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    camera_head: bool = True,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Initialise a ``pi3``-backbone GAGeo network from π³'s ``model.safetensors`` (or a ``.pt``).

    Fills ``backbone.{encoder,decoder,register_token,image_mean,image_std}`` and, with ``camera_head``
    (official ``load_camera_head_weights``), ``camera_head.{camera_decoder,camera_head}``. Everything else
    in the network (task tokens, projections, prompt encoder, GAGeo heads) is outside this load's scope.
    """
    state, source = _read_source(path, allow_pickle)
    key_map = list(PI3_KEY_MAP)
    dropped = list(PI3_DROPPED)
    scope = list(_PI3_BACKBONE_SCOPE)
    if camera_head:
        scope += _PI3_CAMERA_SCOPE
    else:
        key_map = [(s, d) for s, d in key_map if not s.startswith("camera_")]
        dropped.append(KeyRule(r"camera_(decoder|head)\..*", "π³ camera head not requested"))
    return load_mapped_state_dict(
        model, state, key_map=key_map, scope=scope, dropped=dropped, may_be_absent=PI3_MAY_BE_ABSENT,
        extra_allow_missing=extra_allow_missing, extra_allow_unexpected=extra_allow_unexpected,
        strict=strict, dry_run=dry_run, source=source, kind="pi3",
    )


# ------------------------------------------------------------------------------------------------------
# VGGT and WorldMirror

# VGGT aggregator -> GAGeo ``vggt`` backbone (names of gageo.models.backbones.vggt).
VGGT_KEY_MAP: KeyMap = (
    ("aggregator.patch_embed.mask_token", None),
    ("aggregator.patch_embed.", "backbone.encoder."),
    ("aggregator.frame_blocks.", "backbone.frame_blocks."),
    ("aggregator.global_blocks.", "backbone.global_blocks."),
    ("aggregator.camera_token", "backbone.camera_token"),
    ("aggregator.register_token", "backbone.register_token"),
)
VGGT_DROPPED: tuple[KeyRule, ...] = (
    KeyRule(r"aggregator\.patch_embed\.mask_token", "DINOv2 mask token: only used for masked pre-training"),
    KeyRule(r"camera_head\..*", "VGGT camera head (camera-token trunk): GAGeo uses the π³-style camera head"),
    KeyRule(r"(point|depth)_head\..*", "VGGT DPT point / depth heads: GAGeo does not build them"),
    KeyRule(r"track_head\..*", "VGGT track head: GAGeo does not build it"),
)
_AGGREGATOR_SCOPE = (r"backbone\.encoder\..*", r"backbone\.frame_blocks\..*", r"backbone\.global_blocks\..*",
                     r"backbone\.camera_token", r"backbone\.register_token")
# image_mean / image_std are out of scope: VGGT and WorldMirror keep these constants out of their files.

# WorldMirror visual_geometry_transformer -> GAGeo ``worldmirror`` backbone.
WORLDMIRROR_KEY_MAP: KeyMap = (
    ("visual_geometry_transformer.patch_embed.mask_token", None),
    ("visual_geometry_transformer.patch_embed.", "backbone.encoder."),
    ("visual_geometry_transformer.frame_blocks.", "backbone.frame_blocks."),
    ("visual_geometry_transformer.global_blocks.", "backbone.global_blocks."),
    ("visual_geometry_transformer.cam_token", "backbone.camera_token"),
    ("visual_geometry_transformer.reg_token", "backbone.register_token"),
    ("visual_geometry_transformer.pose_embed.", "backbone.pose_embed."),
    ("visual_geometry_transformer.ray_embed.", "backbone.intrinsics_embed."),
    ("visual_geometry_transformer.depth_embed.proj.2.", "backbone.depth_embed."),
)
WORLDMIRROR_DROPPED: tuple[KeyRule, ...] = (
    KeyRule(r"visual_geometry_transformer\.patch_embed\.mask_token",
            "DINOv2 mask token: only used for masked pre-training"),
    KeyRule(r"cam_head\..*", "WorldMirror camera head: GAGeo uses the π³-style camera head"),
    KeyRule(r"(pts|depth|norm|gs)_head\..*", "WorldMirror DPT heads: GAGeo does not build them"),
    KeyRule(r"gs_renderer\..*", "WorldMirror Gaussian-splat renderer: GAGeo does not build it"),
)
_WORLDMIRROR_PRIOR_SCOPE = (r"backbone\.pose_embed\..*", r"backbone\.intrinsics_embed\..*",
                            r"backbone\.depth_embed\..*")


def load_vggt_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Initialise a ``vggt``-backbone GAGeo network from VGGT-1B's ``model.pt`` / ``model.safetensors``.

    Fills the encoder (VGGT's DINOv2 ``patch_embed``), the 24 frame and 24 global blocks and the
    first-frame / other-frame camera and register tokens. VGGT's heads are dropped (``VGGT_DROPPED``).
    """
    state, source = _read_source(path, allow_pickle, unwrap_model=True)
    return load_mapped_state_dict(
        model, state, key_map=VGGT_KEY_MAP, scope=_AGGREGATOR_SCOPE, dropped=VGGT_DROPPED,
        extra_allow_missing=extra_allow_missing,
        extra_allow_unexpected=extra_allow_unexpected, strict=strict, dry_run=dry_run,
        source=source, kind="vggt",
    )


def load_worldmirror_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Initialise a ``worldmirror``-backbone GAGeo network from HunyuanWorld-Mirror's ``model.safetensors``.

    Like ``load_vggt_weights`` plus the pose / intrinsics / depth prior embedders (``pose_embed``,
    ``ray_embed`` -> ``intrinsics_embed``, ``depth_embed.proj.2`` -> ``depth_embed``) when the network
    has them (``priors=True``); a network built without priors drops them explicitly.
    """
    state, source = _read_source(path, allow_pickle)
    model_keys = model.state_dict().keys()
    has_priors = any(k.startswith("backbone.pose_embed.") for k in model_keys)
    dropped = list(WORLDMIRROR_DROPPED)
    key_map = list(WORLDMIRROR_KEY_MAP)
    scope = list(_AGGREGATOR_SCOPE)
    if has_priors:
        scope += _WORLDMIRROR_PRIOR_SCOPE
    else:
        key_map = [(s, d) for s, d in key_map if not s.startswith(
            ("visual_geometry_transformer.pose_embed", "visual_geometry_transformer.ray_embed",
             "visual_geometry_transformer.depth_embed"))]
        dropped.append(KeyRule(r"visual_geometry_transformer\.(pose|ray|depth)_embed\..*",
                               "prior embedders: the network was built without priors"))
    return load_mapped_state_dict(
        model, state, key_map=key_map, scope=scope, dropped=dropped,
        extra_allow_missing=extra_allow_missing,
        extra_allow_unexpected=extra_allow_unexpected, strict=strict, dry_run=dry_run,
        source=source, kind="worldmirror",
    )


# ------------------------------------------------------------------------------------------------------
# SAM2.1 prompt encoder

SAM2_KEY_MAP: KeyMap = (("sam_prompt_encoder.", "prompt_encoder."),)
SAM2_DROPPED: tuple[KeyRule, ...] = (
    KeyRule(r"(?!sam_prompt_encoder\.).*", "SAM2 image encoder / memory / mask decoder: not part of GAGeo"),
)
# The SAM2 part of GAGeo's prompt encoder; sparse_proj / dense_proj are GAGeo's own (stay as initialised).
_SAM2_SCOPE = (r"prompt_encoder\.(pe_layer|point_embeddings|not_a_point_embed|mask_downscaling|no_mask_embed)\..*",)


def load_sam2_prompt_encoder_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Load the 17 SAM2.1 prompt-encoder tensors (``sam2.1_hiera_*.pt``, weights under ``model``)."""
    state, source = _read_source(path, allow_pickle, unwrap_model=True)
    return load_mapped_state_dict(
        model, state, key_map=SAM2_KEY_MAP, scope=_SAM2_SCOPE, dropped=SAM2_DROPPED,
        extra_allow_missing=extra_allow_missing, extra_allow_unexpected=extra_allow_unexpected,
        strict=strict, dry_run=dry_run, source=source, kind="sam2",
    )


# ------------------------------------------------------------------------------------------------------
# the official GAGeo checkpoint

# Official directory resolution order (research/gageo_official.md §8.2).
GAGEO_CHECKPOINT_NAMES = (
    "pytorch_model/mp_rank_00_model_states.pt",
    "mp_rank_00_model_states.pt",
    "pytorch_model.bin",
    "model.safetensors",
)
GAGEO_STATE_KEYS = ("module", "model", "state_dict", "model_state_dict")
_ALIAS_RE = re.compile(r"(.*?)backbone\.masked_blocks\.(\d+)\.(block|masked_attn\.base_attn)\.(.+)")
_LEGACY_RENAMES = ((".output_hypernetworks_mlps.0.", ".output_hypernetwork_mlp."),)


def resolve_gageo_checkpoint(path: str | Path) -> Path:
    """A file is used as is; a directory is searched in the official order."""
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir():
        for name in GAGEO_CHECKPOINT_NAMES:
            if (path / name).is_file():
                return path / name
        raise WeightsError(f"{path}: no GAGeo checkpoint inside (looked for {', '.join(GAGEO_CHECKPOINT_NAMES)})")
    raise WeightsError(f"GAGeo checkpoint not found: {path}")


def _same_tensor(a: Tensor, b: Tensor) -> bool:
    """Equal values; a shared view of the same storage (how torch.save keeps the aliases) is equal at once."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.device.type != "meta" and a.data_ptr() == b.data_ptr() and a.stride() == b.stride():
        return True
    return bool(torch.equal(a, b))


def read_gageo_checkpoint(
    path: WeightsSource, *, allow_pickle: bool = False, check_aliases: bool = True
) -> tuple[dict[str, Tensor], list[str]]:
    """Read an official GAGeo checkpoint into the canonical state dict (fp32, no aliases).

    Returns ``(state, notes)``. Steps: resolve the path; take the first of ``module`` / ``model`` /
    ``state_dict`` / ``model_state_dict`` that is a dict (or the root when all its values are tensors);
    strip a ``module.`` prefix; check every ``backbone.masked_blocks.*`` alias equals its
    ``backbone.decoder.*`` tensor (raise otherwise) and drop it; rename the legacy mask-head key; cast
    bf16 / fp16 tensors to fp32.
    """
    if isinstance(path, Mapping):  # an already-read checkpoint (any of the layouts below)
        file, raw = "<state dict>", path
    else:
        file = resolve_gageo_checkpoint(path)
        raw = read_weights_file(file, allow_pickle=allow_pickle)
    notes = [f"file {file}"]
    if not isinstance(raw, Mapping):
        raise WeightsError(f"{file}: top level is {type(raw).__name__}, expected a dict")
    state: Mapping[str, Any] | None = None
    for name in GAGEO_STATE_KEYS:
        if isinstance(raw.get(name), Mapping):
            state, where = raw[name], f"['{name}']"
            notes.append(f"weights under '{name}'")
            break
    if state is None:
        if raw and all(isinstance(v, Tensor) for v in raw.values()):
            state, where = raw, ""
        else:
            raise WeightsError(
                f"{file}: no weights found (none of {GAGEO_STATE_KEYS} is a dict, and the root is not a "
                f"dict of tensors; top-level keys: {list(raw)[:10]})"
            )
    state = dict(_tensor_dict(state, file, where))  # a copy: the caller's dict is never modified
    if state and next(iter(state)).startswith("module."):
        state = {k.removeprefix("module."): v for k, v in state.items()}
        notes.append("stripped 'module.' prefix")

    aliases = {k: v for k, v in state.items() if _ALIAS_RE.fullmatch(k)}
    if aliases:
        restored = 0
        for key, value in aliases.items():
            pre, idx, kind, rest = _ALIAS_RE.fullmatch(key).groups()
            canonical = f"{pre}backbone.decoder.{idx}.{rest if kind == 'block' else 'attn.' + rest}"
            if canonical not in state:
                state[canonical] = value  # the alias is the only copy: keep its value under the real name
                restored += 1
            elif check_aliases and not _same_tensor(state[canonical], value):
                raise WeightsError(f"{file}: alias {key} differs from {canonical}; the checkpoint is inconsistent")
            del state[key]
        notes.append(
            f"dropped {len(aliases)} backbone.masked_blocks.* alias keys"
            + (" (checked equal to backbone.decoder.*)" if check_aliases else "")
            + (f"; {restored} decoder tensors taken from their alias" if restored else "")
        )

    renamed = 0
    for old, new in _LEGACY_RENAMES:
        for key in [k for k in state if old in k]:
            state[key.replace(old, new)] = state.pop(key)
            renamed += 1
    if renamed:
        notes.append(f"renamed {renamed} legacy mask-head keys (output_hypernetworks_mlps.0 -> output_hypernetwork_mlp)")

    casts: dict[torch.dtype, int] = {}
    for key, value in state.items():
        if value.is_floating_point() and value.dtype != torch.float32:
            casts[value.dtype] = casts.get(value.dtype, 0) + 1
            state[key] = value.float()
    for dtype, n in casts.items():
        notes.append(f"cast {n} tensors {dtype} -> float32")
    return state, notes


def load_gageo_checkpoint(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    key_map: KeyMap | None = None,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Load an official GAGeo checkpoint (or one written by ``convert_gageo_checkpoint``) into the whole
    network, strictly: every network key must be provided and every file key used.

    ``key_map`` renames official keys to the network's where they differ (None: the network mirrors the
    official names, as ``gageo.models.GAGeo`` does). The real DeepSpeed file holds non-tensor bookkeeping
    and may need ``allow_pickle=True``.
    """
    state, notes = read_gageo_checkpoint(path, allow_pickle=allow_pickle)
    return load_mapped_state_dict(
        model, state, key_map=key_map, scope=None, extra_allow_missing=extra_allow_missing,
        extra_allow_unexpected=extra_allow_unexpected, strict=strict, dry_run=dry_run, source=notes[0].removeprefix("file "),
        kind="gageo", notes=notes,
    )


# ------------------------------------------------------------------------------------------------------
# the image encoder alone (DINOv2 ViT with registers)

# Where the DINOv2 weights sit in the files this loader accepts: a bare DINOv2 checkpoint
# (``dinov2_vit*_reg4_pretrain.pth``), or the encoder part of a π³ / GAGeo / VGGT / WorldMirror file.
ENCODER_PREFIXES = ("", "encoder.", "backbone.encoder.", "aggregator.patch_embed.",
                    "visual_geometry_transformer.patch_embed.")
_CHUNKED_BLOCK_RE = re.compile(r"blocks\.\d+\.(\d+)\.(.+)")


def load_encoder_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Fill ``backbone.encoder.*`` (DINOv2 ViT-reg) from a DINOv2 checkpoint or from the encoder part of a
    π³ / GAGeo / VGGT / WorldMirror file (prefix detected from ``ENCODER_PREFIXES``). DINOv2's
    ``mask_token`` and every non-encoder key of the file are dropped explicitly; chunked DINOv2 block names
    (``blocks.{chunk}.{i}.*``) are read as ``blocks.{i}.*``.
    """
    state, source = _read_source(path, allow_pickle, unwrap_model=True)
    prefix = next((p for p in ENCODER_PREFIXES if f"{p}patch_embed.proj.weight" in state), None)
    if prefix is None:
        raise WeightsError(f"{source}: no DINOv2 encoder found (no '<prefix>patch_embed.proj.weight' for any "
                           f"prefix in {ENCODER_PREFIXES})")
    notes = [f"encoder found under prefix {prefix!r}"] if prefix else []
    renamed = {}
    for key, value in state.items():
        m = _CHUNKED_BLOCK_RE.fullmatch(key[len(prefix):]) if key.startswith(prefix) else None
        renamed[f"{prefix}blocks.{m.group(1)}.{m.group(2)}" if m else key] = value
    if len(renamed) != len(state) or any(k not in state for k in renamed):
        notes.append("read chunked DINOv2 block names blocks.{chunk}.{i}.* as blocks.{i}.*")
    dropped = [KeyRule(re.escape(prefix) + r"mask_token", "DINOv2 mask token: only used for masked pre-training")]
    if prefix:
        dropped.append(KeyRule(f"(?!{re.escape(prefix)}).*", "not part of the image encoder"))
    return load_mapped_state_dict(
        model, renamed, key_map=((prefix + "mask_token", None), (prefix, "backbone.encoder.")),
        scope=(r"backbone\.encoder\..*",), dropped=dropped, extra_allow_missing=extra_allow_missing,
        extra_allow_unexpected=extra_allow_unexpected, strict=strict, dry_run=dry_run, source=source,
        kind="encoder", notes=notes,
    )


# ------------------------------------------------------------------------------------------------------
# one entry point for configs

_BACKBONE_LOADERS = {"pi3": "load_pi3_weights", "vggt": "load_vggt_weights", "worldmirror": "load_worldmirror_weights"}


def load_backbone_weights(
    model: nn.Module,
    path: WeightsSource,
    *,
    allow_pickle: bool = False,
    load_camera_head: bool = True,
    strict: bool = True,
    dry_run: bool = False,
) -> LoadReport:
    """The official weights of the network's backbone variant (``model.backbone_name``): π³ (with the camera
    head when ``load_camera_head``), VGGT or WorldMirror; see the loader of each."""
    name = getattr(model, "backbone_name", "pi3")
    if name not in _BACKBONE_LOADERS:
        raise WeightsError(f"no official-weights loader for backbone {name!r} (known: {sorted(_BACKBONE_LOADERS)})")
    loader = globals()[_BACKBONE_LOADERS[name]]
    kwargs = {"camera_head": load_camera_head} if name == "pi3" else {}
    return loader(model, path, allow_pickle=allow_pickle, strict=strict, dry_run=dry_run, **kwargs)


def load_pretrained(
    model: nn.Module,
    *,
    encoder_weights: WeightsSource | None = None,
    backbone_weights: WeightsSource | None = None,
    sam2_weights: WeightsSource | None = None,
    checkpoint: WeightsSource | None = None,
    load_camera_head: bool = True,
    allow_pickle: bool = False,
) -> list[LoadReport]:
    """Initialise ``model`` (a ``gageo.models.GAGeo``) from local files, in this order, each strictly:

    * ``encoder_weights``: a DINOv2 checkpoint (or any file holding the encoder) -> ``backbone.encoder``;
    * ``backbone_weights``: the official file of the network's backbone variant (``model.backbone_name``:
      π³ ``model.safetensors``, VGGT ``model.pt`` / ``model.safetensors``, WorldMirror ``model.safetensors``);
      ``load_camera_head`` also fills the camera head from π³ (official ``load_camera_head_weights``);
    * ``sam2_weights``: ``sam2.1_hiera_*.pt`` -> the SAM2 part of the prompt encoder;
    * ``checkpoint``: a whole GAGeo checkpoint (official or converted); it overwrites everything.

    Returns the reports of the loads that ran (none when every path is None).
    """
    reports = []
    if encoder_weights is not None:
        reports.append(load_encoder_weights(model, encoder_weights, allow_pickle=allow_pickle))
    if backbone_weights is not None:
        reports.append(load_backbone_weights(model, backbone_weights, allow_pickle=allow_pickle,
                                             load_camera_head=load_camera_head))
    if sam2_weights is not None:
        reports.append(load_sam2_prompt_encoder_weights(model, sam2_weights, allow_pickle=allow_pickle))
    if checkpoint is not None:
        reports.append(load_gageo_checkpoint(model, checkpoint, allow_pickle=allow_pickle))
    return reports


# ------------------------------------------------------------------------------------------------------
# conversion to our format

CONVERTED_WEIGHTS_NAME = "model.safetensors"
CONVERTED_CONFIG_NAME = "gageo_config.json"


# The official train.py writes its run config to ``<output_dir>/config.yaml`` and its checkpoints to
# ``<output_dir>/<tag>/pytorch_model/mp_rank_00_model_states.pt``: the config is at most two folders above.
OFFICIAL_RUN_CONFIG_NAME = "config.yaml"
_RUN_CONFIG_LEVELS = 3


def find_official_run_config(path: str | Path) -> Path | None:
    """The official training run's ``config.yaml`` beside a checkpoint (its folder or up to two above,
    the official output layout), or None. ``path`` is a checkpoint file or a folder holding one."""
    path = Path(path)
    try:
        start = resolve_gageo_checkpoint(path).parent
    except WeightsError:
        start = path if path.is_dir() else path.parent
    for folder in [start, *start.parents][:_RUN_CONFIG_LEVELS]:
        if (folder / OFFICIAL_RUN_CONFIG_NAME).is_file():
            return folder / OFFICIAL_RUN_CONFIG_NAME
    return None


def task_token_split_from_config(config: Mapping[str, Any] | str | Path) -> tuple[int, int] | None:
    """``(num_object_tokens, num_position_tokens)`` named by a training config, or None if it names none.

    Accepts the official run config (``model.num_bbox_mask_queries`` / ``num_heatmap_queries`` /
    ``num_learnable_tokens``, read as the official ``train.py`` reads them: a missing
    ``num_bbox_mask_queries`` means 1, a null one the model's legacy rule ``max(num_learnable_tokens - Qh,
    1)``; a missing ``num_heatmap_queries`` means 1), gageo's resolved config (``model.net.num_object_tokens``
    / ``num_position_tokens``, as embedded under ``gageo_config`` in a gageo checkpoint) or either ``model``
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
    ``gageo.models.GAGeo`` constructor arguments that rebuild a network this state dict loads into strictly
    (``GAGeo(**settings["gageo_kwargs"])``).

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

    def shape(key: str) -> tuple[int, ...]:
        if key not in state:
            raise WeightsError(f"{where}: not a GAGeo state dict with a pi3 backbone: missing {key}")
        return tuple(state[key].shape)

    def indices(prefix: str) -> list[int]:
        return sorted({int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))})

    def heads_for(dim: int) -> int:
        return max(1, dim // 64) if dim % max(1, dim // 64) == 0 else 1

    patch_w = shape("backbone.encoder.patch_embed.proj.weight")
    encoder_dim, patch = patch_w[0], patch_w[-1]
    grid = math.isqrt(shape("backbone.encoder.pos_embed")[1] - 1)
    qkv, q_norm = shape("backbone.decoder.0.attn.qkv.weight"), shape("backbone.decoder.0.attn.q_norm.weight")
    embed_dim = qkv[1]
    n_task = shape("backbone.learnable_queries")[1]
    n_object, n_position, split_source = _task_token_split(
        n_task, num_object_tokens, num_position_tokens, run_config, where)
    camera_out = shape("camera_head.camera_decoder.linear_out.weight")
    camera_width = shape("camera_head.camera_decoder.projects.weight")[0]
    sam = "prompt_encoder.sparse_proj.0.weight" in state
    layers = indices("backbone.intermediate_projs.")
    kwargs: dict[str, Any] = {
        "backbone": "pi3",
        "image_size": patch * grid,
        "patch_size": patch,
        "encoder_dim": encoder_dim,
        "encoder_depth": len(indices("backbone.encoder.blocks.")),
        "encoder_heads": heads_for(encoder_dim),
        "pos_embed_grid": grid,
        "embed_dim": embed_dim,
        "depth": len(indices("backbone.decoder.")),
        "num_heads": embed_dim // q_norm[0],
        "head_dim": shape("bbox_head.bbox_embed.layers.0.weight")[0],
        "num_object_tokens": n_object,
        "num_position_tokens": n_position,
        "supervision_layers": layers,
        "deep_supervision": bool(layers),
        "camera_out_dim": camera_out[0],
        "camera_depth": len(indices("camera_head.camera_decoder.blocks.")),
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
    return {"format": "gageo-converted-v1", "backbone": "pi3", "gageo_kwargs": kwargs, "task_tokens": task_tokens,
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

    ``model_factory(settings)`` may build the target network (e.g. ``GAGeo(**settings["gageo_kwargs"])``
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
