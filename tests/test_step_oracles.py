"""Independent oracles for ``GAGeoLitModule.validation_step`` / ``test_step`` (issue 21).

A fixed tiny network and fixed synthetic batches (one different batch per loader) go through a real
``Trainer.validate`` / ``Trainer.test``; the expected values are computed here directly (a plain network
forward with the intended prompt, written in the test -> ``GeoLocMetrics`` / ``GAGeoCriterion``), never
through the step functions or ``net_inputs``, and compared with what the module logs and with its test
rows: per prompt (point / box / mask), per loader (seen / unseen x d2s / g2s), and the mean-box baseline
rows. A recording wrapper checks the exact tensors the network receives (which mask is the query's
contrastive mask, which the reference's). Needs no reference data; a few seconds on one CPU core.
"""

from __future__ import annotations

import copy
import math

import lightning.pytorch as pl
import pytest
import torch
from torch.utils.data import DataLoader

from gageo.data.loaders import EvalLoader
from gageo.engine.lit_module import GAGeoLitModule
from gageo.losses import GAGeoCriterion
from gageo.metrics import GeoLocMetrics
from gageo.models import PROMPT_TYPES, build_gageo

S = 56
VAL_LOADERS = ("seen/d2s", "seen/g2s")
TEST_LOADERS = ("seen/d2s", "seen/g2s", "unseen/d2s", "unseen/g2s")
PROMPTS = ("point", "box", "mask")
MEAN_BOX = (0.5, 0.5, 0.5, 0.5)  # dyadic: the baseline's filled box is exactly pixels 14..41 at S = 56
SCALARS = ("macc", "acc75", "acc50", "box_miou", "mask_miou", "mdice", "aae", "me", "rot_err", "pos_err", "count")


def _rotation(g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))[None]
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q.float()


def make_batch(seed: int, b: int = 3) -> dict:
    """A collated batch in the schema's conventions; every prompt, target and flag differs per seed."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    batch = {
        "query_image": rnd(b, 3, S, S),
        "reference_image": rnd(b, 3, S, S),
        "prompt_point": 8 + rnd(b, 2) * 40,
        "prompt_box": torch.cat([4 + rnd(b, 2) * 20, 10 + rnd(b, 2) * 20], 1),
        "prompt_mask": torch.zeros(b, 1, S, S),
        "target_box": torch.cat([0.3 + rnd(b, 2) * 0.4, 0.15 + rnd(b, 2) * 0.3], 1),
        "target_mask": torch.zeros(b, 1, S, S),
        "camera_position": rnd(b, 2),
        "rotation": torch.stack([_rotation(g) for _ in range(b)]),
        "has_pose": torch.tensor([True, False, True][:b]),
        "has_rotation": torch.tensor([True, True, False][:b]),
        "setup": ["d2s"] * b,
        "meta": {"id": [f"s{seed}_{i}" for i in range(b)], "task_type": ["drone", "ground", "drone"][:b],
                 "size_category": ["small", "large", "medium"][:b], "shape_category": ["regular", "irregular", "regular"][:b]},
    }
    for i in range(b):
        y, x = int(rnd(()) * 20), int(rnd(()) * 20)
        batch["prompt_mask"][i, 0, y : y + 20 + i, x : x + 15] = 1
        y, x = int(rnd(()) * 25), int(rnd(()) * 25)
        batch["target_mask"][i, 0, y : y + 12, x : x + 18 + i] = 1
    return batch


VAL_BATCHES = {"seen/d2s": [make_batch(10), make_batch(11, b=2)], "seen/g2s": [make_batch(12)]}
TEST_BATCHES = {name: [make_batch(100 + 10 * k), make_batch(101 + 10 * k, b=2)] for k, name in enumerate(TEST_LOADERS)}


class FixedBoxes(torch.utils.data.Dataset):
    """A training set whose every sample's target box is ``box`` (for the mean-box baseline)."""

    def __init__(self, box) -> None:
        self.box = torch.tensor(box)

    def __len__(self) -> int:
        return 2

    def target_box(self, index: int, generator=None):
        return self.box


class ListDataModule(pl.LightningDataModule):
    """Pre-built batches as loaders, with what ``GAGeoLitModule.setup`` asks of a data module."""

    def __init__(self, val: dict, test: dict, mean_box=MEAN_BOX):
        super().__init__()
        self.val, self.test, self.mean_box = val, test, mean_box
        self.val_loader_names, self.test_loader_names = list(val), list(test)
        self.seed = 0

    def eval_loaders(self, stage: str) -> list[EvalLoader]:
        names = self.val_loader_names if stage == "validate" else self.test_loader_names
        return [EvalLoader.of(*name.split("/"), PROMPT_TYPES) for name in names]

    def baseline_dataset(self):
        return FixedBoxes(self.mean_box)

    @staticmethod
    def _loader(batches):
        return DataLoader(batches, batch_size=None, shuffle=False, collate_fn=lambda x: x)

    def val_dataloader(self):
        return [self._loader(self.val[n]) for n in self.val_loader_names]

    def test_dataloader(self):
        return [self._loader(self.test[n]) for n in self.test_loader_names]

def tiny_criterion() -> GAGeoCriterion:
    return GAGeoCriterion(supervision_weights={1: 0.1, 2: 0.3, 3: 0.6})


def tiny_module(val_prompt: str = "point", **kwargs) -> GAGeoLitModule:
    torch.manual_seed(0)
    net = build_gageo("tiny", image_size=S, contrastive_queue_size=16)
    return GAGeoLitModule(net, kwargs.pop("criterion", tiny_criterion()), lambda: GeoLocMetrics(image_size=S),
                          val_prompt=val_prompt, **kwargs)


def _trainer() -> pl.Trainer:
    return pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False)


def _inputs(batch: dict, prompt: str, contrastive: bool = False) -> dict:
    """The network input written out by hand: only the intended prompt; the MoCo masks when asked
    (query: the prompt mask in the query image; reference: the target mask in the reference)."""
    inputs = {"query_image": batch["query_image"], "reference_image": batch["reference_image"],
              "prompt_type": prompt, f"prompt_{prompt}": batch[f"prompt_{prompt}"]}
    if contrastive:
        inputs["contrastive_query_mask"] = batch["prompt_mask"]
        inputs["contrastive_reference_mask"] = batch["target_mask"]
    return inputs


def _close(got: float, expected: float, what) -> None:
    if isinstance(expected, float) and math.isnan(expected):
        assert math.isnan(float(got)), what
    else:
        assert float(got) == pytest.approx(expected, rel=1e-5, abs=1e-6), (what, float(got), expected)


class Recorder(torch.nn.Module):
    """Wraps the network; records every input dict it receives (with the module's training flag)."""

    def __init__(self, net):
        super().__init__()
        self.inner, self.calls = net, []

    def forward(self, inputs, return_aux=None):
        self.calls.append(dict(inputs))
        return self.inner(inputs, return_aux=return_aux)

    def encode(self, *args, **kwargs):
        return self.inner.encode(*args, **kwargs)

    def param_groups(self):
        return self.inner.param_groups()


# ------------------------------------------------------------------------------------------ validation
@pytest.mark.parametrize("val_prompt", ["point", "box"])
def test_validation_logs_the_oracle_loss_and_metrics_of_val_prompt(val_prompt):
    torch.set_num_threads(1)
    module = tiny_module(val_prompt)
    oracle_net = copy.deepcopy(module.net).eval()  # same weights and MoCo state, replayed by hand
    criterion = tiny_criterion()
    trainer = _trainer()
    trainer.validate(module, datamodule=ListDataModule(VAL_BATCHES, {}), verbose=False)
    logged = trainer.callback_metrics

    total, count = 0.0, 0
    expected: dict[str, dict] = {}
    with torch.no_grad():
        for name in VAL_LOADERS:  # Lightning's order: loader by loader
            metric = GeoLocMetrics(image_size=S)
            for batch in VAL_BATCHES[name]:
                outputs = oracle_net(_inputs(batch, val_prompt, contrastive=True), return_aux=True)
                losses = criterion(outputs, batch)
                assert "loss_contrastive" in losses and any(k.startswith("inter_") for k in losses)
                total += float(losses["loss"]) * batch["query_image"].shape[0]
                count += batch["query_image"].shape[0]
                metric.update(outputs, batch)
            expected[name] = metric.compute()
    _close(logged["val/loss"], total / count, "val/loss")
    for name in VAL_LOADERS:
        setup = name.split("/")[1]
        for key in SCALARS:
            _close(logged[f"val/{setup}/{key}"], expected[name][key], (name, key))
    assert not any("/size/" in k or "/task/" in k for k in logged)  # per-group entries stay in test tables
    # the MoCo state advanced exactly as in the replay (one key per validation sample)
    torch.testing.assert_close(module.net.contrastive_head.queue, oracle_net.contrastive_head.queue, rtol=0, atol=1e-6)
    assert int(module.net.contrastive_head.queue_ptr) == int(oracle_net.contrastive_head.queue_ptr) == count % 16


def test_validation_passes_the_query_and_reference_masks_where_they_belong():
    module = tiny_module("box")
    module.net = Recorder(module.net)
    _trainer().validate(module, datamodule=ListDataModule(VAL_BATCHES, {}), verbose=False)
    calls = module.net.calls
    batches = [b for name in VAL_LOADERS for b in VAL_BATCHES[name]]
    assert len(calls) == len(batches) == 3
    for inputs, batch in zip(calls, batches, strict=True):
        assert inputs["prompt_type"] == "box"
        assert torch.equal(inputs["prompt_box"], batch["prompt_box"])
        assert torch.equal(inputs["query_image"], batch["query_image"])
        assert torch.equal(inputs["reference_image"], batch["reference_image"])
        assert not torch.equal(batch["prompt_mask"], batch["target_mask"])
        assert torch.equal(inputs["contrastive_query_mask"], batch["prompt_mask"])
        assert torch.equal(inputs["contrastive_reference_mask"], batch["target_mask"])


def test_net_inputs_puts_each_tensor_under_its_own_key():
    module = tiny_module()
    batch = make_batch(7)
    plain = module.net_inputs(batch, "mask")
    assert plain["prompt_type"] == "mask"
    assert not any(k.startswith("contrastive_") for k in plain) and "encoder_features" not in plain
    for key in ("query_image", "reference_image", "prompt_mask"):
        assert plain[key] is batch[key], key
    assert "prompt_point" not in plain and "prompt_box" not in plain  # only the prompt of its type
    features = {"token": torch.zeros(1)}
    full = module.net_inputs(batch, "point", with_contrastive=True, encoder_features=features)
    assert full["prompt_type"] == "point" and full["encoder_features"] is features
    assert full["prompt_point"] is batch["prompt_point"]
    assert full["contrastive_query_mask"] is batch["prompt_mask"]
    assert full["contrastive_reference_mask"] is batch["target_mask"]
    with pytest.raises(KeyError, match="no 'prompt_box'"):
        module.net_inputs({k: v for k, v in batch.items() if k != "prompt_box"}, "box")


# ------------------------------------------------------------------------------------------ test phase
def _baseline_outputs(batch: dict) -> dict:
    """The mean-box baseline written out by hand: box (0.5, 0.5, 0.5, 0.5) = pixels 14..41 filled, camera
    at the tile centre, identity rotation."""
    b = batch["query_image"].shape[0]
    mask = torch.full((b, 1, S, S), -20.0)
    mask[:, :, 14:42, 14:42] = 20.0
    return {"pred_boxes": torch.tensor(MEAN_BOX).expand(b, 1, 4), "mask_logits": mask,
            "bbox_scores": torch.ones(b, 1), "position": torch.full((b, 2), 0.5),
            "rotation_matrix": torch.eye(3).expand(b, 3, 3)}


@pytest.fixture(scope="module")
def tested():
    torch.set_num_threads(1)
    module = tiny_module()
    oracle_net = copy.deepcopy(module.net).eval()
    module.net = Recorder(module.net)
    trainer = _trainer()
    trainer.test(module, datamodule=ListDataModule({}, TEST_BATCHES), verbose=False)
    expected: dict[tuple, dict] = {}
    with torch.no_grad():
        for name in TEST_LOADERS:
            split, setup = name.split("/")
            for prompt in PROMPTS:
                metric = GeoLocMetrics(image_size=S)
                for batch in TEST_BATCHES[name]:
                    metric.update(oracle_net(_inputs(batch, prompt)), batch)
                expected[("GAGeo", split, setup, prompt)] = metric.compute()
            metric = GeoLocMetrics(image_size=S)
            for batch in TEST_BATCHES[name]:
                metric.update(_baseline_outputs(batch), batch)
            expected[("mean-box", split, setup, "-")] = metric.compute()
    rows = {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"] for r in module.test_rows}
    return module, dict(trainer.callback_metrics), rows, expected


def test_test_rows_equal_the_oracle_per_prompt_loader_and_baseline(tested):
    _, logged, rows, expected = tested
    assert set(rows) == set(expected) and len(rows) == 16
    for key, values in expected.items():
        assert set(rows[key]) == set(values), key
        for metric, value in values.items():
            _close(rows[key][metric], value, (key, metric))
        model, split, setup, prompt = key
        tag = "baseline" if model == "mean-box" else prompt
        for metric in SCALARS:
            _close(logged[f"test/{split}/{setup}/{tag}/{metric}"], values[metric], (key, metric))
    counts = {k: v["count"] for k, v in rows.items()}
    assert set(counts.values()) == {5}  # two batches (3 + 2 samples) per loader, each sample once


def test_test_rows_differ_where_the_inputs_differ(tested):
    _, _, rows, _ = tested
    for name in TEST_LOADERS:
        split, setup = name.split("/")
        per_prompt = [rows[("GAGeo", split, setup, p)] for p in PROMPTS]
        for metric in ("box_miou", "pos_err", "rot_err"):
            values = [r[metric] for r in per_prompt]
            assert len(set(values)) == 3, (name, metric, values)  # point / box / mask outputs differ
        baseline = rows[("mean-box", split, setup, "-")]
        assert all(baseline["box_miou"] != r["box_miou"] for r in per_prompt)
    # each loader has its own batches: the rows of one prompt differ across loaders
    assert len({rows[("GAGeo", *n.split("/"), "box")]["box_miou"] for n in TEST_LOADERS}) == 4
    assert len({rows[("mean-box", *n.split("/"), "-")]["mask_miou"] for n in TEST_LOADERS}) == 4


def test_test_step_runs_each_prompt_once_per_batch_with_shared_features(tested):
    module, _, _, _ = tested
    calls = module.net.calls
    batches = [b for n in TEST_LOADERS for b in TEST_BATCHES[n]]
    assert len(calls) == len(batches) * len(PROMPTS)
    for k, inputs in enumerate(calls):
        batch, prompt = batches[k // 3], PROMPTS[k % 3]
        assert inputs["prompt_type"] == prompt
        assert torch.equal(inputs[f"prompt_{prompt}"], batch[f"prompt_{prompt}"])
        assert torch.equal(inputs["query_image"], batch["query_image"])
        assert not any(key.startswith("contrastive_") for key in inputs)  # no MoCo update in test
        assert "encoder_features" in inputs
    for k in range(0, len(calls), 3):  # one encoder pass per batch, shared by the three prompts
        assert calls[k]["encoder_features"] is calls[k + 1]["encoder_features"] is calls[k + 2]["encoder_features"]


def test_baseline_outputs_are_the_mean_box_filled_centre_and_identity():
    from gageo.engine.baseline import box_mask_logits, mean_box_outputs

    batch = make_batch(3, b=2)
    out = mean_box_outputs(torch.tensor([0.25, 0.75, 0.5, 0.25]), batch, S)
    assert torch.equal(out["pred_boxes"], torch.tensor([[[0.25, 0.75, 0.5, 0.25]]] * 2))
    assert torch.equal(out["position"], torch.full((2, 2), 0.5))
    assert torch.equal(out["rotation_matrix"], torch.eye(3).expand(2, 3, 3))
    assert out["bbox_scores"].shape == (2, 1) and out["class_logits"].shape == (2, 1, 1)
    # x in [0, 0.5] -> pixel centres 0..27; y in [0.625, 0.875] -> pixels 35..48 (centres (i + 0.5) / 56)
    expected = torch.full((2, 1, S, S), -20.0)
    expected[:, :, 35:49, 0:28] = 20.0
    assert torch.equal(out["mask_logits"], expected)
    assert torch.equal(box_mask_logits(torch.tensor([[0.5, 0.5, 0.5, 0.5]]), 8, scale=3.0)[0, 0],
                       torch.tensor([[-3.0] * 8] * 2 + [[-3.0] * 2 + [3.0] * 4 + [-3.0] * 2] * 4 + [[-3.0] * 8] * 2))


def test_no_baseline_rows_without_a_mean_box():
    torch.set_num_threads(1)
    module = tiny_module(test_prompts=["mask"])

    class NoMean(ListDataModule):
        def baseline_dataset(self):
            raise FileNotFoundError("no training split")

    one = {"unseen/g2s": TEST_BATCHES["unseen/g2s"][:1]}
    _trainer().test(module, datamodule=NoMean({}, one), verbose=False)
    assert [(r["model"], r["split"], r["setup"], r["prompt"]) for r in module.test_rows] == [("GAGeo", "unseen", "g2s", "mask")]
    assert module.test_rows[0]["metrics"]["count"] == 3


def test_validation_batch_without_a_prompt_mask_gets_no_contrastive_masks():
    """Triplet-like batches (point prompt, no prompt mask) validate without the MoCo term; the loss is the
    criterion without ``loss_contrastive`` on the plain forward."""
    module = tiny_module("point")
    oracle_net = copy.deepcopy(module.net).eval()
    module.net = Recorder(module.net)
    batch = {k: v for k, v in make_batch(5).items() if k != "prompt_mask"}
    trainer = _trainer()
    trainer.validate(module, datamodule=ListDataModule({"seen/d2s": [batch]}, {}), verbose=False)
    (inputs,) = module.net.calls
    assert not any(k.startswith("contrastive_") for k in inputs) and "prompt_mask" not in inputs
    with torch.no_grad():
        losses = tiny_criterion()(oracle_net(_inputs(batch, "point"), return_aux=True), batch)
    assert "loss_contrastive" not in losses
    _close(trainer.callback_metrics["val/loss"], float(losses["loss"]), "val/loss")


def test_validation_with_two_splits_tags_the_split_and_counts_each_loader():
    module = tiny_module("mask")
    oracle_net = copy.deepcopy(module.net).eval()
    loaders = {"seen/d2s": VAL_BATCHES["seen/d2s"], "unseen/d2s": VAL_BATCHES["seen/g2s"]}
    trainer = _trainer()
    trainer.validate(module, datamodule=ListDataModule(loaders, {}), verbose=False)
    logged = trainer.callback_metrics
    assert not any(k.startswith("val/d2s/") for k in logged)
    with torch.no_grad():
        for name, batches in loaders.items():
            metric = GeoLocMetrics(image_size=S)
            for batch in batches:
                metric.update(oracle_net(_inputs(batch, "mask", contrastive=True), return_aux=True), batch)
            for key, value in metric.compute().items():
                if "/" not in key:
                    _close(logged[f"val/{name}/{key}"], value, (name, key))


def test_test_precision_trainer_gives_the_same_oracle_rows():
    module = tiny_module(test_precision="trainer", test_prompts=["box", "point"])
    oracle_net = copy.deepcopy(module.net).eval()
    loaders = {"unseen/d2s": TEST_BATCHES["unseen/d2s"], "seen/g2s": TEST_BATCHES["seen/g2s"][:1]}
    _trainer().test(module, datamodule=ListDataModule({}, loaders), verbose=False)
    rows = {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"] for r in module.test_rows}
    assert list(rows) == [("GAGeo", "unseen", "d2s", "box"), ("GAGeo", "unseen", "d2s", "point"),
                          ("mean-box", "unseen", "d2s", "-"), ("GAGeo", "seen", "g2s", "box"),
                          ("GAGeo", "seen", "g2s", "point"), ("mean-box", "seen", "g2s", "-")]
    with torch.no_grad():
        for name, batches in loaders.items():
            split, setup = name.split("/")
            for prompt in ("box", "point"):
                metric = GeoLocMetrics(image_size=S)
                for batch in batches:
                    metric.update(oracle_net(_inputs(batch, prompt)), batch)
                for key, value in metric.compute().items():
                    _close(rows[("GAGeo", split, setup, prompt)][key], value, (name, prompt, key))


def test_validation_loss_and_logs_are_reduced_over_ranks():
    """The loss is a sample-weighted sum over ranks (the strategy's reduce sees this rank's sum and count),
    and every val / test entry is logged with sync_dist, so DDP reports the global value."""
    module = tiny_module("point")
    oracle_net = copy.deepcopy(module.net).eval()
    logged_with: dict[str, bool] = {}
    original_log = module.log

    def log(name, value, *args, **kwargs):
        logged_with[name] = bool(kwargs.get("sync_dist", False))
        return original_log(name, value, *args, **kwargs)

    module.log = log
    trainer = _trainer()
    other_rank = torch.tensor([30.0, 3.0])  # another rank's loss sum over its 3 samples

    def reduce(tensor, group=None, reduce_op=None):
        if torch.is_tensor(tensor) and tensor.shape == (2,) and reduce_op == "sum":
            return tensor + other_rank
        return tensor

    trainer.strategy.reduce = reduce
    trainer.validate(module, datamodule=ListDataModule(VAL_BATCHES, {}), verbose=False)
    total, count = 0.0, 0
    with torch.no_grad():
        for name in VAL_LOADERS:
            for batch in VAL_BATCHES[name]:
                losses = tiny_criterion()(oracle_net(_inputs(batch, "point", contrastive=True), return_aux=True), batch)
                total += float(losses["loss"]) * batch["query_image"].shape[0]
                count += batch["query_image"].shape[0]
    _close(trainer.callback_metrics["val/loss"], (total + 30.0) / (count + 3), "val/loss")
    assert logged_with and all(logged_with.values()), logged_with
    test_logged: dict[str, bool] = {}
    module.log = lambda name, value, *a, **k: test_logged.__setitem__(name, bool(k.get("sync_dist", False)))
    _trainer().test(module, datamodule=ListDataModule({}, {"seen/d2s": TEST_BATCHES["seen/d2s"][:1]}), verbose=False)
    assert "test/seen/d2s/box/acc50" in test_logged and "test/seen/d2s/baseline/me" in test_logged
    assert all(test_logged.values())
