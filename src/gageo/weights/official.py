"""The official GAGeo checkpoint: find it, read it into the canonical state dict, load it whole.

The official release is a DeepSpeed ``mp_rank_00_model_states.pt`` (or a directory resolved in the official
order, research/gageo_official.md §8.2; a folder converted by ``gageo.weights.conversion`` resolves too).
``read_gageo_checkpoint`` takes the weights from under ``module`` / ``model`` / ``state_dict`` /
``model_state_dict``, strips a ``module.`` prefix, checks every ``backbone.masked_blocks.*`` alias equal to
its ``backbone.decoder.*`` tensor and drops it, renames the legacy mask-head key and casts bf16 / fp16 to
fp32; ``load_gageo_checkpoint`` then loads that strictly into the whole network through the checked load.
``find_official_run_config`` finds the official run's ``config.yaml`` beside a checkpoint.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from gageo.weights.checked import KeyMap, KeyRule, LoadReport, load_mapped_state_dict
from gageo.weights.errors import WeightsError
from gageo.weights.reader import WeightsSource, read_weights_file, tensor_dict

__all__ = [
    "GAGEO_CHECKPOINT_NAMES",
    "GAGEO_STATE_KEYS",
    "OFFICIAL_RUN_CONFIG_NAME",
    "find_official_run_config",
    "load_gageo_checkpoint",
    "read_gageo_checkpoint",
    "resolve_gageo_checkpoint",
]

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
    state = dict(tensor_dict(state, file, where))  # a copy: the caller's dict is never modified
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
