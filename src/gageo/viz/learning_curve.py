"""Learning curves of a training run: each of GAGeo's four outputs against the optimizer step.

After every validation (not the sanity check) ``LearningCurveCallback`` reads the validation metrics the
module logged for each validation loader (``val/<tag>/<metric>``, ``GAGeoLitModule.val_tag``) and
appends one row per loader to ``<dirpath>/learning_curve.csv``; it then redraws
``<dirpath>/learning_curve.png``: box Acc@50 and mIoU, mask mIoU, camera-position error (px) and rotation
error (degrees), one line per loader, with the training and validation losses in a sixth panel. The pose panels
also show, dashed, what the trivial predictors score on the same validation samples (camera at the tile
centre, identity rotation; the official per-sample rules, ``gageo.metrics.functional``), so a curve that
does not leave its dashed line is an output the run did not learn. A third row draws the camera
diagnostics the metrics log (``gageo.metrics.camera_diagnostics``): the position read-outs (soft-argmax,
argmax of the map) against the tile centre and the oracle given target + heading, the heatmap's cell
accuracy and calibration (peak / true-cell probability), and the rotation split (within 15 deg, near a
90 / 180 deg heading confusion); the rotation panel adds the best single rotation, dash-dotted. The rows
are part of the callback's checkpoint state: a resumed run continues its curve.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch

from gageo.metrics.pose_bounds import centre_position_errors, identity_rotation_errors

__all__ = ["LearningCurveCallback", "CURVE_COLUMNS", "DIAGNOSTIC_COLUMNS", "learning_curve_figure", "plot_learning_curve"]

# validation metrics drawn, in panel order: (logged name, panel title, as percent)
PANELS: tuple[tuple[str, str, bool], ...] = (
    ("acc50", "box Acc@50 (%)", True),
    ("box_miou", "box mIoU (%)", True),
    ("mask_miou", "mask mIoU (%)", True),
    ("pos_err", "camera position error (px)", False),
    ("rot_err", "rotation error (deg)", False),
)
# the trivial predictor drawn dashed in a pose panel: metric -> CSV column
TRIVIAL = {"pos_err": "tile_centre_pos_err", "rot_err": "identity_rot_err"}
# the camera diagnostics read from the logged validation metrics (GeoLocMetrics, camera_diagnostics=True)
DIAGNOSTIC_COLUMNS: tuple[str, ...] = (
    "pos_err_argmax", "pos_err_given_target_heading", "cell_acc", "cell_acc1", "peak_prob", "true_cell_prob",
    "rot_err_best_constant", "rot_err_given_heading", "rot_within15", "rot_near90", "rot_near180",
)
# the diagnostics row of panels: (title, as percent, [(column, line style, label)])
DIAGNOSTIC_PANELS: tuple[tuple[str, bool, tuple[tuple[str, str, str], ...]], ...] = (
    ("camera position read-outs (px)", False, (
        ("pos_err", "o-", "soft-argmax"), ("pos_err_argmax", "s:", "argmax"),
        ("tile_centre_pos_err", "--", "tile centre"), ("pos_err_given_target_heading", "-.", "oracle target+heading"))),
    ("position heatmap (%)", True, (
        ("cell_acc", "o-", "argmax cell = target"), ("cell_acc1", "s--", "within 1 cell"),
        ("peak_prob", "^:", "peak prob"), ("true_cell_prob", "v-.", "true-cell prob"))),
    ("rotation split (%)", True, (
        ("rot_within15", "o-", "within 15°"), ("rot_near90", "s--", "near 90° confusion"),
        ("rot_near180", "^:", "near 180° confusion"))),
)
CURVE_COLUMNS: tuple[str, ...] = (
    "step", "epoch", "loader", "acc50", "box_miou", "mask_miou", "pos_err", "rot_err",
    "tile_centre_pos_err", "identity_rot_err", "val_loss", "train_loss", *DIAGNOSTIC_COLUMNS,
)


def _float(value: Any) -> float:
    if value is None:
        return float("nan")
    return float(value.detach().float().item() if isinstance(value, torch.Tensor) else value)


class LearningCurveCallback(pl.Callback):
    """Write ``learning_curve.csv`` / ``.png`` after every validation of a fit.

    Args:
        dirpath: output folder; None = ``trainer.default_root_dir``.
        plot: redraw the PNG after each validation (the CSV is always written).
    """

    def __init__(self, dirpath: str | None = None, plot: bool = True) -> None:
        super().__init__()
        self.dirpath = dirpath
        self.plot = bool(plot)
        self.rows: list[dict[str, Any]] = []
        # per validation loader name: [sum of centre errors, position count, sum of identity errors, rotation count]
        self._trivial: dict[str, list[float]] = {}

    # ------------------------------------------------------------------ state (resume)
    def state_dict(self) -> dict[str, Any]:
        return {"rows": [dict(r) for r in self.rows]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.rows = [dict(r) for r in state_dict.get("rows", [])]

    # ------------------------------------------------------------------ hooks
    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._trivial = {}

    def on_validation_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any,
                                batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        if trainer.sanity_checking:
            return
        name = pl_module.eval_loader("val", dataloader_idx).name
        acc = self._trivial.setdefault(name, [0.0, 0.0, 0.0, 0.0])
        n = batch["query_image"].shape[0]
        if "camera_position" in batch:
            keep = _flags(batch, "has_pose", n)
            if keep.any():
                gt = batch["camera_position"].detach().float().cpu().numpy()[keep]
                # the metrics' S is the reference image's side (masks and boxes are scored at it)
                err = centre_position_errors(gt, int(batch["reference_image"].shape[-1]))
                acc[0] += float(err.sum())
                acc[1] += float(keep.sum())
        if "rotation" in batch:
            keep = _flags(batch, "has_rotation", n)
            if keep.any():
                gt = batch["rotation"].detach().float().cpu().numpy()[keep]
                err = identity_rotation_errors(gt)
                acc[2] += float(err.sum())
                acc[3] += float(keep.sum())

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        loaders = list(pl_module.eval_loaders["val"])
        # every rank takes part in the reduction (DDP: each saw its shard), rank 0 writes
        local = torch.tensor([self._trivial.get(x.name, [0.0] * 4) for x in loaders], dtype=torch.float64,
                             device=pl_module.device).reshape(len(loaders), 4)
        totals = trainer.strategy.reduce(local, reduce_op="sum").cpu().numpy() if loaders else local.numpy()
        metrics = trainer.callback_metrics
        step, epoch = int(trainer.global_step), int(trainer.current_epoch)
        train_loss = _float(metrics.get("train/loss_epoch", metrics.get("train/loss")))
        # plain Python floats: the rows are checkpoint state, which the safe reader loads without pickle
        for loader, (pos_sum, pos_n, rot_sum, rot_n) in zip(loaders, totals.tolist()):
            tag = pl_module.val_tag(loader)
            row: dict[str, Any] = {"step": step, "epoch": epoch, "loader": loader.name}
            for name in ("acc50", "box_miou", "mask_miou", "pos_err", "rot_err"):
                row[name] = _float(metrics.get(f"val/{tag}/{name}"))
            row["tile_centre_pos_err"] = pos_sum / pos_n if pos_n else float("nan")
            row["identity_rot_err"] = rot_sum / rot_n if rot_n else float("nan")
            for name in DIAGNOSTIC_COLUMNS:
                row[name] = _float(metrics.get(f"val/{tag}/{name}"))
            row["val_loss"] = _float(metrics.get("val/loss"))
            row["train_loss"] = train_loss
            self.rows = [r for r in self.rows if not (r["step"] == step and r["loader"] == loader.name)]
            self.rows.append(row)
        if trainer.is_global_zero:
            out = Path(self.dirpath or trainer.default_root_dir)
            out.mkdir(parents=True, exist_ok=True)
            write_curve_csv(self.rows, out / "learning_curve.csv")
            if self.plot:
                plot_learning_curve(self.rows, out / "learning_curve.png")


def _flags(batch: Mapping[str, Any], key: str, n: int) -> np.ndarray:
    flag = batch.get(key)
    if flag is None:
        return np.ones(n, bool)
    return np.asarray(flag.detach().cpu() if isinstance(flag, torch.Tensor) else flag, bool).reshape(-1)


def write_curve_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in CURVE_COLUMNS})


def read_curve_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``learning_curve.csv`` (numbers as floats, ``loader`` as text)."""
    with open(path, newline="") as f:
        return [{k: (v if k == "loader" else float(v) if v not in ("", None) else float("nan"))
                 for k, v in row.items()} for row in csv.DictReader(f)]


def plot_learning_curve(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Draw the nine panels of ``rows`` (``learning_curve.csv``'s) into a PNG at ``path``."""
    path = Path(path)
    learning_curve_figure(rows, title).savefig(path)
    return path


def learning_curve_figure(rows: Sequence[Mapping[str, Any]], title: str | None = None):
    """The matplotlib ``Figure`` of :func:`plot_learning_curve` (3 x 3 panels; a line only for a series
    with a finite value)."""
    from matplotlib.figure import Figure  # no pyplot: no global figure state, no GUI backend

    fig = Figure(figsize=(15, 12.5), dpi=100)
    axes = fig.subplots(3, 3).ravel()
    loaders = sorted({r["loader"] for r in rows})
    colours = {name: f"C{i}" for i, name in enumerate(loaders)}
    for ax, (metric, label, percent) in zip(axes, PANELS):
        for name in loaders:
            mine = sorted((r for r in rows if r["loader"] == name), key=lambda r: r["step"])
            steps = [r["step"] for r in mine]
            scale = 100.0 if percent else 1.0
            ax.plot(steps, [_float(r.get(metric)) * scale for r in mine], "o-", ms=3, color=colours[name],
                    label=name)
            if metric in TRIVIAL:
                level = [_float(r.get(TRIVIAL[metric])) for r in mine]
                if any(math.isfinite(v) for v in level):
                    ax.plot(steps, level, "--", color=colours[name], alpha=0.6,
                            label=f"{name}: {'tile centre' if metric == 'pos_err' else 'identity'}")
            if metric == "rot_err":
                level = [_float(r.get("rot_err_best_constant")) for r in mine]
                if any(math.isfinite(v) for v in level):
                    ax.plot(steps, level, "-.", color=colours[name], alpha=0.6, label=f"{name}: best one rotation")
        ax.set_title(label)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[len(PANELS)]
    first = sorted((r for r in rows if loaders and r["loader"] == loaders[0]), key=lambda r: r["step"])
    steps = [r["step"] for r in first]
    ax.plot(steps, [_float(r.get("train_loss")) for r in first], "o-", ms=3, label="train (epoch mean)")
    ax.plot(steps, [_float(r.get("val_loss")) for r in first], "o-", ms=3, label="validation")
    ax.set_title("loss")
    ax.set_xlabel("optimizer step")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    for ax, (label, percent, lines) in zip(axes[len(PANELS) + 1:], DIAGNOSTIC_PANELS):
        for name in loaders:
            mine = sorted((r for r in rows if r["loader"] == name), key=lambda r: r["step"])
            steps = [r["step"] for r in mine]
            for column, style, what in lines:
                values = [_float(r.get(column)) * (100.0 if percent else 1.0) for r in mine]
                if any(math.isfinite(v) for v in values):
                    ax.plot(steps, values, style, ms=3, color=colours[name], label=f"{name}: {what}")
        ax.set_title(label)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
        if ax.get_lines():  # a run without camera outputs leaves the panel empty
            ax.legend(fontsize=6)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
