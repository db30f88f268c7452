"""Evaluation metrics against the official evaluator's vectors (``reference/vectors/metrics.*``).

The pure per-sample function must agree to 1e-9 (exactly, in practice) and its grouped summary must equal
the official ``summarize()`` output exactly; ``GeoLocMetrics`` accumulates the same values in sum states
(integer-valued metrics exact, the others up to float64 summation order) and adapts the network output
dict and the batch.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from gageo.box_ops import box_iou_px, cxcywh_norm_to_xyxy_px, sanitize_xyxy
from gageo.metrics import GeoLocMetrics, per_sample_metrics, summarize_samples
from gageo.metrics.camera_diagnostics import BOUND_NAMES
from gageo.metrics.functional import DET_THRESHOLDS
from gageo.metrics.geoloc import DIAGNOSTICS

GROUP_KEYS = ("task_type", "size_category", "shape_category")
# Official summary key -> our compute() name.
SUMMARY_NAMES = {
    "count": "count", "det_miou": "box_miou", "det_avg_acc": "macc", "det_acc50": "acc50", "det_acc75": "acc75",
    "rotation_error_deg": "rot_err", "pos_err_px": "pos_err", "model_miou": "mask_miou",
    "model_mdice": "mdice", "model_aae": "aae", "model_me": "me",
}
EXACT_NAMES = {"count", "det_acc50", "det_acc75", "model_aae"}  # integer sums: exact in any order
PER_SAMPLE = {
    "det_iou": "expected_det_iou", "mask_iou": "expected_mask_iou", "mask_dice": "expected_mask_dice",
    "mask_aae": "expected_mask_aae", "mask_me": "expected_mask_me", "rot_err_deg": "expected_rot_err_deg",
    "pos_err_px": "expected_pos_err_px",
}


@pytest.fixture(scope="module")
def metric_vectors(vectors_dir: Path):
    tensors = load_file(vectors_dir / "metrics.safetensors")
    spec = json.loads((vectors_dir / "metrics.json").read_text())
    size = spec["img_size"]

    def unpack(bits):
        return np.unpackbits(bits, axis=-1, count=size).astype(bool)

    pred_fg = unpack(tensors["pred_mask_bits"])
    prob = np.where(pred_fg, tensors["pred_prob_hi"][:, None, None], tensors["pred_prob_lo"][:, None, None])
    inputs = {
        "pred_box_cxcywh": tensors["pred_boxes_cxcywh"],
        "gt_box_xyxy": tensors["gt_boxes_xyxy"],
        "pred_mask_prob": prob.astype(np.float32),
        "gt_mask": unpack(tensors["gt_mask_bits"]),
        "pred_rotation": tensors["pred_R"],
        "gt_rotation": tensors["gt_R"],
        "has_rotation": tensors["has_rotation"].astype(bool),
        "pred_position": tensors["pred_pos"],
        "gt_position": tensors["gt_pos"],
        "has_pose": tensors["has_pose"].astype(bool),
    }
    groups = {k: spec[k] for k in GROUP_KEYS}
    return tensors, spec, inputs, groups


def test_per_sample_values_match_official(metric_vectors):
    tensors, spec, inputs, _ = metric_vectors
    values = per_sample_metrics(image_size=spec["img_size"], **inputs)
    np.testing.assert_array_equal(values["pred_box_xyxy"], tensors["expected_pred_box_xyxy_sanitized"])
    for ours, theirs in PER_SAMPLE.items():
        expected = tensors[theirs]
        assert np.array_equal(np.isnan(values[ours]), np.isnan(expected)), ours
        np.testing.assert_allclose(values[ours], expected, rtol=0, atol=1e-9, equal_nan=True, err_msg=ours)


def test_summary_matches_official_exactly(metric_vectors):
    _, spec, inputs, groups = metric_vectors
    summary = summarize_samples(per_sample_metrics(image_size=spec["img_size"], **inputs), groups)
    expected = spec["expected_summary"]
    assert list(summary) == list(expected)
    for group, entries in expected.items():
        assert set(summary[group]) == set(entries) - {"latency_ms"}, group
        for key, value in entries.items():
            if key != "latency_ms":
                # Bit for bit up to np.mean's own float64 summation order, which follows the CPU's SIMD
                # dispatch (the reference machine sums 10 values left to right, an AMD EPYC here in 8
                # partial sums: size/medium rotation error 1 ulp apart); nothing else may differ.
                got = summary[group][key]
                assert got == value or abs(got - value) <= 2 * np.spacing(abs(value)), (group, key, got, value)


def test_edge_cases_follow_the_official_conventions(metric_vectors):
    tensors, spec, inputs, _ = metric_vectors
    size = spec["img_size"]
    values = per_sample_metrics(image_size=size, **inputs)
    edges = {int(k): v for k, v in spec["edge_cases"].items()}
    both_empty = next(i for i, text in edges.items() if text.startswith("both masks empty"))
    assert values["mask_iou"][both_empty] == values["mask_dice"][both_empty] == 1.0
    assert values["mask_me"][both_empty] == pytest.approx(math.hypot(size, size), abs=0)
    same_rotation = next(i for i, text in edges.items() if text.startswith("identical rotations"))
    assert values["rot_err_deg"][same_rotation] == pytest.approx(math.degrees(math.acos(1 - 1e-7)), rel=1e-12)
    no_pose = next(i for i, text in edges.items() if text.startswith("no rotation / position GT"))
    assert math.isnan(values["rot_err_deg"][no_pose]) and math.isnan(values["pos_err_px"][no_pose])
    # mAcc thresholds are the official float32 arange values; nominal-threshold IoUs fall just below.
    np.testing.assert_array_equal(DET_THRESHOLDS, np.asarray(spec["DET_THRESHOLDS_float32"], np.float32))
    nominal = [i for i, text in edges.items() if "nominally exactly" in text]
    assert (values["det_iou"][nominal] < np.round(values["det_iou"][nominal], 2)).all()


def test_box_rules_on_hand_made_boxes():
    size = 128  # dyadic sizes keep the float32 conversion exact
    # zero width -> 1 px; reversed corners -> swapped; fully outside right -> pinned to the border
    boxes = np.array([[0.5, 0.5, 0.0, 0.25], [0.5, 0.5, -0.25, -0.25], [1.5, 0.5, 0.125, 0.125]],
                     dtype=np.float32)
    xyxy = sanitize_xyxy(cxcywh_norm_to_xyxy_px(boxes, size), size)
    np.testing.assert_array_equal(xyxy[0], [64, 48, 65, 80])
    np.testing.assert_array_equal(xyxy[1], [48, 48, 80, 80])
    np.testing.assert_array_equal(xyxy[2], [127, 56, 127, 72])  # min(S-1, x1+1) keeps it at the border
    iou = box_iou_px(np.array([[0, 0, 10, 10]], np.float32), np.array([[5, 0, 15, 10]], np.float32))
    assert iou[0] == pytest.approx(50 / 150, abs=1e-15)


def accumulate_official_batches(metric: GeoLocMetrics, inputs: dict, groups: dict, batch_size: int) -> None:
    num = len(inputs["pred_box_cxcywh"])
    for start in range(0, num, batch_size):
        part = slice(start, start + batch_size)
        metric.update_samples(
            inputs["pred_box_cxcywh"][part], inputs["gt_box_xyxy"][part], inputs["pred_mask_prob"][part],
            inputs["gt_mask"][part], groups={k: v[part] for k, v in groups.items()},
            **{k: inputs[k][part] for k in ("pred_rotation", "gt_rotation", "has_rotation", "pred_position",
                                           "gt_position", "has_pose")},
        )


def assert_matches_summary(result: dict, expected_summary: dict) -> None:
    reported_groups = {k.rsplit("/", 1)[0] for k in result if "/" in k}
    assert reported_groups == set(expected_summary) - {"overall"}
    for group, entries in expected_summary.items():
        prefix = "" if group == "overall" else f"{group}/"
        for key, value in entries.items():
            if key == "latency_ms":
                continue
            got = result[prefix + SUMMARY_NAMES[key]]
            if key in EXACT_NAMES:
                assert got == value, (group, key)
            else:
                assert got == pytest.approx(value, rel=1e-12, abs=1e-12), (group, key)


def test_metric_states_reproduce_the_official_summary(metric_vectors):
    _, spec, inputs, groups = metric_vectors
    metric = GeoLocMetrics(spec["img_size"])
    accumulate_official_batches(metric, inputs, groups, spec["eval_batch_size"])
    result = metric.compute()
    assert_matches_summary(result, spec["expected_summary"])
    official = {"macc", "acc75", "acc50", "box_miou", "mask_miou", "mdice", "aae", "me", "rot_err", "pos_err", "count"}
    diagnostics = set(DIAGNOSTICS) | set(BOUND_NAMES.values())
    assert set(k for k in result if "/" not in k) == official | diagnostics
    plain = GeoLocMetrics(spec["img_size"], camera_diagnostics=False)
    accumulate_official_batches(plain, inputs, groups, spec["eval_batch_size"])
    plain_result = plain.compute()
    assert set(k for k in plain_result if "/" not in k) == official
    assert {k: v for k, v in result.items() if k.rsplit("/", 1)[-1] not in diagnostics} == pytest.approx(plain_result)
    metric.reset()
    accumulate_official_batches(metric, inputs, groups, 5)  # batching does not matter
    assert_matches_summary(metric.compute(), spec["expected_summary"])
    # compute() is not stale after further updates (torchmetrics' cache is invalidated).
    accumulate_official_batches(metric, inputs, groups, 64)
    assert metric.compute()["count"] == 2 * spec["num_samples"]


def test_update_from_network_outputs_and_batch(metric_vectors):
    """The output-dict / batch adapter: logits, cxcywh targets, meta groups, flags."""
    tensors, spec, inputs, groups = metric_vectors
    size = spec["img_size"]
    prob = torch.from_numpy(inputs["pred_mask_prob"]).double()
    logits = torch.logit(prob).float().unsqueeze(1)  # sigmoid(logit) keeps every > 0.5 decision
    gt = torch.from_numpy(inputs["gt_box_xyxy"]).double() / size
    target_box = torch.stack([(gt[:, 0] + gt[:, 2]) / 2, (gt[:, 1] + gt[:, 3]) / 2,
                              gt[:, 2] - gt[:, 0], gt[:, 3] - gt[:, 1]], 1).float()
    outputs = {
        "pred_boxes": torch.from_numpy(inputs["pred_box_cxcywh"]).unsqueeze(1),
        "mask_logits": logits,
        "rotation_matrix": torch.from_numpy(inputs["pred_rotation"]),
        "position": torch.from_numpy(inputs["pred_position"]),
    }
    batch = {
        "target_box": target_box,
        "target_mask": torch.from_numpy(inputs["gt_mask"]).float().unsqueeze(1),
        "rotation": torch.from_numpy(inputs["gt_rotation"]),
        "camera_position": torch.from_numpy(inputs["gt_position"]),
        "has_rotation": torch.from_numpy(inputs["has_rotation"]),
        "has_pose": torch.from_numpy(inputs["has_pose"]),
        "meta": {k: list(v) for k, v in groups.items()},
    }
    metric = GeoLocMetrics(size)
    metric.update(outputs, batch)
    result = metric.compute()
    expected = spec["expected_summary"]
    for group, entries in expected.items():
        prefix = "" if group == "overall" else f"{group}/"
        for key in ("count", "model_miou", "model_mdice", "model_aae", "model_me", "rotation_error_deg",
                    "pos_err_px"):
            assert result[prefix + SUMMARY_NAMES[key]] == pytest.approx(entries[key], rel=1e-12), (group, key)
        # GT boxes went through normalised cxcywh, so box metrics agree up to that float32 round trip.
        assert result[prefix + "box_miou"] == pytest.approx(entries["det_miou"], abs=1e-4), group


def synthetic_batch(num: int, size: int, queries: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    target = torch.rand(num, 4, generator=gen) * torch.tensor([0.6, 0.6, 0.3, 0.3]) + torch.tensor(
        [0.2, 0.2, 0.1, 0.1])
    outputs = {
        "pred_boxes": torch.rand(num, queries, 4, generator=gen) * 0.5 + 0.25,
        "class_logits": torch.randn(num, queries, 1, generator=gen),
        "mask_logits": torch.randn(num, queries, size, size, generator=gen),
        "rotation_matrix": torch.linalg.qr(torch.randn(num, 3, 3, generator=gen))[0],
        "position": torch.rand(num, 2, generator=gen),
    }
    batch = {
        "target_box": target,
        "target_mask": (torch.rand(num, 1, size, size, generator=gen) > 0.7).float(),
        "rotation": torch.linalg.qr(torch.randn(num, 3, 3, generator=gen))[0],
        "camera_position": torch.rand(num, 2, generator=gen) * 1.4 - 0.2,  # some outside [0,1]
        "has_rotation": torch.arange(num) % 3 != 0,
        "has_pose": torch.arange(num) % 4 != 1,
        "meta": {
            "task_type": ["drone" if i % 2 else "ground" for i in range(num)],
            "size_category": [("small", "medium", "large", "unknown")[i % 4] for i in range(num)],
            "shape_category": [("regular", "irregular", None)[i % 3] for i in range(num)],
        },
    }
    return outputs, batch


def test_multi_query_selection_clipping_and_groups():
    size, num = 24, 12
    outputs, batch = synthetic_batch(num, size, queries=3)
    metric = GeoLocMetrics(size)
    metric.update(outputs, batch)
    result = metric.compute()
    best = outputs["class_logits"][..., 0].argmax(1)
    rows = torch.arange(num)
    gt_pos = batch["camera_position"].clamp(0, 1).numpy()
    values = per_sample_metrics(
        outputs["pred_boxes"][rows, best].numpy(),
        cxcywh_norm_to_xyxy_px(batch["target_box"].numpy(), size),
        torch.sigmoid(outputs["mask_logits"][rows, best]).numpy(), batch["target_mask"][:, 0].numpy(), size,
        outputs["rotation_matrix"].numpy(), batch["rotation"].numpy(), batch["has_rotation"].numpy(),
        outputs["position"].numpy(), gt_pos, batch["has_pose"].numpy(),
    )
    assert result["count"] == num
    assert result["box_miou"] == pytest.approx(values["det_iou"].mean(), rel=1e-12)
    assert result["macc"] == pytest.approx(values["det_hits"].mean() / 10, rel=1e-12)
    assert result["me"] == pytest.approx(values["mask_me"].mean(), rel=1e-12)
    assert result["rot_err"] == pytest.approx(np.nanmean(values["rot_err_deg"]), rel=1e-12)
    assert result["pos_err"] == pytest.approx(np.nanmean(values["pos_err_px"]), rel=1e-12)
    # "unknown" / None labels count overall only; empty groups are not reported.
    assert result["size/small/count"] + result["size/medium/count"] + result["size/large/count"] == 9
    assert result["shape/regular/count"] + result["shape/irregular/count"] == 8
    small = [i for i in range(num) if i % 4 == 0]
    assert result["size/small/aae"] == pytest.approx(values["mask_aae"][small].mean(), rel=1e-12)
    assert "task×size/drone/small/count" not in result  # drone samples are odd, small ones multiples of 4
    assert result["task×size/ground/small/count"] == len(small)
    # Official choice of query: bbox_scores when given.
    outputs["bbox_scores"] = -outputs["class_logits"][..., 0]
    other = GeoLocMetrics(size)
    other.update(outputs, batch)
    assert other.compute()["box_miou"] != pytest.approx(result["box_miou"])


def test_no_pose_outputs_and_bad_inputs():
    size = 16
    outputs, batch = synthetic_batch(4, size, queries=1)
    del outputs["rotation_matrix"], outputs["position"]
    metric = GeoLocMetrics(size)
    metric.update(outputs, batch)
    result = metric.compute()
    assert math.isnan(result["rot_err"]) and math.isnan(result["pos_err"]) and result["count"] == 4
    with pytest.raises(ValueError, match="target_mask"):
        GeoLocMetrics(size * 2).update(outputs, batch)
    batch["meta"]["task_type"] = batch["meta"]["task_type"][:2]
    with pytest.raises(ValueError, match="task_type"):
        metric.update(outputs, batch)
    with pytest.raises(ValueError, match="group_values"):
        GeoLocMetrics(size, group_keys=("city",))
    city = GeoLocMetrics(size, group_keys=("city",), group_values={"city": ["a", "b"]})
    outputs, batch = synthetic_batch(4, size, queries=1)
    batch["meta"]["city"] = ["a", "b", "a", "c"]
    city.update(outputs, batch)
    assert city.compute()["city/a/count"] == 2 and "city/c/count" not in city.compute()


# ---------------------------------------------------------------- ResultsTable
def test_results_table_layouts_and_round_trip(tmp_path):
    from rich.console import Console

    from gageo.metrics import ResultsTable

    size = 16
    table = ResultsTable()
    computed = {}
    for setup, seed in (("d2s", 1), ("g2s", 2)):
        metric = GeoLocMetrics(size)
        metric.update(*synthetic_batch(8, size, queries=1, seed=seed))
        computed[setup] = metric.compute()
        table.add(computed[setup], model="gageo", split="test", setup=setup, prompt="point")
    table.add({"macc": 0.1, "acc75": 0.05, "acc50": 0.25, "count": 8}, model="mean-box", split="test",
              setup="g2s", prompt="point")
    header, lines = table.wide("detection")
    assert header == ["model", "split", "prompt", "D→S mAcc", "D→S Acc@75", "D→S Acc@50", "G→S mAcc",
                      "G→S Acc@75", "G→S Acc@50"]
    gageo, baseline = lines
    assert gageo[3] == f"{100 * computed['d2s']['macc']:.2f}" and gageo[8] == f"{100 * computed['g2s']['acc50']:.2f}"
    assert baseline[:6] == ["mean-box", "test", "point", "–", "–", "–"] and baseline[6:] == ["10.00", "5.00", "25.00"]
    seg = table.to_markdown("segmentation")
    assert "| D→S mIoU | D→S mDice | D→S AAE | D→S ME |" in seg and seg.count("\n") == 4
    assert f"{computed['g2s']['aae']:.1f}" in seg
    grouped = table.wide("detection", group="task/drone")[1][0]
    assert grouped[3] == f"{100 * computed['d2s']['task/drone/macc']:.2f}"
    console = Console(record=True, width=200, file=io.StringIO())
    console.print(table.to_rich("pose"))
    text = console.export_text()
    assert "RotErr" in text and "mean-box" in text
    table.print(title="unit test", console=console)
    text = console.export_text()
    assert all(f"unit test — {name}" in text for name in ("detection", "segmentation", "pose"))
    assert table.to_markdown().count("### ") == 3 and seg in table.to_markdown()
    csv_text = table.to_csv(tmp_path / "r.csv", layout="detection")
    assert csv_text.splitlines()[0] == "model,split,setup,prompt,macc,acc75,acc50,count"
    assert len(csv_text.splitlines()) == 4 and (tmp_path / "r.csv").read_text() == csv_text
    table.to_json(tmp_path / "r.json")
    back = ResultsTable.from_json(tmp_path / "r.json")
    assert [row.key for row in back.rows] == [row.key for row in table.rows]
    for row in table.rows:
        for key, value in row.metrics.items():
            other = back.get(*row.key)[key]
            assert (math.isnan(value) and math.isnan(other)) or other == value, key
    with pytest.raises(ValueError, match="row 0 lacks"):
        ResultsTable.from_json('{"rows": [{"model": "x"}]}')
