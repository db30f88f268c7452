"""Every option of every experimental config group changes what the model computes or is trained on (issue 32).

For each option of the axis groups (discovered from ``src/gageo/conf`` by ``config_groups``), the train
config is composed with it (tiny network, 56 px), the LitModule is built as the entry point builds it
(``build_lit_module``), the training collate is taken from the data module the config instantiates, and one
training step (``training_step`` + backward) runs on a tiny synthetic batch. Then the option's effect is
checked: an entry of ``EFFECTS`` per option (a new option without one fails: "no effect check for option
X"). ``size`` is checked on the meta device (no memory; small / base / large are too big for a CPU step).
Also ``data.prompt_draw`` (step | batch). Every config group is either an axis here or named in ``NOT_AXES``, so
a new experimental group cannot escape its effect checks. About 20 s on one core.
"""

from __future__ import annotations

import warnings

import hydra
import pytest
import torch

from gageo.config import compose_config, config_groups
from gageo.engine.run import build_lit_module

S = 56
GROUPS = config_groups()
AXES = ("backbone", "prompt", "task_tokens", "deep_supervision", "contrastive_head", "loss", "loss_ablation",
        "camera_readout", "presence", "size")
# the groups that are not experimental axes of the model or its training (what runs, where, how it is logged)
NOT_AXES = {"callbacks", "data", "debug", "experiment", "hydra", "hydra/launcher", "logger", "model", "paths",
            "scale", "size/backbone", "trainer"}
TINY = [f"data.image_size={S}", "data.batch_size=2", "print_config=false"]
GROUNDING = {"loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice"}
POSE = {"loss_heatmap", "loss_rotation"}
POSITION_TERMS = {"loss_heatmap", "loss_position_l1", "loss_position_smooth_l1", "loss_heatmap_ce"}
TINY_LAYERS = (1, 2, 3)  # the tiny preset's supervised layers (pi3)


def samples(n: int = 2) -> list[dict]:
    """Unbatched samples in the schema's conventions (every prompt present)."""
    g = torch.Generator().manual_seed(0)
    out = []
    for i in range(n):
        prompt_mask = torch.zeros(1, S, S)
        prompt_mask[0, 10 + i:30, 12:34] = 1
        target_mask = torch.zeros(1, S, S)
        target_mask[0, 20:36, 8 + i:30] = 1
        out.append({
            "query_image": torch.rand(3, S, S, generator=g), "reference_image": torch.rand(3, S, S, generator=g),
            "prompt_point": torch.tensor([20.0 + i, 24.0]), "prompt_box": torch.tensor([12.0, 10.0, 22.0, 20.0]),
            "prompt_mask": prompt_mask, "target_box": torch.tensor([0.34 + 0.01 * i, 0.5, 0.4, 0.3]),
            "target_mask": target_mask, "camera_position": torch.tensor([0.3, 0.7 - 0.1 * i]),
            "rotation": torch.eye(3), "has_pose": torch.tensor(True), "has_rotation": torch.tensor(True),
            "setup": ("d2s", "g2s")[i % 2], "meta": {"id": f"s{i}", "split": "train", "index": i},
        })
    return out


def training_collate(cfg, monkeypatch):
    """The collate the configured data module gives its training loader (the loader itself is not built)."""
    import gageo.data.datamodule as datamodule

    captured = {}

    def fake_loader(dataset, sampler, batch_size, collate, *args, **kwargs):
        captured["collate"] = collate
        return None

    def fake_presence(dataset, settings):
        captured["presence"] = settings
        return dataset

    monkeypatch.setattr(datamodule, "training_loader", fake_loader)
    monkeypatch.setattr(datamodule, "presence_dataset", fake_presence)  # no tiles to cut: presence's checks
    dm = hydra.utils.instantiate(cfg.data, _convert_="partial")
    dm.train_dataset = object()  # no set-up: nothing is read
    dm.train_dataloader()
    return captured["collate"]


class Step:
    """One composed config, its LitModule, the collated batch, the losses and gradients of one step."""

    def __init__(self, overrides, tmp_path, monkeypatch):
        self.cfg = compose_config("train", [*TINY, *overrides], output_dir=tmp_path)
        torch.manual_seed(0)
        self.module = build_lit_module(self.cfg.model)
        self.net = self.module.net
        self.batch = training_collate(self.cfg, monkeypatch)(samples())
        recorded = {}
        forward, criterion = self.net.forward, self.module.criterion.forward

        def spy_net(inputs, *args, **kwargs):
            recorded["inputs"] = inputs
            recorded["outputs"] = forward(inputs, *args, **kwargs)
            return recorded["outputs"]

        def spy_criterion(outputs, batch):
            recorded["losses"] = criterion(outputs, batch)
            return recorded["losses"]

        self.net.forward = spy_net
        self.module.criterion.forward = spy_criterion
        self.module.train()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # self.log without a Trainer
            loss = self.module.training_step(self.batch, 0)
        loss.backward()
        self.inputs, self.outputs, self.losses = recorded["inputs"], recorded["outputs"], recorded["losses"]
        self.loss_terms = {k for k in self.losses if k.startswith("loss_")}
        self.inter = {k for k in self.losses if k.startswith("inter_")}

    def gets_gradient(self, module: torch.nn.Module) -> bool:
        return any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in module.parameters())


# ------------------------------------------------------------------------------------ effect per option
def backbone(name):
    def check(step: Step):
        from gageo.models.backbones import get_backbone_class

        cls = type(step.net.backbone)
        assert cls is get_backbone_class(name) and step.net.backbone_name == name
        others = {get_backbone_class(o) for o in GROUPS["backbone"] if o != name}
        assert cls not in others, f"backbone={name} builds the same class as another option"
        assert step.gets_gradient(step.net.backbone)
    return check


def prompt(name):
    def check(step: Step):
        pe = step.net.prompt_encoder
        if name == "all":
            # no type in the batch: the engine draws one per step from (seed, step), shared by the ranks
            assert "prompt_type" not in step.batch
            assert step.inputs["prompt_type"] == _draw(step.module, 0)
            assert {_draw(step.module, s) for s in range(30)} == {"point", "box", "mask"}
            return
        assert step.batch["prompt_type"] == name
        assert step.inputs["prompt_type"] == name
        assert step.gets_gradient(pe.mask_downscaling) == (name == "mask")
        assert step.gets_gradient(pe.point_embeddings[2]) == (name == "box")  # box corner tokens
        assert step.gets_gradient(pe.point_embeddings[1]) == (name == "point")  # a positive point
    return check


def _draw(module, global_step):
    from gageo.data.prompts import draw_prompt_type

    return draw_prompt_type(module.seed, [f"step/{global_step}/0"])


def task_tokens(n):
    def check(step: Step):
        assert step.net.num_object_tokens == n
        assert tuple(step.outputs["pred_boxes"].shape) == (2, n, 4)
        assert step.outputs["mask_logits"].shape[1] == n and step.outputs["class_logits"].shape[1] == n
        # the task tokens: the object tokens first, then the position tokens
        queries = step.net.backbone.learnable_queries
        assert queries.shape[1] == n + step.net.num_position_tokens and step.net.backbone.num_object_tokens == n
    return check


def deep_supervision(on):
    def check(step: Step):
        if on:
            assert tuple(step.net.supervision_layers) == TINY_LAYERS
            for layer in TINY_LAYERS:
                assert f"inter_{layer}_loss_bbox" in step.inter
            assert step.gets_gradient(step.net.inter_bbox_heads[str(TINY_LAYERS[0])])
        else:
            assert list(step.net.supervision_layers) == [] and not step.inter
            assert len(step.net.inter_bbox_heads) == 0 and not step.outputs.get("aux_outputs")
    return check


def contrastive_head(on):
    def check(step: Step):
        if on:
            assert step.net.contrastive_head is not None and "loss_contrastive" in step.loss_terms
            assert step.gets_gradient(step.net.contrastive_head.encoder_q)
            # the training step passes the MoCo masks: the prompt mask (query) and the target mask (reference)
            assert torch.equal(step.inputs["contrastive_query_mask"], step.batch["prompt_mask"])
            assert torch.equal(step.inputs["contrastive_reference_mask"], step.batch["target_mask"])
        else:
            assert step.net.contrastive_head is None and "loss_contrastive" not in step.loss_terms
            assert "contrastive_query_mask" not in step.inputs
    return check


def pose_terms(present):
    def check(step: Step):
        assert (POSE <= step.loss_terms) == present and (POSE & step.loss_terms == set()) == (not present)
        assert step.gets_gradient(step.net.camera_head) == present
        # (the heatmap head's only weight, query_to_weight, never gets a gradient: a softmax over one
        # query, as officially; the heatmap term reaches the network through the position tokens)
        assert ("heatmap_logits" in step.outputs) and (("loss_heatmap" in step.loss_terms) == present)
    return check


def loss(terms):
    def check(step: Step):
        assert step.loss_terms == set(terms), step.loss_terms
        pose_terms(bool(POSE & set(terms)))(step)
        # the grounding heads are trained by every option
        assert step.gets_gradient(step.net.bbox_head) and step.gets_gradient(step.net.mask_head)
        if "loss_contrastive" in terms:
            assert step.gets_gradient(step.net.contrastive_head.encoder_q)
    return check


def loss_ablation(terms, supervised):
    def check(step: Step):
        loss(terms)(step)
        deep_supervision(supervised)(step)
        contrastive_head("loss_contrastive" in terms)(step)
        if supervised:  # the pose terms at every supervised layer but the last, only when they are on
            assert (f"inter_{TINY_LAYERS[0]}_loss_rotation" in step.inter) == bool(POSE & set(terms))
    return check


def camera_readout(term, distance):
    def check(step: Step):
        # the read-out's position term replaces the heatmap term; only the geometric one adds a distance
        assert term in step.loss_terms and not (POSITION_TERMS - {term}) & step.loss_terms, step.loss_terms
        assert "loss_rotation" in step.loss_terms and step.gets_gradient(step.net.camera_head)
        assert hasattr(step.net.camera_head, "distance_head") is distance
        assert ("camera_distance" in step.outputs) is distance
        if distance:
            assert step.gets_gradient(step.net.camera_head.distance_head)
    return check


def presence(on):
    def check(step: Step):
        from gageo.data.presence import PresenceSettings
        from gageo.data.schema import collate

        settings = PresenceSettings.from_any(dict(step.cfg.data.presence))
        assert settings.on is on and (settings.rate > 0) is on
        assert not {"has_target", "contrastive_samples"} & set(step.inputs)  # the step's batch: all positives
        # the same module on the same samples, the second one target-free (as the data module marks it)
        marked = samples()
        for key in ("target_box", "target_mask", "camera_position", "rotation"):
            marked[1][key] = torch.full_like(marked[1][key], float("nan"))
        marked[1] |= {"has_pose": torch.tensor(False), "has_rotation": torch.tensor(False)}
        for s, flag in zip(marked, (True, False)):
            s["has_target"] = torch.tensor(flag)
        other = Step.__new__(Step)
        step.net.zero_grad()
        batch = collate(marked)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loss = step.module.training_step(batch, 0)
        assert torch.isfinite(loss)
        loss.backward()
        assert other.gets_gradient(step.net.bbox_head.class_embed)
        # the data: the training set the option gives, over a one-tile stand-in (the real geometry:
        # tests/test_presence.py); on, some samples train on another tile with has_target False
        dm = hydra.utils.instantiate(step.cfg.data, _convert_="partial")
        assert dm.presence == settings
        source = presence_dataset(_OneTileSet(), settings)
        torch.manual_seed(0)
        drawn = [source[0] for _ in range(40)]
        negatives = [d for d in drawn if not d["has_target"]]
        assert bool(negatives) is on and (len(negatives) < 40) is True
        for d in negatives:
            assert d["reference_image"].min() == 1.0 and torch.isnan(d["target_box"]).all()
    return check


class _OneTileSet:
    """A training set of one record whose own tile is black; its city's one raw tile is white, 16 px, and
    its target's footprint lies far away from it."""

    root, json_file, crop_size, image_size, library = ".", "stub.json", 8, S, "pil"

    def __init__(self):
        from types import SimpleNamespace

        self.records = [SimpleNamespace(index=0, city="C", reference_file="C/sate/t.png")]

    def __len__(self):
        return 1

    def __getitem__(self, index):
        sample = samples(1)[0]
        sample |= {"reference_image": torch.zeros(3, S, S), "has_target": torch.tensor(True)}
        return sample

    def _load(self, rec, field, relative, expected):
        import numpy as np

        return np.full((16, 16, 3), 255, dtype=np.uint8)


def presence_dataset(dataset, settings):
    from shapely.geometry import Polygon

    from gageo.data.presence import TargetFreeTileDataset, TileGeometry, TilePlacement
    from gageo.data.presence import presence_dataset as real

    if not settings.on:
        return real(dataset, settings)
    far = Polygon([(100, 100), (101, 100), (101, 101)])
    geometry = TileGeometry([far], [TilePlacement("C/sate/t.png", (0.0, 16.0), 1.0, 16, 16)], ["C"])
    return TargetFreeTileDataset(dataset, settings, geometry)


FULL = GROUNDING | POSE | {"loss_contrastive"}
# option -> (extra overrides, check). Options whose defaults need a companion change say so.
EFFECTS = {
    "backbone": {name: ([], backbone(name)) for name in ("pi3", "vggt", "worldmirror")},
    "prompt": {name: ([], prompt(name)) for name in ("all", "point", "box", "mask")},
    "task_tokens": {"obj1": ([], task_tokens(1)), "obj2": ([], task_tokens(2)), "obj4": ([], task_tokens(4))},
    "deep_supervision": {"on": ([], deep_supervision(True)), "off": ([], deep_supervision(False))},
    "contrastive_head": {"on": ([], contrastive_head(True)),
                         "off": (["loss=grounding"], contrastive_head(False))},  # full lists loss_contrastive
    "loss": {"full": ([], loss(FULL)),
             "grounding": (["contrastive_head=off"], loss(GROUNDING)),
             "contrastive": ([], loss(GROUNDING | {"loss_contrastive"}))},
    "loss_ablation": {"grounding": ([], loss_ablation(GROUNDING, False)),
                      "deep_supervision": ([], loss_ablation(GROUNDING, True)),
                      "contrastive": ([], loss_ablation(GROUNDING | {"loss_contrastive"}, True)),
                      "full": ([], loss_ablation(FULL, True))},
    "camera_readout": {"heatmap_focal": ([], camera_readout("loss_heatmap", False)),
                       "soft_argmax_l1": ([], camera_readout("loss_position_l1", False)),
                       "soft_argmax_smooth_l1": ([], camera_readout("loss_position_smooth_l1", False)),
                       "spatial_ce": ([], camera_readout("loss_heatmap_ce", False)),
                       "geometric": ([], camera_readout("loss_position_l1", True))},
    "presence": {"off": ([], presence(False)), "target_free_tiles": ([], presence(True))},
}
SIZE_EXPECTED = {"tiny": (96, 8, False), "small": (384, 24, True), "base": (768, 24, True), "large": (1024, 36, True)}
CASES = [(g, o) for g in AXES if g != "size" for o in GROUPS[g]]


def test_every_axis_option_has_an_effect_check():
    for group in AXES:
        assert group in GROUPS, f"conf/{group}/ is gone; update AXES"
        table = SIZE_EXPECTED if group == "size" else EFFECTS[group]
        missing = sorted(set(GROUPS[group]) - set(table))
        assert not missing, f"no effect check for option(s) {missing} of group {group!r}: add them to EFFECTS"
        stale = sorted(set(table) - set(GROUPS[group]))
        assert not stale, f"EFFECTS lists option(s) {stale} that conf/{group}/ no longer has"


def test_every_config_group_is_an_axis_or_named_as_not_one():
    """A new experimental group must get effect checks here: one that is neither listed fails."""
    unknown = sorted(set(GROUPS) - set(AXES) - NOT_AXES)
    assert not unknown, f"config group(s) {unknown}: add to AXES (with EFFECTS) or to NOT_AXES"
    assert not set(AXES) & NOT_AXES and not NOT_AXES - set(GROUPS)


def _override(group, option):
    return f"+{group}={option}" if group == "loss_ablation" else f"{group}={option}"


@pytest.mark.parametrize(("group", "option"), CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_option_changes_what_is_computed(group, option, tmp_path, monkeypatch):
    if option not in EFFECTS[group]:
        pytest.fail(f"no effect check for option {option!r} of group {group!r}")
    extra, check = EFFECTS[group][option]
    step = Step([_override(group, option), *extra], tmp_path, monkeypatch)
    assert step.cfg.hydra.runtime.choices[group] == option
    assert torch.isfinite(step.losses["loss"])
    check(step)


def test_contrastive_head_off_with_the_full_loss_is_refused(tmp_path, monkeypatch):
    from hydra.errors import InstantiationException

    with pytest.raises(InstantiationException, match="no contrastive head"):
        Step(["contrastive_head=off"], tmp_path, monkeypatch)


@pytest.mark.parametrize("size", GROUPS["size"])
def test_size_option_builds_its_preset(size, tmp_path):
    if size not in SIZE_EXPECTED:
        pytest.fail(f"no effect check for option {size!r} of group 'size'")
    embed_dim, depth, frozen = SIZE_EXPECTED[size]
    cfg = compose_config("train", [*TINY, f"size={size}"], output_dir=tmp_path)
    with torch.device("meta"):
        module = build_lit_module(cfg.model)
    net = module.net
    assert net.embed_dim == embed_dim and len(net.backbone.decoder) == depth
    encoder = [p for name, p in net.backbone.named_parameters() if name.startswith("encoder.")]
    assert encoder and all(p.requires_grad is not frozen for p in encoder)
    assert tuple(net.supervision_layers) == tuple(cfg.model.net.settings.supervision_layers)


@pytest.mark.parametrize("draw", ["step", "batch"])
def test_prompt_draw_reaches_the_training_batches(draw, tmp_path, monkeypatch):
    cfg = compose_config("train", [*TINY, f"data.prompt_draw={draw}"], output_dir=tmp_path)
    collate = training_collate(cfg, monkeypatch)
    batch = collate(samples())
    if draw == "step":
        assert "prompt_type" not in batch
    else:
        assert batch["prompt_type"] in ("point", "box", "mask")
        # drawn from the samples' identities: other samples, other draws
        types = set()
        for k in range(12):
            group = samples()
            for j, s in enumerate(group):
                s["meta"]["index"] = 2 * k + j
            types.add(collate(group)["prompt_type"])
        assert types == {"point", "box", "mask"}
    # a fixed prompt wins over the draw
    fixed = compose_config("train", [*TINY, f"data.prompt_draw={draw}", "prompt=mask"], output_dir=tmp_path)
    assert training_collate(fixed, monkeypatch)(samples())["prompt_type"] == "mask"
