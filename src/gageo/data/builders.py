"""Which dataset each loader of the data module reads: the builder of its CMA-Loc, triplet and CVOGL datasets.

``RecordChecks`` are the record-validation settings every reader shares (``on_bad_record``,
``unknown_fields``, the image check and its cache, ``box_tolerance``). ``DatasetBuilder`` builds the
training dataset, one ``Subset`` per (split entry, setup) for validation / testing, the zero-shot triplet
and CVOGL datasets (each paired with its ``EvalLoader``), and the header-checked training dataset of the
mean-box baseline; it refuses a split without usable records with a ``DataError`` naming the file, and
keeps every dataset it built, by annotation file, for ``GeoLocDataModule.data_report``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from torch.utils.data import Dataset, Subset

from gageo.data.cmaloc import CMALocDataset
from gageo.data.cmaloc_records import SPLIT_FILES
from gageo.data.cvogl import CVOGLSettings
from gageo.data.loaders import EvalLoader
from gageo.data.schema import PROMPT_TYPES
from gageo.data.transforms import DataError
from gageo.data.validation import ON_BAD_RECORD, UNKNOWN_FIELDS, skip_counts

log = logging.getLogger(__name__)

# loader name -> (what the loader is, the dataset it reads)
EvalSets = dict[str, tuple[EvalLoader, Dataset]]


@dataclass(frozen=True)
class RecordChecks:
    """How every reader validates its records (see ``GeoLocDataModule`` and ``gageo.data.validation``)."""

    on_bad_record: str = "raise"
    unknown_fields: str = "warn"
    image_check: str = "decode"
    image_check_cache: object = True
    image_check_threads: int | None = None
    box_tolerance: float = 0.1

    def __post_init__(self) -> None:
        if self.on_bad_record not in ON_BAD_RECORD:
            raise ValueError(f"data.on_bad_record must be one of {ON_BAD_RECORD}, got {self.on_bad_record!r}")
        if self.unknown_fields not in UNKNOWN_FIELDS:
            raise ValueError(f"data.unknown_fields must be one of {UNKNOWN_FIELDS}, got {self.unknown_fields!r}")
        object.__setattr__(self, "box_tolerance", float(self.box_tolerance))


def no_records(dataset: Dataset, source: object) -> str | None:
    """Why ``dataset`` has no usable record (an empty file, or every record skipped), else None."""
    if len(dataset) > 0:  # type: ignore[arg-type]
        return None
    total = int(getattr(dataset, "num_records_in_file", 0))
    if total == 0:
        return f"{source} has no records (an empty list)"
    problems = getattr(dataset, "skipped", [])
    summary = ", ".join(f"{reason}: {count}" for reason, count in skip_counts(problems).items())
    return (f"all {total} records of {source} were skipped as invalid (data.on_bad_record=skip; "
            f"{summary or 'none in the view subset'})")


def no_validation_message(what: str) -> str:
    return (f"{what}. Validation needs at least one usable record: fix the file, or pass "
            "data.require_validation=false to train without validation (no val/loss and no best "
            "checkpoint; the test phase after training then uses the last weights)")


class DatasetBuilder:
    """Builds the datasets of one data root (CMA-Loc layout) with shared reading settings and checks."""

    def __init__(self, root: Path, image_size: int, setups: tuple[str, ...], checks: RecordChecks,
                 crop_size: int | None, raw_satellite_size: int, missing_camera: str | None,
                 triplet_root: Path, require_validation: bool) -> None:
        self.root, self.image_size, self.setups, self.checks = root, image_size, setups, checks
        self.crop_size, self.raw_satellite_size, self.missing_camera = crop_size, raw_satellite_size, missing_camera
        self.triplet_root, self.require_validation = triplet_root, require_validation
        self.datasets: dict[str, Dataset] = {}  # every dataset built so far, by annotation file

    def register(self, dataset: Dataset) -> Dataset:
        """Remember ``dataset`` for ``data_report`` (by its annotation file; a re-read replaces it)."""
        source = getattr(dataset, "json_file", None) or getattr(dataset, "records_file", None)
        self.datasets[str(source)] = dataset
        return dataset

    def cmaloc(self, split: str, style: str, crop: str | None = None, image_check: str | None = None) -> CMALocDataset:
        checks = self.checks
        return self.register(CMALocDataset(
            self.root,
            split=split,
            image_size=self.image_size,
            style=style,
            crop=crop,
            crop_size=self.crop_size,
            raw_satellite_size=self.raw_satellite_size,
            missing_camera=self.missing_camera,
            on_bad_record=checks.on_bad_record,
            unknown_fields=checks.unknown_fields,
            image_check=checks.image_check if image_check is None else image_check,
            image_check_cache=checks.image_check_cache,
            image_check_threads=checks.image_check_threads,
            box_tolerance=checks.box_tolerance,
        ))

    def training(self, split: str, style: str) -> CMALocDataset:
        dataset = self.cmaloc(split, style)
        reason = no_records(dataset, dataset.json_file)
        if reason is not None:
            raise DataError(f"training split ({split}): {reason}; nothing to train on")
        return dataset

    def per_setup(self, splits: Mapping[str, str], style: str, role: str) -> EvalSets:
        """One ``Subset`` per (split entry, setup), read in ``style``.

        ``role`` ``val`` | ``test``. A test split file without usable records raises ``DataError``; a
        validation split file without usable records for ``setups`` raises too under
        ``require_validation``, else it is left out with a WARNING.
        """
        loaders: EvalSets = {}
        for name, split in splits.items():
            dataset = self.cmaloc(split, style)
            reason = no_records(dataset, dataset.json_file)
            if reason is None and role == "val" and not any(dataset.indices_of_setup(s) for s in self.setups):
                counts = dataset.counts_by_setup()
                reason = (f"{dataset.json_file} has no records of the setups {list(self.setups)} "
                          f"({', '.join(f'{k} {v}' for k, v in counts.items())})")
            if reason is not None:
                if role == "test":
                    raise DataError(f"test split {name!r} ({split}): {reason}; nothing to test. Fix the file, or "
                                    "leave the split out of data.test_splits")
                if self.require_validation:
                    raise DataError(no_validation_message(f"validation split {name!r} ({split}): {reason}"))
                log.warning("validation split %r (%s) left out: %s (data.require_validation=false)", name, split, reason)
                continue
            for setup in self.setups:
                indices = dataset.indices_of_setup(setup)
                if indices:
                    loader = EvalLoader.of(name, setup, PROMPT_TYPES)
                    loaders[loader.name] = (loader, Subset(dataset, indices))
                else:
                    log.info("%s (%s) has no %s records; no loader %s/%s", split, dataset.json_file, setup, name, setup)
        return loaders

    def triplets(self, triplets: Mapping[str, Path]) -> EvalSets:
        """One ``<name>/g2d`` dataset per triplet JSON (a path absolute or relative to the root)."""
        from gageo.data.university1652 import TripletDataset

        checks = self.checks
        loaders: EvalSets = {}
        for name, path in triplets.items():
            dataset = self.register(TripletDataset(
                path if path.is_absolute() else self.root / path,
                root=self.triplet_root,
                image_size=self.image_size,
                split=name,
                on_bad_record=checks.on_bad_record,
                image_check=checks.image_check,
                box_tolerance=checks.box_tolerance,
                unknown_fields=checks.unknown_fields,
            ))
            reason = no_records(dataset, dataset.json_file)
            if reason is not None:
                raise DataError(f"triplet split {name!r}: {reason}; nothing to evaluate. Fix the file, or leave "
                                "it out of data.triplets")
            loader = EvalLoader.of(name, "g2d", TripletDataset.prompt_types)
            loaders[loader.name] = (loader, dataset)
        return loaders

    def cvogl(self, settings: CVOGLSettings | None, style: str) -> EvalSets:
        """One ``<split>/<setup>`` dataset per (subset, split) of ``settings`` (none without settings)."""
        if settings is None:
            return {}
        from gageo.data.cvogl import CVOGLDataset

        root, seg_root = settings.roots(self.root)
        checks = self.checks
        loaders: EvalSets = {}
        for subset in settings.subsets:
            for split in settings.splits:
                dataset = CVOGLDataset(
                    root,
                    subset=subset,
                    split=split,
                    image_size=self.image_size,
                    seg_root=seg_root,
                    fov_deg=settings.fov_deg,
                    resize_library="pil" if style == "official_train" else "cv2",
                    on_bad_record=checks.on_bad_record,
                    image_check=checks.image_check,
                    box_tolerance=checks.box_tolerance,
                    trust_pickle=settings.trust_pickle,
                )
                self.register(dataset)
                reason = no_records(dataset, dataset.records_file)
                if reason is not None:
                    raise DataError(f"CVOGL {subset} {split}: {reason}; nothing to evaluate. Fix the file, or "
                                    "leave it out of data.cvogl")
                loader = EvalLoader.of(split, dataset.setup, CVOGLDataset.prompt_types)
                loaders[loader.name] = (loader, dataset)
        return loaders

    def geometry_only(self, split: str, style: str) -> CMALocDataset | None:
        """``split`` read for its geometry (header-only image checks, no pixel decoded): what the mean-box
        baseline averages outside training. None (with a WARNING) when the root has no such annotation
        file (e.g. a zero-shot CVOGL root)."""
        if not (self.root / "json" / SPLIT_FILES.get(split, split)).is_file():
            log.warning("no training annotations under %s: no mean-box baseline", self.root / "json")
            return None
        return self.cmaloc(split, style, image_check="header" if self.checks.image_check != "none" else "none")
