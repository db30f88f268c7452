"""Every option of every config group and every experiment file composes, and the datamodule, the model
(network + criterion + metrics factory) and the Trainer instantiate from each composition.

Large networks are built on the meta device (no memory); Trainers that need a GPU or an optional package
are composed but only instantiated where the hardware / package exists (skipped with the reason).
"""

from __future__ import annotations

import importlib.util

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from gageo.utils.config import CONF_DIR, compose_config, config_groups

GROUPS = config_groups()
# groups whose options are not selected with `group=option` on the train config
NOT_DIRECT = {"experiment", "hydra", "hydra/launcher", "callbacks", "debug"}
TRAIN_GROUP_OPTIONS = [(g, o) for g, opts in GROUPS.items() if g not in NOT_DIRECT for o in opts]
EVAL_EXPERIMENTS = {"zeroshot_g2d", "zeroshot_cvogl"}
SEARCH_EXPERIMENTS = {"search_eval"}


def _override(group: str, option: str) -> str:
    # the model group has one option; `default` trainer is the base of the others
    return f"{group}={option}"


def test_groups_are_the_documented_axes():
    for group in ("data", "model", "backbone", "size", "prompt", "task_tokens", "deep_supervision", "loss",
                  "trainer", "callbacks", "logger", "paths", "hydra", "debug", "scale", "experiment"):
        assert group in GROUPS, f"conf/{group}/ is missing"
    assert set(GROUPS["backbone"]) == {"pi3", "vggt", "worldmirror"}
    assert set(GROUPS["size"]) == {"tiny", "small", "base", "large"}
    assert set(GROUPS["prompt"]) == {"all", "point", "box", "mask"}
    assert {"obj1", "obj2", "obj4"} <= set(GROUPS["task_tokens"])
    assert all(not o.isdigit() for opts in GROUPS.values() for o in opts), "numeric option names break the CLI"
    assert {"cpu", "gpu", "ddp", "fsdp", "deepspeed"} <= set(GROUPS["trainer"])
    assert {"fdr", "overfit", "limit"} <= set(GROUPS["debug"])
    assert {"ablation_loss", "ablation_task_tokens", "ablation_backbone", "paper"} <= set(GROUPS["experiment"])


def test_experiment_not_in_primary_defaults():
    primary = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "train.yaml"))
    names = [next(iter(d)).split(" ")[-1] if isinstance(d, dict) else d for d in primary["defaults"]]
    assert "experiment" not in names and "loss" in names
    assert names.index("loss") > names.index("deep_supervision")


@pytest.mark.parametrize(("group", "option"), TRAIN_GROUP_OPTIONS, ids=[f"{g}={o}" for g, o in TRAIN_GROUP_OPTIONS])
def test_group_option_composes(group, option, tmp_path):
    cfg = compose_config("train", [_override(group, option)], output_dir=tmp_path)
    assert cfg.hydra.runtime.choices[group] == option
    OmegaConf.to_container(cfg, resolve=True)  # every interpolation resolves
    assert str(cfg.paths.output_dir) == str(tmp_path.resolve())


def test_axis_groups_write_into_the_model(tmp_path):
    cfg = compose_config("train", ["backbone=vggt", "prompt=box", "task_tokens=obj2", "trainer.max_epochs=1",
                                   "size=small", "deep_supervision=off"], output_dir=tmp_path)
    assert cfg.model.net.backbone == "vggt"
    assert cfg.model.net.size == "small"
    assert cfg.model.net.num_object_tokens == 2
    assert list(cfg.model.net.supervision_layers) == []
    assert list(cfg.model.criterion.supervision_layers) == []  # the criterion follows the network
    assert cfg.data.fixed_prompt_type == "box"
    assert cfg.trainer.max_epochs == 1
    on = compose_config("train", ["size=large"], output_dir=tmp_path)
    assert list(on.model.net.supervision_layers) == list(on.model.criterion.supervision_layers) == [4, 11, 17]
    chosen = compose_config("train", ["size=large", "model.net.supervision_layers=[2,9]"], output_dir=tmp_path)
    assert list(chosen.model.net.supervision_layers) == list(chosen.model.criterion.supervision_layers) == [2, 9]


@pytest.mark.parametrize("size", ["tiny", "small", "base", "large"])
@pytest.mark.parametrize("backbone", ["pi3", "vggt", "worldmirror"])
def test_size_configs_take_the_supervision_layers_of_the_preset(tmp_path, size, backbone):
    """The config and ``build_gageo`` agree for every size and backbone (VGGT / WorldMirror at large have 24
    pair-layers: [5, 15, 23]); the criterion follows the network."""
    from gageo.models.presets import preset_kwargs

    cfg = compose_config("train", [f"size={size}", f"backbone={backbone}"], output_dir=tmp_path)
    expected = list(preset_kwargs(size, backbone)["supervision_layers"])
    assert list(cfg.model.net.supervision_layers) == list(cfg.model.criterion.supervision_layers) == expected
    if size == "large":
        assert expected == ([4, 11, 17] if backbone == "pi3" else [5, 15, 23])
    resolved = OmegaConf.masked_copy(cfg, [key for key in cfg if key != "hydra"])
    OmegaConf.resolve(resolved)  # in place, as `--cfg job --resolve` does
    assert list(resolved.model.net.supervision_layers) == expected


def test_scale_sets_the_recipe_and_cli_wins(tmp_path):
    paper = compose_config("train", ["scale=paper"], output_dir=tmp_path)
    assert paper.model.net.size == "large" and paper.data.image_size == 518
    assert paper.data.batch_size * paper.trainer.accumulate_grad_batches * paper.trainer.devices == 96
    assert paper.trainer.precision == "bf16-mixed" and paper.trainer.gradient_clip_val == 1.0
    assert paper.trainer.max_epochs == 30 and paper.model.scheduler.warmup_epochs == 5 and paper.seed == 42
    assert (paper.model.optimizer.lr_backbone, paper.model.optimizer.lr_new_tokens, paper.model.optimizer.lr_heads) \
        == (1e-5, 5e-4, 1e-4)
    assert paper.callbacks.model_checkpoint.monitor == "val/loss" and paper.model.val_prompt == "point"
    mixed = compose_config("train", ["scale=paper", "size=base"], output_dir=tmp_path)
    assert mixed.model.net.size == "base"
    laptop = compose_config("train", [], output_dir=tmp_path)
    assert laptop.model.net.size == "tiny" and laptop.hydra.runtime.choices.data == "synthcity"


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
    expected = {"ablation_loss": ("loss", {"grounding", "deep_supervision", "contrastive", "full"}),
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
    [f"task_tokens={t}" for t in GROUPS["task_tokens"]] + [f"loss={x}" for x in GROUPS["loss"]] + \
    [f"deep_supervision={d}" for d in GROUPS["deep_supervision"]] + ["scale=paper"]


@pytest.mark.parametrize("override", MODEL_AXES)
def test_model_instantiates(override, tmp_path):
    from gageo.engine.run import build_lit_module

    cfg = compose_config("train", [override], output_dir=tmp_path)
    if cfg.model.net.size != "tiny":
        with torch.device("meta"):
            net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
        assert net.param_groups()
        return
    torch.manual_seed(0)
    lit = build_lit_module(cfg.model, seed=cfg.seed)
    assert set(lit.net.param_groups()) <= {"backbone", "new_tokens", "heads"}
    assert lit.uses_contrastive == bool(cfg.model.criterion.get("use_contrastive_loss", False))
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


def test_importing_the_engine_registers_the_preset_resolver():
    """A launcher's worker (submitit) only imports gageo.engine.run to unpickle the task; the size presets'
    ``${gageo_preset:...}`` must resolve there too."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = ("import gageo.engine.run; from omegaconf import OmegaConf; "
            "c = OmegaConf.create({'size': 'large', 'backbone': 'vggt', "
            "'layers': '${gageo_preset:supervision_layers,${size},${backbone}}'}); print(list(c.layers))")
    src = Path(__file__).resolve().parents[1] / "src"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(src)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[5, 15, 23]"
