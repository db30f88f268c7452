"""Building the Lightning module from a config: the composed ``model`` node, or the one a checkpoint stores.

``build_lit_module(cfg.model)`` instantiates the ``model`` node as it stands and loads the official weight
files it names; ``load_model(ckpt)`` rebuilds a trained module from the config embedded in a checkpoint (for
notebooks, and ``GAGeoLitModule.load_from_checkpoint``); ``merge_checkpoint_config`` gives an evaluation the
checkpoint's model node and the data settings the model was trained for. A stored config is checked
(``gageo.stored_config``) before anything is built from it. This module sits below ``lit_module`` (it builds the
module by its config target, never by importing it), so the module's own ``load_from_checkpoint`` can call it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from gageo.config import register_resolvers, upgrade_data_config, upgrade_model_config
from gageo.engine.jobs import job_overrides
from gageo.engine.validation import WEIGHT_OPTIONS
from gageo.stored_config import check_stored_config
from gageo.utils.logging import get_logger
from gageo.weights import load_pretrained, load_torch_file, resolve_checkpoint

log = get_logger(__name__)

__all__ = ["build_lit_module", "load_configured_weights", "load_model", "merge_checkpoint_config"]


def build_lit_module(model_cfg: DictConfig) -> pl.LightningModule:
    """Instantiate the ``model`` node as it stands (GAGeoLitModule with its network, criterion and metrics
    factory; every key but ``weights``), then load the official weights it names into the network."""
    register_resolvers()
    node = OmegaConf.to_container(model_cfg, resolve=True)
    weights = node.pop("weights", None)
    module = hydra.utils.instantiate(node, _convert_="partial")
    load_configured_weights(module.net, weights)
    return module


def _plain(node: Any) -> dict:
    if node is None:
        return {}
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)


WEIGHT_FILE_KEYS = {"encoder": "encoder_weights", "backbone": "backbone_weights", "sam2": "sam2_weights",
                    "gageo": "checkpoint"}


def load_configured_weights(net: torch.nn.Module, weights: Mapping[str, Any] | None) -> None:
    """Load the official weight files named in ``model.weights`` (local paths; nothing is downloaded)
    with ``gageo.weights.load_pretrained``: encoder, backbone variant, SAM2 prompt encoder, then a
    whole GAGeo checkpoint; each load is strict and reports missing / unexpected keys."""
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(WEIGHT_FILE_KEYS) - set(WEIGHT_OPTIONS))
    if unknown:  # a misspelled key would otherwise load nothing without a word
        raise KeyError(f"model.weights: unknown key(s) {unknown}; known: {sorted(WEIGHT_FILE_KEYS)} + "
                       f"{', '.join(WEIGHT_OPTIONS)}")
    files = {WEIGHT_FILE_KEYS[k]: v for k, v in weights.items() if k in WEIGHT_FILE_KEYS and v}
    if not files:
        return
    options = {k: bool(weights[k]) for k in ("allow_pickle", "load_camera_head") if k in weights}
    for report in load_pretrained(net, **files, **options):
        log.info(str(report))


def merge_checkpoint_config(cfg: DictConfig, checkpoint: Mapping[str, Any], ckpt_path: Path) -> DictConfig:
    """Take the ``model`` node (and, unless overridden, the data settings the model depends on) from the
    config embedded in the checkpoint; the eval config keeps trainer / logger / paths / test data. A ``data=``
    group on the command line wins over the stored data node (all but the model's image size)."""
    embedded = checkpoint.get("gageo_config")
    if embedded is None:
        raise KeyError(f"{ckpt_path}: no embedded 'gageo_config' (not written by gageo's train job?); "
                       "pass use_checkpoint_config=false and the model groups instead")
    check_stored_config(embedded, f"checkpoint {ckpt_path} (gageo_config)")  # before anything is built from it
    embedded = OmegaConf.create({**embedded, "model": upgrade_model_config(dict(embedded["model"])),
                                 **({"data": upgrade_data_config(dict(embedded["data"]))} if "data" in embedded else {})})
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.model = embedded.model
        explicit = _explicit_data_overrides(cfg)
        if _explicit_data_group() is not None and "data" in embedded:
            # `data=<group>` on the command line: the user names the data, so the group as composed (with
            # its data.* overrides) replaces the stored data node, SynthCity settings and root included;
            # only the resolution stays the model's unless data.image_size is given too
            if "image_size" in embedded.data and "image_size" not in explicit:
                cfg.data.image_size = embedded.data.image_size
        elif cfg.get("inherit_data_from_checkpoint", True) and "data" in embedded:
            # evaluation must see the data the model was trained for (image size, dataset root), but
            # test-time keys given in the eval config (e.g. a zero-shot set) replace the embedded ones.
            merged = embedded.data.copy()
            for key, value in explicit.items():
                OmegaConf.update(merged, key, value, merge=False, force_add=True)
            cfg.data = merged
    return cfg


def _explicit_data_group() -> str | None:
    """The option of the ``data`` group given on the command line (``data=cmaloc``), else None."""
    for override in job_overrides():
        key, sep, value = override.lstrip("+~").partition("=")
        if sep and key.strip() == "data":
            return value
    return None


def _explicit_data_overrides(cfg: DictConfig) -> dict[str, Any]:
    """Data keys (dotted) set on the command line (``data.*``) or by an eval experiment
    (``eval_data_overrides``), resolved against the eval config."""
    keys: dict[str, Any] = {}
    extra = cfg.get("eval_data_overrides")
    if extra is not None:
        keys.update(OmegaConf.to_container(extra, resolve=True))
    for override in job_overrides():
        name = override.lstrip("+~").split("=", 1)[0]
        if name.startswith("data."):
            value = OmegaConf.select(cfg, name)
            keys[name[len("data."):]] = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    return keys


def load_model(ckpt_path: str | Path, map_location: str | torch.device = "cpu",
               allow_pickle: bool = False) -> pl.LightningModule:
    """Rebuild a trained GAGeoLitModule from a checkpoint's embedded config (for notebooks / scripts).

    The file (or a run folder's best checkpoint) is read with ``weights_only=True`` unless ``allow_pickle``
    (trusted files only)."""
    checkpoint = load_torch_file(resolve_checkpoint(ckpt_path), allow_pickle=allow_pickle, map_location=map_location)
    embedded = checkpoint.get("gageo_config")
    if embedded is None:
        raise KeyError(f"{ckpt_path}: no embedded 'gageo_config'")
    check_stored_config(embedded, f"checkpoint {ckpt_path} (gageo_config)")
    cfg = OmegaConf.create({**embedded, "model": upgrade_model_config(dict(embedded["model"]))})
    with open_dict(cfg):
        cfg.model.weights = None
    model = build_lit_module(cfg.model)
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    model.run_config = embedded
    return model.eval()
