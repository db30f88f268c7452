"""Which server files the demo page may read: its visitors' uploads (Gradio's upload folder) and one folder the
operator chose (``files_dir`` in ``conf/demo.yaml``; default the examples folder), nothing else.

A path from the page (an upload's temp file, a checkpoint typed into the page) is resolved (``..`` and links
followed) and must lie inside one of those folders; otherwise it is treated exactly like a path that does not
exist, with the same message, so the page can neither read the server's other files nor tell whether they
exist. Paths the operator gives on the command line (``ckpt_path=``, ``data_root=``) are not restricted, and
a ``DemoSession`` built in Python without ``allowed_folders`` reads what its caller passes.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["checkpoint_from_page", "page_file", "page_folders", "upload_folder", "upload_path"]


def upload_folder() -> Path:
    """Where Gradio keeps uploaded files: its own answer when Gradio imports, else its documented default
    (``GRADIO_TEMP_DIR``, or ``<temp>/gradio``)."""
    try:
        from gradio.utils import get_upload_folder

        return Path(get_upload_folder()).resolve()
    except (ImportError, AttributeError):
        return Path(os.environ.get("GRADIO_TEMP_DIR") or Path(tempfile.gettempdir()) / "gradio").resolve()


def page_folders(files_dir: str | os.PathLike | None, examples_root: str | os.PathLike | None) -> list[Path]:
    """The folders the page may read: Gradio's uploads and ``files_dir`` (else the examples folder)."""
    chosen = files_dir if files_dir not in (None, "") else examples_root
    folders = [upload_folder()]
    if chosen not in (None, ""):
        folders.append(Path(str(chosen)).expanduser().resolve())
    return folders


def page_file(path: Any, folders: Sequence[Path], folder_ok: bool = False) -> Path | None:
    """``path`` resolved when it exists (a file, or with ``folder_ok`` a folder too) inside one of ``folders``;
    None otherwise: the caller gives one message for missing and not allowed alike."""
    if path in (None, ""):
        return None
    try:
        resolved = Path(str(path)).expanduser().resolve()
    except (OSError, RuntimeError, ValueError):
        return None
    if not any(resolved.is_relative_to(folder) for folder in folders):
        return None
    return resolved if resolved.is_file() or (folder_ok and resolved.is_dir()) else None


def upload_path(file: Any) -> str | None:
    """The server path of what a Gradio upload component passes (a path, a file object, or a list of them)."""
    if file is None:
        return None
    if isinstance(file, (list, tuple)):
        file = file[0] if file else None
    return getattr(file, "name", file)


def checkpoint_from_page(text: Any, folders: Sequence[Path], load: Callable[[str], None],
                         refuse: Callable[[str], None]) -> None:
    """Load a checkpoint typed into the page (a file or a run folder) if the page may read it; else call
    ``refuse`` with the one message for a path that is missing or outside the allowed folders. A run folder's
    chosen checkpoint must lie inside too (a link there could point anywhere)."""
    from gageo.weights import resolve_checkpoint

    text = str(text or "").strip().strip("'\"")
    if not text:  # nothing typed: the page's own message for that
        load(text)
        return
    found = page_file(text, folders, folder_ok=True)
    if found is not None and found.is_dir():
        found = page_file(resolve_checkpoint(found), folders, folder_ok=True)
    if found is None:
        where = ", ".join(f"`{f}`" for f in folders[1:]) or "no folder (start the demo with files_dir=<folder>)"
        refuse(f"No checkpoint the page may read at `{text}`: the page reads uploads and files under {where} only "
               "(demo.yaml files_dir); a checkpoint elsewhere is given on the command line (ckpt_path=...).")
        return
    load(str(found))
