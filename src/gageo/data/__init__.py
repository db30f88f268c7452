"""Data layer: readers of CMA-Loc / SynthCity, CVOGL / CVOGL-Seg and University-1652-style triplets,
prompts, validation and the multi-setup ``GeoLocDataModule``; batch keys are defined in ``schema``.

Names are imported lazily so that ``import gageo.data.schema`` stays cheap (no Lightning import).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "CMALocDataset": "gageo.data.cmaloc",
    "CVOGLDataset": "gageo.data.cvogl",
    "TripletDataset": "gageo.data.university1652",
    "GeoLocDataModule": "gageo.data.datamodule",
    "MixedSetupSampler": "gageo.data.samplers",
    "EvalLoader": "gageo.data.loaders",
    "CVOGLSettings": "gageo.data.cvogl",
    "TrainingCollate": "gageo.data.prompts",
    "evaluation_collate": "gageo.data.prompts",
    "DataError": "gageo.data.transforms",
    "DataValidationError": "gageo.data.validation",
    "RecordProblem": "gageo.data.validation",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'gageo.data' has no attribute {name!r}")
