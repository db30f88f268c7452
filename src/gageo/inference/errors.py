"""The errors that inference raises for bad user input, each naming the file, record or field at fault.

``PredictInputError`` covers images, prompts and pair lists; ``CheckpointMismatchError`` a checkpoint whose
weights do not fit the network its config (or the command-line overrides) describes. Both derive from
``ValueError`` so that callers can catch them together; ``src/predict.py`` prints them without a trace.
``CheckpointMismatchError`` is also a ``gageo.weights.WeightsError``, so that catching the weights family
catches a checkpoint refused by ``load_network`` as it does one refused by the converters.
"""

from __future__ import annotations

from gageo.weights.errors import WeightsError


class PredictError(ValueError):
    """Base class of inference errors caused by the user's input (not by a bug)."""


class PredictInputError(PredictError):
    """A missing / unreadable image, a prompt outside the query image, a malformed pair record."""


class CheckpointMismatchError(PredictError, WeightsError):
    """The checkpoint's tensors do not fit the network built from its config (missing / unexpected keys,
    different shapes), or the checkpoint cannot be read as any supported format."""
