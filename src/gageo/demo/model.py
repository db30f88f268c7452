"""The demo's model: load a checkpoint into a ``Predictor``, say on which device and in which precision it
runs, find the data folder its embedded config names, and the messages for a missing or wrong checkpoint.

Nothing here imports Gradio, so the page's logic is testable without it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from gageo.inference.errors import PredictError
from gageo.inference.predictor import Predictor

log = logging.getLogger(__name__)

__all__ = ["DemoError", "DemoModel", "load_model", "no_checkpoint_message", "find_run_folders",
           "checkpoint_config"]


class DemoError(ValueError):
    """A problem the page shows as a message (bad upload, missing prompt, wrong checkpoint, missing data)."""


def find_run_folders(log_dir: str | Path, task: str = "train", limit: int = 5) -> list[Path]:
    """The newest run folders ``<log_dir>/<task>/runs/<timestamp>`` holding a checkpoint, newest first."""
    runs = Path(log_dir) / task / "runs"
    if not runs.is_dir():
        return []
    found = [p for p in runs.iterdir() if (p / "checkpoints").is_dir() and any((p / "checkpoints").glob("*.ckpt"))]
    return sorted(found, reverse=True)[:limit]


def no_checkpoint_message(log_dir: str | Path | None = None) -> str:
    """Markdown: the quickest ways to a checkpoint on a CPU laptop (the main job, a one-epoch run) and how to
    start the demo on it, with the run folders found here. The one-epoch run's time on this project's quiet
    2-core CPU machine: SynthCity generated in 0.5–1 min, an epoch of training and validation 1.34 min, the
    test 1.5 min (docs/results/laptop_budgets.md, the 4x run). Run once on 2026-12-24 with ``nice`` beside other
    jobs (load 9-16) it took 41 min; its test boxes were the mean-box baseline's (Acc@50 0.5-2.4 %)."""
    quick_minutes = 4
    lines = [
        "**No checkpoint loaded.** The demo needs a trained GAGeo checkpoint; the quickest ways on a CPU laptop:",
        "",
        "1. the main job, `make train` (about 15–20 min on a 2-core CPU): generates SynthCity and trains the tiny "
        "preset for 12 epochs (the README's results);",
        f"2. in a hurry, one epoch: `python src/train.py trainer.max_epochs=1` (about {quick_minutes} min on a "
        "2-core CPU, SynthCity generation included): enough to try the page, its boxes no better than guesses;",
        "3. either run writes `outputs/train/runs/<timestamp>/`: start the demo on it with "
        "`python src/demo.py ckpt_path=outputs/train/runs/<timestamp>` (the folder stands for its best checkpoint), "
        "or start `python src/demo.py files_dir=outputs` and type the path in *Checkpoint* below.",
        "",
        "A `.ckpt` file, a folder converted by `python -m gageo.models.convert` or an official GAGeo checkpoint "
        "work too.",
    ]
    try:
        from gageo.pretrained import from_pretrained  # noqa: F401
    except ImportError:
        pass
    else:
        lines.append("From Python, `gageo.pretrained.from_pretrained(source)` builds the network from any of these "
                     "(or a Hugging Face repo id); a folder written by `save_pretrained` is a valid `ckpt_path` too.")
    runs = find_run_folders(log_dir) if log_dir is not None else []
    if runs:
        lines += ["", "Run folders found here (newest first):", *[f"- `{p}`" for p in runs]]
    return "\n".join(lines)


def checkpoint_config(path: Path, allow_pickle: bool = False) -> dict[str, Any] | None:
    """The resolved run config embedded in a gageo Lightning checkpoint (None for other kinds). Read with
    memory mapping, so a second look at a large file costs little."""
    from gageo.weights import load_torch_file, resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.is_file() or path.suffix == ".safetensors":
        return None
    try:
        checkpoint = load_torch_file(path, allow_pickle=allow_pickle, mmap=True)
    except Exception:  # noqa: BLE001 - the network loaded already; no config only means no default data folder
        return None
    config = checkpoint.get("gageo_config") if isinstance(checkpoint, Mapping) else None
    return dict(config) if isinstance(config, Mapping) else None


@dataclass
class DemoModel:
    """A loaded network wrapped in a ``Predictor``, and what the page says about it."""

    predictor: Predictor
    checkpoint: Path
    kind: str
    config: dict[str, Any] | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def device(self) -> str:
        dev = self.predictor.device
        if dev.type == "cuda":
            return f"{dev} ({torch.cuda.get_device_name(dev)})"
        return f"cpu ({torch.get_num_threads()} threads)"

    @property
    def precision(self) -> str:
        dtypes = {p.dtype for p in self.predictor.net.parameters()}
        names = sorted(str(d).removeprefix("torch.") for d in dtypes)
        return "/".join(names) + " (no autocast)"

    @property
    def parameters(self) -> int:
        return sum(p.numel() for p in self.predictor.net.parameters())

    @property
    def data_root(self) -> Path | None:
        """The data folder the checkpoint's embedded config names (``data.root``)."""
        data = (self.config or {}).get("data") or {}
        root = data.get("root") if isinstance(data, Mapping) else None
        return Path(str(root)) if root else None

    @property
    def synthcity_settings(self) -> dict[str, Any] | None:
        data = (self.config or {}).get("data") or {}
        settings = data.get("synthcity") if isinstance(data, Mapping) else None
        return dict(settings) if isinstance(settings, Mapping) else None

    def describe(self) -> str:
        """One Markdown line: checkpoint, size, resolution, device, precision."""
        return (f"**Model** `{self.checkpoint}` ({self.kind}, {self.parameters / 1e6:.1f} M parameters, "
                f"{self.predictor.image_size} px) · **device** {self.device} · **precision** {self.precision}")


def load_model(ckpt_path: str | Path, net_overrides: Mapping[str, Any] | None = None, device: str = "auto",
               allow_pickle: bool = False, cache_size: int = 64, overlay_height: int = 384) -> DemoModel:
    """Load ``ckpt_path`` (a gageo ``.ckpt``, a run folder, a converted folder or an official checkpoint);
    every failure becomes a ``DemoError`` whose message says what is wrong and what to pass instead."""
    from gageo.inference.network import load_network, resolve_device

    text = str(ckpt_path or "").strip().strip("'\"")
    if not text:
        raise DemoError("no checkpoint path given")
    path = Path(text).expanduser()
    try:
        loaded = load_network(path, dict(net_overrides or {}), device=device, allow_pickle=allow_pickle,
                              inference_only=True)
    except PredictError as err:
        raise DemoError(f"Cannot use this checkpoint: {err}") from err
    except Exception as err:  # noqa: BLE001 - anything else while reading / building is still a bad checkpoint
        log.exception("loading %s failed", path)
        raise DemoError(f"Cannot use this checkpoint {path}: it cannot be read or built ({type(err).__name__}: "
                        f"{err}); give a gageo .ckpt file or run folder, a converted folder or an official GAGeo "
                        "checkpoint") from err
    predictor = Predictor(loaded.net, loaded.image_size, resolve_device(device), batch_size=1,
                              cache_features=True, cache_size=cache_size, overlay_height=overlay_height)
    predictor.checkpoint = str(loaded.source)
    config = checkpoint_config(loaded.source, allow_pickle) if loaded.kind == "lightning" else None
    return DemoModel(predictor, Path(loaded.source), loaded.kind, config, dict(loaded.settings))
