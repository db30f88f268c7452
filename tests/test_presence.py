"""Presence learned from target-free tiles (issue 35, item 1): ``data.presence`` (``gageo.data.presence``), the
criterion's target-free samples (``gageo.losses.criterion``), the MoCo head's sample selection and the
training step's diagnostics.

Oracles: the rendered target mask of a record (its ``sate_segmentation``, placed on the ground by the raw
tile's file-name offset, not by the footprint the sampler uses) has no pixel inside a negative window; the
window's pixels are the tile's own; the objectness term of a negative is the focal loss written out
(``-(1 - alpha) p^gamma log(1 - p)`` per query); every other term is the criterion on the positives alone.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import torch
from shapely.geometry import MultiPoint

from gageo.config import compose_config
from gageo.data.cmaloc import CMALocDataset
from gageo.data.datamodule import GeoLocDataModule
from gageo.data.presence import SUPERVISION_KEYS, PresenceSettings, TargetFreeTileDataset
from gageo.data.resumable_loader import SeededDataset
from gageo.data.schema import collate
from gageo.data.transforms import DataError, decode_rle, image_to_tensor, load_rgb, resize_rgb
from gageo.engine.loading import build_lit_module
from gageo.losses.criterion import GAGeoCriterion
from gageo.models.heads.contrastive import ContrastiveHead

S = 56
CITY = {"seed": 0, "cities": 1, "unseen_cities": 1, "city_size_m": 220.0, "ground_pairs_per_city": 12,
        "drone_pairs_per_city": 12, "unseen_pairs_per_city": 4, "workers": 1, "query_size": S, "crop_size": S}
TILE_NAME = re.compile(r"tile_c(\d+)_r(\d+)\.")


@pytest.fixture(scope="module")
def city_root(tmp_path_factory):
    from gageo.synthcity import generate

    return generate(tmp_path_factory.mktemp("presence_city"), dict(CITY), progress=False)


@pytest.fixture(scope="module")
def train_set(city_root):
    return CMALocDataset(city_root, "train", image_size=S, style="official_train", crop_size=S, raw_satellite_size=280)


def _on(rate: float) -> PresenceSettings:
    return PresenceSettings(kind="target_free_tiles", rate=rate)


# ------------------------------------------------------------------------------------------------ data
def test_a_negative_window_does_not_show_the_target(train_set):
    wrapped = TargetFreeTileDataset(train_set, _on(1.0))
    seeded, plain = SeededDataset(wrapped, seed=3), SeededDataset(train_set, seed=3)
    tops = set()
    for index, rec in enumerate(train_set.records):
        for epoch in range(3):
            sample, positive = seeded[(epoch, index)], plain[(epoch, index)]
            assert not sample["has_target"] and not sample["has_pose"] and not sample["has_rotation"]
            for key in SUPERVISION_KEYS:  # marked, never faked
                assert torch.isnan(sample[key]).all(), key
            for key in ("query_image", "prompt_point", "prompt_box", "prompt_mask"):  # the query is the sample's own
                assert torch.equal(sample[key], positive[key]), key
            file, window = sample["meta"]["reference_file"].split("@")
            x0, y0, size = (int(v) for v in window.split(","))
            assert size == S and file.startswith(f"{rec.city}/sate/")  # the same city, a raw tile
            tile = load_rgb(train_set.data_root / file, "pil")
            expected = image_to_tensor(resize_rgb(tile[y0:y0 + size, x0:x0 + size], S, "pil"))
            assert torch.equal(sample["reference_image"], expected)
            # the oracle: the record's rendered target pixels, placed on the ground by the tile names
            gsd = wrapped.geometry.placements[index].gsd
            col, row = (int(v) for v in TILE_NAME.search(rec.reference_file).groups())
            top = wrapped.geometry.placements[index].origin[1] + row * gsd
            tops.add(round(top, 6))
            rows, cols = np.nonzero(decode_rle(rec.sate_segmentation))
            target = MultiPoint(np.stack([(col + cols + 0.5) * gsd, top - (row + rows + 0.5) * gsd], 1))
            ncol, nrow = (int(v) for v in TILE_NAME.search(file).groups())
            window_box = np.array([(ncol + x0) * gsd, top - (nrow + y0 + size) * gsd,
                                   (ncol + x0 + size) * gsd, top - (nrow + y0) * gsd])
            inside = [(window_box[0] <= x <= window_box[2]) and (window_box[1] <= y <= window_box[3])
                      for x, y in ((p.x, p.y) for p in target.geoms)]
            assert not any(inside), (index, file, window)
            used = next(t for t in wrapped.geometry.tiles[rec.city] if t.file == file)
            assert used.window_polygon(x0, y0, size).distance(wrapped.geometry.footprints[index]) > 2.0 * gsd
    assert len(tops) == 1  # every tile of the city hangs from the same top edge: the placements agree


def test_rate_zero_gives_the_batches_of_presence_off(train_set):
    wrapped = TargetFreeTileDataset(train_set, _on(0.0))
    for index in range(len(train_set)):
        a, b = SeededDataset(wrapped, 5)[(1, index)], SeededDataset(train_set, 5)[(1, index)]
        assert a.keys() == b.keys() and a["meta"] == b["meta"]
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, b[key]), key


def _training_batches(root, presence, epochs=1):
    dm = GeoLocDataModule(root, image_size=S, batch_size=4, train_style="official_train", crop_size=S,
                          raw_satellite_size=280, seed=7, presence=presence, image_check="header",
                          train_samples_per_epoch={"d2s": 40, "g2s": 40})
    dm.setup("fit")
    loader = dm.train_dataloader()
    return [batch for _ in range(epochs) for batch in loader]


def test_the_training_loader_mixes_in_negatives_at_the_rate(city_root):
    off = _training_batches(city_root, None)
    zero = _training_batches(city_root, {"kind": "target_free_tiles", "rate": 0.0})
    for a, b in zip(off, zero, strict=True):  # rate 0: the batches of presence off, bit for bit
        for key, value in a.items():
            assert torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key], key
    quarter = _training_batches(city_root, {"kind": "target_free_tiles", "rate": 0.25}, epochs=3)
    flags = torch.cat([b["has_target"] for b in quarter])
    n = flags.numel()
    negatives = int((~flags).sum())
    assert n == 240 and abs(negatives - 0.25 * n) <= 3 * (n * 0.25 * 0.75) ** 0.5, negatives
    again = _training_batches(city_root, {"kind": "target_free_tiles", "rate": 0.25}, epochs=3)
    assert torch.equal(torch.cat([b["has_target"] for b in again]), flags)  # seeded: the same draws
    for batch in quarter:
        for key in SUPERVISION_KEYS:
            assert torch.isfinite(batch[key][batch["has_target"]]).all()
            assert torch.isnan(batch[key][~batch["has_target"]]).all()


def test_presence_is_refused_without_ground_geometry(tmp_path):
    from tests.helpers.datasets import write_cmaloc_folder

    root = write_cmaloc_folder(tmp_path / "cmaloc", {"train": 4, "val": 2, "test": 2, "unseen_test": 2})
    dm = GeoLocDataModule(root, image_size=S, train_style="official_train", presence=_on(0.25))
    with pytest.raises(DataError, match=r"meta[/\\]train_all\.json.*does not exist.*presence=off"):
        dm.setup("fit")
    with pytest.raises(ValueError, match="data.presence.rate"):
        PresenceSettings(kind="target_free_tiles", rate=1.5)
    with pytest.raises(ValueError, match="unknown key"):
        PresenceSettings.from_any({"kind": "target_free_tiles", "rat": 0.2})


def test_scale_paper_composes_presence_off():
    for overrides in (["scale=paper"], ["+experiment=paper"]):
        cfg = compose_config("train", [*overrides, "print_config=false"])
        assert cfg.hydra.runtime.choices["presence"] == "off"
        assert not PresenceSettings.from_any(dict(cfg.data.presence)).on
    assert compose_config("train", ["print_config=false"]).data.presence.kind == "off"  # the default too
    on = compose_config("train", ["presence=target_free_tiles", "print_config=false"]).data.presence
    assert PresenceSettings.from_any(dict(on)) == PresenceSettings("target_free_tiles", 0.25, 2.0)


# ------------------------------------------------------------------------------------------- criterion
def _outputs(b=5, q=2, layers=(1, 2, 3), seed=0):
    g = torch.Generator().manual_seed(seed)

    def stage(pose):
        out = {"pred_boxes": torch.rand(b, q, 4, generator=g) * 0.5 + 0.25,
               "class_logits": torch.randn(b, q, 1, generator=g) * 2,
               "mask_logits": torch.randn(b, q, 16, 16, generator=g)}
        if pose:
            out |= {"heatmap_logits": torch.randn(b, 8, 8, generator=g),
                    "rotation_matrix": torch.linalg.qr(torch.randn(b, 3, 3, generator=g))[0]}
        return {k: v.requires_grad_() for k, v in out.items()}

    outputs = stage(True)
    outputs["aux_outputs"] = [{"layer": layer, **stage(layer != layers[-1])} for layer in layers]
    return outputs


def _batch(b=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(b, 1, 32, 32)
    mask[:, :, 8:20, 6:24] = 1
    return {"target_box": torch.rand(b, 4, generator=g) * 0.3 + torch.tensor([0.35, 0.35, 0.1, 0.1]),
            "target_mask": mask, "camera_position": torch.rand(b, 2, generator=g),
            "rotation": torch.linalg.qr(torch.randn(b, 3, 3, generator=g))[0],
            "has_pose": torch.ones(b, dtype=torch.bool), "has_rotation": torch.ones(b, dtype=torch.bool)}


def _criterion():
    return GAGeoCriterion(terms=("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice",
                                 "loss_heatmap", "loss_rotation"))


def _mark(batch, flags):
    marked = {**batch, "has_target": flags, "has_pose": batch["has_pose"] & flags,
              "has_rotation": batch["has_rotation"] & flags}
    for key in SUPERVISION_KEYS:
        marked[key] = batch[key].clone()
        marked[key][~flags] = float("nan")
    return marked


def _focal_no_object(logits, alpha=0.25, gamma=2.0):
    p = torch.sigmoid(logits.detach().double())
    return float((-(1 - alpha) * p**gamma * torch.log(1 - p)).sum())


def _subset(values, index):
    out = {k: (v[index] if isinstance(v, torch.Tensor) else v) for k, v in values.items() if k != "aux_outputs"}
    if "aux_outputs" in values:
        out["aux_outputs"] = [_subset(a, index) for a in values["aux_outputs"]]
    return out


def test_without_negatives_the_losses_are_todays_bit_for_bit():
    criterion, outputs, batch = _criterion(), _outputs(), _batch()
    today = criterion(outputs, batch)
    flagged = criterion(outputs, {**batch, "has_target": torch.ones(5, dtype=torch.bool)})
    assert today.keys() == flagged.keys()
    for key, value in today.items():
        assert torch.equal(value, flagged[key]), key


def test_negatives_only_add_a_zero_label_objectness_term():
    criterion, outputs, batch = _criterion(), _outputs(), _batch()
    flags = torch.tensor([True, False, True, True, False])
    losses = criterion(outputs, _mark(batch, flags))
    positive, negative = flags.nonzero().squeeze(1), (~flags).nonzero().squeeze(1)
    alone = criterion(_subset(outputs, positive), _subset(batch, positive))
    assert losses.keys() == alone.keys()
    weights = {1: 0.1, 2: 0.3, 3: 0.6}
    for key, value in alone.items():
        if key == "loss":
            continue
        if key.endswith("loss_class"):
            layer = int(key.split("_")[1]) if key.startswith("inter_") else None
            stage = outputs if layer is None else outputs["aux_outputs"][layer - 1]
            extra = _focal_no_object(stage["class_logits"][negative]) / 3  # three positives
            expected = float(value) + (weights[layer] if layer else 1.0) * extra
            assert float(losses[key]) == pytest.approx(expected, rel=1e-5), key
        else:  # matched, normalised and averaged over the positives only
            torch.testing.assert_close(losses[key], value, rtol=0, atol=0, msg=key)
    assert torch.isfinite(losses["loss"])
    torch.testing.assert_close(losses["loss"], criterion.total(losses))


def test_a_batch_of_negatives_trains_the_objectness_only():
    criterion, outputs, batch = _criterion(), _outputs(b=3), _batch(b=3)
    losses = criterion(outputs, _mark(batch, torch.zeros(3, dtype=torch.bool)))
    assert set(losses) == criterion.expected_keys([1, 2, 3])
    class_keys = {k for k in losses if k.endswith("loss_class")}
    for key in set(losses) - class_keys - {"loss"}:
        assert float(losses[key]) == 0.0, key
    assert float(losses["loss_class"]) == pytest.approx(_focal_no_object(outputs["class_logits"]), rel=1e-5)
    expected = 2.0 * sum(float(losses[k]) for k in class_keys)
    assert float(losses["loss"]) == pytest.approx(expected, rel=1e-6)
    losses["loss"].backward()
    stages = [outputs, *outputs["aux_outputs"]]
    for stage in stages:
        assert stage["class_logits"].grad.abs().sum() > 0
        for key in ("pred_boxes", "mask_logits", "heatmap_logits", "rotation_matrix"):
            if key in stage:
                assert stage[key].grad is not None and not stage[key].grad.any(), key


def test_the_moco_head_leaves_negatives_out():
    torch.manual_seed(0)
    head = ContrastiveHead(8, proj_dim=4, queue_size=16)
    twin = ContrastiveHead(8, proj_dim=4, queue_size=16)
    twin.load_state_dict(head.state_dict())
    g = torch.Generator().manual_seed(2)
    ref, qry = torch.randn(4, 16, 8, generator=g), torch.randn(4, 16, 8, generator=g)
    mask = torch.ones(4, 1, 8, 8)
    keep = torch.tensor([True, False, True, False])
    loss = head(ref, qry, mask, mask, samples=keep)
    alone = twin(ref[keep], qry[keep], mask[keep], mask[keep])
    assert torch.equal(loss, alone) and int(head.queue_ptr) == 2 and torch.equal(head.queue, twin.queue)
    none = head(ref, qry, mask, mask, samples=torch.zeros(4, dtype=torch.bool))
    assert float(none) == 0.0 and int(head.queue_ptr) == 2  # no key enqueued
    none.backward()
    assert all(p.grad is not None and not p.grad.any() for p in head.encoder_q.parameters())


# ------------------------------------------------------------------------------------------- the network
def _lit(overrides=()):
    cfg = compose_config("train", [f"data.image_size={S}", "print_config=false", *overrides])
    torch.manual_seed(0)
    return build_lit_module(cfg.model)


def _samples(b, negatives, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(b):
        reference = torch.rand(3, S, S, generator=g) * 0.3
        mask = torch.zeros(1, S, S)
        if i not in negatives:  # a bright square: the object
            reference[:, 16:36, 20:40] = 0.9
            mask[:, 16:36, 20:40] = 1
        prompt = torch.zeros(1, S, S)
        prompt[:, 10:40, 12:44] = 1
        sample = {"query_image": torch.rand(3, S, S, generator=g), "reference_image": reference,
                  "prompt_point": torch.tensor([28.0, 25.0]), "prompt_box": torch.tensor([12.0, 10.0, 32.0, 30.0]),
                  "prompt_mask": prompt, "target_box": torch.tensor([30 / S, 26 / S, 20 / S, 20 / S]),
                  "target_mask": mask, "camera_position": torch.tensor([0.5, 0.9]), "rotation": torch.eye(3),
                  "has_pose": torch.tensor(True), "has_rotation": torch.tensor(True), "has_target": torch.tensor(True),
                  "setup": "d2s", "meta": {"id": f"s{i}", "index": i}}
        if i in negatives:
            for key in SUPERVISION_KEYS:
                sample[key] = torch.full_like(sample[key], float("nan"))
            sample |= {"has_pose": torch.tensor(False), "has_rotation": torch.tensor(False),
                       "has_target": torch.tensor(False)}
        out.append(sample)
    return collate(out, prompt_type="point")


def _step(lit, batch):
    lit.train()
    lit.zero_grad()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log without a Trainer
        loss = lit.training_step(batch, 0)
    loss.backward()
    return loss


def _grads(module):
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


def test_negatives_reach_the_class_head_and_not_the_box_or_mask_heads():
    lit = _lit(["loss=grounding", "contrastive_head=off"])
    batch = _samples(4, negatives={1, 3})
    assert torch.isfinite(_step(lit, batch))
    mixed_box, mixed_mask = _grads(lit.net.bbox_head.bbox_embed), _grads(lit.net.mask_head)
    positives = _subset({k: v for k, v in batch.items() if k not in ("setup", "meta", "prompt_type")},
                        torch.tensor([0, 2]))
    _step(lit, {**positives, "prompt_type": "point"})
    for a, b in zip(mixed_box + mixed_mask, _grads(lit.net.bbox_head.bbox_embed) + _grads(lit.net.mask_head)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)  # the negatives add nothing there
    _step(lit, _samples(2, negatives={0, 1}))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in lit.net.bbox_head.class_embed.parameters())
    for module in (lit.net.bbox_head.bbox_embed, lit.net.mask_head):
        assert all(p.grad is None or not p.grad.any() for p in module.parameters())
    summary = lit.presence.summary()
    assert summary["target_free_tiles"] == 4 and summary["samples"] == 6 and "presence_auroc" in summary


def test_a_few_steps_teach_objectness_to_say_not_here():
    lit = _lit()  # the laptop recipe: full loss, MoCo head, deep supervision
    batch = _samples(4, negatives={1, 3})
    optimizer = torch.optim.Adam(lit.net.parameters(), lr=2e-3)
    for _ in range(12):
        _step(lit, batch)
        optimizer.step()
    lit.eval()
    with torch.no_grad():
        scores = torch.sigmoid(lit.net(lit.net_inputs(batch, "point"))["class_logits"]).amax(dim=(1, 2))
    assert scores[1] < 0.5 and scores[3] < 0.5, scores
    assert scores[0] > 0.5 and scores[2] > 0.5, scores
