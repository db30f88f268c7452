"""The heatmap head's ``heatmap_logits`` setting (docs/camera_readout.md): each option's logits by hand,
the cosine option's range bounded whatever the feature norms, the setting carried from the config to the
head and the record, and ``dot`` (the official head, ``scale=paper``) unchanged, parameter for parameter."""

from __future__ import annotations

import math

import hydra
import pytest
import torch
from hydra.errors import InstantiationException

from gageo.config import compose_config
from gageo.models import build_gageo
from gageo.models.heads import HeatmapHead

# one query against a 2 x 2 grid of 2-wide patches: dot products 3, 0, -2, 8; norms |q| = sqrt(5)
QUERY = torch.tensor([[[1.0, 2.0]]])
PATCHES = torch.tensor([[[3.0, 0.0], [0.0, 0.0], [-2.0, 0.0], [2.0, 3.0]]])
DOTS = torch.tensor([[[3.0, 0.0], [-2.0, 8.0]]])
NORMS = torch.tensor([[[3.0, 0.0], [2.0, math.sqrt(13.0)]]])


def test_each_option_computes_its_logits_by_hand():
    dot = HeatmapHead(2)(QUERY, PATCHES, 4)["heatmap_logits"]
    torch.testing.assert_close(dot, DOTS)
    scaled = HeatmapHead(2, logits="scaled_dot")(QUERY, PATCHES, 4)["heatmap_logits"]
    torch.testing.assert_close(scaled, DOTS / math.sqrt(2.0))
    cosine = HeatmapHead(2, logits="cosine")(QUERY, PATCHES, 4)["heatmap_logits"]
    # the zero patch normalises to zero (F.normalize's eps): its cosine is 0
    expected = 10.0 * DOTS / (math.sqrt(5.0) * NORMS.clamp_min(1e-12))
    torch.testing.assert_close(cosine, expected)


def test_cosine_logits_do_not_grow_with_the_feature_norms():
    g = torch.Generator().manual_seed(0)
    query, patches = torch.randn(2, 1, 16, generator=g), torch.randn(2, 64, 16, generator=g)
    cosine, dot = HeatmapHead(16, logits="cosine"), HeatmapHead(16)
    small = cosine(query, patches, 16)["heatmap_logits"]
    large = cosine(50.0 * query, 20.0 * patches, 16)["heatmap_logits"]
    torch.testing.assert_close(small, large)
    assert float(large.detach().abs().max()) <= 10.0 + 1e-5  # |cos| <= 1 times the initial scale
    # the official head's logits grow with the product of the norms (1000 x here)
    torch.testing.assert_close(dot(50.0 * query, 20.0 * patches, 16)["heatmap_logits"],
                               1000.0 * dot(query, patches, 16)["heatmap_logits"], rtol=1e-5, atol=1e-2)
    # the scale is learnt: a step on it moves the logits
    cosine(query, patches, 16)["heatmap_logits"].sum().backward()
    assert cosine.logit_scale.grad is not None and float(cosine.logit_scale.grad) != 0.0


def test_only_cosine_adds_a_parameter_and_unknown_options_are_refused():
    assert [n for n, _ in HeatmapHead(8).named_parameters()] == ["query_to_weight.weight", "query_to_weight.bias"]
    assert [n for n, _ in HeatmapHead(8, logits="scaled_dot").named_parameters()] == [
        "query_to_weight.weight", "query_to_weight.bias"]
    assert "logit_scale" in dict(HeatmapHead(8, logits="cosine").named_parameters())
    with pytest.raises(ValueError, match="one of .*'dot'.*got 'softmax'"):
        HeatmapHead(8, logits="softmax")


@pytest.mark.parametrize("option", ["scaled_dot", "cosine"])
def test_the_setting_reaches_the_head_and_the_record(option):
    cfg = compose_config("train", [f"model.net.settings.heatmap_logits={option}", "print_config=false"])
    net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    assert net.heatmap_head.logits == option and net.settings["heatmap_logits"] == option
    assert build_gageo("tiny", heatmap_logits=option).heatmap_head.logits == option
    # a part built against its record is refused, naming the setting
    cfg.model.net.heatmap_head.logits = "dot"
    with pytest.raises(InstantiationException, match="heatmap_logits"):
        hydra.utils.instantiate(cfg.model.net, _convert_="partial")


def test_the_default_is_the_official_head():
    net = build_gageo("tiny")
    assert net.heatmap_head.logits == "dot" and net.settings["heatmap_logits"] == "dot"
    assert not any("logit_scale" in name for name, _ in net.named_parameters())
