"""Rebuild a GAGeo network for inference from whatever checkpoint the user has: ``load_network``.

The one way a trained network is rebuilt from a file (predict, the demo, export, ``gageo.pretrained`` and
notebooks go through it). It sits above the network and the weight readers it combines (the model never
imports its loader). Three kinds are recognised, in this order:

* a **Lightning checkpoint** written by ``gageo.engine`` (``*.ckpt``): the network is instantiated from the
  resolved run config embedded under ``gageo_config`` (``model.net``: today's parts and ``settings``, or an
  earlier gageo's flat ``build_gageo`` node) and its ``net.*`` weights are loaded strictly; with overrides,
  today's node is rebuilt with ``build_gageo`` from its ``settings`` and the overrides (the stored parts
  hold resolved values, so a changed setting would not reach them);
* a **converted official checkpoint** or a gageo folder (``gageo_config.json`` + ``model.safetensors``,
  written by ``python -m gageo.models.convert`` / ``save_pretrained``): ``build_gageo(**gageo_kwargs)`` from
  the JSON, weights through ``gageo.weights.official.load_gageo_checkpoint``;
* an **official GAGeo checkpoint** (``mp_rank_00_model_states.pt``, ``pytorch_model.bin``,
  ``model.safetensors`` or a folder holding one): the settings are read off the weights
  (``infer_gageo_settings``), then loaded the same way. The weights do not tell how the task tokens split
  into object / position tokens: ``net_overrides`` ``num_object_tokens`` / ``num_position_tokens`` give it,
  else the official run's ``config.yaml`` beside the checkpoint; a checkpoint with 2 task tokens (the
  released one) can only be 1 + 1, any other count without either is refused with what to pass.

``inference_only`` (what predict, search and the demo ask for) builds the network without its
deep-supervision parts (``supervision_layers=[]``: the per-layer heads and projections that only a training
forward runs, ``gageo.models.gageo.DEEP_SUPERVISION_KEYS``) and leaves their weights unread: 8 % fewer
parameters at large, the same outputs. ``net_overrides`` (flat ``build_gageo`` settings, e.g. ``image_size``) win over what the
checkpoint says; weights that then do not fit raise inference's ``CheckpointMismatchError`` (a
``gageo.inference.PredictError``: bad user input) listing the offending keys; every file is read through
``gageo.weights.reader``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from gageo.inference.config_file import read_converted_config
from gageo.inference.errors import CheckpointMismatchError
from gageo.models.build import build_gageo
from gageo.models.gageo import DEEP_SUPERVISION_KEYS
from gageo.models.presets import upgrade_settings
from gageo.stored_config import StoredConfigError, check_stored_config
from gageo.weights.conversion import CONVERTED_CONFIG_NAME, infer_gageo_settings
from gageo.weights.errors import CheckpointFileError, WeightsError
from gageo.weights.official import find_official_run_config, load_gageo_checkpoint, read_gageo_checkpoint
from gageo.weights.reader import load_torch_file, resolve_checkpoint

__all__ = ["INFERENCE_ONLY_SETTINGS", "LoadedNetwork", "check_state_fits", "load_network", "resolve_device"]

# the build_gageo settings of an inference-only network (benchmarks build theirs the same way)
INFERENCE_ONLY_SETTINGS = {"supervision_layers": []}


def _mismatch(message: str) -> Exception:
    return CheckpointMismatchError(message)


@dataclass
class LoadedNetwork:
    """A network ready for inference (eval mode, on its device) and where it came from."""

    net: nn.Module
    kind: str  # "lightning" | "converted" | "official"
    source: Path
    image_size: int
    settings: dict[str, Any] = field(default_factory=dict)


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``auto`` (or None) picks CUDA when available, else the CPU; anything else is passed to torch."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def check_state_fits(net: nn.Module, state: Mapping[str, torch.Tensor], source: str, described_by: str,
                     max_keys: int = 8) -> None:
    """Raise ``CheckpointMismatchError`` unless ``state`` has exactly the network's keys and shapes."""
    own = net.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [(k, tuple(state[k].shape), tuple(own[k].shape)) for k in sorted(set(own) & set(state))
              if tuple(state[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or shapes):
        return

    def listing(items: list) -> str:
        more = f" ... (+{len(items) - max_keys} more)" if len(items) > max_keys else ""
        return ", ".join(str(i) for i in items[:max_keys]) + more

    parts = []
    if missing:
        parts.append(f"{len(missing)} network keys missing from the checkpoint: {listing(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} checkpoint keys the network does not have: {listing(unexpected)}")
    if shapes:
        parts.append(f"{len(shapes)} shape mismatches (key, checkpoint, network): {listing(shapes)}")
    raise _mismatch(
        f"checkpoint {source} does not match the network described by {described_by}:\n  " + "\n  ".join(parts)
    )


def _without_deep_supervision(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state`` less the deep-supervision weights, which an inference-only network does not have."""
    return {k: v for k, v in state.items() if not k.startswith(DEEP_SUPERVISION_KEYS)}


def _torch_load(path: Path, allow_pickle: bool) -> Any:
    try:
        return load_torch_file(path, allow_pickle=allow_pickle)
    except CheckpointFileError as err:
        raise _mismatch(str(err)) from err


def _load_lightning(path: Path, checkpoint: Mapping[str, Any], overrides: Mapping[str, Any],
                    inference_only: bool = False) -> LoadedNetwork:
    import hydra
    from omegaconf import OmegaConf

    if inference_only:  # as _load_official does: the settings of the network built, the weights it reads
        overrides = {**overrides, **INFERENCE_ONLY_SETTINGS}
    embedded = checkpoint.get("gageo_config")
    if not isinstance(embedded, Mapping) or "model" not in embedded or "net" not in embedded["model"]:
        raise _mismatch(
            f"checkpoint {path} has a Lightning 'state_dict' but no embedded 'gageo_config.model.net' "
            "(not written by gageo's train job?); convert it or pass an official GAGeo checkpoint"
        )
    from gageo.config import upgrade_net_settings
    from gageo.stored_config import StoredConfigError

    try:  # the whole stored config, before any of it becomes an OmegaConf node or an object
        check_stored_config(embedded, f"checkpoint {path} (gageo_config)")
    except StoredConfigError as err:
        raise _mismatch(str(err)) from err
    net_cfg = OmegaConf.create(upgrade_net_settings(dict(embedded["model"]["net"])))
    if "settings" in net_cfg and overrides:  # today's node: its record, with the overrides, rebuilds it
        net_cfg = OmegaConf.create({**OmegaConf.to_container(net_cfg.settings), **overrides})
        net = build_gageo(**OmegaConf.to_container(net_cfg))
    else:
        for key, value in overrides.items():
            OmegaConf.update(net_cfg, key, value, force_add=True)
        net = hydra.utils.instantiate(net_cfg, _convert_="partial")
    state = {k.removeprefix("net."): v for k, v in checkpoint["state_dict"].items() if k.startswith("net.")}
    if not state:
        raise _mismatch(f"checkpoint {path}: 'state_dict' has no 'net.*' keys")
    described = "its embedded config (model.net)" + (f" with overrides {dict(overrides)}" if overrides else "")
    if inference_only:
        state = _without_deep_supervision(state)
    check_state_fits(net, state, str(path), described)
    net.load_state_dict(state, strict=True)
    # the flat settings the network records (an earlier flat node: the node itself)
    settings = getattr(net, "settings", None) or OmegaConf.to_container(net_cfg, resolve=True)
    return LoadedNetwork(net, "lightning", path, int(net.image_size), settings)


def _load_official(path: Path, overrides: Mapping[str, Any], allow_pickle: bool,
                   already_read: Mapping[str, Any] | None = None, inference_only: bool = False) -> LoadedNetwork:

    config_file = (path if path.is_dir() else path.parent) / CONVERTED_CONFIG_NAME
    try:
        state, notes = read_gageo_checkpoint(path if already_read is None else already_read,
                                             allow_pickle=allow_pickle)
    except WeightsError as err:
        raise _mismatch(f"cannot read {path} as a GAGeo checkpoint: {err}") from err
    if config_file.is_file():
        try:  # names the file and the key; a foreign _target_ is refused as in any stored config
            kind, settings = "converted", read_converted_config(config_file)
        except StoredConfigError as err:
            raise _mismatch(str(err)) from err
        described = str(config_file)
    else:
        kind, described = "official", "the settings inferred from its weights"
        # the task-token split is not in the weights: the overrides, else the official run's config.yaml
        split = {k: overrides[k] for k in ("num_object_tokens", "num_position_tokens") if k in overrides}
        run_config = None if split else find_official_run_config(path)
        if run_config is not None:
            described += f" and {run_config}"
        try:
            file = path if already_read is not None else notes[0].removeprefix("file ")  # the resolved file
            settings = infer_gageo_settings(state, **split, run_config=run_config, source=file)
        except WeightsError as err:
            raise _mismatch(str(err)) from err
    kwargs = upgrade_settings(dict(settings.get("gageo_kwargs") or {}))
    if not kwargs:
        raise _mismatch(f"{described}: no 'gageo_kwargs' (network settings)")
    kwargs.update(overrides)
    if overrides:
        described += f" with overrides {dict(overrides)}"
    if inference_only:  # after the settings were read off the full weights (they name the supervised layers)
        kwargs.update(INFERENCE_ONLY_SETTINGS)
        state = _without_deep_supervision(state)
    net = build_gageo(**kwargs)
    check_state_fits(net, state, str(path), described)
    try:
        load_gageo_checkpoint(net, state).raise_if_failed()
    except WeightsError as err:
        raise _mismatch(f"checkpoint {path} does not load into the network ({described}): {err}") from err
    return LoadedNetwork(net, kind, path, int(net.image_size), kwargs)


def load_network(ckpt_path: str | Path, net_overrides: Mapping[str, Any] | None = None, *,
                 device: str | torch.device | None = "cpu", allow_pickle: bool = False,
                 inference_only: bool = False) -> LoadedNetwork:
    """Build the network a checkpoint describes, load its weights strictly, move it to ``device``, eval mode.

    ``inference_only``: without the deep-supervision parts (module docstring); every other weight is still
    loaded strictly. Such a network is for inference: its ``aux_outputs`` are empty, so do not train it.

    ``ckpt_path`` may also be a gageo run folder: its best checkpoint (else ``last.ckpt``) is used.

    ``allow_pickle`` permits full unpickling of files that ``weights_only=True`` refuses (trusted files only).
    """
    path = Path(str(ckpt_path)).expanduser()
    if not path.exists():
        raise _mismatch(f"ckpt_path: no checkpoint file or folder at {path}")
    path = resolve_checkpoint(path)
    overrides = dict(net_overrides or {})
    loaded: LoadedNetwork | None = None
    checkpoint = None
    if path.is_file() and path.suffix != ".safetensors":
        checkpoint = _torch_load(path, allow_pickle)  # read once; reused below for official files
        if isinstance(checkpoint, Mapping) and "state_dict" in checkpoint and (
            "gageo_config" in checkpoint or "pytorch-lightning_version" in checkpoint
        ):
            loaded = _load_lightning(path, checkpoint, overrides, inference_only)
    if loaded is None:
        loaded = _load_official(path, overrides, allow_pickle,
                                checkpoint if isinstance(checkpoint, Mapping) else None, inference_only)
    loaded.net.to(resolve_device(device)).eval()
    return loaded
