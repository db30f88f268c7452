"""How the Trainer writes and reads ``.ckpt`` files: a Lightning CheckpointIO plugin.

Writes are atomic: the checkpoint goes to a temporary file in the target folder, is fsynced, then
``os.replace``d onto the final name, so a run killed while saving never leaves a truncated ``last.ckpt``
(the previous one stays intact); temporary files that a killed run left behind for the same name are
removed at the next save, and the file gets the usual permissions (``0666`` less the umask) instead of
``mkstemp``'s ``0600``. Reads go through ``gageo.weights.load_torch_file``: ``weights_only=True``
unless the caller asked for ``weights_only=False`` (gageo passes that only for ``allow_pickle=true``), and a
truncated or refused file raises gageo's error naming it (and the checkpoints beside it).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from gageo.weights import load_torch_file


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` with atomic ``save_checkpoint`` and safe ``load_checkpoint``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | Path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO does not take storage_options (got {storage_options!r})")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in path.parent.glob(f".{path.name}.*.tmp"):  # left by a run killed mid-write
            stale.unlink(missing_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            os.fchmod(fd, 0o666 & ~_umask())
            with os.fdopen(fd, "wb") as fh:
                torch.save(checkpoint, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp_name, path)
        except BaseException:
            if os.path.exists(tmp_name):
                os.remove(tmp_name)
            raise

    def load_checkpoint(self, path: str | Path, map_location: Any | None = None,
                        weights_only: bool | None = None) -> dict[str, Any]:
        # None (Lightning's default) means safe too: only an explicit False (allow_pickle) unpickles
        return load_torch_file(path, allow_pickle=weights_only is False,
                               map_location=map_location if map_location is not None else "cpu")
