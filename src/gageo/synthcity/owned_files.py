"""Which files in a SynthCity folder the generator wrote, so that a regeneration removes those and nothing else.

A generation lists every file it wrote under its layout folders (``json/``, ``urban/``, ``meta/``,
``triplets/``, ``geo/``) in the manifest (``synthcity.json``, key ``files``: relative path -> size and SHA-256;
content, not mtime, so two generations of the same settings still write the same manifest bytes).
``remove_owned_files`` is what a regeneration runs first: it checks that every file in those folders is
listed and unchanged, refuses otherwise (``FileExistsError`` naming the folder and the first unknown or
changed file) before removing anything, then removes exactly the listed files and the folders they leave
empty. ``json/`` + ``urban/`` is also real CMA-Loc's layout: a stray ``synthcity.json`` in a CMA-Loc folder
(no list, or a list that does not name its files) therefore never deletes a user's data. Files beside the
layout folders (a preview sheet, the image-check cache) are neither listed nor touched.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

__all__ = ["LAYOUT_DIRS", "adopt_new_files", "file_entry", "owned_file_list", "present_files", "remove_owned_files"]

LAYOUT_DIRS = ("json", "urban", "meta", "triplets", "geo")
_DELETE_BY_HAND = ("if it holds nothing of yours, delete the folder by hand and generate again (or choose an "
                   "empty folder)")


def file_entry(path: Path) -> dict[str, Any]:
    """Size and SHA-256 of one file."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"size": path.stat().st_size, "sha256": digest.hexdigest()}


def _present(root: Path) -> list[str]:
    """Every file (and link) under the layout folders, as sorted relative POSIX paths."""
    found = []
    for name in LAYOUT_DIRS:
        top = root / name
        if top.is_symlink() or top.is_file():
            found.append(name)
            continue
        for folder, dirs, files in os.walk(top):
            here = Path(folder)
            found += [(here / d).relative_to(root).as_posix() for d in dirs if (here / d).is_symlink()]
            found += [(here / f).relative_to(root).as_posix() for f in files]
    return sorted(found)


def owned_file_list(root: Path) -> dict[str, dict[str, Any]]:
    """The ``files`` entry of a manifest for what the layout folders of ``root`` hold now."""
    return {rel: file_entry(root / rel) for rel in _present(root)}


def remove_owned_files(root: Path, manifest: dict | None, manifest_name: str) -> None:
    """Remove what ``manifest`` says a generation wrote into ``root`` (see the module docstring)."""
    listed = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(listed, dict):
        raise FileExistsError(
            f"{root}: its {manifest_name} does not list the files a generation wrote (written by an older gageo, or "
            f"not by gageo at all), so nothing there is removed to regenerate SynthCity; {_DELETE_BY_HAND}")
    for rel in _present(root):  # everything is checked before anything is removed
        path = root / rel
        if rel not in listed:
            how = ("an interrupted generation (complete: false) or someone else" if not manifest.get("complete")
                   else "someone else")
            raise FileExistsError(f"{root}: {rel} is not a file SynthCity generated there (added by {how}); "
                                  f"refusing to regenerate over it: {_DELETE_BY_HAND}")
        if path.is_symlink() or file_entry(path) != listed[rel]:
            raise FileExistsError(f"{root}: {rel} changed since SynthCity generated it; refusing to regenerate over "
                                  f"it: {_DELETE_BY_HAND}")
    for rel in listed:
        path = root / rel
        if path.is_file() and not path.is_symlink():
            path.unlink()
    for name in LAYOUT_DIRS:  # the folders the files leave empty, deepest first; a non-empty one stays
        for folder, _, _ in sorted(os.walk(root / name), key=lambda w: -len(Path(w[0]).parts)):
            try:
                os.rmdir(folder)
            except OSError:
                pass
    (root / manifest_name).unlink(missing_ok=True)


def adopt_new_files(root: Path, before: set[str], manifest: dict, write) -> None:
    """Add the files that appeared under the layout folders since ``before`` (e.g. ``geo/`` written later by
    ``ensure_orthophotos``) to a manifest that lists files, and write it with ``write(manifest)``."""
    if not isinstance(manifest.get("files"), dict):
        return  # an older manifest lists nothing: regeneration refuses it anyway
    new = [rel for rel in _present(root) if rel not in before]
    if new:
        manifest["files"].update({rel: file_entry(root / rel) for rel in new})
        manifest["files"] = dict(sorted(manifest["files"].items()))
        write(manifest)


def present_files(root: Path) -> set[str]:
    """The relative paths under the layout folders now (``before`` for ``adopt_new_files``)."""
    return set(_present(root))
