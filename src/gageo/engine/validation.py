"""Start-up checks of a composed run config, before anything is built or any data is generated.

Each problem raises ``ConfigError`` naming the offending key and the value, e.g. an image size that is not a positive whole number or
not a multiple of the patch size, deep-supervision layers outside the backbone depth, zero task tokens,
a training / evaluation prompt type the data cannot provide, a weight file that does not exist, bf16
precision on a CPU without bf16 support, or a GPU accelerator on a machine without CUDA.
"""

from __future__ import annotations

import inspect
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from gageo.constants import PROMPT_TYPES
from gageo.utils.precision import cpu_supports_bf16

PATCH_SIZE = 14  # DINOv2 encoder patch (every preset)


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key."""


def _select(cfg: DictConfig, key: str, default=None):
    value = OmegaConf.select(cfg, key, default=default, throw_on_missing=False)
    return default if value is None else value


def _backbone_pair_layers(size: str, depth_override, backbone: str = "pi3") -> int | None:
    """Number of (frame, global) pair-layers of the backbone of a size preset (depth / 2)."""
    depth = depth_override
    if depth is None:
        try:
            from gageo.models.presets import preset_kwargs
        except ImportError:
            return None
        try:
            depth = preset_kwargs(size, backbone)["depth"]
        except (ValueError, KeyError):
            raise ConfigError(f"model.net.size={size!r} is not a known size preset") from None
    return int(depth) // 2


def validate_config(cfg: DictConfig, stage: str = "fit") -> None:
    """Raise ``ConfigError`` on the first configuration problem found (see the module docstring)."""
    net = _select(cfg, "model.net", {})
    patch = int(_select(cfg, "model.net.patch_size", PATCH_SIZE))
    # data.image_size first: model.net.image_size usually interpolates it, and the user set that one
    for key in ("data.image_size", "model.net.image_size"):
        _check_image_size(key, _select(cfg, key), patch)
    image_size = _select(cfg, "model.net.image_size", _select(cfg, "data.image_size"))
    data_size = _select(cfg, "data.image_size")
    if data_size is not None and image_size is not None and int(data_size) != int(image_size):
        raise ConfigError(f"model.net.image_size={image_size} differs from data.image_size={data_size}")

    tokens = net.get("num_object_tokens", 1) if net else 1
    if tokens is None or int(tokens) < 1:
        raise ConfigError(f"model.net.num_object_tokens={tokens}: at least one object task token is needed")

    layers = list(net.get("supervision_layers", []) or []) if net else []
    if layers:
        pairs = _backbone_pair_layers(str(net.get("size", "tiny")), net.get("depth"), str(net.get("backbone", "pi3")))
        if pairs is not None:
            bad = [layer for layer in layers if not 0 <= int(layer) < pairs]
            if bad:
                raise ConfigError(
                    f"model.net.supervision_layers={layers}: layer(s) {bad} outside the backbone's "
                    f"{pairs} pair-layers (valid: 0..{pairs - 1}) for size {net.get('size')!r}")
        if len(set(layers)) != len(layers) or sorted(layers) != [int(v) for v in layers]:
            raise ConfigError(f"model.net.supervision_layers={layers} must be strictly increasing")

    for key in ("data.fixed_prompt_type", "model.val_prompt"):
        value = _select(cfg, key)
        if value is not None and value not in PROMPT_TYPES:
            raise ConfigError(f"{key}={value!r} is not a prompt type; expected one of {PROMPT_TYPES}")
    for value in _select(cfg, "model.test_prompts", []) or []:
        if value not in PROMPT_TYPES:
            raise ConfigError(f"model.test_prompts contains {value!r}; expected a subset of {PROMPT_TYPES}")
    weights = _select(cfg, "model.weights", {}) or {}
    for key, path in weights.items():
        if key in ("allow_pickle", "load_camera_head"):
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
        raise ConfigError(f"trainer.precision={precision} on a CPU without native bf16 support; "
                          "use trainer.precision=32-true")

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
