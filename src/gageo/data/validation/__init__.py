"""Set-up-time validation of dataset records, so that bad input fails before training, in the main process.

Each reader turns its annotation file into a list of records and runs them through these checks; every
problem is a ``RecordProblem`` naming the annotation file, the record index and the field. The parts:
``problems`` (the problem / error types and policies), ``images`` (each image file checked once:
``decode`` | ``header`` | ``none``), ``store`` (the persistent image-check cache), ``records`` (the
per-field ``RecordChecker``) and ``reports`` (raise or skip, and the unknown-field report). The names
below are the public surface; import them from here.
"""

from __future__ import annotations

from gageo.data.validation.images import IMAGE_CHECKS, ImageInfoCache, default_threads, probe_image
from gageo.data.validation.problems import (
    ON_BAD_RECORD,
    SKIP_ADVICE,
    UNKNOWN_FIELDS,
    DataValidationError,
    RecordProblem,
    process_rank,
)
from gageo.data.validation.records import RecordChecker, duplicate_records, path_escape, rle_problem
from gageo.data.validation.reports import resolve_bad_records, skip_counts, unknown_field_report
from gageo.data.validation.store import ImageCheckError, ImageCheckStore, open_store, user_cache_home

__all__ = [
    "IMAGE_CHECKS",
    "ON_BAD_RECORD",
    "SKIP_ADVICE",
    "UNKNOWN_FIELDS",
    "DataValidationError",
    "ImageCheckError",
    "ImageCheckStore",
    "ImageInfoCache",
    "RecordChecker",
    "RecordProblem",
    "default_threads",
    "open_store",
    "probe_image",
    "process_rank",
    "duplicate_records",
    "path_escape",
    "resolve_bad_records",
    "rle_problem",
    "skip_counts",
    "unknown_field_report",
    "user_cache_home",
]
