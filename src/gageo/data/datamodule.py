"""``GeoLocDataModule``: the LightningDataModule that feeds training, validation and testing.

It reads one CMA-Loc-layout folder (real CMA-Loc or SynthCity output; with ``synthcity`` settings,
``prepare_data`` first has ``gageo.synthcity.ensure_dataset`` generate or reuse it). Training mixes G->S
and D->S samples with configurable weights (``train_samples_per_epoch``: samples drawn per epoch per
setup; default every record once; ``gageo.data.samplers``), draws one prompt type per batch
(``gageo.data.prompts.TrainingCollate``) and drops the last incomplete batch; ``train_dataloader`` returns
the resumable loader of ``gageo.data.resumable_loader`` (epoch pinned to the trainer's, mid-epoch skip
after a restart, per-sample seeds); with ``presence`` on, the training set mixes in target-free windows
(``gageo.data.presence``, a departure from the paper, off by default). Validation and testing return one loader per (split, setup),
described in order by ``eval_loaders(stage)`` (``gageo.data.loaders.EvalLoader``; names
``<split name>/<setup>``, e.g. ``seen/d2s``, also in ``val_loader_names`` / ``test_loader_names``), plus
optional zero-shot ground->drone triplet loaders (``seen/g2d``, ``unseen/g2d``; SynthCity writes
``triplets/{seen,unseen}_triplets.json``) and optional zero-shot CVOGL / CVOGL-Seg loaders (``cvogl``
settings, ``gageo.data.cvogl.CVOGLSettings``; named ``<split>/<setup>``, e.g. ``test/g2s`` for
``CVOGL_SVI``), whose batches carry the point prompt only. Which dataset each loader reads is
``gageo.data.builders``; ``baseline_dataset()`` gives the training records the mean-box baseline averages
(``gageo.engine.baseline.mean_target_box``).

Batch size is **per device**: under DDP each rank gets ``batch_size`` samples per step (global batch =
``batch_size x devices x accumulate_grad_batches``); Lightning shards the training sampler across ranks,
and evaluation loaders are sharded by ``EvalShardSampler`` (each sample once, no padding). The training
prompt type is drawn per step by the engine (``prompt_draw="step"``, official) or, with
``prompt_draw="batch"``, is a hash of ``seed`` and the batch's sample ids; both are reproducible and
independent of the number of workers. All records are validated in ``setup``, in the main process, before
any worker starts. Their images are checked once per file: ``prepare_data`` (local rank 0, before every
rank's ``setup``) fills the image-check cache (``image_check_cache``, keyed by file size and mtime) that
the ranks' datasets then read; later runs reuse it for unchanged files.

Bad input is never silent: invalid records raise (``on_bad_record="raise"``) or are dropped and counted
(``"skip"``); unknown record fields are counted and warned about (``unknown_fields="warn"``) or fatal
(``"error"``); both tallies, per annotation file, are in ``data_report()``. A training or test split file
with no usable record (an empty list, or every record skipped) is an error naming the file; so is a
validation split without usable records unless ``require_validation=False``, which turns validation off
with a WARNING (no ``val/loss``, no best checkpoint: the test phase after training uses the last weights).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Subset

from gageo.data.builders import DatasetBuilder, EvalSets, RecordChecks, no_validation_message
from gageo.data.cmaloc import CMALocDataset, check_split_images
from gageo.data.cvogl import CVOGLSettings
from gageo.data.loaders import EvalLoader, LoaderOptions, evaluation_loaders, training_loader
from gageo.data.presence import PresenceSettings, presence_dataset
from gageo.data.prompts import PROMPT_DRAWS, TrainingCollate
from gageo.data.resumable_loader import trainer_progress
from gageo.data.samplers import MixedSetupSampler
from gageo.data.schema import PROMPT_TYPES
from gageo.data.transforms import DataError
from gageo.data.validation import ImageCheckStore, open_store, skip_counts

log = logging.getLogger(__name__)

TRAIN_SETUPS = ("d2s", "g2s")
VAL_STAGES, TEST_STAGES = ("fit", "validate"), ("test", "predict")


class GeoLocDataModule(L.LightningDataModule):
    """Multi-setup data module over a CMA-Loc-layout folder.

    Args:
        root: dataset folder (``json/`` + ``urban/``).
        image_size: model resolution S.
        batch_size: training batch size **per device**; ``eval_batch_size`` (default: same) for val / test.
        num_workers: DataLoader workers (persistent when > 0); ``prefetch_factor`` when > 0.
        train_split: split file key for training (``train``).
        val_splits / test_splits: loader-name prefix -> split key, e.g. ``{"seen": "val"}`` and
            ``{"seen": "test", "unseen": "unseen_test"}``; one loader per (entry, setup present).
        setups: setups used everywhere (``d2s``, ``g2s``).
        train_samples_per_epoch: setup -> samples per epoch (weights of the mix); None = every record once.
        style: ``official_test`` | ``official_train`` (``CMALocDataset``), the test loaders' style; ``train_style``
            and ``val_style`` override it for training and validation (default: ``style``). The
            official recipe (``conf/data/*.yaml``): training and validation ``official_train`` (the
            official ``CrossViewDataset``: training crops of ``sate``, validation the pre-cropped
            ``crop_sate``, read with PIL, camera not clipped), paper test ``eval`` (``EvalDataset``).
        missing_camera: ``default_centre`` | ``unsupervised`` | None (default: each loader's style's
            official behaviour, ``official_train`` -> ``default_centre``, ``official_test`` -> ``unsupervised``);
            see ``CMALocDataset``. A value applies to every CMA-Loc loader.
        crop_size: raw-satellite window of the training crop (default: SynthCity's ``crop_size`` when
            ``synthcity`` is given, else S).
        raw_satellite_size: raw satellite side (its centre is the ``default_centre`` camera; default:
            SynthCity's ``raw_size`` when ``synthcity`` is given, else the official 1280).
        on_bad_record, unknown_fields, image_check, image_check_cache, image_check_threads, box_tolerance:
            how records are validated (``gageo.data.builders.RecordChecks``). ``on_bad_record``: ``raise``
            (an invalid record is a ``DataValidationError`` naming file, record and field) | ``skip``
            (invalid records are dropped, counted in ``data_report()``; on the command line
            ``data.on_bad_record=skip``). ``unknown_fields``: ``warn`` (record keys the reader does not know
            are counted per file, with the nearest known name, in one WARNING per file and in
            ``data_report()``) | ``error`` (fatal). ``image_check``: ``decode`` | ``header`` | ``none``
            (``gageo.data.validation``; the ``cmaloc`` config uses ``header``). ``image_check_cache``:
            ``True`` (default: ``<root>/.gageo_cache/``, or the user cache when the root is read-only) | a
            folder | ``False``; ``prepare_data`` fills it once (local rank 0), every rank's ``setup`` reads
            it. ``image_check_threads``: default the usable CPUs, at most 8.
        require_validation: True (default): ``setup("fit" / "validate")`` raises ``DataError`` naming the
            file when a validation split has no usable record (empty, every record skipped, or none of
            ``setups``), or when no validation loader results at all; False: such a split is left out
            with a WARNING, and without any loader validation is off (no ``val/loss``, no best checkpoint;
            the test phase after training uses the last weights).
        fixed_prompt_type: train with one prompt type only (default: one drawn per step, see prompt_draw).
        prompt_draw: ``step`` (official: the engine draws the type per step, the same on every rank) |
            ``batch`` (drawn in the collate from the batch's sample identities, per rank).
        seed: sampler / prompt-draw / worker / per-sample seed.
        synthcity: SynthCity settings (``gageo.synthcity.SynthCitySettings`` or a mapping, built with
            ``SynthCitySettings.from_any``); when given, ``prepare_data`` generates / reuses the dataset
            at ``root`` with ``gageo.synthcity.ensure_dataset``.
        triplets: optional University-1652-style triplet JSONs, split name -> path (absolute or relative
            to ``root``), e.g. ``{"seen": "triplets/seen_triplets.json"}``; one ``<name>/g2d`` test loader
            each (and validation loaders when ``triplets_in_val``). ``triplet_root``: image root of
            their paths (default ``root``; University-1652: the ``University-Release`` folder).
        cvogl: optional zero-shot CVOGL test loaders: ``gageo.data.cvogl.CVOGLSettings``, or its mapping
            ``{"subsets": [CVOGL_SVI, CVOGL_DroneAerial], "splits": [val, test], "root": <CVOGL folder,
            default root>, "seg_root": <CVOGL-Seg folder, default the sibling CVOGL-Seg when it exists,
            else none (filled-box masks)>, "fov_deg": 90, "trust_pickle": false}``.
        pin_memory: None = when CUDA is available.
        multiprocessing_context: DataLoader worker start method (None = platform default, ``fork`` on
            Linux; ``spawn`` is the safest with third-party thread pools but starts slower).
        resumable: True (default): ``train_dataloader`` is a ``ResumableDataLoader`` (exact mid-epoch
            resume; random crops from per-sample seeds); False: a plain DataLoader whose random crops come
            from the workers' torch RNG (``exact_resume=false`` runs).
        presence: target-free training tiles (``gageo.data.presence.PresenceSettings`` or its mapping
            ``{"kind": "off" | "target_free_tiles", "rate": 0.25, "margin_px": 2.0}``; config group
            ``presence``; default off, as in the paper): with probability ``rate`` a training sample's
            satellite window is replaced by one of the same city that does not show the target
            (``has_target`` False). Validation and test loaders never get one. Needs SynthCity's
            ``meta/`` geometry; refused, naming the missing file, on a dataset without it.
    """

    def __init__(
        self,
        root: str | Path,
        image_size: int = 112,
        batch_size: int = 8,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        prefetch_factor: int | None = None,
        train_split: str = "train",
        val_splits: Mapping[str, str] | None = None,
        test_splits: Mapping[str, str] | None = None,
        setups: tuple[str, ...] | list[str] = TRAIN_SETUPS,
        train_samples_per_epoch: Mapping[str, int] | None = None,
        style: str = "official_test",
        train_style: str | None = None,
        val_style: str | None = None,
        missing_camera: str | None = None,
        crop_size: int | None = None,
        raw_satellite_size: int | None = None,
        on_bad_record: str = "raise",
        unknown_fields: str = "warn",
        require_validation: bool = True,
        image_check: str = "decode",
        image_check_cache: bool | str | Path | None = True,
        image_check_threads: int | None = None,
        box_tolerance: float = 0.1,
        fixed_prompt_type: str | None = None,
        prompt_draw: str = "step",
        seed: int = 0,
        synthcity: Any = None,
        triplets: Mapping[str, str | Path] | None = None,
        triplet_root: str | Path | None = None,
        triplets_in_val: bool = False,
        cvogl: CVOGLSettings | Mapping[str, Any] | None = None,
        pin_memory: bool | None = None,
        multiprocessing_context: str | None = None,
        resumable: bool = True,
        presence: PresenceSettings | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.root = Path(root)
        self.image_size = int(image_size)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size) if eval_batch_size is not None else self.batch_size
        self.train_split = train_split
        self.val_splits = dict(val_splits) if val_splits is not None else {"seen": "val"}
        self.test_splits = dict(test_splits) if test_splits is not None else {"seen": "test", "unseen": "unseen_test"}
        unknown = [s for s in setups if s not in TRAIN_SETUPS]
        if unknown:
            raise ValueError(f"setups must be among {TRAIN_SETUPS} (g2d comes from triplets), got {unknown}")
        self.setups = tuple(setups)
        self.train_samples_per_epoch = dict(train_samples_per_epoch) if train_samples_per_epoch else None
        self.style = style
        self.train_style = train_style or style
        self.val_style = val_style or style
        self.missing_camera = missing_camera
        self.synthcity = None
        if synthcity is not None:  # the source to generate; its sizes set the training window's scale
            from gageo.synthcity.settings import SynthCitySettings

            self.synthcity = SynthCitySettings.from_any(synthcity)
            crop_size = self.synthcity.crop_size if crop_size is None else crop_size
            raw_satellite_size = self.synthcity.raw_size if raw_satellite_size is None else raw_satellite_size
        self.crop_size = crop_size
        self.raw_satellite_size = int(raw_satellite_size) if raw_satellite_size is not None else 1280
        self.checks = RecordChecks(on_bad_record, unknown_fields, image_check, image_check_cache,
                                   image_check_threads, box_tolerance)
        self.require_validation = bool(require_validation)
        if fixed_prompt_type is not None and fixed_prompt_type not in PROMPT_TYPES:
            raise ValueError(f"fixed_prompt_type must be one of {PROMPT_TYPES}, got {fixed_prompt_type!r}")
        self.fixed_prompt_type = fixed_prompt_type
        if prompt_draw not in PROMPT_DRAWS:
            raise ValueError(f"data.prompt_draw must be one of {PROMPT_DRAWS}, got {prompt_draw!r}")
        self.prompt_draw = prompt_draw
        self.seed = int(seed)
        self.triplets = {k: Path(v) for k, v in triplets.items()} if triplets else {}
        self.triplets_in_val = bool(triplets_in_val)
        self.cvogl = CVOGLSettings.from_any(cvogl)
        self.loader_options = LoaderOptions(
            num_workers=int(num_workers), prefetch_factor=prefetch_factor,
            pin_memory=torch.cuda.is_available() if pin_memory is None else bool(pin_memory),
            multiprocessing_context=multiprocessing_context,
        )
        self.resumable = bool(resumable)
        self.presence = PresenceSettings.from_any(presence)
        self.builder = DatasetBuilder(
            self.root, self.image_size, self.setups, self.checks, crop_size=self.crop_size,
            raw_satellite_size=self.raw_satellite_size, missing_camera=missing_camera,
            triplet_root=Path(triplet_root) if triplet_root is not None else self.root,
            require_validation=self.require_validation,
        )

        self.train_dataset: CMALocDataset | None = None
        self.train_sampler: MixedSetupSampler | None = None
        self._train_source: Any = None  # what the training loader reads: train_dataset, or it with target-free tiles
        self._start_epoch = 0  # the training sampler's epoch, restored by load_state_dict
        self._val: EvalSets | None = None  # None until built
        self._test: EvalSets | None = None
        self._baseline: Subset | None = None

    # ------------------------------------------------------------------ datasets
    def prepare_data(self) -> None:
        """Generate (or reuse, by fingerprint) SynthCity at ``root`` when settings are given; then check
        the images of the splits this run reads, once, into the image-check cache.

        Lightning calls this on local rank 0 only while the other ranks wait, then ``setup`` on every
        rank, whose datasets find each unchanged image in the cache and open none. Which splits: those of
        the attached trainer's stage (all without a trainer). Nothing is checked when ``image_check`` is
        ``none`` or ``image_check_cache`` is off (each rank then checks its own images in ``setup``).
        """
        if self.synthcity is not None:
            from gageo.synthcity import ensure_dataset  # lazy: only SynthCity runs need the generator

            ensure_dataset(self.root, self.synthcity)
        store = self._open_store()
        if store is None:
            return
        for split, mode in self._image_check_splits(self._trainer_stage()):
            check_split_images(self.root, split, image_check=mode, image_check_cache=store,
                               image_check_threads=self.checks.image_check_threads)

    def _open_store(self) -> ImageCheckStore | None:
        return open_store(self.checks.image_check_cache, self.root) if self.checks.image_check != "none" else None

    def _trainer_stage(self) -> str | None:
        """``fit`` | ``validate`` | ``test`` | ``predict`` for the attached trainer's run, else None."""
        state = getattr(getattr(self, "trainer", None), "state", None)
        value = getattr(getattr(state, "fn", None), "value", None)
        return value if value in ("fit", "validate", "test", "predict") else None

    def _image_check_splits(self, stage: str | None) -> list[tuple[str, str]]:
        """(split, check mode) of the CMA-Loc splits read in ``stage`` (all for None): those ``setup``
        builds, plus for ``test`` the training split that ``baseline_dataset`` reads with header checks."""
        splits = []
        if stage in (None, "fit"):
            splits.append(self.train_split)
        if stage in (None, "fit", "validate"):
            splits.extend(self.val_splits.values())
        if stage in (None, "test", "predict"):
            splits.extend(self.test_splits.values())
        pairs = [(split, self.checks.image_check) for split in dict.fromkeys(splits)]
        if stage == "test" and self.train_split not in splits:
            pairs.append((self.train_split, "header"))
        return pairs

    def _training_sampler(self, dataset: CMALocDataset) -> MixedSetupSampler:
        pools = {s: dataset.indices_of_setup(s) for s in self.setups}
        counts = self.train_samples_per_epoch or {s: len(p) for s, p in pools.items()}
        missing = [s for s in counts if s not in self.setups]
        if missing:
            raise ValueError(f"train_samples_per_epoch names setups {missing} not in setups {self.setups}")
        empty = [s for s in counts if counts[s] > 0 and not pools.get(s)]
        if empty:
            raise ValueError(f"train_samples_per_epoch asks for setups {empty} but {dataset.json_file} has no such records")
        sampler = MixedSetupSampler(pools, counts, seed=self.seed)
        sampler.set_epoch(self._start_epoch)
        if len(sampler) == 0:
            raise ValueError(f"no training samples in {dataset.json_file} for setups {self.setups}")
        log.info(
            "training data %s: %d records (%s), %d samples per epoch (%s), %d skipped as invalid",
            dataset.json_file, len(dataset), ", ".join(f"{k} {len(v)}" for k, v in pools.items()), len(sampler),
            ", ".join(f"{k} {v}" for k, v in sampler.counts.items()), len({p.index for p in dataset.skipped}),
        )
        return sampler

    def _validation_sets(self) -> EvalSets:
        sets = self.builder.per_setup(self.val_splits, self.val_style, role="val")
        if self.triplets_in_val:
            sets.update(self.builder.triplets(self.triplets))
        if sets:
            log.info("validation loaders: %s", ", ".join(f"{k} ({len(d)})" for k, (_, d) in sets.items()))
        elif self.require_validation:
            raise DataError(no_validation_message(
                f"no validation loader: data.val_splits is {self.val_splits or 'empty'}"))
        else:
            log.warning("validation is off: no validation loader (data.require_validation=false): no val/loss "
                        "and no best checkpoint; the test phase after training uses the last weights")
        return sets

    def setup(self, stage: str | None = None) -> None:
        # one shared in-memory copy of the image-check cache for the datasets built here (while referenced)
        store = self._open_store()
        if stage in (None, "fit") and self.train_dataset is None:
            self.train_dataset = self.builder.training(self.train_split, self.train_style)
            self.train_sampler = self._training_sampler(self.train_dataset)
            self.training_source()  # presence: its geometry is read (or refused) now, before any worker starts
        if stage in (None, *VAL_STAGES) and self._val is None:
            self._val = self._validation_sets()
        if stage in (None, *TEST_STAGES) and self._test is None:
            self._test = {
                **self.builder.per_setup(self.test_splits, self.style, role="test"),
                **self.builder.triplets(self.triplets),
                **self.builder.cvogl(self.cvogl, self.style),
            }
            log.info("test loaders: %s", ", ".join(f"{k} ({len(d)})" for k, (_, d) in self._test.items()) or "none")
        del store  # released: the datasets keep their records, not the cache

    def _eval_sets(self, stage: str) -> EvalSets:
        if stage in VAL_STAGES:
            if self._val is None:
                self.setup("validate")
            return self._val  # type: ignore[return-value]
        if stage in TEST_STAGES:
            if self._test is None:
                self.setup("test")
            return self._test  # type: ignore[return-value]
        raise ValueError(f"stage must be one of {VAL_STAGES + TEST_STAGES}, got {stage!r}")

    def eval_loaders(self, stage: str) -> list[EvalLoader]:
        """The evaluation loaders of ``stage`` in dataloader order: ``fit`` / ``validate`` -> those of
        ``val_dataloader()``, ``test`` / ``predict`` -> those of ``test_dataloader()`` (built on demand)."""
        return [loader for loader, _ in self._eval_sets(stage).values()]

    @property
    def val_loader_names(self) -> list[str]:
        return [loader.name for loader in self.eval_loaders("validate")]

    @property
    def test_loader_names(self) -> list[str]:
        return [loader.name for loader in self.eval_loaders("test")]

    def data_report(self) -> dict[str, dict]:
        """What the data layer dropped or ignored, per annotation file, for every dataset built so far.

        JSON-serialisable (plain dicts, ints, strings); files with nothing to report are left out::

            {"skipped": {<file>: {<reason>: <problems>, ...}},        # on_bad_record=skip
             "skipped_records": {<file>: {"skipped": <records>, "total": <records in the file>}},
             "unknown_fields": {<file>: {<field>: {"count": <records>, "nearest": <known field> | None}}}}

        ``<file>`` is the annotation file as a string (CMA-Loc / triplet JSON, CVOGL ``.pth``); reasons are
        ``RecordProblem.reason`` (``missing image``, ``non-finite``, ``bad rle``, ...), counted per problem
        (a record with two problems counts under both); ``skipped_records`` counts records. Datasets are
        those ``setup`` built (train, validation, test, triplet, CVOGL) and the one ``baseline_dataset``
        reads; every DDP rank returns the same report.
        """
        skipped: dict[str, dict[str, int]] = {}
        records: dict[str, dict[str, int]] = {}
        unknown: dict[str, dict[str, dict]] = {}
        for source, dataset in self.builder.datasets.items():
            problems = list(getattr(dataset, "skipped", []) or [])
            if problems:
                skipped[source] = {str(k): int(v) for k, v in skip_counts(problems).items()}
                records[source] = {"skipped": len({p.index for p in problems}),
                                   "total": int(getattr(dataset, "num_records_in_file", 0))}
            found = getattr(dataset, "unknown_fields_found", None) or {}
            if found:
                unknown[source] = {
                    str(k): {"count": int(v["count"]), "nearest": None if v["nearest"] is None else str(v["nearest"])}
                    for k, v in found.items()
                }
        return {"skipped": skipped, "skipped_records": records, "unknown_fields": unknown}

    def baseline_dataset(self) -> Subset | None:
        """The training records the mean-box baseline averages: a ``Subset`` of the training dataset over
        its records of ``setups``, in file order (``gageo.engine.baseline.mean_target_box`` with ``seed``).

        The training dataset of ``setup("fit")`` when built; else the training split read for its geometry
        only (header-only image checks, no pixel decoded). None when ``root`` has no training annotation
        file (e.g. a zero-shot CVOGL root): there is no baseline then.
        """
        if self._baseline is None:
            dataset = self.train_dataset or self.builder.geometry_only(self.train_split, self.train_style)
            if dataset is None:
                return None
            self._baseline = Subset(dataset, sorted(i for s in self.setups for i in dataset.indices_of_setup(s)))
        return self._baseline

    # ------------------------------------------------------------------ loaders
    def _train_progress(self) -> tuple[int, int] | None:
        """(epoch, batches already done in it) of the attached trainer's fit loop; None without a trainer."""
        return None if self.trainer is None else trainer_progress(self.trainer)

    def training_source(self) -> Any:
        """The dataset the training loader reads: ``train_dataset``, wrapped in a
        ``gageo.data.presence.TargetFreeTileDataset`` when ``presence`` is on (built once)."""
        if self._train_source is None or getattr(self._train_source, "dataset", self._train_source) is not self.train_dataset:
            self._train_source = presence_dataset(self.train_dataset, self.presence)
        return self._train_source

    def train_dataloader(self) -> DataLoader:
        if self.train_dataset is None:
            self.setup("fit")
        collate = TrainingCollate(seed=self.seed, fixed_prompt_type=self.fixed_prompt_type, draw=self.prompt_draw)
        return training_loader(self.training_source(), self.train_sampler, self.batch_size, collate, self.seed,
                               self.loader_options, progress=self._train_progress, resumable=self.resumable)

    def val_dataloader(self) -> list[DataLoader]:
        datasets = [dataset for _, dataset in self._eval_sets("validate").values()]
        return evaluation_loaders(datasets, self.eval_batch_size, self.loader_options)

    def test_dataloader(self) -> list[DataLoader]:
        datasets = [dataset for _, dataset in self._eval_sets("test").values()]
        return evaluation_loaders(datasets, self.eval_batch_size, self.loader_options)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {"sampler_epoch": self.train_sampler.epoch if self.train_sampler is not None else 0}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._start_epoch = int(state_dict.get("sampler_epoch", 0))
        if self.train_sampler is not None:
            self.train_sampler.set_epoch(self._start_epoch)
