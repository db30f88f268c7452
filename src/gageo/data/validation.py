"""Set-up-time validation of dataset records, so that bad input fails before training, in the main process.

Each reader turns its annotation file into a list of records and runs them through the checks here:
missing or unreadable images, RLE sizes that disagree with their image, malformed RLE counts, boxes with
non-positive size or lying outside the image by more than a tolerance, non-finite numbers, points outside
the image and missing / mistyped fields. Every problem is a ``RecordProblem`` naming the annotation file,
the record index and the field. ``on_bad_record="raise"`` (default) raises ``DataValidationError``
listing them; ``"skip"`` drops the bad records and logs how many were skipped and why (on the command
line: ``data.on_bad_record=skip``). Numbers must also be finite after the float32 conversion the loaders
apply (a JSON integer too large for a float is reported, never raised as an ``OverflowError``).

Unknown record fields (``unknown_field_report``): every key of a record that its reader's schema does not
know (e.g. a misspelled ``relative_r,,oll``) is counted per annotation file. ``unknown_fields="warn"``
(default) logs one WARNING per file listing each unknown field, its count and the nearest known field
name (``difflib.get_close_matches``; ``relative_r,,oll`` -> ``relative_roll``); ``"error"`` raises a
``DataValidationError`` naming the file, the record index and the field. The counts are returned so
that ``GeoLocDataModule.data_report`` can publish them.

Image checks (``image_check``), once per image file:

* ``"decode"``: the whole file is decoded (PIL ``load``); catches anything PIL cannot decode, including
  corrupt pixel data in the middle of a file. Costs a full decode per image.
* ``"header"``: the header is parsed (format and size, no pixel data) and, for JPEG / PNG, the file's
  last 4 KiB must hold the end marker (JPEG ``FFD9``, PNG ``IEND``), which catches files cut short (an
  interrupted copy or download, the usual kind of damage). Corrupt data *inside* a complete file passes;
  ``"decode"`` catches it. At load time PIL (the ``crossview`` style) still fails with a ``DataError``
  naming the file; OpenCV (the ``eval`` style) decodes a damaged JPEG with a grey fill and only warns.
* ``"none"``: nothing is opened; sizes are read lazily from the headers when a sample is loaded.

Checks run on a thread pool (``threads``) with progress: a rich bar when stderr is a terminal, else a log
line every 15 s (count / total, rate, time left), on rank 0 only. Results can persist in an
``ImageCheckStore`` (one JSON file per dataset root, by default ``<root>/.gageo_cache/image_check.json``),
keyed per image by its path relative to the root, file size, ``mtime_ns`` and check mode; a ``decode``
result also satisfies a ``header`` query, not the reverse. Later runs, and the other ranks of a DDP run
(``GeoLocDataModule.prepare_data`` fills it on local rank 0 before every rank's ``setup``), then only
``stat`` each file. A changed file (size or mtime) is checked again; failures are never cached.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import logging
import math
import os
import stat as stat_module
import sys
import tempfile
import threading
import time
import weakref
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from gageo.data.transforms import DataError

log = logging.getLogger(__name__)

ON_BAD_RECORD = ("raise", "skip")
UNKNOWN_FIELDS = ("warn", "error")
SKIP_ADVICE = "to drop them, pass data.on_bad_record=skip on the command line, or on_bad_record='skip' in Python"
IMAGE_CHECKS = ("decode", "header", "none")
TAIL_BYTES = 4096  # the header check looks for the JPEG / PNG end marker in this many last bytes
END_MARKERS = {"JPEG": b"\xff\xd9", "MPO": b"\xff\xd9", "PNG": b"IEND"}
CACHE_FOLDER = ".gageo_cache"
CACHE_FILE = "image_check.json"
CACHE_FORMAT = 1
PROGRESS_EVERY_S = 15.0
_BATCH = 128  # images per thread-pool task


@dataclass(frozen=True)
class RecordProblem:
    """One reason why one record cannot be used."""

    file: str
    index: int
    field: str
    reason: str  # short category used in the skip summary
    message: str

    def __str__(self) -> str:
        return f"{self.file}: record {self.index}: field '{self.field}': {self.message}"


class DataValidationError(DataError):
    """Raised at set-up time when records are bad and ``on_bad_record="raise"`` (or have unknown fields and
    ``unknown_fields="error"``). ``advice`` replaces the default hint (how to skip bad records)."""

    def __init__(self, problems: list[RecordProblem], total: int, advice: str | None = None) -> None:
        self.problems = problems
        shown = "\n  ".join(str(p) for p in problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        n_bad = len({(p.file, p.index) for p in problems})
        super().__init__(
            f"{n_bad} of {total} records are invalid ({advice or SKIP_ADVICE}):\n  {shown}{more}"
        )


class ImageCheckError(DataError):
    """The image-check cache setting is invalid."""


def process_rank() -> int:
    """Global rank of this process (torch.distributed when initialised, else the launcher's env), 0 alone."""
    try:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return int(dist.get_rank())
    except Exception:  # pragma: no cover - a broken torch.distributed must not break validation
        pass
    for name in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        value = os.environ.get(name, "")
        if value.isdigit():
            return int(value)
    return 0


def default_threads() -> int:
    """Image-check threads: the CPUs this process may use, at most 8."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus))


def user_cache_home() -> Path:
    """Where a cache goes when the dataset root is read-only: ``$XDG_CACHE_HOME/gageo`` (``~/.cache/gageo``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gageo" / "image_check"


def _root_id(root: Path) -> str:
    resolved = str(Path(root).expanduser().resolve())
    return f"{Path(resolved).name or 'root'}-{hashlib.sha1(resolved.encode()).hexdigest()[:12]}"


def _read_only_reason(folder: Path) -> str | None:
    """Why nothing should be written in ``folder`` (or its nearest existing parent), or None.

    Besides ``os.access``, a folder without any write permission bit counts as read-only, so that a
    process running as root (which ``os.access`` lets write anywhere) leaves a read-only dataset alone.
    """
    for candidate in (folder, *folder.parents):
        try:
            st = os.stat(candidate)
        except FileNotFoundError:
            continue
        except OSError as exc:
            return f"{candidate}: {exc}"
        if not stat_module.S_ISDIR(st.st_mode):
            return f"{candidate} is not a folder"
        if not st.st_mode & 0o222 or not os.access(candidate, os.W_OK):
            return f"{candidate} is read-only"
        return None
    return f"{folder}: no existing parent folder"


# An entry: (file size, mtime_ns, mode, width, height).
Entry = tuple[int, int, str, int, int]


class ImageCheckStore:
    """Persistent image-check results of one dataset root (see the module docstring).

    ``folder=None``: ``<root>/.gageo_cache/image_check.json``, falling back (with a warning) to
    ``user_cache_home()/image_check-<root name>-<hash>.json`` when the root is not writable; both are read.
    ``folder=<dir>``: ``<dir>/image_check-<root name>-<hash>.json`` only (one folder can serve many roots).
    Writes are atomic (temporary file in the same folder, then ``os.replace``) and merge what is on disk
    at that moment, so concurrent writers never leave a torn file; at worst one writer's new entries are
    lost, and those images are checked again next time. Use ``open_store`` to share one instance per
    process while it is alive.
    """

    def __init__(self, root: str | Path, folder: str | Path | None = None) -> None:
        self.root = Path(root)
        if folder is None:
            fallback = user_cache_home() / f"image_check-{_root_id(self.root)}.json"
            self.locations = [self.root / CACHE_FOLDER / CACHE_FILE, fallback]
        else:
            self.locations = [Path(folder).expanduser() / f"image_check-{_root_id(self.root)}.json"]
        self.path: Path | None = None  # where the entries were last read from / written to
        self.entries: dict[str, Entry] = {}
        self._new: dict[str, Entry] = {}
        self._lock = threading.Lock()
        self._warned = False
        for location in self.locations:
            loaded = self._read(location)
            if loaded:
                for key, entry in loaded.items():
                    self.entries.setdefault(key, entry)
                self.path = self.path or location

    # ------------------------------------------------------------------ keys and entries
    def key(self, path: Path) -> str:
        """The path relative to the root (``urban/<city>/mono/<name>``), absolute when outside it."""
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return Path(path).as_posix()

    def lookup(self, key: str, size: int, mtime_ns: int, mode: str) -> tuple[int, int] | None:
        """(width, height) when ``key`` was checked at this size and mtime with ``mode`` or stronger."""
        entry = self.entries.get(key)
        if entry is None or entry[0] != size or entry[1] != mtime_ns:
            return None
        if mode == "decode" and entry[2] != "decode":
            return None
        return entry[3], entry[4]

    def record(self, key: str, size: int, mtime_ns: int, mode: str, width_height: tuple[int, int]) -> None:
        entry = (int(size), int(mtime_ns), mode, int(width_height[0]), int(width_height[1]))
        with self._lock:
            self.entries[key] = entry
            self._new[key] = entry

    @property
    def dirty(self) -> bool:
        return bool(self._new)

    # ------------------------------------------------------------------ disk
    @staticmethod
    def _read(location: Path) -> dict[str, Entry]:
        try:
            with open(location, encoding="utf-8") as handle:
                data = json.load(handle)
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            log.warning("ignoring unreadable image-check cache %s (%s); its images are checked again", location, exc)
            return {}
        if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT or not isinstance(data.get("folders"), dict):
            log.warning("ignoring image-check cache %s: not format %d", location, CACHE_FORMAT)
            return {}
        entries: dict[str, Entry] = {}
        for folder, files in data["folders"].items():
            if not isinstance(files, dict):
                continue
            for name, value in files.items():
                if (
                    isinstance(value, list)
                    and len(value) == 5
                    and value[2] in ("decode", "header")
                    and all(isinstance(v, int) for i, v in enumerate(value) if i != 2)
                ):
                    entries[f"{folder}/{name}" if folder else name] = tuple(value)  # type: ignore[assignment]
        return entries

    @staticmethod
    def _serialise(entries: dict[str, Entry], root: Path) -> dict:
        folders: dict[str, dict[str, list]] = {}
        for key in sorted(entries):
            folder, _, name = key.rpartition("/")
            folders.setdefault(folder, {})[name] = list(entries[key])
        return {"format": CACHE_FORMAT, "root": str(root), "folders": folders}

    def save(self) -> Path | None:
        """Write new entries (merged with the file's current content) atomically; the path, or None."""
        if not self._new:
            return self.path
        errors = []
        for location in self.locations:
            tmp_name = None
            refusal = _read_only_reason(location.parent)
            if refusal is not None:
                errors.append(refusal)
                continue
            try:
                location.parent.mkdir(parents=True, exist_ok=True)
                with self._lock:
                    merged = self._read(location)
                    merged.update(self._new)
                    for key, entry in self.entries.items():
                        merged.setdefault(key, entry)
                    payload = self._serialise(merged, self.root)
                    new_count = len(self._new)
                with tempfile.NamedTemporaryFile(
                    "w", encoding="utf-8", dir=location.parent, prefix=f".{location.name}.", suffix=".tmp", delete=False
                ) as handle:
                    tmp_name = handle.name
                    json.dump(payload, handle, separators=(",", ":"))
                os.chmod(tmp_name, 0o644)  # NamedTemporaryFile makes 0600; other users' ranks read it too
                os.replace(tmp_name, location)
                tmp_name = None
            except OSError as exc:
                errors.append(f"{location}: {exc}")
                continue
            finally:
                if tmp_name is not None:
                    try:
                        os.unlink(tmp_name)
                    except OSError:
                        pass
            with self._lock:
                self._new.clear()
            if location != self.locations[0] and not self._warned:
                log.warning(
                    "image-check cache: cannot write under the dataset root (%s); wrote %s instead "
                    "(set image_check_cache to a folder to choose)", errors[0], location,
                )
                self._warned = True
            self.path = location
            log.debug("image-check cache: %d new entries written to %s", new_count, location)
            return location
        log.warning("image-check cache not written (%s); later runs check these images again", "; ".join(errors))
        return None


_OPEN_STORES: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def open_store(setting: object, root: str | Path) -> ImageCheckStore | None:
    """The store a setting names: ``True`` / ``"auto"`` -> the default location under ``root``;
    ``False`` / ``None`` / ``"off"`` -> no cache; a folder path -> that folder; a store -> itself.

    While a returned store is referenced, later calls for the same location get the same instance, so
    the datasets of one set-up share one copy of the entries instead of re-reading the file.
    """
    if isinstance(setting, ImageCheckStore):
        return setting
    if setting is None or setting is False:
        return None
    folder: str | Path | None
    if setting is True:
        folder = None
    elif isinstance(setting, (str, Path)):
        text = str(setting).strip()
        if text.lower() in ("", "off", "none", "false", "no", "0"):
            return None
        folder = None if text.lower() in ("auto", "true", "on", "yes", "1") else text
    else:
        raise ImageCheckError(f"image_check_cache must be true, false or a folder path, got {setting!r}")
    key = (str(Path(root).expanduser().resolve()), None if folder is None else str(Path(folder).expanduser().resolve()))
    store = _OPEN_STORES.get(key)
    if store is None:
        store = ImageCheckStore(root, folder)
        _OPEN_STORES[key] = store
    return store


# ---------------------------------------------------------------------- one image
def probe_image(path: Path, mode: str) -> tuple[int, int] | str:
    """(width, height) after a ``header`` or ``decode`` check, or an error message naming the file."""
    try:
        with Image.open(path) as im:
            size = (int(im.size[0]), int(im.size[1]))
            if mode == "decode":
                im.load()  # full decode: catches truncated / corrupt pixel data
            else:
                marker = END_MARKERS.get(im.format or "")
                if marker is not None:
                    fp = im.fp
                    end = fp.seek(0, os.SEEK_END)
                    fp.seek(max(0, end - TAIL_BYTES))
                    if marker not in fp.read(TAIL_BYTES):
                        return (
                            f"cannot decode image {path}: {im.format} file looks truncated (no end marker in its "
                            f"last {TAIL_BYTES} bytes)"
                        )
            return size
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        return f"cannot decode image {path}: {exc}"


class _Progress:
    """Count / total, rate and time left: a rich bar on a terminal, else a log line every ``every_s``."""

    def __init__(self, total: int, desc: str, every_s: float | None = None) -> None:
        self.total, self.desc = total, desc
        self.every_s = PROGRESS_EVERY_S if every_s is None else every_s
        self.done = 0
        self.start = self.last = time.perf_counter()
        self.show = process_rank() == 0
        self._bar = None
        if self.show and total > 0 and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                ProgressColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.text import Text

            class RateColumn(ProgressColumn):
                def render(self, task) -> Text:  # noqa: ANN001
                    return Text(f"{task.speed:,.0f} img/s" if task.speed else "- img/s")

            self._bar = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), RateColumn(),
                TimeElapsedColumn(), TextColumn("elapsed,"), TimeRemainingColumn(), TextColumn("left"),
                console=Console(stderr=True),
            )
            self._bar.start()
            self._task = self._bar.add_task(desc, total=total)

    def advance(self, count: int) -> None:
        self.done += count
        if self._bar is not None:
            self._bar.update(self._task, advance=count)
            return
        now = time.perf_counter()
        if self.show and now - self.last >= self.every_s and self.done < self.total:
            self.last = now
            rate = self.done / max(now - self.start, 1e-9)
            log.info(
                "%s: %d / %d images (%.0f%%), %.0f images/s, about %.0f s left",
                self.desc, self.done, self.total, 100.0 * self.done / self.total, rate, (self.total - self.done) / rate,
            )

    def close(self) -> float:
        if self._bar is not None:
            self._bar.stop()
        return time.perf_counter() - self.start


class ImageInfoCache:
    """Checks each image file once (existence, readability) and remembers its (width, height).

    ``mode``: ``decode`` | ``header`` | ``none`` (module docstring). ``store``: an ``ImageCheckStore`` (or
    None) whose entries spare the check of an unchanged file. ``threads``: thread-pool size of
    ``check_all`` (default ``default_threads()``; raise it on a network filesystem, where opening a
    file is mostly waiting). Counters: ``opened`` (files opened), ``from_cache`` (answered by the store),
    ``bad`` (failures), ``seconds`` (time in ``check_all``).
    """

    def __init__(self, mode: str = "decode", store: ImageCheckStore | None = None, threads: int | None = None) -> None:
        if mode not in IMAGE_CHECKS:
            raise ValueError(f"image check mode must be one of {IMAGE_CHECKS}, got {mode!r}")
        if threads is not None and int(threads) < 1:
            raise ValueError(f"image check threads must be >= 1, got {threads}")
        self.mode = mode
        self.store = store if mode != "none" else None
        self.threads = int(threads) if threads is not None else default_threads()
        self._sizes: dict[Path, tuple[int, int] | str] = {}
        self.opened = self.from_cache = self.bad = 0
        self.seconds = 0.0

    def size(self, path: Path) -> tuple[int, int] | str:
        """(width, height), or an error message string when the file is missing / unreadable."""
        path = Path(path)
        if path not in self._sizes:
            result, how = self._check(path)
            self._count(how, result)
            self._sizes[path] = result
        return self._sizes[path]

    def _count(self, how: str, result: tuple[int, int] | str) -> None:
        if how == "cache":
            self.from_cache += 1
        elif how == "opened":
            self.opened += 1
        if isinstance(result, str):
            self.bad += 1

    def _check(self, path: Path) -> tuple[tuple[int, int] | str, str]:
        """(result, how) with how in ``cache`` | ``opened`` | ``missing``."""
        try:
            st = os.stat(path)
        except (FileNotFoundError, NotADirectoryError):
            return f"image file not found: {path}", "missing"
        except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the name
            return f"cannot read image {path!r}: {exc}", "missing"
        if not stat_module.S_ISREG(st.st_mode):
            return f"image file not found: {path}", "missing"
        key = None
        if self.store is not None:
            key = self.store.key(path)
            cached = self.store.lookup(key, st.st_size, st.st_mtime_ns, self.mode)
            if cached is not None:
                return cached, "cache"
        result = probe_image(path, self.mode)
        if key is not None and not isinstance(result, str):
            self.store.record(key, st.st_size, st.st_mtime_ns, self.mode, result)
        return result, "opened"

    def _check_batch(self, paths: list[Path]) -> list[tuple[tuple[int, int] | str, str]]:
        return [self._check(p) for p in paths]

    def check_all(self, paths: Iterable[str | Path], desc: str = "image check") -> None:
        """Check every not-yet-seen image of ``paths`` (on the thread pool, with progress), then save the store."""
        if self.mode == "none":
            return
        todo = [p for p in dict.fromkeys(Path(p) for p in paths) if p not in self._sizes]
        if not todo:
            return
        opened0, cached0, bad0 = self.opened, self.from_cache, self.bad
        rank0 = process_rank() == 0
        if rank0:
            log.info(
                "%s: checking %d images (%s check, %d threads, cache %s)", desc, len(todo), self.mode, self.threads,
                "off" if self.store is None else (self.store.path or self.store.locations[0]),
            )
        progress = _Progress(len(todo), desc)
        batches = [todo[i : i + _BATCH] for i in range(0, len(todo), _BATCH)]
        try:
            if self.threads > 1 and len(batches) > 1:
                from concurrent.futures import ThreadPoolExecutor

                pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="image-check")
                try:
                    self._collect(batches, pool.map(self._check_batch, batches), progress)
                finally:  # on Ctrl-C / an error, drop the queued batches instead of finishing them
                    pool.shutdown(wait=True, cancel_futures=True)
            else:
                self._collect(batches, map(self._check_batch, batches), progress)
        finally:
            elapsed = progress.close()
            self.seconds += elapsed
        written = self.store.save() if self.store is not None and self.store.dirty else None
        opened, cached, bad = self.opened - opened0, self.from_cache - cached0, self.bad - bad0
        (log.info if rank0 else log.debug)(
            "%s: %d images in %.1f s (%.0f images/s): %d from the cache, %d opened (%s check), %d bad%s",
            desc, len(todo), elapsed, len(todo) / max(elapsed, 1e-9), cached, opened, self.mode, bad,
            f"; cache written to {written}" if written else "",
        )

    def _collect(self, batches: list[list[Path]], results: Iterable, progress: _Progress) -> None:
        for batch, batch_results in zip(batches, results):
            for path, (result, how) in zip(batch, batch_results):
                self._sizes[path] = result
                self._count(how, result)
            progress.advance(len(batch))

    def release(self) -> None:
        """Save what is new, then drop the store and the per-path memo (keeps pickled datasets small)."""
        if self.store is not None and self.store.dirty:
            self.store.save()
        self.store = None
        self._sizes = {}


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _finite(value: int | float) -> bool:
    """True when ``value`` is finite as a float32 (what the loaders store); a huge JSON integer, which
    ``float()`` cannot hold, is not."""
    try:
        number = float(value)
    except OverflowError:
        return False
    return math.isfinite(number) and abs(number) <= FLOAT32_MAX


def _short(value: object, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a record can hold arbitrarily large junk)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 5] + " ...)"


def _string_runs(counts: str) -> np.ndarray | str:
    """Run lengths of a COCO compressed-RLE string (pycocotools ``rleFrString``, vectorised), or a reason."""
    try:
        raw = np.frombuffer(counts.encode("ascii"), dtype=np.uint8)
    except UnicodeEncodeError:
        return "the counts string is not ASCII"
    if raw.size == 0:
        return np.zeros(0, dtype=np.int64)
    if raw.min() < 48 or raw.max() > 111:
        return "the counts string has characters outside the COCO RLE alphabet ('0' to 'o')"
    code = raw.astype(np.int64) - 48
    more = (code & 0x20) != 0
    if more[-1]:
        return "the counts string ends in the middle of a number"
    ends = np.flatnonzero(~more)
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts + 1
    if lengths.max() > 12:
        return "a run length in the counts string is too large"
    digit = np.arange(raw.size) - np.repeat(starts, lengths)
    values = np.add.reduceat((code & 0x1F) << (5 * digit), starts)
    negative = (code[ends] & 0x10) != 0
    values = np.where(negative, values - (np.int64(1) << (5 * lengths)), values)
    # rleFrString: from the 4th number on, each is a difference to the number two places before
    runs = values.copy()
    runs[2::2] = np.cumsum(values[2::2])
    runs[1::2] = np.cumsum(values[1::2])
    return runs


def rle_problem(counts: str | list, height: int, width: int) -> str | None:
    """Why ``counts`` cannot be the COCO RLE of an ``height x width`` mask, or None.

    Valid: non-negative run lengths summing to ``height * width`` (what ``pycocotools`` encodes). Cheaper
    than decoding (no ``H x W`` buffer, about 10x on a 1280² mask) and stricter: pycocotools decodes a
    string whose runs fall short of ``H x W`` without complaint, leaving the rest of the mask undefined.
    """
    if isinstance(counts, list):
        if not all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
            return "uncompressed counts must be integers"
        try:
            runs = np.asarray(counts, dtype=np.int64)
        except OverflowError:
            return "a run length is too large"
    else:
        runs = _string_runs(counts)
        if isinstance(runs, str):
            return runs
    if runs.size and int(runs.min()) < 0:
        return "negative run length"
    total = int(runs.sum())
    if total != height * width:
        return f"run lengths sum to {total}, not H x W = {height * width}"
    return None


class RecordChecker:
    """Collects problems for one record; helpers return the parsed value or None when bad."""

    def __init__(self, file: str, index: int, record: object) -> None:
        self.file = file
        self.index = index
        self.record = record if isinstance(record, dict) else {}
        self.problems: list[RecordProblem] = []
        if not isinstance(record, dict):
            self.add("<record>", "type", f"expected a JSON object, got {type(record).__name__}")

    def add(self, field: str, reason: str, message: str) -> None:
        self.problems.append(RecordProblem(self.file, self.index, field, reason, message))

    def string(self, *names: str, required: bool = True) -> str | None:
        for name in names:
            if name in self.record:
                value = self.record[name]
                if not isinstance(value, str) or not value:
                    self.add(name, "type", f"expected a non-empty string, got {_short(value)}")
                    return None
                if "\x00" in value:
                    self.add(name, "type", f"the string {value!r} holds a NUL character")
                    return None
                return value
        if required:
            self.add(names[0], "missing field", "required field is missing")
        return None

    def number(self, name: str, required: bool = False) -> float | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if not _is_number(value):
            self.add(name, "type", f"expected a number, got {_short(value)}")
            return None
        if not _finite(value):
            self.add(name, "non-finite", f"value {_short(value)} is not finite (as a float32)")
            return None
        return float(value)

    def optional_string(self, name: str) -> str | None:
        """A string field that may be absent or null (grouping keys such as ``size_category``)."""
        value = self.record.get(name)
        if value is not None and not isinstance(value, str):
            self.add(name, "type", f"expected a string or null, got {_short(value)}")
            return None
        return value

    def vector(self, name: str, length: int, required: bool = True) -> np.ndarray | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if isinstance(value, dict) and set(value) >= {"x", "y"} and length == 2:
            value = [value["x"], value["y"]]
        if not isinstance(value, (list, tuple)) or len(value) != length or not all(_is_number(v) for v in value):
            self.add(name, "type", f"expected a list of {length} numbers, got {_short(value)}")
            return None
        if not all(_finite(v) for v in value):
            self.add(name, "non-finite", f"non-finite number (as a float32) in {_short(list(value))}")
            return None
        return np.asarray(value, dtype=np.float64)

    def rle(self, name: str, image_size: tuple[int, int] | None, required: bool = True) -> dict | None:
        """Checks a COCO RLE; its ``size`` ([H, W]) must equal the image's size."""
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if (
            not isinstance(value, dict)
            or "size" not in value
            or "counts" not in value
            or not isinstance(value["counts"], (str, list))
            or not isinstance(value["size"], (list, tuple))
            or len(value["size"]) != 2
        ):
            self.add(name, "type", "expected a COCO RLE {'size': [H, W], 'counts': ...}")
            return None
        height, width = value["size"]
        if not all(_is_number(v) and _finite(v) and float(v).is_integer() and v >= 0 for v in (height, width)):
            self.add(name, "type", f"RLE size must be two non-negative integers [H, W], got {_short(value['size'])}")
            return None
        height, width = int(height), int(width)
        if image_size is not None and (width, height) != tuple(image_size):
            self.add(
                name,
                "rle size mismatch",
                f"RLE size [H, W] = [{height}, {width}] disagrees with its image "
                f"({image_size[1]} x {image_size[0]}, H x W)",
            )
            return None
        problem = rle_problem(value["counts"], height, width)
        if problem is not None:
            self.add(name, "bad rle", f"malformed RLE counts: {problem}")
            return None
        return value

    def box_xywh(self, name: str, image_size: tuple[int, int] | None, tolerance: float) -> np.ndarray | None:
        """Checks a pixel xywh box: positive size, within the image up to ``tolerance`` x its size."""
        box = self.vector(name, 4)
        if box is None:
            return None
        if box[2] <= 0 or box[3] <= 0:
            self.add(name, "non-positive box", f"box {box.tolist()} has non-positive width or height")
            return None
        if image_size is not None:
            width, height = image_size
            tol_x, tol_y = tolerance * width, tolerance * height
            x1, y1, x2, y2 = box[0], box[1], box[0] + box[2], box[1] + box[3]
            if x1 < -tol_x or y1 < -tol_y or x2 > width + tol_x or y2 > height + tol_y:
                self.add(
                    name,
                    "box outside image",
                    f"box xywh {box.tolist()} extends outside the {width}x{height} image by more than "
                    f"the tolerance ({tolerance:g} of the image size)",
                )
                return None
            if min(x2, width) <= max(x1, 0) or min(y2, height) <= max(y1, 0):
                self.add(name, "box outside image", f"box xywh {box.tolist()} does not overlap the image")
                return None
        return box

    def point(self, name: str, image_size: tuple[int, int] | None, required: bool = True) -> np.ndarray | None:
        point = self.vector(name, 2, required=required)
        if point is None or image_size is None:
            return point
        width, height = image_size
        if not (0 <= point[0] <= width and 0 <= point[1] <= height):
            self.add(name, "point outside image", f"point {point.tolist()} is outside the {width}x{height} image")
            return None
        return point

    def image(self, field: str, path: Path, cache: ImageInfoCache) -> tuple[int, int] | None:
        if cache.mode == "none":
            return None
        size = cache.size(path)
        if isinstance(size, str):
            self.add(field, "missing image" if "not found" in size else "undecodable image", size)
            return None
        return size


def resolve_bad_records(
    problems: list[RecordProblem], total: int, on_bad_record: str, source: str
) -> set[int]:
    """Raise (``"raise"``) or log a summary and return the indices to drop (``"skip"``)."""
    if on_bad_record not in ON_BAD_RECORD:
        raise ValueError(f"on_bad_record must be one of {ON_BAD_RECORD}, got {on_bad_record!r}")
    if not problems:
        return set()
    if on_bad_record == "raise":
        raise DataValidationError(problems, total)
    bad = {p.index for p in problems}
    reasons = Counter(p.reason for p in problems)
    summary = ", ".join(f"{reason}: {count}" for reason, count in reasons.most_common())
    log.warning("%s: skipping %d of %d records (%s)", source, len(bad), total, summary)
    return bad


def skip_counts(problems: Iterable[RecordProblem]) -> dict[str, int]:
    """Problems per reason (``RecordProblem.reason``), most frequent first: the skip summary as data."""
    return dict(Counter(p.reason for p in problems).most_common())


_WARNED_UNKNOWN: set[tuple] = set()  # (file, size, mtime_ns, fields): warn once per file and process


def unknown_field_report(
    records: list, known: Iterable[str], source: str, mode: str = "warn", reader: str = "record"
) -> dict[str, dict]:
    """Count the keys of ``records`` (the dict ones) that are not in ``known``; report them once per file.

    Returns ``{field: {"count": records holding it, "nearest": closest known name or None}}`` (empty when
    every key is known). ``mode="warn"``: one WARNING for the file (rank 0; once per file and process
    while the file is unchanged); ``"error"``: ``DataValidationError`` with one problem per (record,
    unknown field), each naming ``source``, the record index and the field.
    """
    if mode not in UNKNOWN_FIELDS:
        raise ValueError(f"unknown_fields must be one of {UNKNOWN_FIELDS}, got {mode!r}")
    known = frozenset(known)
    counts: Counter[str] = Counter()
    first: dict[str, list[int]] = {}
    for index, record in enumerate(records):
        if not isinstance(record, dict):
            continue
        for key in record:
            if key not in known:
                counts[key] += 1
                first.setdefault(key, []).append(index)
    if not counts:
        return {}
    names = sorted(known)
    report = {
        str(key): {"count": int(count), "nearest": next(iter(difflib.get_close_matches(str(key), names, n=1)), None)}
        for key, count in sorted(counts.items(), key=lambda kv: (-kv[1], str(kv[0])))
    }

    def hint(key: str) -> str:
        nearest = report[key]["nearest"]
        return f"did you mean '{nearest}'?" if nearest else "no known field is close"

    if mode == "error":
        problems = [
            RecordProblem(source, index, str(key), "unknown field", f"unknown {reader} field ({hint(key)})")
            for key, indices in first.items()
            for index in indices
        ]
        problems.sort(key=lambda p: (p.index, p.field))
        raise DataValidationError(
            problems, len(records),
            advice="data.unknown_fields=error: fix the field names, or pass data.unknown_fields=warn to ignore them",
        )
    try:
        st = os.stat(source)
        stamp: tuple = (st.st_size, st.st_mtime_ns)
    except (OSError, ValueError):
        stamp = ()
    key = (str(source), stamp, tuple(report))
    if key not in _WARNED_UNKNOWN:
        _WARNED_UNKNOWN.add(key)
        listing = "; ".join(
            f"'{k}' in {v['count']} record{'s' if v['count'] != 1 else ''} ({hint(k)})" for k, v in report.items()
        )
        (log.warning if process_rank() == 0 else log.debug)(
            "%s: %d unknown %s field%s, ignored (data.unknown_fields=error makes them fatal): %s",
            source, len(report), reader, "s" if len(report) != 1 else "", listing,
        )
    return report
