"""The persistent image-check cache: one JSON file per dataset root, so unchanged images are checked once.

Results persist in an ``ImageCheckStore`` (by default ``<root>/.gageo_cache/image_check.json``, falling back
to the user cache when the root is read-only), keyed per image by its path relative to the root, file
size, ``mtime_ns`` and check mode; a ``decode`` result also satisfies a ``header`` query, not the reverse.
Later runs, and the other ranks of a DDP run (``GeoLocDataModule.prepare_data`` fills it on local rank 0
before every rank's ``setup``), then only ``stat`` each file. A changed file (size or mtime) is checked
again; failures are never cached. ``open_store`` turns the ``image_check_cache`` setting into a store.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat as stat_module
import tempfile
import threading
import weakref
from pathlib import Path

from gageo.data.transforms import DataError

log = logging.getLogger(__name__)

CACHE_FOLDER = ".gageo_cache"
CACHE_FILE = "image_check.json"
CACHE_FORMAT = 1


class ImageCheckError(DataError):
    """The image-check cache setting is invalid."""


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
