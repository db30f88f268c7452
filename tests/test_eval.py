"""Evaluation of a checkpoint written by a training run: ``evaluate`` rebuilds the model from the
checkpoint's embedded config and reproduces the test metrics the training run reported; ``load_model``
rebuilds it for notebooks; zero-shot ground->drone evaluation runs on SynthCity's triplets."""

from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.engine.run import evaluate, load_model, train
from gageo.utils.precision import cpu_supports_bf16
from helpers.tiny import tiny_dataset, tiny_overrides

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
    # NaN is written as null (ResultsTable.to_json); read it back as NaN, as ResultsTable.from_json does
    return {(r["model"], r["split"], r["setup"], r["prompt"]):
            {k: float("nan") if v is None else v for k, v in r["metrics"].items()}
            for r in json.loads(path.read_text())["rows"]}


def test_eval_reproduces_the_training_run_metrics(trained, tmp_path):
    run, train_metrics = trained
    best = next((run / "checkpoints").glob("best_*.ckpt"))
    assert (run / "checkpoints" / "last.ckpt").is_file()
    checkpoint = torch.load(best, map_location="cpu", weights_only=False)
    assert checkpoint["gageo_config"]["model"]["net"]["settings"]["size"] == "tiny"  # resolved config embedded

    cfg = compose_config("eval", [*EVAL_QUIET, "debug=limit", "trainer.limit_test_batches=2", f"ckpt_path={best}"],
                         output_dir=tmp_path)
    metrics = evaluate(cfg)
    for key, value in train_metrics.items():
        if key.startswith("test/"):
            # nan_ok: a diagnostic the mean-box row has no input for (its heatmap) is NaN in both
            assert metrics[key] == pytest.approx(value, rel=1e-6, abs=1e-9, nan_ok=True), key
    evaluated, reported = _rows(tmp_path / "results.json"), _rows(run / "results.json")
    assert evaluated.keys() == reported.keys()
    for key, values in reported.items():
        assert evaluated[key] == pytest.approx(values, rel=1e-6, abs=1e-9, nan_ok=True), key
    for kind in ("md", "csv", "json"):
        assert (tmp_path / f"results.{kind}").is_file()


def test_load_model_rebuilds_the_network(trained):
    run, _ = trained
    model = load_model(run / "checkpoints" / "last.ckpt")
    assert not model.training and model.run_config["model"]["net"]["settings"]["backbone"] == "pi3"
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
    from helpers.datasets import write_cvogl_folder

    run, _ = trained
    cvogl = write_cvogl_folder(tmp_path / "CVOGL", seg_root=tmp_path / "CVOGL-Seg")
    cfg = compose_config("eval", [*EVAL_QUIET, "+experiment=zeroshot_cvogl", "data.cvogl.splits=[test]",
                                  f"data.cvogl.root={cvogl}", f"ckpt_path={run / 'checkpoints' / 'last.ckpt'}"],
                         output_dir=tmp_path / "eval")
    evaluate(cfg)
    rows = _rows(tmp_path / "eval" / "results.json")
    assert {(k[1], k[2]) for k in rows} == {("test", "g2s"), ("test", "d2s")}
    assert {k[3] for k in rows if k[0] == "GAGeo"} == {"point"}


def _resolved(run_dir):
    from omegaconf import OmegaConf

    return OmegaConf.load(run_dir / "config_resolved.yaml")


def test_eval_rows_equal_a_hand_run_of_the_checkpoint(trained, tmp_path):
    """An oracle independent of ``test_step``: the checkpoint's network run here on the first test batch of
    each loader with each prompt, through GeoLocMetrics, gives the rows ``evaluate`` writes."""
    from gageo.engine.run import build_datamodule
    from gageo.metrics import GeoLocMetrics

    run, _ = trained
    best = next((run / "checkpoints").glob("best_*.ckpt"))
    cfg = compose_config("eval", [*EVAL_QUIET, "debug=limit", "trainer.limit_test_batches=1", f"ckpt_path={best}"],
                         output_dir=tmp_path)
    evaluate(cfg)
    rows = _rows(tmp_path / "results.json")
    dm = build_datamodule(_resolved(tmp_path))
    dm.setup("test")
    model = load_model(best)
    size = dm.image_size
    checked = 0
    with torch.no_grad():
        for name, loader in zip(dm.test_loader_names, dm.test_dataloader(), strict=True):
            batch = next(iter(loader))
            split, setup = name.split("/")
            for prompt in ("point", "box", "mask"):
                metric = GeoLocMetrics(image_size=size)
                outputs = model.net({"query_image": batch["query_image"], "reference_image": batch["reference_image"],
                                     "prompt_type": prompt, f"prompt_{prompt}": batch[f"prompt_{prompt}"]})
                metric.update(outputs, batch)
                expected = metric.compute()
                got = rows[("GAGeo", split, setup, prompt)]
                assert set(got) == set(expected)
                for key, value in expected.items():
                    assert got[key] == pytest.approx(value, rel=1e-5, abs=1e-6, nan_ok=True), (name, prompt, key)
                checked += 1
    assert checked == 12


def test_use_checkpoint_config_false_takes_the_model_from_the_eval_config(trained, tmp_path):
    run, _ = trained
    last = run / "checkpoints" / "last.ckpt"
    checkpoint = torch.load(last, map_location="cpu", weights_only=False)
    stripped = tmp_path / "no_config.ckpt"
    torch.save({"state_dict": checkpoint["state_dict"]}, stripped)
    data = [o for o in _resolved_overrides(run)]
    with pytest.raises(KeyError, match="no embedded 'gageo_config'"):
        evaluate(compose_config("eval", [*EVAL_QUIET, *data, "debug=limit", "trainer.limit_test_batches=1",
                                         f"ckpt_path={stripped}"], output_dir=tmp_path / "refused"))
    # the eval config's model groups (the same tiny network here) build the model; the weights load strictly
    metrics = evaluate(compose_config("eval", [*EVAL_QUIET, *data, "debug=limit", "trainer.limit_test_batches=1",
                                               "use_checkpoint_config=false", f"ckpt_path={stripped}"],
                                      output_dir=tmp_path / "plain"))
    reference = evaluate(compose_config("eval", [*EVAL_QUIET, "debug=limit", "trainer.limit_test_batches=1",
                                                 f"ckpt_path={last}"], output_dir=tmp_path / "embedded"))
    # the stored rows themselves (NaN stored as null, so equal where both have no value)
    assert (json.loads((tmp_path / "plain" / "results.json").read_text())["rows"]
            == json.loads((tmp_path / "embedded" / "results.json").read_text())["rows"])
    assert metrics == pytest.approx(reference, nan_ok=True)
    # a different network in the eval config does not fit the weights: strict loading refuses it
    with pytest.raises(RuntimeError, match="state_dict"):
        evaluate(compose_config("eval", [*EVAL_QUIET, *data, "debug=limit", "task_tokens=obj2",
                                         "use_checkpoint_config=false", f"ckpt_path={stripped}"],
                                output_dir=tmp_path / "mismatch"))


def _resolved_overrides(run):
    """The data settings of the training run, as eval overrides (the same tiny_overrides)."""
    root = _resolved(run).data.root
    return [o for o in tiny_overrides(root) if o.startswith(("data.", "+data."))]


def test_merge_checkpoint_config_takes_model_and_data_from_the_checkpoint(tmp_path):
    from omegaconf import OmegaConf

    from gageo.engine.run import merge_checkpoint_config

    embedded = {"model": {"net": {"size": "small", "image_size": 224}, "val_prompt": "box"},
                "data": {"_target_": "gageo.data.datamodule.GeoLocDataModule", "root": "/trained/on", "image_size": 224, "batch_size": 3}}
    cfg = compose_config("eval", [*EVAL_QUIET, "ckpt_path=x.ckpt"], output_dir=tmp_path)
    merged = merge_checkpoint_config(cfg, {"gageo_config": embedded}, tmp_path / "x.ckpt")
    assert OmegaConf.to_container(merged.model) == embedded["model"]
    assert OmegaConf.to_container(merged.data) == embedded["data"]
    assert merged.trainer == cfg.trainer and merged.paths == cfg.paths and merged.task_name == "eval"
    assert cfg.model.net.settings.size == "tiny" and cfg.data.root != "/trained/on"  # the eval config is not modified
    # test-time data keys of an eval experiment replace the embedded ones
    with_overrides = cfg.copy()
    OmegaConf.update(with_overrides, "eval_data_overrides", {"root": "/zero/shot", "image_size": 112}, force_add=True)
    merged = merge_checkpoint_config(with_overrides, {"gageo_config": embedded}, tmp_path / "x.ckpt")
    assert merged.data.root == "/zero/shot" and merged.data.image_size == 112 and merged.data.batch_size == 3
    # so do data keys given on the command line
    cli = compose_config("eval", [*EVAL_QUIET, "ckpt_path=x.ckpt", "data.image_size=64"], output_dir=tmp_path)
    merged = merge_checkpoint_config(cli, {"gageo_config": embedded}, tmp_path / "x.ckpt")
    assert merged.data.image_size == 64 and merged.data.root == "/trained/on" and merged.model.net.size == "small"
    # inherit_data_from_checkpoint=false keeps the eval config's data, still with the checkpoint's model
    keep = cfg.copy()
    keep.inherit_data_from_checkpoint = False
    merged = merge_checkpoint_config(keep, {"gageo_config": embedded}, tmp_path / "x.ckpt")
    assert merged.data == cfg.data and merged.model.net.size == "small"
    with pytest.raises(KeyError, match="use_checkpoint_config=false"):
        merge_checkpoint_config(cfg, {"state_dict": {}}, tmp_path / "x.ckpt")


def test_best_checkpoint_is_preferred_over_last(tmp_path):
    from types import SimpleNamespace

    from gageo.engine.run import _best_checkpoint

    best, last = tmp_path / "best_epoch0.ckpt", tmp_path / "last.ckpt"
    best.write_bytes(b"x")
    last.write_bytes(b"y")
    callback = SimpleNamespace(best_model_path=str(best), last_model_path=str(last))
    assert _best_checkpoint(SimpleNamespace(checkpoint_callback=callback)) == str(best)
    sharded = tmp_path / "best_deepspeed"
    sharded.mkdir()  # a DeepSpeed checkpoint is a folder
    callback.best_model_path = str(sharded)
    assert _best_checkpoint(SimpleNamespace(checkpoint_callback=callback)) == str(sharded)
    callback.best_model_path = str(tmp_path / "deleted.ckpt")  # not on disk: test the current weights
    assert _best_checkpoint(SimpleNamespace(checkpoint_callback=callback)) is None
    callback.best_model_path = ""
    assert _best_checkpoint(SimpleNamespace(checkpoint_callback=callback)) is None
    assert _best_checkpoint(SimpleNamespace(checkpoint_callback=None)) is None



@pytest.mark.skipif(not cpu_supports_bf16(),
                    reason="this CPU has no native bf16")
def test_eval_in_bf16_is_within_the_stated_tolerance_of_fp32(trained, tmp_path):
    """``eval.py precision=bf16`` runs the test phase under bf16 autocast, and its tables stay close to fp32's:
    accuracies within one sample's flip, mIoU within 0.2 points, rotation within 1 degree, camera position
    within 3 px. The position bound is wider than docs/precision.md's 0.1 px for the trained laptop
    checkpoint (0.014 px measured there): this network has seen a few batches, its position heatmap is
    nearly flat and its soft-argmax moves by up to 2.1 px (measured) with bf16 rounding."""
    run, _ = trained
    best = next((run / "checkpoints").glob("best_*.ckpt"))
    tables = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / precision
        cfg = compose_config("eval", [*EVAL_QUIET, "debug=limit", "trainer.limit_test_batches=1",
                                      f"ckpt_path={best}", f"precision={precision}"], output_dir=out)
        evaluate(cfg)
        assert OmegaConf.load(out / "config_resolved.yaml").model.test_precision == (
            "32-true" if precision == "fp32" else "trainer")
        tables[precision] = _rows(out / "results.json")
    assert tables["fp32"].keys() == tables["bf16"].keys()
    for key, fp32 in tables["fp32"].items():
        bf16 = tables["bf16"][key]
        one_sample = 100.0 / max(fp32["count"], 1)
        for name in ("macc", "acc50", "acc75"):
            assert abs(bf16[name] - fp32[name]) * 100 <= max(1.0, one_sample) + 1e-6, (key, name)
        for name in ("box_miou", "mask_miou"):
            assert abs(bf16[name] - fp32[name]) * 100 <= 0.2, (key, name)
        assert abs(bf16["pos_err"] - fp32["pos_err"]) <= 3.0 and abs(bf16["rot_err"] - fp32["rot_err"]) <= 1.0, key


# ---------------------------------------------------------------------------------------------- data=<group> wins
def _untrained_checkpoint(tmp_path):
    """A gageo checkpoint of the tiny network (untrained) whose stored data is SynthCity at 112 px, written
    without training: what eval reads from a real one (state dict + resolved run config)."""
    from gageo.engine.run import build_lit_module, resolved_config

    cfg = compose_config("train", ["size=tiny", "data=synthcity", f"data.root={tmp_path / 'trained_on'}"],
                         output_dir=tmp_path / "train")
    module = build_lit_module(cfg.model)
    path = tmp_path / "model.ckpt"
    torch.save({"state_dict": module.state_dict(), "gageo_config": resolved_config(cfg)}, path)
    return path, resolved_config(cfg)


def test_an_explicit_data_group_wins_over_the_checkpoints_data(tmp_path):
    from gageo.engine.run import merge_checkpoint_config

    ckpt, stored = _untrained_checkpoint(tmp_path)
    assert stored["data"]["synthcity"] and stored["data"]["image_size"] == 112
    cfg = compose_config("eval", [*EVAL_QUIET, f"ckpt_path={ckpt}", "data=cmaloc", "data.root=/real/CMA-Loc"],
                         output_dir=tmp_path / "eval")
    merged = merge_checkpoint_config(cfg, {"gageo_config": stored}, ckpt)
    assert merged.data.synthcity is None and merged.data.root == "/real/CMA-Loc"  # nothing to generate
    assert merged.data.raw_satellite_size == 1280  # the cmaloc group's own keys
    assert merged.data.image_size == 112  # the model's resolution
    sized = compose_config("eval", [*EVAL_QUIET, f"ckpt_path={ckpt}", "data=cmaloc", "data.image_size=224"],
                           output_dir=tmp_path / "eval2")
    assert merge_checkpoint_config(sized, {"gageo_config": stored}, ckpt).data.image_size == 224
    # without data= the stored data still wins (with the data.* keys given)
    plain = compose_config("eval", [*EVAL_QUIET, f"ckpt_path={ckpt}", "data.root=/elsewhere"],
                           output_dir=tmp_path / "eval3")
    merged = merge_checkpoint_config(plain, {"gageo_config": stored}, ckpt)
    assert merged.data.synthcity and merged.data.root == "/elsewhere"


def test_eval_on_a_missing_cmaloc_root_fails_naming_it_and_creates_nothing(tmp_path):
    """``data=cmaloc data.root=<missing>`` used to generate SynthCity into that folder (the checkpoint's
    SynthCity settings won); now it exits non-zero naming the folder and the missing annotation file."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    ckpt, _ = _untrained_checkpoint(tmp_path)
    missing = tmp_path / "no" / "CMA-Loc"
    repo = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(repo / "src" / "eval.py"), f"ckpt_path={ckpt}", "data=cmaloc",
                          f"data.root={missing}", f"hydra.run.dir={tmp_path / 'eval'}", *EVAL_QUIET],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(repo / "src"), "OMP_NUM_THREADS": "1"})
    assert run.returncode != 0
    assert str(missing) in run.stderr and "json/test_all.json" in run.stderr, run.stderr[-3000:]
    assert f"the data folder {missing} does not exist" in run.stderr
    assert not missing.exists() and not missing.parent.exists()
