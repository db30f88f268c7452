"""``gageo.from_pretrained`` / ``gageo.save_pretrained``: a trained network in and out of one folder, and every
kind of weights a user may hold turned into a network in one call.

A **gageo folder** is ``model.safetensors`` (the network's state dict, float32) + ``gageo_config.json``
(``{"format": "gageo", "gageo_kwargs": ...}``: the network's flat settings, ``net.settings``, that
``gageo.models.build_gageo`` rebuilds it from) + ``README.md`` (a short
model card); it is the layout ``python -m gageo.models.convert`` writes, so a converted official checkpoint
is one too. ``from_pretrained(source)`` accepts:

* a gageo folder, a gageo run folder (its best checkpoint) or a Lightning ``.ckpt`` written by gageo's train
  job, an official GAGeo checkpoint (``mp_rank_00_model_states.pt`` or a folder holding one): all through
  ``gageo.weights.load_network``, read safely (``allow_pickle`` is the opt-in);
* an official **backbone** file (π³ ``model.safetensors``, VGGT ``model.pt`` / ``model.safetensors``,
  WorldMirror ``model.safetensors``), recognised by its keys: a ``size`` preset network (default ``large``,
  the only one those weights fit) of that backbone with the file's weights; its GAGeo heads are untrained;
* a **Hugging Face repo id** (``owner/name``): downloaded with ``huggingface_hub`` into its cache (offline with
  ``HF_HUB_OFFLINE=1``: the cache only), then read as above; an official GAGeo checkpoint found in the
  snapshot (the release's ``gageo/mp_rank_00_model_states.pt`` layout) is converted once into
  ``<cache>/gageo-converted/<repo>/<revision>/`` and read from there afterwards.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from gageo.inference.network import load_network
from gageo.weights import (
    BACKBONE_FILE_MARKERS,
    CONVERTED_CONFIG_NAME,
    CONVERTED_WEIGHTS_NAME,
    convert_gageo_checkpoint,
    load_backbone_weights,
    load_torch_file,
)
from gageo.weights.reader import safetensors_keys

__all__ = ["from_pretrained", "save_pretrained", "backbone_of_file"]

log = logging.getLogger(__name__)
CONFIG_NAME = CONVERTED_CONFIG_NAME  # a gageo folder is laid out as a converted official checkpoint
WEIGHTS_NAME = CONVERTED_WEIGHTS_NAME
_REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*$")

CARD = """# GAGeo ({size_line})

A GAGeo network for cross-view object geo-localization (query photo + prompt -> building box and mask in
the satellite tile, camera position and rotation), saved by gageo.

- backbone: {backbone}; image size: {image_size} px; object / position task tokens: {tokens}
- parameters: {params:,}
- files: `model.safetensors` (weights, float32), `gageo_config.json` (settings for `build_gageo`)

```python
import gageo
net = gageo.from_pretrained("{where}")
```

{extra}
"""


def save_pretrained(net: nn.Module, directory: str | Path, *, card: str = "") -> Path:
    """Write ``net`` (a ``GAGeo``) as a gageo folder; ``card`` is appended to the model card.

    ``gageo_kwargs`` is the network's record of its flat settings (``net.settings``: set by ``build_gageo`` and
    by a config's ``model.net.settings``); before anything is written, ``build_gageo(**settings)`` is built on
    the meta device and must have the network's state-dict keys and shapes, so a folder never names
    settings that do not rebuild its weights' network (a config that changed a part directly)."""
    from safetensors.torch import save_file

    from gageo.models.build import build_gageo

    kwargs = getattr(net, "settings", None)
    if not isinstance(kwargs, dict):
        raise TypeError(f"save_pretrained needs a GAGeo network with its flat settings (net.settings, set by "
                        f"build_gageo or a config's model.net.settings), got {type(net).__name__}")
    with torch.device("meta"):
        rebuilt = build_gageo(**kwargs).state_dict()
    ours = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    if {k: tuple(v.shape) for k, v in rebuilt.items()} != ours:
        differ = sorted(set(ours).symmetric_difference(rebuilt)) or \
            sorted(k for k in ours if tuple(rebuilt[k].shape) != ours[k])
        raise ValueError(f"save_pretrained: the network's settings do not rebuild its layout (build_gageo(**net.settings) "
                         f"differs at {differ[:5]}{' ...' if len(differ) > 5 else ''}); was a part changed without "
                         "its setting (model.net.settings.<name>)?")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float32 if v.is_floating_point() else v.dtype).contiguous()
             for k, v in net.state_dict().items()}
    save_file(state, str(directory / WEIGHTS_NAME), metadata={"format": "gageo"})
    settings = {"format": "gageo", "gageo_kwargs": kwargs, "image_size": int(net.image_size),
                "num_tensors": len(state)}
    (directory / CONFIG_NAME).write_text(json.dumps(settings, indent=1, default=_jsonable) + "\n")
    (directory / "README.md").write_text(CARD.format(
        size_line=f"{kwargs.get('embed_dim')}-wide, {kwargs.get('depth')} decoder layers",
        backbone=kwargs.get("backbone"), image_size=net.image_size,
        tokens=f"{kwargs.get('num_object_tokens')} / {kwargs.get('num_position_tokens')}",
        params=sum(p.numel() for p in net.parameters()), where=directory, extra=card))
    return directory


def _jsonable(value: Any) -> Any:
    if isinstance(value, (set, tuple)):
        return list(value)
    raise TypeError(f"gageo_config.json: {value!r} ({type(value).__name__}) is not JSON-serialisable")


def backbone_of_file(path: str | Path) -> str | None:
    """``pi3`` / ``vggt`` / ``worldmirror`` when ``path`` is an official backbone file (by its keys), else None."""
    path = Path(path)
    if path.suffix == ".safetensors":
        keys = safetensors_keys(path)  # a corrupt file: CheckpointReadError naming it
    else:
        raw = load_torch_file(path, mmap=True)
        raw = raw.get("model", raw) if isinstance(raw, dict) else raw
        keys = list(raw) if isinstance(raw, dict) else []
    heads = {k.split(".", 1)[0] for k in keys}
    if "bbox_head" in heads or "backbone" in heads or any(k.startswith("module.") for k in keys):
        return None  # a whole GAGeo network, not a backbone file
    for prefix, name in BACKBONE_FILE_MARKERS.items():  # first key segment -> backbone (gageo.weights.sources)
        if prefix in heads:
            return name
    return None


def _from_backbone_file(path: Path, backbone: str, size: str, image_size: int, allow_pickle: bool,
                        overrides: dict) -> nn.Module:
    from gageo.models.build import build_gageo

    net = build_gageo(size=size, backbone=backbone, image_size=image_size, **overrides)
    report = load_backbone_weights(net, path, allow_pickle=allow_pickle)
    log.info(str(report))
    log.warning("%s: a %s backbone file; the GAGeo network built around it (size %s) has untrained task heads",
                path, backbone, size)
    return net.eval()


def _offline() -> bool:
    """``HF_HUB_OFFLINE`` as set now (huggingface_hub reads it once, when it is first imported)."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def _snapshot(repo_id: str, revision: str | None, cache_dir: str | Path | None,
              local_files_only: bool | None) -> tuple[Path, str]:
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:  # pragma: no cover - huggingface_hub is a dependency
        raise ImportError("from_pretrained with a repo id needs huggingface_hub (pip install huggingface_hub)") from err
    local_only = _offline() if local_files_only is None else bool(local_files_only)
    try:
        folder = Path(snapshot_download(repo_id=repo_id, revision=revision, cache_dir=cache_dir,
                                        local_files_only=local_only))
    except Exception as err:  # noqa: BLE001 - the hub client's errors, named with what was asked
        where = "the local Hugging Face cache" + (f" {cache_dir}" if cache_dir else "")
        raise FileNotFoundError(f"{repo_id}" + (f"@{revision}" if revision else "") + ": not found "
                                + (f"in {where} (offline)" if local_only else f"on the hub or in {where}")
                                + f" ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from err
    return folder, folder.name  # the snapshot folder is named by its commit


def _find(folder: Path, name: str) -> Path | None:
    hits = sorted(folder.rglob(name), key=lambda p: (len(p.relative_to(folder).parts), str(p)))
    return hits[0] if hits else None


def _resolve_hub(repo_id: str, revision: str | None, cache_dir: str | Path | None, allow_pickle: bool,
                 local_files_only: bool | None) -> Path:
    """A local gageo folder (or checkpoint) for a hub repo: its own files, or its official checkpoint
    converted once."""
    snapshot, commit = _snapshot(repo_id, revision, cache_dir, local_files_only)
    config = _find(snapshot, CONFIG_NAME)
    if config is not None:
        return config.parent
    official = _find(snapshot, "mp_rank_00_model_states.pt")
    if official is None:
        found = _find(snapshot, WEIGHTS_NAME) or _find(snapshot, "model.pt")
        if found is None:
            raise FileNotFoundError(f"{repo_id}@{commit}: no gageo folder ({CONFIG_NAME}), official GAGeo checkpoint "
                                    "(mp_rank_00_model_states.pt) or weights file (model.safetensors / model.pt) "
                                    f"in the snapshot {snapshot}")
        return found
    converted = snapshot.parents[1] / "gageo-converted" / commit
    if not (converted / CONFIG_NAME).is_file():
        log.info("%s: converting the official checkpoint %s once into %s", repo_id, official, converted)
        convert_gageo_checkpoint(official, converted, allow_pickle=allow_pickle, overwrite=True)
    return converted


def from_pretrained(source: str | Path, *, revision: str | None = None, cache_dir: str | Path | None = None,
                    size: str = "large", image_size: int | None = None, net_overrides: dict | None = None,
                    allow_pickle: bool = False, device: str | torch.device = "cpu",
                    local_files_only: bool | None = None) -> nn.Module:
    """A GAGeo network (eval mode, on ``device``) from ``source`` (see the module docstring).

    ``revision`` / ``cache_dir``: for a hub repo id. ``size`` / ``image_size``: the preset and resolution of
    the network built around an official backbone file (default large at 518 px). ``net_overrides``:
    ``GAGeo`` arguments that win over what the source says. ``allow_pickle``: unpickle a file that safe
    loading refuses (trusted files only). ``local_files_only``: the hub cache only (default: whatever
    ``HF_HUB_OFFLINE`` says at the call)."""
    overrides = dict(net_overrides or {})
    path = Path(str(source)).expanduser()
    if not path.exists():
        if not _REPO_ID.match(str(source)):
            raise FileNotFoundError(f"from_pretrained: {source} is neither a local file or folder nor a Hugging "
                                    "Face repo id (owner/name)")
        path = _resolve_hub(str(source), revision, cache_dir, allow_pickle, local_files_only)
    if path.is_file() and path.suffix in (".safetensors", ".pt", ".pth", ".bin"):
        backbone = backbone_of_file(path)
        if backbone is not None:
            net = _from_backbone_file(path, backbone, size, image_size or 518, allow_pickle, overrides)
            return net.to(device)
    return load_network(path, overrides, device=device, allow_pickle=allow_pickle).net
