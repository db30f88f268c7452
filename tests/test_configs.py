"""Every option of every config group and every experiment file composes, and the datamodule, the model
(network + criterion + metrics factory) and the Trainer instantiate from each composition.

Large networks are built on the meta device (no memory); Trainers that need a GPU or an optional package
are composed but only instantiated where the hardware / package exists (skipped with the reason).
"""

from __future__ import annotations

import importlib.util
from types import SimpleNamespace

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from gageo.config import CONF_DIR, compose_config, config_groups

GROUPS = config_groups()
# groups whose options are not selected with `group=option` on the train config
NOT_DIRECT = {"experiment", "hydra", "hydra/launcher", "callbacks", "debug", "loss_ablation"}
# groups added with `+group=option` (not in the primary defaults)
APPENDED = {"loss_ablation"}
TRAIN_GROUP_OPTIONS = [(g, o) for g, opts in GROUPS.items() if g not in NOT_DIRECT for o in opts]
EVAL_EXPERIMENTS = {"zeroshot_g2d", "zeroshot_cvogl"}
SEARCH_EXPERIMENTS = {"search_eval"}


def _override(group: str, option: str) -> str:
    # the model group has one option; `default` trainer is the base of the others
    return f"{group}={option}"


def test_groups_are_the_documented_axes():
    for group in ("data", "model", "backbone", "size", "prompt", "task_tokens", "deep_supervision",
                  "contrastive_head", "loss", "loss_ablation", "trainer", "callbacks", "logger", "paths", "hydra", "debug", "scale", "experiment"):
        assert group in GROUPS, f"conf/{group}/ is missing"
    assert set(GROUPS["backbone"]) == {"pi3", "vggt", "worldmirror"}
    assert set(GROUPS["size"]) == {"tiny", "small", "base", "large"}
    assert set(GROUPS["prompt"]) == {"all", "point", "box", "mask"}
    assert {"obj1", "obj2", "obj4"} <= set(GROUPS["task_tokens"])
    assert all(not o.isdigit() for opts in GROUPS.values() for o in opts), "numeric option names break the CLI"
    assert {"cpu", "gpu", "ddp", "fsdp", "deepspeed"} <= set(GROUPS["trainer"])
    assert {"fdr", "overfit", "limit"} <= set(GROUPS["debug"])
    assert {"ablation_loss", "ablation_task_tokens", "ablation_backbone", "paper"} <= set(GROUPS["experiment"])
    assert set(GROUPS["loss"]) == {"grounding", "contrastive", "full"}
    assert set(GROUPS["loss_ablation"]) == {"grounding", "deep_supervision", "contrastive", "full"}


def test_experiment_not_in_primary_defaults():
    shared = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "common.yaml"))  # train.yaml and eval.yaml include it
    names = [next(iter(d)).split(" ")[-1] if isinstance(d, dict) else d for d in shared["defaults"]]
    for primary in ("train", "eval"):
        assert OmegaConf.load(CONF_DIR / f"{primary}.yaml").defaults[:2] == ["_self_", "common"]
    assert "experiment" not in names and "loss_ablation" not in names and "loss" in names


@pytest.mark.parametrize(("group", "option"), TRAIN_GROUP_OPTIONS, ids=[f"{g}={o}" for g, o in TRAIN_GROUP_OPTIONS])
def test_group_option_composes(group, option, tmp_path):
    cfg = compose_config("train", [_override(group, option)], output_dir=tmp_path)
    assert cfg.hydra.runtime.choices[group] == option
    OmegaConf.to_container(cfg, resolve=True)  # every interpolation resolves
    assert str(cfg.paths.output_dir) == str(tmp_path.resolve())


def test_axis_groups_write_into_the_model(tmp_path):
    cfg = compose_config("train", ["backbone=vggt", "prompt=box", "task_tokens=obj2", "trainer.max_epochs=1",
                                   "size=small", "deep_supervision=off"], output_dir=tmp_path)
    assert cfg.model.net.settings.backbone == "vggt"
    assert cfg.model.net.backbone._target_ == "gageo.models.backbones.vggt.VGGTBackbone"
    assert cfg.model.net.settings.size == "small"
    assert cfg.model.net.settings.num_object_tokens == 2
    assert list(cfg.model.net.settings.supervision_layers) == []
    assert list(cfg.model.net.intermediate_heads.layers) == [] == list(cfg.model.net.backbone.supervision_layers)
    assert "supervision_layers" not in OmegaConf.to_container(cfg.model.criterion)  # the network's setting alone
    assert cfg.data.fixed_prompt_type == "box"
    assert cfg.trainer.max_epochs == 1
    on = compose_config("train", ["size=large"], output_dir=tmp_path)
    assert list(on.model.net.settings.supervision_layers) == [4, 11, 17]
    chosen = compose_config("train", ["size=large", "model.net.settings.supervision_layers=[2,9]",
                                      "deep_supervision=off"], output_dir=tmp_path)  # the command line wins
    assert list(chosen.model.net.settings.supervision_layers) == [2, 9]
    assert list(chosen.model.net.intermediate_heads.layers) == [2, 9]  # the parts read it from there
    vggt = compose_config("train", ["deep_supervision=on", "size=large", "backbone=vggt"], output_dir=tmp_path)
    assert list(vggt.model.net.settings.supervision_layers) == [5, 15, 23]  # the preset of this size and backbone
    assert vggt.model.net.backbone.depth == 48 and vggt.hydra.runtime.choices["size/backbone"] == "large_vggt"
    off = compose_config("train", ["deep_supervision=off", "size=large", "backbone=worldmirror"], output_dir=tmp_path)
    assert list(off.model.net.settings.supervision_layers) == [] and off.model.net.backbone.depth == 48


@pytest.mark.parametrize("size", ["tiny", "small", "base", "large"])
@pytest.mark.parametrize("backbone", ["pi3", "vggt", "worldmirror"])
def test_size_configs_take_the_supervision_layers_of_the_preset(tmp_path, size, backbone):
    """The config and ``build_gageo`` agree for every size and backbone (VGGT / WorldMirror at large have 24
    pair-layers: [5, 15, 23]), and the criterion gets one weight per supervised layer."""
    from gageo.models.presets import preset_kwargs

    cfg = compose_config("train", [f"size={size}", f"backbone={backbone}"], output_dir=tmp_path)
    expected = list(preset_kwargs(size, backbone)["supervision_layers"])
    assert list(cfg.model.net.settings.supervision_layers) == expected
    assert len(cfg.model.criterion.supervision_weights) == len(expected)
    if size == "large":
        assert expected == ([4, 11, 17] if backbone == "pi3" else [5, 15, 23])
    resolved = OmegaConf.masked_copy(cfg, [key for key in cfg if key != "hydra"])
    OmegaConf.resolve(resolved)  # in place, as `--cfg job --resolve` does
    assert list(resolved.model.net.settings.supervision_layers) == expected


def test_scale_sets_the_recipe_and_cli_wins(tmp_path):
    paper = compose_config("train", ["scale=paper"], output_dir=tmp_path)
    assert paper.model.net.settings.size == "large" and paper.data.image_size == 518
    assert paper.data.batch_size * paper.trainer.accumulate_grad_batches * paper.trainer.devices == 96
    assert paper.trainer.precision == "bf16-mixed" and paper.trainer.gradient_clip_val == 1.0
    assert paper.trainer.max_epochs == 30 and paper.model.scheduler.warmup_epochs == 5 and paper.seed == 42
    assert (paper.model.optimizer.lr_backbone, paper.model.optimizer.lr_new_tokens, paper.model.optimizer.lr_heads) \
        == (1e-5, 5e-4, 1e-4)
    assert paper.callbacks.model_checkpoint.monitor == "val/loss" and paper.model.val_prompt == "point"
    mixed = compose_config("train", ["scale=paper", "size=base"], output_dir=tmp_path)
    assert mixed.model.net.settings.size == "base"
    laptop = compose_config("train", [], output_dir=tmp_path)
    assert laptop.model.net.settings.size == "tiny" and laptop.hydra.runtime.choices.data == "synthcity"


@pytest.mark.parametrize("debug", GROUPS["debug"])
def test_debug_profiles_compose(debug, tmp_path):
    cfg = compose_config("train", [f"debug={debug}"], output_dir=tmp_path)
    assert cfg.task_name == "debug" and cfg.trainer.accelerator == "cpu"


@pytest.mark.parametrize("callbacks", GROUPS["callbacks"])
def test_callback_options_compose(callbacks, tmp_path):
    from hydra.utils import get_class
    from lightning.pytorch import Callback

    from gageo.utils.instantiate import instantiate_children

    cfg = compose_config("train", [f"callbacks={callbacks}"], output_dir=tmp_path)
    built = instantiate_children(cfg.callbacks, "callbacks")
    nodes = [node for node in (cfg.callbacks or {}).values() if node is not None and "_target_" in node]
    # one Lightning callback per configured node, of the configured class, with the configured settings
    assert len(built) == len(nodes)
    for cb, node in zip(built, nodes, strict=True):
        assert isinstance(cb, Callback) and type(cb) is get_class(node._target_), (type(cb), node._target_)
        for key, value in node.items():
            if key.startswith("_") or not hasattr(cb, key) or OmegaConf.is_config(value):
                continue
            attr = getattr(cb, key)
            if isinstance(attr, (bool, int, float, str)) or attr is None:
                expected = str(value) if key in ("dirpath",) and value is not None else value
                assert attr == expected or str(attr) == str(expected), (cb, key, attr, value)
    if callbacks == "default":
        checkpoints = [cb for cb in built if type(cb).__name__ == "ModelCheckpoint"]
        assert checkpoints and any(cb.monitor == "val/loss" and cb.mode == "min" for cb in checkpoints)
        assert any(cb.save_last for cb in checkpoints)
    if callbacks in ("none",):
        assert built == []


@pytest.mark.parametrize("experiment", GROUPS["experiment"])
def test_experiment_composes(experiment, tmp_path):
    primary = ("eval" if experiment in EVAL_EXPERIMENTS else "search" if experiment in SEARCH_EXPERIMENTS
               else "train")
    overrides = [f"+experiment={experiment}"] + (["ckpt_path=/nonexistent.ckpt"] if primary != "train" else [])
    cfg = compose_config(primary, overrides, output_dir=tmp_path)
    assert cfg.task_name == experiment
    OmegaConf.to_container(cfg, resolve=True)
    sweep = OmegaConf.select(cfg, "hydra.sweeper.params") or {}
    expected = {"ablation_loss": ("+loss_ablation", {"grounding", "deep_supervision", "contrastive", "full"}),
                "ablation_task_tokens": ("task_tokens", {"obj1", "obj2", "obj4"}),
                "ablation_backbone": ("backbone", {"pi3", "vggt", "worldmirror"})}
    if experiment in expected:
        axis, values = expected[experiment]
        assert set(str(sweep[axis]).split(",")) == values


def test_hydra_folders(tmp_path):
    cfg = compose_config("train", [])
    assert cfg.hydra.run.dir.startswith("outputs/train/runs/")
    assert cfg.hydra.sweep.dir.startswith("outputs/train/multiruns/") and OmegaConf.to_container(cfg.hydra.sweep)["subdir"] == "${hydra.job.num}"
    assert cfg.hydra.job.chdir is False


# ---------------------------------------------------------------------------- instantiation
MODEL_AXES = [f"backbone={b}" for b in GROUPS["backbone"]] + [f"size={s}" for s in GROUPS["size"]] + \
    [f"task_tokens={t}" for t in GROUPS["task_tokens"]] + [f"+loss_ablation={x}" for x in GROUPS["loss_ablation"]] + \
    [f"deep_supervision={d}" for d in GROUPS["deep_supervision"]] + ["scale=paper"]


@pytest.mark.parametrize("override", MODEL_AXES)
def test_model_instantiates(override, tmp_path):
    from gageo.engine.run import build_lit_module

    cfg = compose_config("train", [override], output_dir=tmp_path)
    if cfg.model.net.settings.size != "tiny":
        with torch.device("meta"):
            net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
        assert net.param_groups()
        return
    torch.manual_seed(0)
    lit = build_lit_module(cfg.model)
    assert set(lit.net.param_groups()) <= {"backbone", "new_tokens", "heads"}
    assert lit.uses_contrastive == ("loss_contrastive" in cfg.model.criterion.terms) == cfg.model.net.settings.contrastive
    assert set(lit.criterion.terms) == set(cfg.model.criterion.terms)
    assert lit.metrics_factory() is not lit.metrics_factory()  # a factory: fresh metric state each call


@pytest.mark.parametrize("data", GROUPS["data"])
def test_datamodule_instantiates(data, tmp_path):
    cfg = compose_config("train", [f"data={data}"], output_dir=tmp_path)
    dm = hydra.utils.instantiate(cfg.data, _convert_="partial")
    assert dm.image_size == cfg.data.image_size and dm.batch_size == cfg.data.batch_size


def _trainer_available(cfg) -> str | None:
    accel = cfg.trainer.accelerator
    if accel == "gpu" and not torch.cuda.is_available():
        return "needs a CUDA GPU"
    if "deepspeed" in str(cfg.trainer.get("strategy")).lower() and importlib.util.find_spec("deepspeed") is None:
        return "needs the deepspeed package"
    return None


@pytest.mark.parametrize("trainer", [t for t in GROUPS["trainer"] if t != "default"])
def test_trainer_instantiates(trainer, tmp_path):
    from gageo.engine.run import build_trainer

    cfg = compose_config("train", [f"trainer={trainer}"], output_dir=tmp_path)
    reason = _trainer_available(cfg)
    if reason:
        pytest.skip(reason=f"trainer={trainer} composes; instantiation {reason}")
    built = build_trainer(cfg)
    assert built.max_epochs == cfg.trainer.max_epochs


@pytest.mark.parametrize("logger", GROUPS["logger"])
def test_logger_instantiates(logger, tmp_path):
    from gageo.utils.instantiate import instantiate_children

    cfg = compose_config("train", [f"logger={logger}"], output_dir=tmp_path)
    needs = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(logger)
    if needs and importlib.util.find_spec(needs) is None:
        pytest.skip(reason=f"logger={logger} composes; instantiation needs the {needs} package")
    built = instantiate_children(cfg.logger, "logger")
    assert len(built) == (0 if logger == "none" else 1)


def test_slurm_launcher_composes(tmp_path):
    if importlib.util.find_spec("hydra_plugins") is None or \
            importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        pytest.skip(reason="hydra-submitit-launcher (optional extra `submitit`) is not installed")
    cfg = compose_config("train", ["hydra/launcher=slurm"], output_dir=tmp_path)
    assert "submitit" in cfg.hydra.launcher._target_
    assert (cfg.hydra.launcher.nodes, cfg.hydra.launcher.tasks_per_node, cfg.hydra.launcher.gpus_per_node) == (1, 1, 1)
    # the paper's 8 devices per node: one task (and GPU) per Lightning process, nodes from trainer.num_nodes
    cfg = compose_config("train", ["hydra/launcher=slurm", "scale=paper", "trainer.num_nodes=2"], output_dir=tmp_path)
    assert (cfg.hydra.launcher.nodes, cfg.hydra.launcher.tasks_per_node, cfg.hydra.launcher.gpus_per_node) == (2, 8, 8)
    cfg = compose_config("train", ["hydra/launcher=slurm", "trainer.devices=[0,1,2]"], output_dir=tmp_path)
    assert cfg.hydra.launcher.tasks_per_node == 3
    cfg = compose_config("train", ["hydra/launcher=slurm", "trainer.devices=auto"], output_dir=tmp_path)
    with pytest.raises(Exception, match="needs a number of devices per node"):  # noqa: PT011 - OmegaConf wraps it
        _ = cfg.hydra.launcher.tasks_per_node


def test_a_launchers_worker_gets_the_resolvers_by_unpickling_the_task():
    """A launcher's worker (submitit) unpickles the task function and runs it; unpickling imports the
    entry-point module, whose body registers the resolvers (``${gageo_run_name:...}`` of the run folder,
    ``${gageo_device_count:...}`` of the launcher) explicitly. Importing the engine registers nothing."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    cloudpickle = pytest.importorskip("cloudpickle", reason="comes with the submitit extra")

    from gageo.cli.eval import eval_task
    from gageo.cli.train import train_task

    src = Path(__file__).resolve().parents[1] / "src"
    for task in (train_task, eval_task):  # pickled by reference to its module, not by value
        assert task.__module__.encode() in cloudpickle.dumps(task)
    # one fresh process: importing the engine registers nothing; unpickling the task registers the resolvers
    code = ("import pickle, sys; from omegaconf import OmegaConf; import gageo.engine.run\n"
            "c = OmegaConf.create({'devices': [0, 1, 2], 'layers': '${gageo_device_count:${devices}}'})\n"
            "try:\n    c.layers\n    print('registered by the import')\nexcept Exception:\n    print('not registered')\n"
            "pickle.loads(sys.stdin.buffer.read()); print(c.layers)")
    out = subprocess.run([sys.executable, "-c", code], input=cloudpickle.dumps(train_task), capture_output=True,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(src)})
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    assert out.stdout.decode().split() == ["not", "registered", "3"]


def test_model_nodes_of_earlier_versions_build_the_same_objective(tmp_path):
    """A checkpoint's embedded ``model`` node from before the loss group listed terms (switches and
    ``weight_*``; ``loss=deep_supervision`` was grounding + deep supervision) builds today's criterion."""
    from hydra.utils import instantiate

    from gageo.config import upgrade_data_config, upgrade_model_config, upgrade_net_settings

    old_full = {"_target_": "gageo.losses.GAGeoCriterion", "weight_bbox": 5.0, "weight_giou": 2.0,
                "weight_class": 2.0, "weight_mask_bce": 2.0, "weight_mask_dice": 5.0, "weight_heatmap": 0.1,
                "weight_rotation": 0.1, "weight_contrastive": 0.1, "use_deep_supervision": True,
                "use_contrastive_loss": True, "use_rot_pos_supervision": True, "use_heatmap_loss": True,
                "supervision_layers": [1, 2, 3], "supervision_weights": [0.1, 0.3, 0.6], "smooth_rotation": True}
    old_row_b = {**old_full, "use_contrastive_loss": False, "use_rot_pos_supervision": False}
    for old, row in ((old_full, "full"), (old_row_b, "deep_supervision")):
        cfg = compose_config("train", [f"+loss_ablation={row}"], output_dir=tmp_path)
        today = instantiate(OmegaConf.to_container(cfg.model.criterion, resolve=True))
        today.bind_network(SimpleNamespace(supervision_layers=list(cfg.model.net.settings.supervision_layers)))
        upgraded = instantiate(upgrade_model_config({"criterion": old})["criterion"])
        assert (upgraded.terms, upgraded.weights, upgraded.supervision_weights) == \
            (today.terms, today.weights, today.supervision_weights), row
    current = OmegaConf.to_container(compose_config("train", [], output_dir=tmp_path).model, resolve=True)
    assert upgrade_model_config(current) == current  # today's form is left as it is
    assert upgrade_net_settings({"size": "tiny", "deep_supervision": False}) == {"size": "tiny",
                                                                                 "supervision_layers": []}
    assert upgrade_data_config({"style": "eval", "train_style": "crossview", "val_style": "crossview"}) == {
        "style": "official_test", "train_style": "official_train", "val_style": "official_train"}


def test_a_quoted_value_with_a_comma_is_one_value_as_the_readme_says(tmp_path):
    # README (Quick start): a comma in an unquoted override value makes Hydra read a sweep
    cfg = compose_config("train", ['model.weights.backbone="/w/a,b.safetensors"'], output_dir=tmp_path)
    assert cfg.model.weights.backbone == "/w/a,b.safetensors"


@pytest.mark.parametrize("size", ["tiny", "small", "base", "large"])
@pytest.mark.parametrize("backbone", ["pi3", "vggt", "worldmirror"])
def test_size_files_build_what_build_gageo_builds(tmp_path, size, backbone):
    """One source of truth for the numbers: ``conf/size/<size>.yaml`` (and ``conf/size/backbone/``) compose
    the same network as ``build_gageo`` from ``gageo.models.presets``: the same flat settings record, the same
    state-dict keys and shapes (on the meta device), and for ``tiny`` the same weights under one seed."""
    from gageo.models import build_gageo

    cfg = compose_config("train", [f"size={size}", f"backbone={backbone}"], output_dir=tmp_path)
    image_size = cfg.data.image_size
    if size == "tiny":
        torch.manual_seed(0)
        composed = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
        torch.manual_seed(0)
        built = build_gageo(size, backbone, image_size)
        theirs = built.state_dict()
        assert list(composed.state_dict()) == list(theirs)
        assert all(torch.equal(v, theirs[k]) for k, v in composed.state_dict().items())
    else:
        with torch.device("meta"):
            composed = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
            built = build_gageo(size, backbone, image_size)
        assert [(k, v.shape) for k, v in composed.state_dict().items()] == \
            [(k, v.shape) for k, v in built.state_dict().items()]
    assert composed.settings == built.settings
    assert [(k, p.requires_grad) for k, p in composed.named_parameters()] == \
        [(k, p.requires_grad) for k, p in built.named_parameters()]


def test_a_flat_model_net_of_an_earlier_checkpoint_still_builds(tmp_path):
    """Checkpoints written before the network was assembled from parts store ``model.net`` as the flat
    ``build_gageo`` node; it loads unchanged (the factory keeps the names) and builds the same network."""
    from gageo.config import upgrade_model_config
    from gageo.models import build_gageo

    flat = {"_target_": "gageo.models.build_gageo", "size": "tiny", "backbone": "pi3", "image_size": 112,
            "num_object_tokens": 2, "activation_checkpointing": False, "contrastive_all_gather": False,
            "supervision_layers": [1, 2, 3], "contrastive": True, "contrastive_key_encoder_ema": "official"}
    node = upgrade_model_config({"net": dict(flat)})["net"]
    assert node == flat
    torch.manual_seed(0)
    net = hydra.utils.instantiate(node, _convert_="partial")
    torch.manual_seed(0)
    same = build_gageo("tiny", image_size=112, num_object_tokens=2)
    assert all(torch.equal(v, same.state_dict()[k]) for k, v in net.state_dict().items())
    assert net.settings == same.settings and net.num_object_tokens == 2
    old = upgrade_model_config({"net": {**flat, "deep_supervision": False}})["net"]
    assert old["supervision_layers"] == [] and "deep_supervision" not in old


def test_old_net_keys_are_refused_naming_where_they_are_now(tmp_path):
    from gageo.engine.validation import ConfigError, validate_config

    cfg = compose_config("train", ["+model.net.image_size=112"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"model\.net\.image_size: .*model\.net\.settings\.image_size"):
        validate_config(cfg)
    cfg = compose_config("train", ["+model.net.freeze_encoder=true"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"model\.net\.settings\.freeze_encoder"):
        validate_config(cfg)
    cfg = compose_config("train", ["model.net.settings.activation_checkpointing=true",
                                   "model.net.settings.contrastive_key_encoder_ema=fp32_master"], output_dir=tmp_path)
    validate_config(cfg)
    with torch.device("meta"):
        net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    assert net.backbone.activation_checkpointing and net.contrastive_head.key_encoder_ema == "fp32_master"
