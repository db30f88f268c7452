"""The one error family for weight and checkpoint problems.

``WeightsError`` is the base: a checkpoint or weights file that gageo cannot read, or whose tensors do not
fit the network (the message then holds the load report). The file-reading errors of ``gageo.weights.reader``
derive from it through ``CheckpointFileError``: ``UnsafeCheckpointError`` (safe loading refuses the file;
``allow_pickle`` is the opt-in) and ``CheckpointReadError`` (missing, empty, truncated or not a torch file).
Catching ``WeightsError`` therefore catches every one of them, and also inference's
``CheckpointMismatchError`` (a ``WeightsError`` and a ``ValueError``), which ``load_network`` raises for the
user-input error path of ``predict``.
"""

from __future__ import annotations

__all__ = ["CheckpointFileError", "CheckpointReadError", "UnsafeCheckpointError", "WeightsError"]


class WeightsError(RuntimeError):
    """A checkpoint could not be read, or does not fit the network (the message holds the report)."""


class CheckpointFileError(WeightsError):
    """A torch file that gageo will not (or cannot) read; the message names the file."""


class UnsafeCheckpointError(CheckpointFileError):
    """The file holds Python objects beyond tensors and plain values: reading it would run its pickle."""


class CheckpointReadError(CheckpointFileError):
    """The file is missing, truncated or not a torch file at all."""
