"""``GeoLocDataModule``: the LightningDataModule that feeds training, validation and testing.

It reads one CMA-Loc-layout folder (real CMA-Loc or SynthCity output; ``prepare_data`` generates
SynthCity first when ``synthcity`` settings are given). Training mixes G->S and D->S samples with
configurable weights (``train_samples_per_epoch``: samples drawn per epoch per setup; default every
record once), draws one prompt type per batch (``gageo.data.prompts.TrainingCollate``) and drops the
last incomplete batch. Validation and testing return one loader per (split, setup), named
``<split name>/<setup>`` in ``val_loader_names`` / ``test_loader_names`` (e.g. ``seen/d2s``,
``unseen/g2s``), plus optional zero-shot ground->drone triplet loaders (``seen/g2d``, ``unseen/g2d``;
SynthCity writes ``triplets/{seen,unseen}_triplets.json``) and optional zero-shot CVOGL / CVOGL-Seg
loaders (``cvogl`` settings; named ``<split>/<setup>``, e.g. ``test/g2s`` for ``CVOGL_SVI``).
``loader_prompt_types`` says which prompt types each evaluation loader supports (triplets and CVOGL:
point only; their batches carry no box / mask prompt).

Batch size is **per device**: under DDP each rank gets ``batch_size`` samples per step (global batch =
``batch_size x devices x accumulate_grad_batches``); Lightning shards the training sampler across ranks,
and evaluation loaders are sharded by ``EvalShardSampler`` (each sample once, no padding).
Worker seeding: crop offsets use torch's RNG, which DataLoader seeds per worker from its generator
(``seed``); the training prompt type is drawn per step by the engine (``prompt_draw="step"``, official)
or, with ``prompt_draw="batch"``, is a hash of ``seed`` and the batch's sample ids; both are
reproducible and independent of the number of workers. All records are validated in ``setup``, in the
main process, before any worker starts. Their images are checked once per file: ``prepare_data`` (local
rank 0, before every rank's ``setup``) fills the image-check cache (``image_check_cache``, keyed by file
size and mtime) that the ranks' datasets then read; later runs reuse it for unchanged files.

Bad input is never silent: invalid records raise (``on_bad_record="raise"``) or are dropped and counted
(``"skip"``); unknown record fields are counted and warned about (``unknown_fields="warn"``) or fatal
(``"error"``); both tallies, per annotation file, are in ``data_report()``. A training or test split file
with no usable record (an empty list, or every record skipped) is an error naming the file; so is a
validation split without usable records unless ``require_validation=False``, which turns validation off
with a WARNING (no ``val/loss``, no best checkpoint: the test phase after training uses the last weights).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler

from gageo.data.cmaloc import CMALocDataset, check_split_images
from gageo.data.prompts import PROMPT_DRAWS, TrainingCollate, evaluation_collate
from gageo.data.schema import PROMPT_TYPES
from gageo.data.transforms import DataError
from gageo.data.validation import ON_BAD_RECORD, UNKNOWN_FIELDS, open_store, skip_counts

log = logging.getLogger(__name__)

TRAIN_SETUPS = ("d2s", "g2s")


def limit_worker_threads(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: OpenCV without its thread pool inside workers.

    OpenCV's pool is not fork-safe (a forked worker can hang in ``cv2.resize`` when the parent used
    the pool; pytorch/pytorch#1355); workers are the parallelism. torch already uses 1 thread there.
    """
    import cv2

    cv2.setNumThreads(0)


class MixedSetupSampler(Sampler[int]):
    """Each epoch: ``counts[setup]`` indices drawn from that setup's pool, then shuffled together.

    A pool is drawn without replacement while the count fits (repeated whole permutations beyond).
    The epoch's order comes from ``seed`` and an epoch counter advanced on every ``__iter__``, in the
    main process, so it does not depend on workers; ``set_epoch`` pins the counter (resume, DDP).
    """

    def __init__(self, pools: Mapping[str, list[int]], counts: Mapping[str, int], seed: int = 0) -> None:
        self.pools = {k: list(v) for k, v in pools.items() if counts.get(k, 0) > 0 and len(v) > 0}
        self.counts = {k: int(counts[k]) for k in self.pools}
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return sum(self.counts.values())

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        self.epoch += 1
        chosen: list[int] = []
        for setup in sorted(self.pools):
            pool, count = self.pools[setup], self.counts[setup]
            picks: list[int] = []
            while len(picks) < count:
                order = torch.randperm(len(pool), generator=generator).tolist()
                picks.extend(pool[i] for i in order[: count - len(picks)])
            chosen.extend(picks)
        order = torch.randperm(len(chosen), generator=generator).tolist()
        return iter([chosen[i] for i in order])


class EvalShardSampler(DistributedSampler):
    """Evaluation sharding without padding: rank ``r`` of ``W`` gets indices ``r, r + W, r + 2W, ...``.

    Every sample is evaluated exactly once across ranks (shards differ in length by at most one), so
    metrics summed over ranks equal the single-process metrics. Lightning's default for evaluation under
    DDP pads the shards by repeating samples, which biases the metrics; being a ``DistributedSampler``
    subclass, this one is kept by Lightning instead of being replaced.
    """

    def __init__(self, dataset: Dataset, num_replicas: int | None = None, rank: int | None = None) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)
        self.indices = list(range(self.rank, len(dataset), self.num_replicas))  # type: ignore[arg-type]
        self.num_samples = len(self.indices)
        self.total_size = len(dataset)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def _distributed_world() -> int:
    return torch.distributed.get_world_size() if torch.distributed.is_available() and torch.distributed.is_initialized() else 1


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
        style: ``eval`` | ``crossview`` (``CMALocDataset``), the test loaders' style; ``train_style``
            and ``val_style`` override it for training and validation (default: ``style``). The
            official recipe (``conf/data/*.yaml``): training and validation ``crossview`` (the
            official ``CrossViewDataset``: training crops of ``sate``, validation the pre-cropped
            ``crop_sate``, read with PIL, camera not clipped), paper test ``eval`` (``EvalDataset``).
        missing_camera: ``default_centre`` | ``unsupervised`` | None (default: each loader's style's
            official behaviour, ``crossview`` -> ``default_centre``, ``eval`` -> ``unsupervised``);
            see ``CMALocDataset``. A value applies to every CMA-Loc loader.
        crop_size: raw-satellite window of the training crop (default: SynthCity's ``crop_size`` when
            ``synthcity`` is given, else S).
        raw_satellite_size: raw satellite side (its centre is the ``default_centre`` camera; default:
            SynthCity's ``raw_size`` when ``synthcity`` is given, else the official 1280).
        on_bad_record: ``raise`` (an invalid record is a ``DataValidationError`` naming file, record and
            field) | ``skip`` (invalid records are dropped, counted in ``data_report()``; on the command
            line ``data.on_bad_record=skip``); image_check: ``decode`` | ``header`` | ``none``
            (``gageo.data.validation``; the ``cmaloc`` config uses ``header``).
        unknown_fields: ``warn`` (record keys the reader does not know are counted per file, with the
            nearest known name, in one WARNING per file and in ``data_report()``) | ``error`` (fatal:
            ``DataValidationError`` naming file, record and field).
        require_validation: True (default): ``setup("fit" / "validate")`` raises ``DataError`` naming the
            file when a validation split has no usable record (empty, every record skipped, or none of
            ``setups``), or when no validation loader results at all; False: such a split is left out
            with a WARNING, and without any loader validation is off (no ``val/loss``, no best checkpoint;
            the test phase after training uses the last weights).
        image_check_cache: ``True`` (default: ``<root>/.gageo_cache/``, or the user cache when the root
            is read-only) | a folder | ``False``: where image-check results persist, keyed by file size
            and mtime; ``prepare_data`` fills it once (local rank 0), every rank's ``setup`` reads it.
        image_check_threads: threads of the image check (default: usable CPUs, at most 8).
        fixed_prompt_type: train with one prompt type only (default: one drawn per step, see prompt_draw).
        prompt_draw: ``step`` (official: the engine draws the type per step, the same on every rank) |
            ``batch`` (drawn in the collate from the batch's sample identities, per rank).
        seed: sampler / prompt-draw / worker seed.
        synthcity: SynthCity settings (mapping); when given, ``prepare_data`` generates / reuses the
            dataset at ``root`` with ``gageo.synthcity.ensure_dataset``.
        triplets: optional University-1652-style triplet JSONs, split name -> path (absolute or relative
            to ``root``), e.g. ``{"seen": "triplets/seen_triplets.json"}``; one ``<name>/g2d`` test loader
            each (and validation loaders when ``triplets_in_val``). ``triplet_root``: image root of
            their paths (default ``root``; University-1652: the ``University-Release`` folder).
        cvogl: optional zero-shot CVOGL test loaders: ``{"subsets": [CVOGL_SVI, CVOGL_DroneAerial],
            "splits": [val, test], "root": <CVOGL folder, default root>, "seg_root": <CVOGL-Seg folder,
            default the sibling CVOGL-Seg when it exists, else none (filled-box masks)>, "fov_deg": 90,
            "trust_pickle": false}``.
        pin_memory: None = when CUDA is available.
        multiprocessing_context: DataLoader worker start method (None = platform default, ``fork`` on
            Linux; ``spawn`` is the safest with third-party thread pools but starts slower).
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
        style: str = "eval",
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
        synthcity: Mapping[str, Any] | None = None,
        triplets: Mapping[str, str | Path] | None = None,
        triplet_root: str | Path | None = None,
        triplets_in_val: bool = False,
        cvogl: Mapping[str, Any] | None = None,
        pin_memory: bool | None = None,
        multiprocessing_context: str | None = None,
    ) -> None:
        super().__init__()
        self.root = Path(root)
        self.image_size = int(image_size)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size) if eval_batch_size is not None else self.batch_size
        self.num_workers = int(num_workers)
        self.prefetch_factor = prefetch_factor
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
        self.synthcity = dict(synthcity) if synthcity is not None else None
        if self.synthcity is not None:
            # SynthCity's own sizes: the training window matches its crop_sate scale
            from gageo.synthcity.settings import SynthCitySettings

            generated = SynthCitySettings.from_any(self.synthcity)
            crop_size = generated.crop_size if crop_size is None else crop_size
            raw_satellite_size = generated.raw_size if raw_satellite_size is None else raw_satellite_size
        self.crop_size = crop_size
        self.raw_satellite_size = int(raw_satellite_size) if raw_satellite_size is not None else 1280
        if on_bad_record not in ON_BAD_RECORD:
            raise ValueError(f"data.on_bad_record must be one of {ON_BAD_RECORD}, got {on_bad_record!r}")
        if unknown_fields not in UNKNOWN_FIELDS:
            raise ValueError(f"data.unknown_fields must be one of {UNKNOWN_FIELDS}, got {unknown_fields!r}")
        self.on_bad_record = on_bad_record
        self.unknown_fields = unknown_fields
        self.require_validation = bool(require_validation)
        self.image_check = image_check
        self.image_check_cache = image_check_cache
        self.image_check_threads = image_check_threads
        self.box_tolerance = float(box_tolerance)
        if fixed_prompt_type is not None and fixed_prompt_type not in PROMPT_TYPES:
            raise ValueError(f"fixed_prompt_type must be one of {PROMPT_TYPES}, got {fixed_prompt_type!r}")
        self.fixed_prompt_type = fixed_prompt_type
        if prompt_draw not in PROMPT_DRAWS:
            raise ValueError(f"data.prompt_draw must be one of {PROMPT_DRAWS}, got {prompt_draw!r}")
        self.prompt_draw = prompt_draw
        self.seed = int(seed)
        self.triplets = {k: Path(v) for k, v in triplets.items()} if triplets else {}
        self.triplet_root = Path(triplet_root) if triplet_root is not None else self.root
        self.triplets_in_val = bool(triplets_in_val)
        self.cvogl = dict(cvogl) if cvogl is not None else None
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else bool(pin_memory)
        self.multiprocessing_context = multiprocessing_context

        self.train_dataset: CMALocDataset | None = None
        self.train_sampler: MixedSetupSampler | None = None
        self._val: dict[str, Dataset] = {}
        self._test: dict[str, Dataset] = {}
        self._val_built = self._test_built = False
        # every dataset built so far, by annotation file (data_report)
        self._datasets: dict[str, Dataset] = {}
        self.loader_prompt_types: dict[str, tuple[str, ...]] = {}
        self._mean_box: torch.Tensor | None = None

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
        store = open_store(self.image_check_cache, self.root) if self.image_check != "none" else None
        if store is None:
            return
        for split, mode in self._image_check_splits(self._trainer_stage()):
            check_split_images(
                self.root, split, image_check=mode, image_check_cache=store, image_check_threads=self.image_check_threads,
            )

    def _trainer_stage(self) -> str | None:
        """``fit`` | ``validate`` | ``test`` | ``predict`` for the attached trainer's run, else None."""
        state = getattr(getattr(self, "trainer", None), "state", None)
        value = getattr(getattr(state, "fn", None), "value", None)
        return value if value in ("fit", "validate", "test", "predict") else None

    def _image_check_splits(self, stage: str | None) -> list[tuple[str, str]]:
        """(split, check mode) of the CMA-Loc splits read in ``stage`` (all for None): those ``setup``
        builds, plus for ``test`` the training split that ``mean_train_box`` reads with header checks."""
        splits = []
        if stage in (None, "fit"):
            splits.append(self.train_split)
        if stage in (None, "fit", "validate"):
            splits.extend(self.val_splits.values())
        if stage in (None, "test", "predict"):
            splits.extend(self.test_splits.values())
        pairs = [(split, self.image_check) for split in dict.fromkeys(splits)]
        if stage == "test" and self.train_split not in splits:
            pairs.append((self.train_split, "header"))
        return pairs

    def _register(self, dataset: Dataset) -> Dataset:
        """Remember ``dataset`` for ``data_report`` (by its annotation file; a re-read replaces it)."""
        source = getattr(dataset, "json_file", None) or getattr(dataset, "records_file", None)
        self._datasets[str(source)] = dataset
        return dataset

    def _dataset(self, split: str, style: str, crop: str | None = None) -> CMALocDataset:
        return self._register(CMALocDataset(
            self.root,
            split=split,
            image_size=self.image_size,
            style=style,
            crop=crop,
            crop_size=self.crop_size,
            raw_satellite_size=self.raw_satellite_size,
            missing_camera=self.missing_camera,
            on_bad_record=self.on_bad_record,
            unknown_fields=self.unknown_fields,
            image_check=self.image_check,
            image_check_cache=self.image_check_cache,
            image_check_threads=self.image_check_threads,
            box_tolerance=self.box_tolerance,
        ))

    @staticmethod
    def _no_records(dataset: Dataset, source: object) -> str | None:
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

    def _per_setup(self, splits: Mapping[str, str], style: str, role: str) -> dict[str, Dataset]:
        """One ``Subset`` per (split entry, setup), read in ``style``.

        ``role`` ``val`` | ``test``. A test split file without usable records raises ``DataError``; a
        validation split file without usable records for ``setups`` raises too under
        ``require_validation``, else it is left out with a WARNING.
        """
        loaders: dict[str, Dataset] = {}
        for name, split in splits.items():
            dataset = self._dataset(split, style)
            reason = self._no_records(dataset, dataset.json_file)
            if reason is None and role == "val" and not any(dataset.indices_of_setup(s) for s in self.setups):
                counts = dataset.counts_by_setup()
                reason = (f"{dataset.json_file} has no records of the setups {list(self.setups)} "
                          f"({', '.join(f'{k} {v}' for k, v in counts.items())})")
            if reason is not None:
                if role == "test":
                    raise DataError(f"test split {name!r} ({split}): {reason}; nothing to test. Fix the file, or "
                                    "leave the split out of data.test_splits")
                if self.require_validation:
                    raise DataError(self._no_validation_message(f"validation split {name!r} ({split}): {reason}"))
                log.warning("validation split %r (%s) left out: %s (data.require_validation=false)", name, split, reason)
                continue
            for setup in self.setups:
                indices = dataset.indices_of_setup(setup)
                if indices:
                    loaders[f"{name}/{setup}"] = Subset(dataset, indices)
                    self.loader_prompt_types[f"{name}/{setup}"] = PROMPT_TYPES
                else:
                    log.info("%s (%s) has no %s records; no loader %s/%s", split, dataset.json_file, setup, name, setup)
        return loaders

    @staticmethod
    def _no_validation_message(what: str) -> str:
        return (f"{what}. Validation needs at least one usable record: fix the file, or pass "
                "data.require_validation=false to train without validation (no val/loss and no best "
                "checkpoint; the test phase after training then uses the last weights)")

    def _triplets(self) -> dict[str, Dataset]:
        from gageo.data.university1652 import TripletDataset

        loaders: dict[str, Dataset] = {}
        for name, path in self.triplets.items():
            dataset = self._register(TripletDataset(
                path if path.is_absolute() else self.root / path,
                root=self.triplet_root,
                image_size=self.image_size,
                split=name,
                on_bad_record=self.on_bad_record,
                image_check=self.image_check,
                box_tolerance=self.box_tolerance,
                unknown_fields=self.unknown_fields,
            ))
            reason = self._no_records(dataset, dataset.json_file)
            if reason is not None:
                raise DataError(f"triplet split {name!r}: {reason}; nothing to evaluate. Fix the file, or leave "
                                "it out of data.triplets")
            loaders[f"{name}/g2d"] = dataset
            self.loader_prompt_types[f"{name}/g2d"] = TripletDataset.prompt_types
        return loaders

    def _cvogl(self) -> dict[str, Dataset]:
        if self.cvogl is None:
            return {}
        from gageo.data.cvogl import SUBSETS, CVOGLDataset

        known = {"subsets", "splits", "root", "seg_root", "fov_deg", "trust_pickle"}
        unknown = sorted(set(self.cvogl) - known)
        if unknown:
            raise ValueError(f"unknown cvogl setting(s) {unknown}; known: {sorted(known)}")
        root = Path(self.cvogl.get("root") or self.root)
        seg_root = self.cvogl.get("seg_root")
        if seg_root is None and (root.parent / "CVOGL-Seg").is_dir():
            seg_root = root.parent / "CVOGL-Seg"
        loaders: dict[str, Dataset] = {}
        for subset in self.cvogl.get("subsets", list(SUBSETS)):
            for split in self.cvogl.get("splits", ["test"]):
                dataset = CVOGLDataset(
                    root,
                    subset=subset,
                    split=split,
                    image_size=self.image_size,
                    seg_root=seg_root,
                    fov_deg=float(self.cvogl.get("fov_deg", 90.0)),
                    resize_library="pil" if self.style == "crossview" else "cv2",
                    on_bad_record=self.on_bad_record,
                    image_check=self.image_check,
                    box_tolerance=self.box_tolerance,
                    trust_pickle=bool(self.cvogl.get("trust_pickle", False)),
                )
                self._register(dataset)
                reason = self._no_records(dataset, dataset.records_file)
                if reason is not None:
                    raise DataError(f"CVOGL {subset} {split}: {reason}; nothing to evaluate. Fix the file, or "
                                    "leave it out of data.cvogl")
                name = f"{split}/{dataset.setup}"
                loaders[name] = dataset
                self.loader_prompt_types[name] = CVOGLDataset.prompt_types
        return loaders

    def setup(self, stage: str | None = None) -> None:
        # one shared in-memory copy of the image-check cache for the datasets built here (while referenced)
        store = open_store(self.image_check_cache, self.root) if self.image_check != "none" else None
        if stage in (None, "fit") and self.train_dataset is None:
            self.train_dataset = self._dataset(self.train_split, self.train_style)
            reason = self._no_records(self.train_dataset, self.train_dataset.json_file)
            if reason is not None:
                raise DataError(f"training split ({self.train_split}): {reason}; nothing to train on")
            pools = {s: self.train_dataset.indices_of_setup(s) for s in self.setups}
            counts = self.train_samples_per_epoch or {s: len(p) for s, p in pools.items()}
            missing = [s for s in counts if s not in self.setups]
            if missing:
                raise ValueError(f"train_samples_per_epoch names setups {missing} not in setups {self.setups}")
            empty = [s for s in counts if counts[s] > 0 and not pools.get(s)]
            if empty:
                raise ValueError(
                    f"train_samples_per_epoch asks for setups {empty} but {self.train_dataset.json_file} has no such records"
                )
            self.train_sampler = MixedSetupSampler(pools, counts, seed=self.seed)
            self.train_sampler.set_epoch(getattr(self, "_resume_epoch", 0))
            if len(self.train_sampler) == 0:
                raise ValueError(f"no training samples in {self.train_dataset.json_file} for setups {self.setups}")
            log.info(
                "training data %s: %d records (%s), %d samples per epoch (%s), %d skipped as invalid",
                self.train_dataset.json_file, len(self.train_dataset),
                ", ".join(f"{k} {len(v)}" for k, v in pools.items()), len(self.train_sampler),
                ", ".join(f"{k} {v}" for k, v in self.train_sampler.counts.items()),
                len({p.index for p in self.train_dataset.skipped}),
            )
        if stage in (None, "fit", "validate") and not self._val_built:
            self._val = self._per_setup(self.val_splits, self.val_style, role="val")
            if self.triplets_in_val:
                self._val.update(self._triplets())
            if self._val:
                log.info("validation loaders: %s", ", ".join(f"{k} ({len(v)})" for k, v in self._val.items()))
            elif self.require_validation:
                raise DataError(self._no_validation_message(
                    f"no validation loader: data.val_splits is {self.val_splits or 'empty'}"))
            else:
                log.warning("validation is off: no validation loader (data.require_validation=false): no val/loss "
                            "and no best checkpoint; the test phase after training uses the last weights")
            self._val_built = True
        if stage in (None, "test", "predict") and not self._test_built:
            self._test = self._per_setup(self.test_splits, self.style, role="test")
            self._test.update(self._triplets())
            self._test.update(self._cvogl())
            self._test_built = True
            log.info("test loaders: %s", ", ".join(f"{k} ({len(v)})" for k, v in self._test.items()) or "none")
        del store  # released: the datasets keep their records, not the cache

    @property
    def val_loader_names(self) -> list[str]:
        if not self._val_built:
            self.setup("validate")
        return list(self._val)

    @property
    def test_loader_names(self) -> list[str]:
        if not self._test_built:
            self.setup("test")
        return list(self._test)

    def data_report(self) -> dict[str, dict]:
        """What the data layer dropped or ignored, per annotation file, for every dataset built so far.

        JSON-serialisable (plain dicts, ints, strings); files with nothing to report are left out::

            {"skipped": {<file>: {<reason>: <problems>, ...}},        # on_bad_record=skip
             "skipped_records": {<file>: {"skipped": <records>, "total": <records in the file>}},
             "unknown_fields": {<file>: {<field>: {"count": <records>, "nearest": <known field> | None}}}}

        ``<file>`` is the annotation file as a string (CMA-Loc / triplet JSON, CVOGL ``.pth``); reasons are
        ``RecordProblem.reason`` (``missing image``, ``non-finite``, ``bad rle``, ...), counted per problem
        (a record with two problems counts under both); ``skipped_records`` counts records. Datasets are
        those ``setup`` built (train, validation, test, triplet, CVOGL) and the one ``mean_train_box``
        reads; every DDP rank returns the same report.
        """
        skipped: dict[str, dict[str, int]] = {}
        records: dict[str, dict[str, int]] = {}
        unknown: dict[str, dict[str, dict]] = {}
        for source, dataset in self._datasets.items():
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

    def mean_train_box(self) -> torch.Tensor | None:
        """Mean training target box, normalised cxcywh [4] (one deterministic pass of the training crops).

        Only the geometry is computed (no pixel is decoded; outside training the records are read with
        header-only image checks); crops use a generator seeded by ``seed``. None when ``root`` has no
        training annotation file (e.g. a zero-shot CVOGL root): there is no baseline then.
        """
        if self._mean_box is None:
            dataset = self.train_dataset
            if dataset is None:
                from gageo.data.cmaloc import SPLIT_FILES

                if not (self.root / "json" / SPLIT_FILES.get(self.train_split, self.train_split)).is_file():
                    log.warning("no training annotations under %s: mean_train_box() is None", self.root / "json")
                    return None
                dataset = self._register(CMALocDataset(
                    self.root, split=self.train_split, image_size=self.image_size, style=self.train_style,
                    crop_size=self.crop_size, raw_satellite_size=self.raw_satellite_size,
                    missing_camera=self.missing_camera,
                    on_bad_record=self.on_bad_record, image_check="header" if self.image_check != "none" else "none",
                    image_check_cache=self.image_check_cache, image_check_threads=self.image_check_threads,
                    box_tolerance=self.box_tolerance, unknown_fields=self.unknown_fields,
                ))
            indices = sorted(i for s in self.setups for i in dataset.indices_of_setup(s))
            if not indices:
                raise ValueError(f"no training records in {dataset.json_file} to average")
            generator = torch.Generator().manual_seed(self.seed)
            boxes = torch.stack([dataset.target_box(i, generator) for i in indices])
            self._mean_box = boxes.mean(dim=0)
        return self._mean_box.clone()

    # ------------------------------------------------------------------ loaders
    def _loader_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"num_workers": self.num_workers, "pin_memory": self.pin_memory}
        if self.num_workers > 0:
            kwargs["persistent_workers"] = True
            kwargs["worker_init_fn"] = limit_worker_threads
            if self.multiprocessing_context is not None:
                kwargs["multiprocessing_context"] = self.multiprocessing_context
            if self.prefetch_factor is not None:
                kwargs["prefetch_factor"] = int(self.prefetch_factor)
        return kwargs

    def train_dataloader(self) -> DataLoader:
        if self.train_dataset is None:
            self.setup("fit")
        return DataLoader(
            self.train_dataset,
            batch_size=self.batch_size,
            sampler=self.train_sampler,
            drop_last=True,
            collate_fn=TrainingCollate(seed=self.seed, fixed_prompt_type=self.fixed_prompt_type,
                                       draw=self.prompt_draw),
            generator=torch.Generator().manual_seed(self.seed),
            **self._loader_kwargs(),
        )

    def _eval_loaders(self, datasets: Mapping[str, Dataset]) -> list[DataLoader]:
        # under DDP every sample is evaluated once (no padded repeats): metrics equal a single process's
        sharded = _distributed_world() > 1
        return [
            DataLoader(
                dataset,
                batch_size=self.eval_batch_size,
                sampler=EvalShardSampler(dataset) if sharded else None,
                shuffle=False,
                drop_last=False,
                collate_fn=evaluation_collate,
                **self._loader_kwargs(),
            )
            for dataset in datasets.values()
        ]

    def val_dataloader(self) -> list[DataLoader]:
        if not self._val_built:
            self.setup("validate")
        return self._eval_loaders(self._val)

    def test_dataloader(self) -> list[DataLoader]:
        if not self._test_built:
            self.setup("test")
        return self._eval_loaders(self._test)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {"sampler_epoch": self.train_sampler.epoch if self.train_sampler is not None else 0}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._resume_epoch = int(state_dict.get("sampler_epoch", 0))
        if self.train_sampler is not None:
            self.train_sampler.set_epoch(self._resume_epoch)
