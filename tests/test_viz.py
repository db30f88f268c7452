"""Overlays and qualitative grids: prompts, boxes, masks and cameras are drawn where their coordinates say
(in every image's own pixel frame, after scaling to the display height), panel and grid sizes follow their
inputs, ``grid_from_batch`` reads a batch + network outputs in the schema's conventions, and the grid
callback writes one PNG per (loader, prompt) and logs it to TensorBoard."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from gageo.box_ops import evaluator_box_iou
from gageo.data.loaders import EvalLoader
from gageo.engine.lit_module import GAGeoLitModule
from gageo.losses import GAGeoCriterion
from gageo.models import PROMPT_TYPES
from gageo.viz.callback import QualitativeGridCallback
from gageo.viz.grid import grid_from_batch, grid_rows_from_batch
from gageo.viz.overlay import (
    CAMERA_COLOUR,
    CAPTION_HEIGHT,
    GT_COLOUR,
    PRED_COLOUR,
    PROMPT_COLOUR,
    draw_annotations,
    draw_camera,
    draw_prompt,
    result_panel,
    save_png,
)

GREY = 90


def _grey(h: int, w: int) -> np.ndarray:
    return np.full((h, w, 3), GREY, np.uint8)


def _is(pixel: np.ndarray, colour, tol: int = 2) -> bool:
    return bool(np.abs(pixel.astype(int) - np.array(colour)).max() <= tol)


def test_prompts_are_drawn_at_their_pixels():
    point = draw_prompt(_grey(60, 80), "point", (70, 10))
    assert _is(point[10, 70], PROMPT_COLOUR) and _is(point[50, 10], (GREY,) * 3)
    box = draw_prompt(_grey(60, 80), "box", (10, 20, 30, 15))  # x, y, w, h
    assert _is(box[20, 25], PROMPT_COLOUR) and _is(box[35, 25], PROMPT_COLOUR) and _is(box[27, 25], (GREY,) * 3)
    mask = np.zeros((60, 80), bool)
    mask[5:15, 50:70] = True
    tinted = draw_prompt(_grey(60, 80), "mask", mask)
    assert not _is(tinted[10, 60], (GREY,) * 3) and _is(tinted[40, 20], (GREY,) * 3)
    with pytest.raises(ValueError, match="unknown prompt type"):
        draw_prompt(_grey(8, 8), "scribble", None)


def test_camera_heading_arrow_points_along_the_direction():
    img = draw_camera(_grey(100, 100), (50, 50), (1.0, 0.0))
    # anti-aliased line: within 30 of the colour on its axis; untouched behind the camera
    assert _is(img[50, 60], CAMERA_COLOUR, 30) and _is(img[50, 38], (GREY,) * 3)  # arrow to the right only
    img = draw_camera(_grey(100, 100), (50, 50), (0.0, -1.0))
    assert _is(img[40, 50], CAMERA_COLOUR, 30) and _is(img[62, 50], (GREY,) * 3)  # up = negative y


def test_annotations_follow_the_display_scale():
    # a 40x20 reference with a box in its own pixels, shown 80 pixels high (x4)
    img = draw_annotations(_grey(20, 40), {"box_xyxy": [5, 5, 15, 10]}, PRED_COLOUR, CAMERA_COLOUR, height=80)
    assert img.shape == (80, 160, 3)
    assert _is(img[20, 40], PRED_COLOUR) and _is(img[40, 60], PRED_COLOUR) and _is(img[30, 50], (GREY,) * 3)


def test_result_panel_size_and_caption():
    query, reference = _grey(120, 150), _grey(160, 200)
    mask = np.zeros((160, 200), bool)
    mask[40:80, 50:120] = True
    pred = {"box_xyxy": [50, 40, 120, 80], "mask": mask, "camera_xy": [100, 150], "heading_xy": [0, -1],
            "heatmap": np.random.default_rng(0).random((16, 16)), "score": 0.9}
    panel = result_panel(query, reference, "point", (75, 60), pred, height=200, caption="hello")
    widths = [round(150 * 200 / 120), round(200 * 200 / 160), round(200 * 200 / 160)]
    assert panel.shape == (200 + CAPTION_HEIGHT, sum(widths) + 8, 3)
    without = result_panel(query, reference, "point", (75, 60), {k: v for k, v in pred.items() if k != "heatmap"},
                           height=200)
    assert without.shape == (200, widths[0] + widths[1] + 4, 3)
    # the predicted box edge sits at x = 50 of the reference, i.e. its panel offset + 50 * 200/160
    ref_x0 = widths[0] + 4
    assert _is(without[75, ref_x0 + round(50 * 200 / 160)], PRED_COLOUR)


def _batch_and_outputs(s: int = 56, b: int = 3):
    torch.manual_seed(0)
    batch = {
        "query_image": torch.rand(b, 3, s, s) * 0.3,
        "reference_image": torch.rand(b, 3, s, s) * 0.3,
        "prompt_point": torch.tensor([[10.0, 12.0]] * b),
        "prompt_box": torch.tensor([[5.0, 6.0, 20.0, 10.0]] * b),
        "prompt_mask": torch.zeros(b, 1, s, s),
        "target_box": torch.tensor([[0.25, 0.25, 0.2, 0.2]] * b),  # normalised cxcywh: pixels 8.4..19.6
        "target_mask": torch.zeros(b, 1, s, s),
        "camera_position": torch.tensor([[0.5, 0.9]] * b),
        "rotation": torch.eye(3).expand(b, 3, 3).clone(),
        "has_pose": torch.tensor([True, False, True]),
        "has_rotation": torch.tensor([True, False, True]),
        "setup": ["g2s", "d2s", "g2s"],
        "meta": {"id": ["a", "b", "c"]},
    }
    batch["prompt_mask"][:, :, 20:30, 20:30] = 1
    batch["target_mask"][:, :, 10:18, 10:18] = 1
    outputs = {
        "pred_boxes": torch.tensor([[[0.25, 0.25, 0.2, 0.2], [0.75, 0.75, 0.2, 0.2]]] * b),
        "bbox_scores": torch.tensor([[0.1, 0.9]] * b),  # the second object query wins
        "mask_logits": torch.full((b, 2, s, s), -5.0),
        "position": torch.tensor([[0.1, 0.1]] * b),
        "rotation_matrix": torch.eye(3).expand(b, 3, 3),
    }
    outputs["mask_logits"][:, 1, 38:46, 38:46] = 5.0
    return batch, outputs


def test_grid_rows_follow_the_batch_conventions():
    batch, outputs = _batch_and_outputs()
    rows = grid_rows_from_batch(batch, outputs, n=2, prompt_type="box")
    assert len(rows) == 2
    r0, r1 = rows
    assert r0["gt"]["box_xyxy"] == pytest.approx([8.4, 8.4, 19.6, 19.6], abs=1e-4)
    assert r0["pred"]["box_xyxy"] == pytest.approx([36.4, 36.4, 47.6, 47.6], abs=1e-4)  # best-scoring query
    assert r0["pred"]["mask"][40, 40] and not r0["pred"]["mask"][10, 10]
    assert r0["gt"]["camera_xy"] == pytest.approx([28.0, 50.4]) and "camera_xy" not in r1["gt"]  # has_pose
    assert r0["prompt"] == [5.0, 6.0, 20.0, 10.0]
    assert "a" in r0["label"] and "g2s" in r0["label"] and "IoU 0.00" in r0["label"]
    # the label's IoU is the evaluator's (sanitised prediction, clipped ground truth at S = 56)
    row = grid_rows_from_batch(batch, {**outputs, "pred_boxes": torch.tensor([[[0.5, 0.5, 0.5, 0.5]] * 2] * 3)},
                               n=1, prompt_type="box")[0]
    iou, _ = evaluator_box_iou(np.array([[0.5, 0.5, 0.5, 0.5]]), np.array([r0["gt"]["box_xyxy"]]), 56)
    assert row["pred"]["box_xyxy"] == pytest.approx([14.0, 14.0, 42.0, 42.0])
    assert iou[0] == pytest.approx(5.6**2 / (11.2**2 + 28.0**2 - 5.6**2), rel=1e-5)
    assert f"IoU {iou[0]:.2f}" in row["label"] == "a  g2s  box  IoU 0.04  score 0.90"
    with pytest.raises(ValueError, match="unknown prompt type"):
        grid_rows_from_batch(batch, outputs, prompt_type="lasso")


def test_grid_from_batch_draws_ground_truth_and_prediction_columns(tmp_path):
    batch, outputs = _batch_and_outputs()
    cell = 112  # x2 of S = 56
    grid = grid_from_batch(batch, outputs, n=3, prompt_type="point", cell=cell)
    assert grid.shape == (3 * (cell + CAPTION_HEIGHT + 4), 3 * cell + 8, 3)
    top = CAPTION_HEIGHT  # first row, below its label
    gt_x0, pred_x0 = cell + 4, 2 * cell + 8
    # the GT box left edge at x = 8.4 px (S frame) -> 17 px in the cell; the prediction's at 36.4 -> 73
    assert _is(grid[top + 28, gt_x0 + 17], GT_COLOUR)
    assert _is(grid[top + 84, pred_x0 + 73], PRED_COLOUR)
    assert not _is(grid[top + 84, gt_x0 + 73], PRED_COLOUR)
    save_png(tmp_path / "grid.png", grid)
    assert cv2.imread(str(tmp_path / "grid.png")).shape == grid.shape


def _module(net, test=(), val=(), test_prompts=PROMPT_TYPES, val_prompt="point") -> GAGeoLitModule:
    """A LitModule around ``net`` whose evaluation loaders are named ``test`` / ``val`` (as the datamodule
    would announce them)."""
    module = GAGeoLitModule(net, GAGeoCriterion(), lambda: None, test_prompts=test_prompts, val_prompt=val_prompt)
    module.eval_loaders = {stage: [EvalLoader.of(*name.split("/"), PROMPT_TYPES) for name in names]
                           for stage, names in (("val", val), ("test", test))}
    return module


class _Net(torch.nn.Module):
    def __init__(self, outputs):
        super().__init__()
        self.outputs, self.calls = outputs, []

    def forward(self, inputs, return_aux=None):
        self.calls.append(inputs["prompt_type"])
        return self.outputs


def test_callback_collects_n_samples_per_loader_and_logs_to_tensorboard(tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger

    batch, outputs = _batch_and_outputs()
    net = _Net(outputs)
    module = _module(net, test=["seen/g2s", "unseen/d2s"], val=["seen/d2s"], test_prompts=("point", "box"),
                     val_prompt="box")
    logger = TensorBoardLogger(str(tmp_path), name="tb")
    trainer = SimpleNamespace(is_global_zero=True, default_root_dir=str(tmp_path), loggers=[logger], current_epoch=0,
                              global_step=7, sanity_checking=False)
    cb = QualitativeGridCallback(num_samples=4)
    cb.on_test_epoch_start(trainer, module)
    for _ in range(3):  # 3 batches of 3 on loader 0; the network runs only while rows are missing
        cb.on_test_batch_end(trainer, module, None, batch, 0, dataloader_idx=0)
    cb.on_test_batch_end(trainer, module, {"point": outputs, "box": outputs}, batch, 0, dataloader_idx=1)
    assert net.calls == ["point", "box", "point", "box"]
    cb.on_test_epoch_end(trainer, module)
    names = sorted(p.name for p in cb.written)
    assert names == ["test_seen_g2s_box.png", "test_seen_g2s_point.png", "test_unseen_d2s_box.png",
                     "test_unseen_d2s_point.png"]
    heights = {p.name: cv2.imread(str(p)).shape[0] for p in cb.written}
    assert heights["test_seen_g2s_point.png"] == 4 * (192 + CAPTION_HEIGHT + 4)
    assert heights["test_unseen_d2s_box.png"] == 3 * (192 + CAPTION_HEIGHT + 4)
    logger.experiment.flush()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(next((tmp_path / "tb").rglob("events.out.tfevents.*")).parent))
    events.Reload()
    assert "qualitative/test/seen/g2s/point" in events.Tags()["images"]

    # validation grids (opt-in) use the module's val_prompt, carry the epoch and skip the sanity check
    val = QualitativeGridCallback(num_samples=2, stages=("val",), dirpath=str(tmp_path / "val"), log_images=False)
    trainer.sanity_checking = True
    val.on_validation_batch_end(trainer, module, None, batch, 0)
    val.on_validation_epoch_end(trainer, module)
    assert val.written == []
    trainer.sanity_checking, trainer.current_epoch = False, 3
    val.on_validation_epoch_start(trainer, module)
    val.on_validation_batch_end(trainer, module, None, batch, 0)
    val.on_validation_epoch_end(trainer, module)
    assert [p.name for p in val.written] == ["val_epoch003_seen_d2s_box.png"]
    with pytest.raises(ValueError, match="num_samples"):
        QualitativeGridCallback(num_samples=0)
    with pytest.raises(ValueError, match="unknown stage"):
        QualitativeGridCallback(stages=("train",))


def test_grid_rows_take_each_samples_best_query_among_three():
    """Q = 3 with a different winner per sample (query 2, query 1, query 2): box, mask and score of the
    winner, never query 0 (whose box and mask are elsewhere)."""
    batch, _ = _batch_and_outputs()
    s = 56
    boxes = torch.tensor([[0.1, 0.1, 0.1, 0.1], [0.5, 0.5, 0.25, 0.25], [0.75, 0.25, 0.5, 0.25]])
    masks = torch.full((3, 3, s, s), -5.0)
    for k in range(3):
        masks[:, k, 14 * k : 14 * k + 14] = 5.0  # query k: rows 14k .. 14k + 13
    outputs = {"pred_boxes": boxes.expand(3, 3, 4).clone(), "mask_logits": masks,
               "bbox_scores": torch.tensor([[0.5, 0.1, 0.8], [0.5, 0.9, 0.2], [0.3, 0.2, 0.31]])}
    rows = grid_rows_from_batch(batch, outputs, prompt_type="mask")
    for row, best, score in zip(rows, (2, 1, 2), (0.8, 0.9, 0.31), strict=True):
        cx, cy, w, h = boxes[best].tolist()
        corners = [(cx - w / 2) * s, (cy - h / 2) * s, (cx + w / 2) * s, (cy + h / 2) * s]
        assert row["pred"]["box_xyxy"] == pytest.approx(np.clip(corners, 0, s - 1), abs=1e-4)  # as evaluated
        assert row["pred"]["score"] == pytest.approx(score)
        ys = np.nonzero(row["pred"]["mask"].any(1))[0]
        assert (ys.min(), ys.max()) == (14 * best, 14 * best + 13)
        assert f"score {score:.2f}" in row["label"]
        assert row["prompt"].shape == (s, s) and row["prompt"][25, 25] and not row["prompt"][5, 5]


def test_grids_go_to_an_offline_wandb_logger(tmp_path, monkeypatch):
    """With ``logger=wandb`` (offline, the config's default) each grid is logged as a W&B image."""
    pytest.importorskip("wandb", reason='pip install -e ".[wandb]"')
    from lightning.pytorch.loggers import WandbLogger

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    batch, outputs = _batch_and_outputs()
    module = _module(_Net(outputs), test=["seen/g2s"], test_prompts=("point",))
    logger = WandbLogger(save_dir=str(tmp_path), offline=True, project="gageo-test", name="viz")
    logged = []
    original = logger.log_image
    monkeypatch.setattr(logger, "log_image", lambda **kw: (logged.append(kw), original(**kw)))
    trainer = SimpleNamespace(is_global_zero=True, default_root_dir=str(tmp_path), loggers=[logger], current_epoch=0,
                              global_step=3, sanity_checking=False)
    cb = QualitativeGridCallback(num_samples=2)
    cb.on_test_epoch_start(trainer, module)
    cb.on_test_batch_end(trainer, module, None, batch, 0, dataloader_idx=0)
    cb.on_test_epoch_end(trainer, module)
    assert [kw["key"] for kw in logged] == ["qualitative/test/seen/g2s/point"]
    assert logged[0]["images"][0].shape == cv2.imread(str(cb.written[0])).shape
    logger.experiment.finish()
    media = list((tmp_path / "wandb").rglob("*.png"))
    assert media, "the offline run holds the logged image"
