"""Run helpers of the project's own tests: a tiny SynthCity dataset (about 100 pairs, seconds to
generate), the overrides that point a composed run config at it with debug-sized limits, a free port for
multi-process gloo tests, and the paper recipe shrunk to a CPU rehearsal (moved here from
``gageo.utils.testing``: nothing in the package uses them)."""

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


# ----------------------------------------------------------------------------------- paper rehearsals
REHEARSAL_BATCHES_PER_EPOCH, REHEARSAL_ACCUMULATION, REHEARSAL_EPOCHS = 8, 4, 2


def paper_rehearsal_overrides(data_root: str | Path, run_dir: str | Path, *, size: str = "tiny", devices: int = 2,
                              batches_per_epoch: int = REHEARSAL_BATCHES_PER_EPOCH) -> list[str]:
    """``scale=paper`` shrunk to what this machine runs: the tiny network (or ``size``) on the tiny SynthCity
    at 112 px with no loader workers, 2 CPU processes (or ``devices``), 8 batches per epoch (or
    ``batches_per_epoch``), 2 epochs with 1 of warm-up (the paper's 5 of 30, shrunk with them), an LR log
    every step, and no official weights: the frozen encoders start random, which only
    ``model.weights.allow_random_encoders=true`` lets a run do (with a WARNING). Everything else stays the
    paper's recipe."""
    data = [o for o in tiny_overrides(data_root, batch_size=3)
            if o.startswith(("data.root", "+data.synthcity", "data.train_samples_per_epoch"))]
    return [
        "scale=paper", f"size={size}", "data=synthcity", *data, "data.image_size=112", "data.num_workers=0",
        "trainer.accelerator=cpu", f"trainer.devices={devices}", f"trainer.max_epochs={REHEARSAL_EPOCHS}",
        f"+trainer.limit_train_batches={batches_per_epoch}", "+trainer.limit_val_batches=2",
        "model.scheduler.warmup_epochs=1", "trainer.log_every_n_steps=1", "print_config=false",
        "model.weights.allow_random_encoders=true",
        f"hydra.run.dir={Path(run_dir).as_posix()}",
    ]


def paper_result_keys() -> set[tuple[str, str, str, str]]:
    """(model, split, setup, prompt) of every row the paper's test phase writes."""
    splits, setups = ("seen", "unseen"), ("d2s", "g2s")
    keys = {("GAGeo", split, setup, prompt) for split in splits for setup in setups for prompt in ("point", "box", "mask")}
    return keys | {("mean-box", split, setup, "-") for split in splits for setup in setups}
