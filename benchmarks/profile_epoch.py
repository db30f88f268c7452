"""Where an epoch of ``make train`` spends its time: the training batches against the validation that follows.

Issue 34 item 5: the default run (12 epochs) should fit its 15 min, and the step alone
(``profile_train_step.py``) is only part of an epoch. This composes the train job's own config (the
default laptop recipe plus any ``key=value`` overrides given after ``--``), runs it through
``gageo.engine.run.train`` itself with a timing callback added (no test phase): ``--epochs`` epochs
of ``--train-batches`` batches each followed by the full validation, and prints, per epoch, the seconds
of the training batches, of the validation loop, and of everything else (checkpointing, the learning-curve
plot, the loop's own hooks), each as a share of the epoch. With ``--profile`` the validation loop of the last
epoch runs under ``cProfile`` and the functions with the most cumulative time are listed (gageo's own
first), so the share can be traced to its code. Data: ``--data`` (a SynthCity folder), else the config's
folder, generated first when missing, as the train job does. The run's folder (checkpoints, logs, and the
smoke run's tiny data) is a temporary one, removed at the end, or ``--output DIR``, kept.

    python benchmarks/profile_epoch.py [--epochs 2] [--train-batches 50] [--profile] [-- data.synthcity.version=2 ...]
    python benchmarks/profile_epoch.py --smoke        # tiny data from tests/helpers, seconds (the tests)
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from roofline import print_header  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _timing_callback(profile_last: bool, epochs: int):
    import lightning.pytorch as pl

    class EpochTimes(pl.Callback):
        """Wall time of each epoch's training batches and of its validation loop."""

        def __init__(self) -> None:
            self.rows: list[dict[str, float]] = []
            self.profile: cProfile.Profile | None = None
            self._t: dict[str, float] = {}

        def on_train_epoch_start(self, trainer, pl_module) -> None:
            self._t = {"epoch": time.perf_counter()}

        def on_validation_epoch_start(self, trainer, pl_module) -> None:
            if trainer.sanity_checking or "epoch" not in self._t:
                return
            self._t["val"] = time.perf_counter()
            self._t["train"] = self._t["val"] - self._t["epoch"]
            if profile_last and len(self.rows) == epochs - 1:
                self.profile = cProfile.Profile()
                self.profile.enable()

        def on_validation_epoch_end(self, trainer, pl_module) -> None:
            if trainer.sanity_checking or "val" not in self._t:
                return
            if self.profile is not None:
                self.profile.disable()
            self._t["val_end"] = time.perf_counter()

        def on_train_epoch_end(self, trainer, pl_module) -> None:
            end = time.perf_counter()
            if "val_end" not in self._t:  # no validation this epoch
                self._t.update(val=end, val_end=end, train=end - self._t["epoch"])
            total = end - self._t["epoch"]
            validation = self._t["val_end"] - self._t["val"]
            self.rows.append({"epoch": float(len(self.rows)), "train_s": self._t["train"], "val_s": validation,
                              "other_s": total - self._t["train"] - validation, "epoch_s": total})

    return EpochTimes()


def run(epochs: int, train_batches: int, profile: bool, data: Path | None, overrides: list[str],
        smoke: bool, threads: int, output: Path | None = None) -> list[dict[str, float]]:
    """The per-epoch timings; the run's folder is ``output`` (kept) or a temporary one (removed, even on error:
    a smoke run leaves about 60 MB of checkpoints and data)."""
    if output is not None:
        output.mkdir(parents=True, exist_ok=True)
        return _run_in(output, epochs, train_batches, profile, data, overrides, smoke, threads)
    out = Path(tempfile.mkdtemp(prefix="gageo_profile_epoch_"))
    try:
        return _run_in(out, epochs, train_batches, profile, data, overrides, smoke, threads)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _run_in(out: Path, epochs: int, train_batches: int, profile: bool, data: Path | None, overrides: list[str],
            smoke: bool, threads: int) -> list[dict[str, float]]:
    import torch

    from gageo.config import compose_config
    from gageo.engine.run import train

    torch.set_num_threads(threads)
    extra = [f"trainer.max_epochs={epochs}", f"trainer.limit_train_batches={train_batches}", "test=false",
             "logger=csv"]
    if smoke:
        sys.path.insert(0, str(REPO / "tests"))
        from helpers.tiny import tiny_dataset, tiny_overrides

        extra = [*tiny_overrides(tiny_dataset(out / "data")), "debug=limit", *extra, "trainer.limit_val_batches=2"]
    elif data is not None:
        extra.append(f"data.root={data}")
    timer = _timing_callback(profile, epochs)
    # the train job itself, so the epoch measured is the one `make train` runs (its callbacks, loggers, resume)
    train(compose_config("train", [*extra, *overrides], output_dir=out), extra_callbacks=[timer])
    if timer.profile is not None:
        text = io.StringIO()
        stats = pstats.Stats(timer.profile, stream=text).sort_stats("cumulative")
        stats.print_stats(r"gageo", 25)
        stats.print_stats(25)
        print(text.getvalue())
    return timer.rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--train-batches", type=int, default=50)
    parser.add_argument("--profile", action="store_true", help="cProfile the last epoch's validation loop")
    parser.add_argument("--data", type=Path, default=None, help="an existing SynthCity folder (default: the config's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="tiny data, 1 epoch of 2 batches (seconds)")
    parser.add_argument("--output", type=Path, default=None,
                        help="keep the run's folder here (default: a temporary folder, removed at the end)")
    parser.add_argument("overrides", nargs="*", help="train config overrides (after --)")
    args = parser.parse_args()
    if args.smoke:
        args.epochs, args.train_batches = 1, 2
    print_header(args.threads)
    rows = run(args.epochs, args.train_batches, args.profile, args.data, args.overrides, args.smoke, args.threads,
               args.output)
    print(f"{'epoch':>5} {'train s':>8} {'val s':>7} {'other s':>8} {'epoch s':>8}   train / val / other %")
    for r in rows:
        e = r["epoch_s"]
        print(f"{int(r['epoch']):>5} {r['train_s']:8.1f} {r['val_s']:7.1f} {r['other_s']:8.1f} {e:8.1f}   "
              f"{100 * r['train_s'] / e:.0f} / {100 * r['val_s'] / e:.0f} / {100 * r['other_s'] / e:.0f}")


if __name__ == "__main__":
    main()
