"""The one safe way gageo reads a weights or checkpoint file (torch file, safetensors, DeepSpeed shard folder).

Unpickling runs code stored in the file, so every torch read passes ``weights_only=True`` to ``torch.load``
explicitly, whatever ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` says (torch lets that variable override only
calls that leave ``weights_only`` unset). A file that safe loading refuses is rejected with
``UnsafeCheckpointError`` naming the file and the one opt-in, ``allow_pickle=true``; an unreadable or
truncated file raises ``CheckpointReadError`` naming the file and, for a run's checkpoint, the other
checkpoints beside it. DeepSpeed reads its own shard files with full unpickling, so a DeepSpeed checkpoint
folder is first read here file by file (with DeepSpeed's few plain state classes allow-listed) before
DeepSpeed is let at it. ``resolve_checkpoint`` turns a gageo run folder into its best (else last) checkpoint.
``read_weights_file`` reads a ``.safetensors`` file (tensors only) or a torch file; ``read_tensors`` turns a
path or an in-memory state dict into a checked dict of tensors for the loaders. Nothing is downloaded.
"""

from __future__ import annotations

import importlib
import logging
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gageo.weights.errors import CheckpointReadError, UnsafeCheckpointError, WeightsError

__all__ = [
    "ALLOW_PICKLE_OPT_IN",
    "WeightsSource",
    "is_deepspeed_checkpoint",
    "load_torch_file",
    "read_tensors",
    "read_weights_file",
    "resolve_checkpoint",
    "tensor_dict",
    "verify_checkpoint",
]

log = logging.getLogger(__name__)

ALLOW_PICKLE_OPT_IN = "allow_pickle=true (Python: allow_pickle=True)"
# what a loader takes: a local path, or a state dict already in memory
WeightsSource = str | Path | Mapping[str, Tensor]


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    # torch's refusal starts with advice to pass weights_only=False; the useful part is the unpickler's line
    for line in text.splitlines():
        if "WeightsUnpickler error" in line or "GLOBAL" in line:
            return line.strip()
    return text.splitlines()[0] if text else type(err).__name__


def _neighbours(path: Path) -> str:
    """The other checkpoints in the same folder (newest first), for an error about a broken one."""
    folder = path.parent
    if not folder.is_dir():
        return ""
    others = sorted((p for p in folder.iterdir() if p != path and (p.suffix == ".ckpt")),
                    key=lambda p: p.stat().st_mtime, reverse=True)
    if not others:
        return " No other checkpoint is in that folder."
    return " Other checkpoints in that folder (newest first): " + ", ".join(str(p) for p in others[:5]) + "."


def _safe_globals() -> list[Any]:
    """Plain state classes DeepSpeed's own shard files hold (``torch.serialization.get_unsafe_globals_in_checkpoint``
    on a ZeRO-2 bf16 folder: the loss scaler, the ZeRO stage enum, a parameter fragment's address tuple)."""
    allowed: list[Any] = []
    try:
        from deepspeed.runtime.fp16.loss_scaler import DynamicLossScaler, LossScaler

        allowed += [LossScaler, DynamicLossScaler]
    except Exception:  # noqa: BLE001 - DeepSpeed absent or changed: nothing extra is allowed
        pass
    for module, name in (("deepspeed.runtime.zero.config", "ZeroStageEnum"),
                         ("deepspeed.utils.tensor_fragment", "fragment_address")):
        try:
            allowed.append(getattr(importlib.import_module(module), name))
        except Exception:  # noqa: BLE001 - absent in this DeepSpeed version: not allowed then
            pass
    return allowed


def load_torch_file(path: str | Path, *, allow_pickle: bool = False, map_location: Any = "cpu",
                    mmap: bool = False, extra_safe_globals: list[Any] | None = None) -> Any:
    """Read a torch file with ``weights_only=True``; only ``allow_pickle`` unpickles a refused file fully.

    Raises ``UnsafeCheckpointError`` (refused, names the opt-in) or ``CheckpointReadError`` (missing,
    truncated, not a torch file)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointReadError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise CheckpointReadError(f"{path}: the file is empty (0 bytes).{_neighbours(path)}")
    allowed = list(extra_safe_globals or [])
    mmap = mmap and zipfile.is_zipfile(path)  # torch maps only its zip format; a legacy file is read whole
    try:
        with torch.serialization.safe_globals(allowed):
            return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # noqa: BLE001 - garbage bytes raise almost anything (IndexError, KeyError, ...)
        # refused = the pickle names a Python global (a class or function) that safe loading does not allow;
        # anything else (an unknown opcode, a truncated stream, a broken zip) is a damaged or foreign file
        refused = isinstance(err, pickle.UnpicklingError) and "GLOBAL" in str(err)
        if not refused:
            raise CheckpointReadError(
                f"{path}: not a readable torch file, truncated or corrupt ({type(err).__name__}: "
                f"{_first_line(err)}).{_neighbours(path)}"
            ) from err
        if not allow_pickle:
            raise UnsafeCheckpointError(
                f"{path}: refused, the file holds Python objects beyond tensors and plain values "
                f"({_first_line(err)}); reading it would run code stored in the file. If you trust the file, "
                f"pass {ALLOW_PICKLE_OPT_IN}."
            ) from err
    log.warning("%s: unpickling fully (weights_only=False) because allow_pickle is set", path)
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # noqa: BLE001 - anything the pickle raises is a read failure of this file
        raise CheckpointReadError(f"{path}: could not be unpickled ({type(err).__name__}: {_first_line(err)})") from err


def is_deepspeed_checkpoint(path: str | Path) -> bool:
    """A DeepSpeed checkpoint folder as Lightning writes it (``latest`` tag file + a shard folder)."""
    path = Path(path)
    return path.is_dir() and (path / "latest").is_file()


def verify_checkpoint(path: str | Path, *, allow_pickle: bool = False) -> None:
    """Read a checkpoint (a file, or every ``*.pt`` shard of a DeepSpeed folder) safely, to refuse it with a
    gageo error before Lightning or DeepSpeed reads it their own way. Nothing is kept in memory."""
    path = Path(path)
    if is_deepspeed_checkpoint(path):
        tag = (path / "latest").read_text().strip()
        shards = sorted((path / tag).glob("*.pt")) if (path / tag).is_dir() else []
        if not shards:
            raise CheckpointReadError(f"{path}: DeepSpeed checkpoint folder without shard files under {path / tag}")
        for shard in shards:
            load_torch_file(shard, allow_pickle=allow_pickle, mmap=not allow_pickle,
                            extra_safe_globals=_safe_globals())
        return
    if path.is_dir():
        raise CheckpointReadError(f"{path}: a folder, but neither a gageo run folder nor a DeepSpeed checkpoint")
    load_torch_file(path, allow_pickle=allow_pickle, mmap=not allow_pickle)


def resolve_checkpoint(path: str | Path) -> Path:
    """A gageo run folder (``<run>/checkpoints/``) stands for its best checkpoint, else ``last.ckpt``;
    anything else is returned as given."""
    path = Path(path).expanduser()
    folder = path / "checkpoints"
    if not path.is_dir() or not folder.is_dir():
        return path
    best = sorted(p for p in folder.glob("*.ckpt") if p.name != "last.ckpt")
    if best:
        return best[-1]
    if (folder / "last.ckpt").exists():
        return folder / "last.ckpt"
    return path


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
            raise CheckpointReadError(f"{path}: not a readable safetensors file ({err})") from err
    try:
        return load_torch_file(path, allow_pickle=allow_pickle)
    except UnsafeCheckpointError as err:
        raise UnsafeCheckpointError(f"{err} Or convert it once with `python -m gageo.models.convert SRC DST "
                                    "--allow-pickle` and use DST.") from err


def safetensors_keys(path: str | Path) -> list[str]:
    """The tensor names of a ``.safetensors`` file (its header only); a truncated or foreign file raises
    ``CheckpointReadError`` naming it instead of safetensors' own ``SafetensorError``."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), "pt") as handle:
            return list(handle.keys())
    except Exception as err:  # noqa: BLE001 - SafetensorError, OSError, ...: a read failure of this file
        raise CheckpointReadError(f"{path}: not a readable safetensors file ({_first_line(err)}); it may be "
                                  "truncated (an interrupted download or copy)") from err


def tensor_dict(obj: Any, path: str | Path, where: str = "") -> dict[str, Tensor]:
    """``obj`` as a plain dict of tensors, or a ``WeightsError`` naming ``path`` (and ``where`` inside it)."""
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}{where}: expected a dict of tensors, got {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise WeightsError(f"{path}{where}: entries that are not tensors: {bad[:5]}")
    return dict(obj)


def read_tensors(source: WeightsSource, *, allow_pickle: bool = False,
                 unwrap_model: bool = False) -> tuple[dict[str, Tensor], str]:
    """(tensors, description) of a path (read from disk) or of an in-memory state dict (used as is).
    ``unwrap_model`` takes the tensors of a ``{'model': state_dict}`` wrapper (SAM2 files, some VGGT re-saves)."""
    if isinstance(source, Mapping):
        return tensor_dict(source, "<state dict>"), "<state dict>"
    raw = read_weights_file(source, allow_pickle=allow_pickle)
    if unwrap_model and isinstance(raw, Mapping) and isinstance(raw.get("model"), Mapping):
        raw = raw["model"]
    return tensor_dict(raw, source), str(source)
