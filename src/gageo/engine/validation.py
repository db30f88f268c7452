"""Start-up checks of a composed run config, before anything is built or any data is generated.

Each problem raises ``ConfigError`` naming the offending key and the value, e.g. an image size that is not a positive whole number or
not a multiple of the patch size, deep-supervision layers outside the backbone depth, zero task tokens,
a training / evaluation prompt type the data cannot provide, a weight file that does not exist, bf16
precision on a CPU without bf16 support (unless ``GAGEO_EMULATE_BF16=1``), or a GPU accelerator on a
machine without CUDA.

``check_training_weights`` is the one check a training run cannot switch off with ``validate_config=false``:
a frozen encoder (the paper's recipe) without its pretrained weights would train around random features
that never learn, so it refuses to start unless ``model.weights.allow_random_encoders=true``.
"""

from __future__ import annotations

import inspect
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from gageo.constants import PROMPT_TYPES
from gageo.utils.logging import get_logger
from gageo.utils.precision import EMULATE_BF16_ENV, bf16_emulation_requested, cpu_supports_bf16

log = get_logger(__name__)

PATCH_SIZE = 14  # DINOv2 encoder patch (every preset)
# model.weights keys that are options, not files
WEIGHT_OPTIONS = ("allow_pickle", "load_camera_head", "allow_random_encoders")
# the official file of each backbone variant (gageo.weights.sources); each also carries the DINOv2 encoder
BACKBONE_FILES = {"pi3": "π³ model.safetensors", "vggt": "VGGT model.pt or model.safetensors",
                  "worldmirror": "WorldMirror model.safetensors"}


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key."""


def _select(cfg: DictConfig, key: str, default=None):
    value = OmegaConf.select(cfg, key, default=default, throw_on_missing=False)
    return default if value is None else value


def net_settings(cfg: DictConfig) -> tuple[dict, str]:
    """(the network's flat settings, the config key they sit under): ``model.net.settings`` of today's
    node (the parts read them from there), or ``model.net`` itself in the earlier flat ``build_gageo`` form
    that a checkpoint's config may hold. Every setting is given in today's node; a flat node leaves the
    preset's to ``gageo.models.presets``."""
    net = _select(cfg, "model.net", {}) or {}
    if isinstance(net, DictConfig) and "settings" in net:
        settings = _select(cfg, "model.net.settings", {}) or {}
        return dict(settings.items()) if isinstance(settings, DictConfig) else dict(settings), "model.net.settings"
    return (dict(net.items()) if isinstance(net, DictConfig) else dict(net)), "model.net"


def _preset_value(settings: dict, name: str, where: str):
    """A setting a flat node may leave to its size preset (None where the preset is unknown)."""
    if settings.get(name) is not None:
        return settings[name]
    size, backbone = str(settings.get("size", "tiny")), str(settings.get("backbone", "pi3"))
    from gageo.models.presets import DEFAULTS, preset_kwargs

    try:
        return {**DEFAULTS, **preset_kwargs(size, backbone)}.get(name)
    except ValueError:
        raise ConfigError(f"{where}.size={size!r} is not a known size preset") from None


def validate_config(cfg: DictConfig, stage: str = "fit") -> None:
    """Raise ``ConfigError`` on the first configuration problem found (see the module docstring)."""
    net, where = net_settings(cfg)
    patch = int(net.get("patch_size") or PATCH_SIZE)
    # data.image_size first: the network's image_size usually interpolates it, and the user set that one
    _check_image_size("data.image_size", _select(cfg, "data.image_size"), patch)
    _check_image_size(f"{where}.image_size", net.get("image_size"), patch)
    image_size = net.get("image_size", _select(cfg, "data.image_size"))
    data_size = _select(cfg, "data.image_size")
    if data_size is not None and image_size is not None and int(data_size) != int(image_size):
        raise ConfigError(f"{where}.image_size={image_size} differs from data.image_size={data_size}")

    tokens = net.get("num_object_tokens", 1)
    if tokens is None or int(tokens) < 1:
        raise ConfigError(f"{where}.num_object_tokens={tokens}: at least one object task token is needed")

    layers = list(net.get("supervision_layers", []) or [])
    if layers:
        pairs = int(_preset_value(net, "depth", where)) // 2
        bad = [layer for layer in layers if not 0 <= int(layer) < pairs]
        if bad:
            raise ConfigError(
                f"{where}.supervision_layers={layers}: layer(s) {bad} outside the backbone's "
                f"{pairs} pair-layers (valid: 0..{pairs - 1}) for size {net.get('size')!r}")
        if len(set(layers)) != len(layers) or sorted(layers) != [int(v) for v in layers]:
            raise ConfigError(f"{where}.supervision_layers={layers} must be strictly increasing")
    if where == "model.net.settings":
        _check_net_keys(cfg)

    for key in ("data.fixed_prompt_type", "model.val_prompt"):
        value = _select(cfg, key)
        if value is not None and value not in PROMPT_TYPES:
            raise ConfigError(f"{key}={value!r} is not a prompt type; expected one of {PROMPT_TYPES}")
    for value in _select(cfg, "model.test_prompts", []) or []:
        if value not in PROMPT_TYPES:
            raise ConfigError(f"model.test_prompts contains {value!r}; expected a subset of {PROMPT_TYPES}")
    weights = _select(cfg, "model.weights", {}) or {}
    for key, path in weights.items():
        if key in WEIGHT_OPTIONS:
            continue
        if path and not Path(str(path)).exists():
            raise ConfigError(f"model.weights.{key}={path}: file not found (weights are never downloaded; "
                              "give a local path or null)")

    precision = str(_select(cfg, "trainer.precision", "32-true"))
    accelerator = str(_select(cfg, "trainer.accelerator", "cpu"))
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"trainer.accelerator={accelerator} but no CUDA device is available "
                          "(use trainer=cpu, or trainer=ddp for CPU processes)")
    if on_cpu and "bf16" in precision and not cpu_supports_bf16():
        if not bf16_emulation_requested():
            raise ConfigError(f"trainer.precision={precision} on a CPU without native bf16 support; "
                              f"use trainer.precision=32-true (or {EMULATE_BF16_ENV}=1 to emulate bf16: slow, "
                              "for rehearsing a bf16 recipe)")
        log.warning(f"trainer.precision={precision} on a CPU without native bf16: emulated in software "
                    f"({EMULATE_BF16_ENV}=1), the same autocast several times slower than fp32")

    _check_constructor_keys(cfg, "data")

    batch = _select(cfg, "data.batch_size")
    if batch is not None and int(batch) < 1:
        raise ConfigError(f"data.batch_size={batch} must be at least 1")
    accum = _select(cfg, "trainer.accumulate_grad_batches", 1)
    if int(accum) < 1:
        raise ConfigError(f"trainer.accumulate_grad_batches={accum} must be at least 1")


def _check_image_size(key: str, value, patch: int) -> None:
    """An image side must be a whole, positive multiple of the encoder patch: ``int()`` would truncate
    112.5 and a negative or zero side passes the modulo test, so both are refused by name here."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key}={value!r} must be a whole number of pixels, a positive multiple of the "
                          f"encoder patch size {patch} (e.g. {8 * patch} or {16 * patch})")
    if value < patch:
        raise ConfigError(f"{key}={value} must be a positive multiple of the encoder patch size {patch} "
                          f"(at least {patch}; e.g. {8 * patch} or {16 * patch})")
    if value % patch != 0:
        raise ConfigError(f"{key}={value} is not a multiple of the encoder patch size {patch} "
                          f"(e.g. use {value // patch * patch} or {(value // patch + 1) * patch})")


def _check_constructor_keys(cfg: DictConfig, node: str) -> None:
    """Every key of ``cfg.<node>`` must be an argument of its ``_target_`` (names the unknown key)."""
    section = _select(cfg, node)
    if not isinstance(section, DictConfig) or "_target_" not in section:
        return
    try:
        from hydra.utils import get_object

        target = get_object(section._target_)
    except Exception as err:  # noqa: BLE001 - report any import problem as a config error
        raise ConfigError(f"{node}._target_={section._target_}: cannot be imported ({err})") from None
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    unknown = [k for k in section if not str(k).startswith("_") and k not in params]
    if unknown:
        raise ConfigError(f"{node}.{unknown[0]}: not an argument of {section._target_} "
                          f"(unknown keys {unknown}; accepted: {sorted(k for k in params if k != 'self')})")


def _check_net_keys(cfg: DictConfig) -> None:
    """``model.net`` holds the network's parts, its two forward flags and ``settings``; a flat setting given
    where it stood before the network was assembled from parts (``+model.net.image_size=...``) is refused,
    naming where it is now (``model.net.settings.image_size``), and so is any other key GAGeo does not take."""
    from gageo.models.presets import SETTINGS

    net = _select(cfg, "model.net")
    moved = [k for k in net if k in SETTINGS and k not in ("backbone", "official_prompt_rope",
                                                          "official_contrastive_eval_update")]
    if moved:
        raise ConfigError(f"model.net.{moved[0]}: the network's settings are under model.net.settings now "
                          f"(set model.net.settings.{moved[0]}=...; the parts read it from there)")
    _check_constructor_keys(cfg, "model.net")


def frozen_parts_without_weights(cfg: DictConfig) -> list[str]:
    """The pretrained weights a training run of ``cfg`` lacks, one line each naming the config key to set.

    The rule: a network whose encoder is frozen (``model.net.settings.freeze_encoder``; the sizes small / base /
    large freeze it, tiny trains its own, and ``scale=paper`` freezes it at every size) must start from the
    DINOv2 encoder (``model.weights.encoder``, or the backbone file, which carries it), from the SAM2.1 prompt
    encoder when that is frozen too (``model.net.settings.freeze_prompt_encoder``, default: as the encoder) and, at
    ``size=large`` (the one width the official backbone files have), from the backbone file. A whole GAGeo
    checkpoint (``model.weights.gageo``) or a checkpoint to resume from (``ckpt_path``) supplies them all."""
    net, where = net_settings(cfg)
    weights = _select(cfg, "model.weights", {}) or {}
    if weights.get("gageo") or _select(cfg, "ckpt_path"):
        return []
    size, backbone = str(net.get("size", "tiny")), str(net.get("backbone", "pi3"))
    try:
        frozen = bool(_preset_value(net, "freeze_encoder", where))
    except ConfigError:
        frozen = True
    if not frozen:
        return []
    prompt_frozen = net.get("freeze_prompt_encoder")
    prompt_frozen = frozen if prompt_frozen is None else bool(prompt_frozen)
    backbone_file = BACKBONE_FILES.get(backbone, f"the {backbone} backbone file")
    missing = []
    if not (weights.get("encoder") or weights.get("backbone")):
        missing.append(f"DINOv2 image encoder (frozen): model.weights.backbone=<{backbone_file}> (it carries the "
                       "encoder) or model.weights.encoder=<a DINOv2 checkpoint>")
    if size == "large" and not weights.get("backbone"):
        missing.append(f"{backbone} backbone (fine-tuned from it): model.weights.backbone=<{backbone_file}>")
    if prompt_frozen and not weights.get("sam2"):
        missing.append("SAM2.1 prompt encoder (frozen): model.weights.sam2=<sam2.1_hiera_large.pt>")
    return missing


def check_training_weights(cfg: DictConfig) -> None:
    """Refuse to train a frozen encoder from random weights (``frozen_parts_without_weights``): ``ConfigError``
    naming each missing weight and its config key, before anything is built or written. With
    ``model.weights.allow_random_encoders=true`` the run goes on, with a WARNING that its numbers mean
    nothing (the CPU rehearsals of the paper recipe use it)."""
    missing = frozen_parts_without_weights(cfg)
    if not missing:
        return
    if _select(cfg, "model.weights.allow_random_encoders", False):
        log.warning("model.weights.allow_random_encoders=true: training with RANDOM weights in place of the "
                    f"pretrained {'; '.join(m.split(':')[0] for m in missing)}. A frozen random encoder never "
                    "learns: the numbers of this run mean nothing (a rehearsal of the recipe, not a result).")
        return
    lines = "".join(f"\n  - {m}" for m in missing)
    raise ConfigError(
        "a frozen encoder trains only from its pretrained weights, and these are not set (local paths; "
        f"nothing is downloaded):{lines}\nor give model.weights.gageo=<official mp_rank_00_model_states.pt or a "
        "converted GAGeo checkpoint> for the whole network. To train from random weights anyway (a rehearsal; "
        "the numbers mean nothing): model.weights.allow_random_encoders=true")
