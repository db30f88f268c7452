"""Evaluation of a checkpoint written by a training run: ``evaluate`` rebuilds the model from the
checkpoint's embedded config and reproduces the test metrics the training run reported; ``load_model``
rebuilds it for notebooks; zero-shot ground->drone evaluation runs on SynthCity's triplets."""

from __future__ import annotations

import json

import pytest
import torch

from gageo.engine.run import evaluate, load_model, train
from gageo.utils.config import compose_config
from gageo.utils.testing import tiny_dataset, tiny_overrides

EVAL_QUIET = ["+trainer.enable_progress_bar=false", "+trainer.enable_model_summary=false", "print_config=false"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))
    run = tmp_path_factory.mktemp("train_run")
    cfg = compose_config("train", [*tiny_overrides(root), "debug=limit", "trainer.limit_test_batches=2"],
                         output_dir=run)
    metrics = train(cfg)
    return run, metrics


def _rows(path):
    return {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"]
            for r in json.loads(path.read_text())["rows"]}


def test_eval_reproduces_the_training_run_metrics(trained, tmp_path):
    run, train_metrics = trained
    best = next((run / "checkpoints").glob("best_*.ckpt"))
    assert (run / "checkpoints" / "last.ckpt").is_file()
    checkpoint = torch.load(best, map_location="cpu", weights_only=False)
    assert checkpoint["gageo_config"]["model"]["net"]["size"] == "tiny"  # resolved config embedded

    cfg = compose_config("eval", [*EVAL_QUIET, "debug=limit", "trainer.limit_test_batches=2", f"ckpt_path={best}"],
                         output_dir=tmp_path)
    metrics = evaluate(cfg)
    for key, value in train_metrics.items():
        if key.startswith("test/"):
            assert metrics[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
    evaluated, reported = _rows(tmp_path / "results.json"), _rows(run / "results.json")
    assert evaluated.keys() == reported.keys()
    for key, values in reported.items():
        assert evaluated[key] == pytest.approx(values, rel=1e-6, abs=1e-9), key
    for kind in ("md", "csv", "json"):
        assert (tmp_path / f"results.{kind}").is_file()


def test_load_model_rebuilds_the_network(trained):
    run, _ = trained
    model = load_model(run / "checkpoints" / "last.ckpt")
    assert not model.training and model.run_config["model"]["net"]["backbone"] == "pi3"
    state = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    for key, value in model.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_zero_shot_ground_to_drone(trained, tmp_path):
    run, _ = trained
    cfg = compose_config("eval", [*EVAL_QUIET, "+experiment=zeroshot_g2d", f"ckpt_path={run / 'checkpoints' / 'last.ckpt'}"],
                         output_dir=tmp_path)
    metrics = evaluate(cfg)
    rows = _rows(tmp_path / "results.json")
    g2d = {k for k in rows if k[2] == "g2d"}
    assert g2d and all(k[2] == "g2d" for k in rows)  # only the triplets were evaluated
    assert {k[3] for k in g2d if k[0] == "GAGeo"} == {"point"}  # triplets carry point prompts only
    assert "test/seen/g2d/point/macc" in metrics and "test/seen/g2d/point/mask_miou" in metrics


def test_zero_shot_cvogl(trained, tmp_path):
    from gageo.data.fixtures import write_cvogl_folder

    run, _ = trained
    cvogl = write_cvogl_folder(tmp_path / "CVOGL", seg_root=tmp_path / "CVOGL-Seg")
    cfg = compose_config("eval", [*EVAL_QUIET, "+experiment=zeroshot_cvogl", "data.cvogl.splits=[test]",
                                  f"data.cvogl.root={cvogl}", f"ckpt_path={run / 'checkpoints' / 'last.ckpt'}"],
                         output_dir=tmp_path / "eval")
    evaluate(cfg)
    rows = _rows(tmp_path / "eval" / "results.json")
    assert {(k[1], k[2]) for k in rows} == {("test", "g2s"), ("test", "d2s")}
    assert {k[3] for k in rows if k[0] == "GAGeo"} == {"point"}
