"""The engine: Lightning wiring of the pure parts. ``lit_module`` (``GAGeoLitModule``; its plain bookkeeping
in ``train_step``, ``presence`` and ``eval_layout``), ``run`` (the ``train`` / ``evaluate`` jobs behind
``src/train.py`` / ``src/eval.py``, ``load_model``), ``validation``
(start-up config checks), ``resumable`` (exact mid-epoch resume of the data stream), ``checkpoint_io``
(atomic checkpoint writes), ``strategies`` (a CPU DeepSpeed strategy for rehearsing the official
recipe) and ``tables`` (results files); ``write_report`` is ``gageo.metrics.sweep_report``'s.
Names are imported lazily so that ``import gageo.engine`` stays cheap."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GAGeoLitModule": "gageo.engine.lit_module",
    "NonFiniteError": "gageo.engine.nonfinite",
    "train": "gageo.engine.run",
    "evaluate": "gageo.engine.run",
    "load_model": "gageo.engine.loading",
    "ConfigError": "gageo.engine.validation",
    "validate_config": "gageo.engine.validation",
    "AtomicCheckpointIO": "gageo.engine.checkpoint_io",
    "write_report": "gageo.metrics.sweep_report",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'gageo.engine' has no attribute {name!r}")
