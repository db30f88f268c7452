"""The official files a GAGeo network is partly initialised from, as data, and the one loader for them all.

Each source is a ``SourceSpec`` (the ``SOURCES`` table): the key map from the file's names to the network's,
the network keys the load covers (``scope``), the file keys dropped on purpose and the network keys the file
may lack (``KeyRule`` allow-lists, each with its reason), optional parts (π³'s camera head, WorldMirror's
prior embedders) and, for the encoder, where in the file the weights may sit. ``load_source_weights(net,
name, path)`` reads the file safely, applies its spec and loads through the checked load. Facts from
``research/backbones.md`` §5 and ``research/gageo_official.md`` §3.6, §8:

* π³ ``model.safetensors``: ``encoder.* / decoder.* / register_token / image_{mean,std}`` -> ``backbone.*``;
  ``camera_decoder.* / camera_head.*`` -> ``camera_head.{camera_decoder,camera_head}.*``; the point /
  confidence decoders and heads are dropped (GAGeo does not build them).
* VGGT ``model.pt`` / ``model.safetensors`` and WorldMirror ``model.safetensors``: the aggregator (DINOv2
  patch embed, frame / global blocks, camera / register tokens, WorldMirror's prior embedders) ->
  ``backbone.*`` of a ``vggt`` / ``worldmirror`` network; their own heads are dropped.
* SAM2.1 ``sam2.1_hiera_*.pt``: ``model['sam_prompt_encoder.*']`` -> ``prompt_encoder.*``.
* DINOv2 ``dinov2_vit*_reg4_pretrain.pth`` (or the encoder part of any file above) -> ``backbone.encoder.*``.

``load_pretrained`` runs the loads a config's ``model.weights.*`` names (the backbone file chosen by the
network's backbone variant), then a whole GAGeo checkpoint (``gageo.weights.official``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from gageo.weights.checked import KeyMap, KeyRule, LoadReport, load_mapped_state_dict
from gageo.weights.errors import WeightsError
from gageo.weights.official import load_gageo_checkpoint
from gageo.weights.reader import WeightsSource, read_tensors

__all__ = [
    "BACKBONE_FILE_MARKERS",
    "BACKBONE_SOURCES",
    "ENCODER_PREFIXES",
    "OptionalPart",
    "KeyRename",
    "PI3_KEY_MAP",
    "SAM2_KEY_MAP",
    "SOURCES",
    "SourceSpec",
    "VGGT_KEY_MAP",
    "WORLDMIRROR_KEY_MAP",
    "load_backbone_weights",
    "load_encoder_weights",
    "load_pi3_weights",
    "load_pretrained",
    "load_sam2_prompt_encoder_weights",
    "load_source_weights",
    "load_vggt_weights",
    "load_worldmirror_weights",
]


@dataclass(frozen=True)
class OptionalPart:
    """A part of a source file that a load may leave out: its key-map entries (``key_prefixes``), the
    network keys it fills (``scope``) and how its file keys are reported when it is left out (``dropped``).
    It is loaded when the network has a key starting with ``present_if``, or, without ``present_if``, when
    the caller's ``parts={name: bool}`` says so (default: loaded)."""

    name: str
    key_prefixes: tuple[str, ...]
    scope: tuple[str, ...]
    dropped: KeyRule
    present_if: str | None = None


@dataclass(frozen=True)
class KeyRename:
    """File keys (relative to the found prefix) that fully match ``pattern`` are read as ``replacement``
    (``re`` backreferences); ``note`` goes into the report when any key was renamed."""

    pattern: str
    replacement: str
    note: str


@dataclass(frozen=True)
class SourceSpec:
    """How one kind of official file maps onto a GAGeo network (see the module docstring).

    ``key_map`` / ``dropped`` / ``renames`` are relative to the prefix the weights sit under in the file:
    the first of ``prefixes`` under which ``marker`` is a key (without a ``marker``: the first prefix, "").
    Keys outside a non-empty found prefix are dropped for ``outside``. ``unwrap_model`` reads the tensors of a
    ``{'model': state_dict}`` file. ``backbone``: the network backbone variant the file initialises;
    ``markers``: first key segments that identify such a file; ``roles``: (role, key-map source prefix) of
    the network parts whose names other code asks the table for (``network_prefix``)."""

    name: str
    title: str
    key_map: KeyMap
    scope: tuple[str, ...]
    dropped: tuple[KeyRule, ...] = ()
    may_be_absent: tuple[KeyRule, ...] = ()
    parts: tuple[OptionalPart, ...] = ()
    unwrap_model: bool = False
    prefixes: tuple[str, ...] = ("",)
    marker: str | None = None
    outside: str | None = None
    renames: tuple[KeyRename, ...] = ()
    backbone: str | None = None
    markers: tuple[str, ...] = ()
    roles: tuple[tuple[str, str], ...] = ()

    def network_prefix(self, role: str) -> str:
        """The network prefix that the key-map entry of ``role`` writes to (e.g. π³ ``decoder`` ->
        ``backbone.decoder.``)."""
        destination = dict(self.key_map)[dict(self.roles)[role]]
        if destination is None:
            raise WeightsError(f"{self.name}: the key map drops the {role} part")
        return destination


_MASK_TOKEN = "DINOv2 mask token: only used for masked pre-training"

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
PI3 = SourceSpec(
    name="pi3", title="π³ model.safetensors", key_map=PI3_KEY_MAP, dropped=PI3_DROPPED,
    may_be_absent=PI3_MAY_BE_ABSENT,
    scope=(r"backbone\.encoder\..*", r"backbone\.decoder\..*", r"backbone\.register_token",
           r"backbone\.image_(mean|std)"),
    parts=(OptionalPart("camera_head", ("camera_",),
                        (r"camera_head\.camera_decoder\..*", r"camera_head\.camera_head\..*"),
                        KeyRule(r"camera_(decoder|head)\..*", "π³ camera head not requested")),),
    backbone="pi3", markers=("point_decoder", "camera_decoder"),
    roles=(("encoder", "encoder."), ("decoder", "decoder."), ("camera_decoder", "camera_decoder.")),
)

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
    KeyRule(r"aggregator\.patch_embed\.mask_token", _MASK_TOKEN),
    KeyRule(r"camera_head\..*", "VGGT camera head (camera-token trunk): GAGeo uses the π³-style camera head"),
    KeyRule(r"(point|depth)_head\..*", "VGGT DPT point / depth heads: GAGeo does not build them"),
    KeyRule(r"track_head\..*", "VGGT track head: GAGeo does not build it"),
)
# image_mean / image_std are out of scope: VGGT and WorldMirror keep these constants out of their files.
_AGGREGATOR_SCOPE = (r"backbone\.encoder\..*", r"backbone\.frame_blocks\..*", r"backbone\.global_blocks\..*",
                     r"backbone\.camera_token", r"backbone\.register_token")
VGGT = SourceSpec(name="vggt", title="VGGT model.pt / model.safetensors", key_map=VGGT_KEY_MAP,
                  scope=_AGGREGATOR_SCOPE, dropped=VGGT_DROPPED, unwrap_model=True, backbone="vggt",
                  markers=("aggregator",))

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
    KeyRule(r"visual_geometry_transformer\.patch_embed\.mask_token", _MASK_TOKEN),
    KeyRule(r"cam_head\..*", "WorldMirror camera head: GAGeo uses the π³-style camera head"),
    KeyRule(r"(pts|depth|norm|gs)_head\..*", "WorldMirror DPT heads: GAGeo does not build them"),
    KeyRule(r"gs_renderer\..*", "WorldMirror Gaussian-splat renderer: GAGeo does not build it"),
)
# the pose / intrinsics / depth prior embedders: loaded into a network built with priors, else dropped
_WORLDMIRROR_PRIORS = OptionalPart(
    "priors", ("visual_geometry_transformer.pose_embed", "visual_geometry_transformer.ray_embed",
               "visual_geometry_transformer.depth_embed"),
    (r"backbone\.pose_embed\..*", r"backbone\.intrinsics_embed\..*", r"backbone\.depth_embed\..*"),
    KeyRule(r"visual_geometry_transformer\.(pose|ray|depth)_embed\..*",
            "prior embedders: the network was built without priors"),
    present_if="backbone.pose_embed.",
)
WORLDMIRROR = SourceSpec(name="worldmirror", title="WorldMirror model.safetensors", key_map=WORLDMIRROR_KEY_MAP,
                         scope=_AGGREGATOR_SCOPE, dropped=WORLDMIRROR_DROPPED, parts=(_WORLDMIRROR_PRIORS,),
                         backbone="worldmirror", markers=("visual_geometry_transformer",))

# SAM2.1: the prompt encoder only. sparse_proj / dense_proj are GAGeo's own (stay as initialised).
SAM2_KEY_MAP: KeyMap = (("sam_prompt_encoder.", "prompt_encoder."),)
SAM2_DROPPED: tuple[KeyRule, ...] = (
    KeyRule(r"(?!sam_prompt_encoder\.).*", "SAM2 image encoder / memory / mask decoder: not part of GAGeo"),
)
SAM2 = SourceSpec(
    name="sam2", title="SAM2.1 checkpoint", key_map=SAM2_KEY_MAP, dropped=SAM2_DROPPED, unwrap_model=True,
    scope=(r"prompt_encoder\.(pe_layer|point_embeddings|not_a_point_embed|mask_downscaling|no_mask_embed)\..*",),
)

# Where the DINOv2 weights sit in the files the encoder load accepts: a bare DINOv2 checkpoint
# (``dinov2_vit*_reg4_pretrain.pth``), or the encoder part of a π³ / GAGeo / VGGT / WorldMirror file.
ENCODER_PREFIXES = ("", "encoder.", "backbone.encoder.", "aggregator.patch_embed.",
                    "visual_geometry_transformer.patch_embed.")
ENCODER = SourceSpec(
    name="encoder", title="DINOv2 encoder", key_map=(("mask_token", None), ("", "backbone.encoder.")),
    scope=(r"backbone\.encoder\..*",), dropped=(KeyRule(r"mask_token", _MASK_TOKEN),), unwrap_model=True,
    prefixes=ENCODER_PREFIXES, marker="patch_embed.proj.weight", outside="not part of the image encoder",
    renames=(KeyRename(r"blocks\.\d+\.(\d+)\.(.+)", r"blocks.\1.\2",
                       "read chunked DINOv2 block names blocks.{chunk}.{i}.* as blocks.{i}.*"),),
)

SOURCES: dict[str, SourceSpec] = {spec.name: spec for spec in (PI3, VGGT, WORLDMIRROR, SAM2, ENCODER)}
BACKBONE_SOURCES: dict[str, SourceSpec] = {spec.backbone: spec for spec in SOURCES.values() if spec.backbone}
# first key segment -> backbone variant of an official backbone file (checked against the manifests)
BACKBONE_FILE_MARKERS: dict[str, str] = {m: spec.backbone for spec in (WORLDMIRROR, VGGT, PI3) for m in spec.markers}


def _prefix_of(spec: SourceSpec, state: Mapping[str, Tensor], where: str) -> str:
    if spec.marker is None:
        return spec.prefixes[0]
    prefix = next((p for p in spec.prefixes if f"{p}{spec.marker}" in state), None)
    if prefix is None:
        raise WeightsError(f"{where}: no {spec.title} found (no '<prefix>{spec.marker}' for any "
                           f"prefix in {spec.prefixes})")
    return prefix


def _renamed(spec: SourceSpec, state: dict[str, Tensor], prefix: str, notes: list[str]) -> dict[str, Tensor]:
    for rule in spec.renames:
        pattern, renamed = re.compile(rule.pattern), {}
        for key, value in state.items():
            m = pattern.fullmatch(key[len(prefix):]) if key.startswith(prefix) else None
            renamed[prefix + m.expand(rule.replacement) if m else key] = value
        if len(renamed) != len(state) or any(k not in state for k in renamed):
            notes.append(rule.note)
        state = renamed
    return state


def load_source_weights(
    model: nn.Module,
    source: str,
    path: WeightsSource,
    *,
    parts: Mapping[str, bool] | None = None,
    allow_pickle: bool = False,
    strict: bool = True,
    dry_run: bool = False,
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
) -> LoadReport:
    """Initialise the part of ``model`` that the official file ``path`` of kind ``source`` (a key of
    ``SOURCES``) covers; ``path`` may be a local file or a state dict already in memory (meta tensors work
    with ``dry_run=True``, which checks without copying). ``parts`` switches optional parts (π³:
    ``{"camera_head": False}``). The load is strict unless ``strict=False``; see ``load_mapped_state_dict``."""
    if source not in SOURCES:
        raise WeightsError(f"unknown weights source {source!r} (known: {sorted(SOURCES)})")
    spec = SOURCES[source]
    switches = {p.name for p in spec.parts if p.present_if is None}
    unknown = sorted(set(parts or {}) - switches)
    if unknown:
        raise WeightsError(f"{source}: no optional part(s) {unknown} (known: {sorted(switches)})")
    state, where = read_tensors(path, allow_pickle=allow_pickle, unwrap_model=spec.unwrap_model)
    prefix = _prefix_of(spec, state, where)
    notes = [f"{spec.name} found under prefix {prefix!r}"] if prefix else []
    state = _renamed(spec, state, prefix, notes)
    key_map = [(prefix + s, d) for s, d in spec.key_map]
    scope = list(spec.scope)
    dropped = [KeyRule(re.escape(prefix) + r.pattern, r.reason) for r in spec.dropped]
    if prefix and spec.outside:
        dropped.append(KeyRule(f"(?!{re.escape(prefix)}).*", spec.outside))
    for part in spec.parts:
        if part.present_if is not None:
            wanted = any(k.startswith(part.present_if) for k in model.state_dict())
        else:
            wanted = bool((parts or {}).get(part.name, True))
        if wanted:
            scope += part.scope
        else:
            key_map = [(s, d) for s, d in key_map if not s.startswith(tuple(prefix + p for p in part.key_prefixes))]
            dropped.append(part.dropped)
    return load_mapped_state_dict(
        model, state, key_map=key_map, scope=scope, dropped=dropped, may_be_absent=spec.may_be_absent,
        extra_allow_missing=extra_allow_missing, extra_allow_unexpected=extra_allow_unexpected,
        strict=strict, dry_run=dry_run, source=where, kind=spec.name, notes=notes,
    )


def load_pi3_weights(model: nn.Module, path: WeightsSource, *, camera_head: bool = True, **options: Any) -> LoadReport:
    """π³'s ``model.safetensors`` -> ``backbone.*`` and, with ``camera_head`` (official
    ``load_camera_head_weights``), ``camera_head.*``; options as ``load_source_weights``."""
    return load_source_weights(model, "pi3", path, parts={"camera_head": camera_head}, **options)


def load_vggt_weights(model: nn.Module, path: WeightsSource, **options: Any) -> LoadReport:
    """VGGT-1B's ``model.pt`` / ``model.safetensors`` -> the ``vggt`` backbone (its heads are dropped)."""
    return load_source_weights(model, "vggt", path, **options)


def load_worldmirror_weights(model: nn.Module, path: WeightsSource, **options: Any) -> LoadReport:
    """HunyuanWorld-Mirror's ``model.safetensors`` -> the ``worldmirror`` backbone, with the prior embedders
    when the network has them (``priors=True``); a network built without priors drops them explicitly."""
    return load_source_weights(model, "worldmirror", path, **options)


def load_sam2_prompt_encoder_weights(model: nn.Module, path: WeightsSource, **options: Any) -> LoadReport:
    """The 17 SAM2.1 prompt-encoder tensors (``sam2.1_hiera_*.pt``, weights under ``model``)."""
    return load_source_weights(model, "sam2", path, **options)


def load_encoder_weights(model: nn.Module, path: WeightsSource, **options: Any) -> LoadReport:
    """``backbone.encoder.*`` from a DINOv2 checkpoint or the encoder part of a π³ / GAGeo / VGGT /
    WorldMirror file (prefix found from ``ENCODER_PREFIXES``; chunked block names read as plain ones)."""
    return load_source_weights(model, "encoder", path, **options)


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
    head when ``load_camera_head``), VGGT or WorldMirror; see ``SOURCES``."""
    name = getattr(model, "backbone_name", "pi3")
    if name not in BACKBONE_SOURCES:
        raise WeightsError(f"no official-weights loader for backbone {name!r} (known: {sorted(BACKBONE_SOURCES)})")
    spec = BACKBONE_SOURCES[name]
    parts = {p.name: load_camera_head for p in spec.parts if p.name == "camera_head"}
    return load_source_weights(model, spec.name, path, parts=parts, allow_pickle=allow_pickle, strict=strict,
                               dry_run=dry_run)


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
        reports.append(load_source_weights(model, "encoder", encoder_weights, allow_pickle=allow_pickle))
    if backbone_weights is not None:
        reports.append(load_backbone_weights(model, backbone_weights, allow_pickle=allow_pickle,
                                             load_camera_head=load_camera_head))
    if sam2_weights is not None:
        reports.append(load_source_weights(model, "sam2", sam2_weights, allow_pickle=allow_pickle))
    if checkpoint is not None:
        reports.append(load_gageo_checkpoint(model, checkpoint, allow_pickle=allow_pickle))
    return reports
