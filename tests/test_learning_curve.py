"""The learning-curve callback of a training run: one CSV row per validation and loader whose values are
the ones the module logged, trivial-predictor levels equal to the official metrics of the mean-box
baseline on the same validation batches, a PNG, and a curve that survives a resume."""

from __future__ import annotations

import csv

import pytest
import torch
from PIL import Image

from gageo.config import compose_config
from gageo.engine.baseline import mean_box_outputs
from gageo.engine.run import build_datamodule, train
from gageo.metrics import GeoLocMetrics
from gageo.viz.learning_curve import (
    CURVE_COLUMNS,
    DIAGNOSTIC_COLUMNS,
    LearningCurveCallback,
    learning_curve_figure,
    plot_learning_curve,
    read_curve_csv,
)
from helpers.tiny import tiny_dataset, tiny_overrides


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _overrides(data_root):
    return [*tiny_overrides(data_root), "debug=limit", "trainer.max_epochs=2", "logger=csv",
            "+callbacks.learning_curve._target_=gageo.viz.learning_curve.LearningCurveCallback",
            "+callbacks.learning_curve.dirpath=${paths.output_dir}"]


def test_rows_are_the_logged_validation_metrics_and_the_trivial_levels(data_root, tmp_path):
    cfg = compose_config("train", _overrides(data_root), output_dir=tmp_path)
    train(cfg)
    rows = read_curve_csv(tmp_path / "learning_curve.csv")
    with open(tmp_path / "learning_curve.csv") as f:
        assert tuple(next(csv.reader(f))) == CURVE_COLUMNS
    dm = build_datamodule(cfg)
    dm.setup("fit")
    names = dm.val_loader_names
    assert names  # the tiny set's validation split (seen; the setups that have validation records)
    # one row per validation (2 epochs) and loader, at the optimizer step of that validation
    assert [(r["loader"], int(r["epoch"]), int(r["step"])) for r in rows] == [
        (name, epoch, step) for epoch, step in ((0, 4), (1, 8)) for name in names]
    with open(next(tmp_path.glob("csv/*/metrics.csv"))) as f:
        logged = [r for r in csv.DictReader(f) if r.get("val/loss")]
    assert len(logged) == 2
    for epoch, log_row in enumerate(logged):
        for name in names:
            setup = name.split("/")[-1]  # one validation split: logged as val/<setup>/<metric>
            row = next(r for r in rows if r["epoch"] == epoch and r["loader"] == name)
            for metric in ("acc50", "box_miou", "mask_miou", "pos_err", "rot_err", *DIAGNOSTIC_COLUMNS):
                assert row[metric] == pytest.approx(float(log_row[f"val/{setup}/{metric}"]), rel=1e-6), (name, metric)
            assert row["val_loss"] == pytest.approx(float(log_row["val/loss"]), rel=1e-6)
    # the dashed levels: the official metrics of the tile-centre camera and the identity rotation on the
    # same validation batches (limit_val_batches=2)
    for name, loader in zip(dm.val_loader_names, dm.val_dataloader(), strict=True):
        metric = GeoLocMetrics(image_size=dm.image_size)
        for i, batch in enumerate(loader):
            if i == 2:
                break
            metric.update(mean_box_outputs(torch.tensor([0.5, 0.5, 0.2, 0.2]), batch, dm.image_size), batch)
        expected = metric.compute()
        for row in (r for r in rows if r["loader"] == name):
            assert row["tile_centre_pos_err"] == pytest.approx(expected["pos_err"], rel=1e-9)
            assert row["identity_rot_err"] == pytest.approx(expected["rot_err"], rel=1e-9)
            assert row["identity_rot_err"] > 1.0 and row["tile_centre_pos_err"] > 1.0
            # the metric's own trivial columns (logged) agree with the callback's
            setup = name.split("/")[-1]
            log_row = logged[int(row["epoch"])]
            assert float(log_row[f"val/{setup}/pos_err_centre"]) == pytest.approx(row["tile_centre_pos_err"], rel=1e-6)
            assert float(log_row[f"val/{setup}/rot_err_identity"]) == pytest.approx(row["identity_rot_err"], rel=1e-6)
    with Image.open(tmp_path / "learning_curve.png") as png:
        assert png.size == (1500, 1250)


def test_the_curve_is_checkpoint_state():
    callback = LearningCurveCallback()
    callback.rows = [{"step": 10, "epoch": 0, "loader": "seen/d2s", "acc50": 0.25}]
    restored = LearningCurveCallback()
    restored.load_state_dict(callback.state_dict())
    assert restored.rows == callback.rows and restored.rows[0] is not callback.rows[0]


def test_plot_draws_rows_with_missing_pose(tmp_path):
    rows = [{"step": s, "epoch": e, "loader": "seen/d2s", "acc50": 0.1 * e, "box_miou": 0.2, "mask_miou": 0.3,
             "pos_err": float("nan"), "rot_err": 50.0 - e, "tile_centre_pos_err": float("nan"),
             "identity_rot_err": 90.0, "val_loss": 3.0 - e, "train_loss": 3.5 - e} for e, s in enumerate((5, 10))]
    out = plot_learning_curve(rows, tmp_path / "c.png", title="t")
    with Image.open(out) as png:
        assert png.size == (1500, 1250)


def test_the_plot_draws_the_camera_diagnostics(tmp_path):
    """Every diagnostic series of a row with values is a line of its panel; a series without values
    (NaN: e.g. no rotation predicted) draws nothing; the PNG is written."""
    rows = [{"step": step, "epoch": i, "loader": "seen/d2s", "acc50": 0.1 * i, "pos_err": 30.0 - i,
             "tile_centre_pos_err": 31.0, "rot_err": 80.0, "identity_rot_err": 88.0, "val_loss": 2.0,
             "train_loss": 2.5, "pos_err_argmax": 28.0, "pos_err_given_target_heading": 5.0, "cell_acc": 0.2,
             "cell_acc1": 0.5, "peak_prob": 0.3, "true_cell_prob": 0.1, "rot_err_best_constant": 78.0,
             "rot_err_given_heading": 2.0, "rot_within15": 0.25, "rot_near90": 0.5, "rot_near180": float("nan")}
            for i, step in enumerate((10, 20))]
    fig = learning_curve_figure(rows)
    labels = {ax.get_title(): {line.get_label() for line in ax.get_lines()} for ax in fig.axes}
    assert labels["camera position read-outs (px)"] == {
        "seen/d2s: soft-argmax", "seen/d2s: argmax", "seen/d2s: tile centre", "seen/d2s: oracle target+heading"}
    assert labels["position heatmap (%)"] == {
        "seen/d2s: argmax cell = target", "seen/d2s: within 1 cell", "seen/d2s: peak prob", "seen/d2s: true-cell prob"}
    assert labels["rotation split (%)"] == {"seen/d2s: within 15°", "seen/d2s: near 90° confusion"}
    assert "seen/d2s: best one rotation" in labels["rotation error (deg)"]
    heatmap = next(ax for ax in fig.axes if ax.get_title() == "position heatmap (%)")
    cell = next(line for line in heatmap.get_lines() if line.get_label().endswith("argmax cell = target"))
    assert list(cell.get_ydata()) == pytest.approx([20.0, 20.0]) and list(cell.get_xdata()) == [10, 20]
    path = plot_learning_curve(rows, tmp_path / "curve.png")
    with Image.open(path) as png:
        assert png.size == (1500, 1250)
