"""Inputs from files the user did not write themselves are data, never code or a licence to overwrite:

* a checkpoint (or converted folder) whose stored config names a ``_target_`` that would write a file is
  refused by every path that builds a model from it (eval, predict, search, export, the demo,
  ``from_pretrained``, ``load_model`` and ``GAGeoLitModule.load_from_checkpoint``) before anything is
  instantiated, with an error naming the key path and the target, and the file is never created;
* a pair / query list with two records of the same id (one output file for both) is refused, naming the
  file and both line numbers.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gageo.config import compose_config
from gageo.stored_config import StoredConfigError, allowed_target, check_stored_config, project_targets

QUIET = ["print_config=false"]
EVIL = "pathlib.Path.touch"


def _evil_node(marker: Path) -> dict:
    return {"_target_": EVIL, "_args_": [str(marker)]}


def _net_config(marker: Path) -> dict:
    """A tiny network's settings with the file-writing target one level down (model.net.encoder)."""
    return {"_target_": "gageo.models.build_gageo", "size": "tiny", "image_size": 112,
            "encoder": _evil_node(marker)}


@pytest.fixture
def crafted(tmp_path) -> tuple[Path, Path]:
    """(a Lightning-shaped checkpoint whose stored config would touch ``marker``, marker)."""
    marker = tmp_path / "TOUCHED"
    ckpt = tmp_path / "crafted.ckpt"
    config = {"model": {"_target_": "gageo.engine.lit_module.GAGeoLitModule", "net": _net_config(marker)},
              "data": {"_target_": "gageo.data.datamodule.GeoLocDataModule", "root": str(tmp_path / "data")}}
    torch.save({"state_dict": {"net.x": torch.zeros(1)}, "gageo_config": config,
                "pytorch-lightning_version": "2.6.0", "epoch": 0, "global_step": 0}, ckpt)
    return ckpt, marker


@pytest.fixture
def crafted_folder(tmp_path) -> tuple[Path, Path]:
    """(a converted-checkpoint folder whose gageo_config.json holds the target, marker)."""
    from safetensors.torch import save_file

    marker = tmp_path / "TOUCHED_FOLDER"
    folder = tmp_path / "converted"
    folder.mkdir()
    save_file({"x": torch.zeros(1)}, str(folder / "model.safetensors"))
    (folder / "gageo_config.json").write_text(json.dumps({"gageo_kwargs": {"size": "tiny",
                                                                             "encoder": _evil_node(marker)}}))
    return folder, marker


def _names_key_and_target(err: BaseException, key: str) -> None:
    text = str(err)
    assert key in text and EVIL in text, text


def test_the_target_really_writes_the_file(tmp_path):
    """The crafted node is a real attack: instantiating it creates the marker (so its absence means something)."""
    import hydra

    marker = tmp_path / "m"
    hydra.utils.instantiate(_evil_node(marker))
    assert marker.exists()


def test_allow_list_follows_the_config_tree():
    targets = project_targets()
    assert "lightning.pytorch.Trainer" in targets and "gageo.models.GAGeo" in targets
    assert "gageo.models.prompt_encoder.PromptEncoder.for_image" in targets  # a part's constructor
    assert allowed_target("gageo.engine.lit_module.GAGeoLitModule")  # defined in gageo, named in conf/
    assert allowed_target("gageo.models.gageo.GAGeo")  # defined in gageo, not in conf/
    assert allowed_target("gageo.models.build_gageo")  # an earlier checkpoint's flat model.net
    for bad in (EVIL, "builtins.open", "os.system", "gageo.engine.run.Path.touch", "gageo.engine.run.hydra.utils.instantiate",
                "gageo.engine.run.json.loads", "lightning.pytorch.callbacks.BasePredictionWriter", None, 3):
        assert not allowed_target(bad), bad


@pytest.mark.parametrize("config, key", [
    ({"model": {"net": {"encoder": {"_target_": EVIL}}}}, "model.net.encoder._target_"),
    ({"callbacks": [{"_target_": "builtins.open", "_args_": ["x", "w"]}]}, "callbacks[0]._target_"),
    ({"model": {"opt": {"_target_": EVIL, "_partial_": True}}}, "model.opt._target_"),
    ({"model": {"_target_": "gageo.models.build_gageo",
                "_args_": [{"_target_": "gageo.models.build_gageo", "x": {"_target_": EVIL}}]}}, "model._args_[0].x._target_"),
])
def test_every_target_anywhere_is_checked(config, key):
    with pytest.raises(StoredConfigError) as err:
        check_stored_config(config, "some.ckpt")
    assert key in str(err.value) and "some.ckpt" in str(err.value)


def test_interpolations_are_refused():
    """``oc.create`` would build a new node (with a target) when the config is resolved."""
    config = {"model": {"net": {"encoder": "${oc.create:{_target_: pathlib.Path.touch, _args_: [x]}}"}}}
    with pytest.raises(StoredConfigError, match=r"model\.net\.encoder"):
        check_stored_config(config, "x.ckpt")


def test_a_legit_stored_config_passes(tmp_path):
    cfg = compose_config("train", ["size=tiny"], output_dir=tmp_path)
    from gageo.engine.run import resolved_config

    check_stored_config(resolved_config(cfg), "run config")


# ---------------------------------------------------------------------------------------------- every path
def test_eval_refuses(crafted, tmp_path):
    from gageo.engine.run import evaluate

    ckpt, marker = crafted
    cfg = compose_config("eval", [*QUIET, f"ckpt_path={ckpt}"], output_dir=tmp_path / "eval")
    with pytest.raises(StoredConfigError) as err:
        evaluate(cfg)
    _names_key_and_target(err.value, "model.net.encoder._target_")
    assert str(ckpt) in str(err.value) and not marker.exists()


def test_load_model_and_load_from_checkpoint_refuse(crafted):
    from gageo.engine.lit_module import GAGeoLitModule
    from gageo.engine.run import load_model

    ckpt, marker = crafted
    for load in (load_model, GAGeoLitModule.load_from_checkpoint):
        with pytest.raises(StoredConfigError) as err:
            load(ckpt)
        _names_key_and_target(err.value, "model.net.encoder._target_")
    assert not marker.exists()


def _png(path: Path, size: int = 64) -> Path:
    cv2.imwrite(str(path), np.full((size, size, 3), 128, np.uint8))
    return path


def test_predict_job_refuses(crafted, tmp_path):
    from gageo.inference import PredictError
    from gageo.inference.cli import run_predict

    ckpt, marker = crafted
    q, r = _png(tmp_path / "q.png"), _png(tmp_path / "r.png")
    cfg = compose_config("predict", [f"ckpt_path={ckpt}", f"query={q}", f"reference={r}", "prompt.point=[5,5]"],
                         output_dir=tmp_path / "predict")
    with pytest.raises(PredictError) as err:  # predict's user-error family: printed without a trace, status 2
        run_predict(cfg)
    _names_key_and_target(err.value, "model.net.encoder._target_")
    assert not marker.exists()


def test_search_export_demo_and_from_pretrained_refuse(crafted, crafted_folder, capsys):
    from gageo.demo.model import DemoError
    from gageo.demo.model import load_model as demo_load_model
    from gageo.export.__main__ import main as export_main
    from gageo.inference import PredictError
    from gageo.pretrained import from_pretrained
    from gageo.search.searcher import AreaSearcher

    ckpt, marker = crafted
    with pytest.raises(PredictError) as err:
        AreaSearcher(str(ckpt))
    _names_key_and_target(err.value, "model.net.encoder._target_")
    assert export_main([f"ckpt={ckpt}"]) == 2
    _names_key_and_target(capsys.readouterr().err, "model.net.encoder._target_")
    with pytest.raises(DemoError) as err:
        demo_load_model(ckpt, device="cpu")
    _names_key_and_target(err.value, "model.net.encoder._target_")
    with pytest.raises(PredictError) as err:
        from_pretrained(ckpt)
    _names_key_and_target(err.value, "model.net.encoder._target_")
    assert not marker.exists()

    folder, folder_marker = crafted_folder
    with pytest.raises(PredictError) as err:
        from_pretrained(folder)
    _names_key_and_target(err.value, "gageo_kwargs.encoder._target_")
    assert not folder_marker.exists()


# ---------------------------------------------------------------------------------------------- duplicate ids
def _pair_files(tmp_path: Path) -> tuple[Path, Path]:
    return _png(tmp_path / "q.png"), _png(tmp_path / "r.png")


def test_pair_list_with_a_duplicate_id_is_refused_naming_both_lines(tmp_path):
    from gageo.inference import PredictInputError, read_pair_list

    _pair_files(tmp_path)
    records = [{"id": "a", "query": "q.png", "reference": "r.png", "point": [5, 5]},
               {"id": "b", "query": "q.png", "reference": "r.png", "point": [6, 6]},
               {"id": "a", "query": "q.png", "reference": "r.png", "point": [7, 7]}]
    listing = tmp_path / "pairs.json"
    listing.write_text("[\n" + ",\n".join(json.dumps(r) for r in records) + "\n]\n")  # records on lines 2, 3, 4
    with pytest.raises(PredictInputError) as err:
        read_pair_list(listing)
    assert str(listing) in str(err.value) and "lines 2 and 4" in str(err.value) and "'a'" in str(err.value)
    wrapped = tmp_path / "wrapped.json"
    wrapped.write_text(json.dumps({"note": {"x": [1, 2]}, "pairs": records}, indent=1))
    with pytest.raises(PredictInputError, match=r"lines \d+ and \d+ \(records 0 and 2\)"):
        read_pair_list(wrapped)
    csv_file = tmp_path / "pairs.csv"
    csv_file.write_text("id,query,reference,point_x,point_y\nx,q.png,r.png,5,5\ny,q.png,r.png,5,5\n"
                        "x y,q.png,r.png,5,5\n")  # "x y" becomes x_y: no clash with x
    assert [r.id for r in read_pair_list(csv_file)] == ["x", "y", "x_y"]
    csv_file.write_text("id,query,reference,point_x,point_y\nx,q.png,r.png,5,5\ny,q.png,r.png,5,5\n"
                        "x,q.png,r.png,5,5\n")
    with pytest.raises(PredictInputError, match=r"pairs.csv: lines 2 and 4 \(records 0 and 2\)"):
        read_pair_list(csv_file)


def test_query_list_with_a_duplicate_id_is_refused_naming_both_lines(tmp_path):
    from gageo.inference import PredictInputError
    from gageo.search.batch import read_query_list

    _png(tmp_path / "q.png")
    listing = tmp_path / "queries.json"
    listing.write_text(json.dumps({"queries": [{"id": "same", "query": "q.png", "point": [5, 5]},
                                               {"id": "same", "query": "q.png", "point": [9, 9]}]}, indent=2))
    with pytest.raises(PredictInputError) as err:
        read_query_list(listing, 112)
    assert str(listing) in str(err.value) and "lines 3 and 11" in str(err.value), err.value  # indent=2: 8 lines a record
    csv_file = tmp_path / "queries.csv"
    csv_file.write_text("id,query,point_x,point_y\nsame,q.png,5,5\nsame,q.png,9,9\n")
    with pytest.raises(PredictInputError, match=r"queries.csv: lines 2 and 3"):
        read_query_list(csv_file, 112)


# ---------------------------------------------------------------------------------------------- the demo's files
@pytest.fixture
def demo_folders(tmp_path, monkeypatch):
    """(Gradio's upload folder, the allowed folder, a server file outside both)."""
    uploads = tmp_path / "gradio"
    uploads.mkdir()
    monkeypatch.setenv("GRADIO_TEMP_DIR", str(uploads))
    allowed = tmp_path / "examples"
    allowed.mkdir()
    secret = _png(tmp_path / "server_secret.png")
    return uploads, allowed, secret


def test_demo_uploads_come_only_from_uploads_and_the_configured_folder(demo_folders, tmp_path):
    from gageo.demo.app import DemoApp, DemoSettings
    from gageo.demo.model import DemoError

    uploads, allowed, secret = demo_folders
    settings = DemoSettings(ckpt_path=None)
    settings.files_dir = str(allowed)  # (set as an attribute: the test then also runs, and fails, on older code)
    session = DemoApp(settings).new_session()
    messages = set()
    link = uploads / "link.png"
    link.symlink_to(secret)
    for path in (secret, tmp_path / "missing.png", uploads / "missing.png", uploads / ".." / secret.name, link):
        with pytest.raises(DemoError) as err:
            session.upload_query(path)
        messages.add(str(err.value))
    assert messages == {"No query file was received; choose an image file (PNG, JPEG, WebP, BMP or TIFF)."}
    with pytest.raises(DemoError, match="No satellite tile file was received"):
        session.upload_reference(secret)
    session.upload_query(_png(uploads / "q.png"))  # an upload
    session.upload_reference(_png(allowed / "r.png"))  # the configured folder
    with pytest.raises(DemoError, match="No mask file was received"):
        session.upload_mask(secret)
    assert session.query is not None and session.reference is not None
    session.close()


def test_demo_checkpoint_box_reads_only_the_allowed_folders_and_says_the_same_for_missing(demo_folders, tmp_path):
    from gageo.demo.app import DemoApp, DemoSettings

    uploads, allowed, _ = demo_folders
    outside = tmp_path / "elsewhere.ckpt"
    outside.write_bytes(b"a server file")
    # files_dir unset: the examples folder (data_root) is the allowed one
    app = DemoApp(DemoSettings(ckpt_path=None, data_root=str(allowed)))
    assert app.page_folders()[1:] == [allowed.resolve()]
    said = {}
    for name, path in (("exists", outside), ("missing", tmp_path / "nothing.ckpt"),
                       ("missing_inside", allowed / "nothing.ckpt")):
        app.load_from_page(str(path))
        said[name] = app.model_message.replace(str(path), "<path>")
        assert app.model is None
    assert said["exists"] == said["missing"] == said["missing_inside"], said
    assert "No checkpoint the page may read" in said["exists"] and "Cannot use" not in said["exists"]
    inside = allowed / "garbage.ckpt"
    inside.write_bytes(b"not a torch file")
    app.load_from_page(str(inside))  # inside: read, and refused for what it is
    assert "Cannot use this checkpoint" in app.model_message
