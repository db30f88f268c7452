"""The Python API around checkpoints: ``GAGeoLitModule.load_from_checkpoint`` (Lightning's habit) rebuilds
the module from the run config a gageo checkpoint embeds, from a file or a run folder, with the weights
equal to the saved ones and the arguments Lightning users would pass refused clearly where they cannot
apply."""

from __future__ import annotations

import pytest
import torch

from gageo.config import compose_config
from gageo.engine.lit_module import GAGeoLitModule
from gageo.engine.run import build_lit_module, resolved_config


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(0)
    cfg = compose_config("train", ["size=tiny"])
    module = build_lit_module(cfg.model)
    for p in module.net.parameters():  # not the construction defaults: a load must really copy
        p.data.add_(torch.randn_like(p) * 0.01)
    run = tmp_path_factory.mktemp("run")
    (run / "checkpoints").mkdir()
    path = run / "checkpoints" / "best_epoch000.ckpt"
    torch.save({"state_dict": module.state_dict(), "gageo_config": resolved_config(cfg)}, path)
    return module, run, path


@pytest.mark.parametrize("where", ["file", "run folder"])
def test_load_from_checkpoint_rebuilds_the_module(saved, where):
    module, run, path = saved
    loaded = GAGeoLitModule.load_from_checkpoint(path if where == "file" else run)
    assert isinstance(loaded, GAGeoLitModule) and not loaded.training
    own, back = module.state_dict(), loaded.state_dict()
    assert own.keys() == back.keys()
    for key in own:
        assert torch.equal(own[key], back[key]), key
    assert loaded.run_config["model"]["net"]["settings"]["size"] == "tiny"


def test_load_from_checkpoint_refuses_what_it_cannot_honour(saved):
    _, _, path = saved
    with pytest.raises(TypeError, match="embedded run config"):
        GAGeoLitModule.load_from_checkpoint(path, lr=1.0)
    with pytest.raises(TypeError, match="embedded run config"):
        GAGeoLitModule.load_from_checkpoint(path, strict=False)
