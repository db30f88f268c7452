"""Helpers for the project's own tests and quick checks: a tiny SynthCity dataset (about 100 pairs,
seconds to generate) and the overrides that point a composed run config at it with debug-sized limits."""

from __future__ import annotations

import socket
from pathlib import Path

# Small enough to generate in a few seconds on one core; both setups in every split.
TINY_SYNTHCITY: dict[str, int] = {
    "seed": 0, "cities": 1, "unseen_cities": 1, "ground_pairs_per_city": 48, "drone_pairs_per_city": 48,
    "unseen_pairs_per_city": 12, "workers": 1,
}


def tiny_dataset(root: str | Path) -> Path:
    """Generate (or reuse) the tiny SynthCity dataset at ``root``."""
    from gageo.synthcity import ensure_dataset

    return Path(ensure_dataset(root, dict(TINY_SYNTHCITY)))


def tiny_overrides(root: str | Path, batch_size: int = 4, callbacks: str = "plain") -> list[str]:
    """Overrides: tiny dataset at ``root`` (already generated), small batches, quiet output."""
    settings = [f"+data.synthcity.{k}={v}" for k, v in TINY_SYNTHCITY.items() if k != "seed"]
    return [f"data.root={Path(root).as_posix()}", f"data.batch_size={batch_size}", f"data.eval_batch_size={batch_size * 2}",
            "data.train_samples_per_epoch=null",
            *settings, "print_config=false", f"callbacks={callbacks}",
            "+trainer.enable_progress_bar=false", "+trainer.enable_model_summary=false"]


def free_port() -> int:
    """A free TCP port on the loopback interface (``init_method`` of multi-process gloo tests)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
