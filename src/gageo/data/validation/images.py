"""Image checks: each image file is checked once (existence, readability) and its size remembered.

Modes (``image_check``): ``"decode"`` decodes the whole file (PIL ``load``), catching anything PIL cannot
decode, including corrupt pixel data in the middle of a file, at the cost of a full decode per image.
``"header"`` parses the header (format and size, no pixel data) and, for JPEG / PNG, requires the end
marker (JPEG ``FFD9``, PNG ``IEND``) in the file's last 4 KiB, which catches files cut short (an
interrupted copy or download, the usual kind of damage); corrupt data *inside* a complete file passes
(at load time PIL, the ``official_train`` style, still fails with a ``DataError`` naming the file; OpenCV, the
``eval`` style, decodes a damaged JPEG with a grey fill and only warns). ``"none"`` opens nothing: sizes
are read lazily from the headers when a sample is loaded. ``ImageInfoCache.check_all`` runs the checks
on a thread pool with progress (a rich bar when stderr is a terminal, else a log line every 15 s, on rank
0 only) and answers unchanged files from an ``ImageCheckStore`` (``gageo.data.validation.store``).
"""

from __future__ import annotations

import logging
import os
import stat as stat_module
import sys
import time
from collections.abc import Iterable
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from gageo.data.validation.problems import process_rank
from gageo.data.validation.store import ImageCheckStore

log = logging.getLogger(__name__)

IMAGE_CHECKS = ("decode", "header", "none")
TAIL_BYTES = 4096  # the header check looks for the JPEG / PNG end marker in this many last bytes
END_MARKERS = {"JPEG": b"\xff\xd9", "MPO": b"\xff\xd9", "PNG": b"IEND"}
PROGRESS_EVERY_S = 15.0
_BATCH = 128  # images per thread-pool task


def default_threads() -> int:
    """Image-check threads: the CPUs this process may use, at most 8."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus))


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
