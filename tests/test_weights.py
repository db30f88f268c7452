"""Checkpoint loading (``gageo.weights``) and conversion (``gageo.models.convert``).

No official weights exist here, so every official format is faked from small tensors with the official key
names: the reduced official GAGeo model's own weights (``vectors/tiny_model_weights.safetensors``) give the
GAGeo, π³ and SAM2 layouts; the manifests (``reference/*_state_dict.tsv``) give the full-size key sets,
checked without allocating memory.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from gageo import weights
from gageo.models import convert
from gageo.weights import (
    PI3_KEY_MAP,
    VGGT_KEY_MAP,
    WORLDMIRROR_KEY_MAP,
    KeyRule,
    WeightsError,
    load_gageo_checkpoint,
    load_mapped_state_dict,
    load_pi3_weights,
    load_sam2_prompt_encoder_weights,
    map_keys,
    read_gageo_checkpoint,
    read_weights_file,
)

# ------------------------------------------------------------------------------------------------------
# helpers


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These networks are tiny: one intra-op thread is fastest on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def read_manifest(path: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """name -> (shape, dtype) of a ``*_state_dict.tsv`` manifest."""
    rows = path.read_text().splitlines()
    assert rows[0].split("\t") == ["name", "shape", "dtype"], f"{path}: unexpected header {rows[0]!r}"
    out = {}
    for row in rows[1:]:
        name, shape, dtype = row.split("\t")
        out[name] = (tuple(int(s) for s in re.findall(r"\d+", shape)), dtype)
    return out


class TensorTree(nn.Module):
    """A module whose state dict has exactly the given names (dotted paths become nested modules)."""

    def __init__(self, tensors: dict[str, torch.Tensor]) -> None:
        super().__init__()
        for name, value in tensors.items():
            *path, leaf = name.split(".")
            module: nn.Module = self
            for part in path:
                if part not in module._modules:
                    module.add_module(part, nn.Module())
                module = module._modules[part]
            if value.is_floating_point():
                module.register_parameter(leaf, nn.Parameter(torch.zeros_like(value, dtype=torch.float32)))
            else:
                module.register_buffer(leaf, torch.zeros_like(value))


def alias_entries(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The official ``backbone.masked_blocks.*`` aliases (same tensors as ``backbone.decoder.*``)."""
    out = {}
    for key, value in state.items():
        m = re.fullmatch(r"backbone\.decoder\.(\d+)\.(.+)", key)
        if m:
            idx, rest = m.groups()
            out[f"backbone.masked_blocks.{idx}.block.{rest}"] = value
            if rest.startswith("attn."):
                out[f"backbone.masked_blocks.{idx}.masked_attn.base_attn.{rest[5:]}"] = value
    return out


@pytest.fixture(scope="module")
def tiny_state(vectors_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(vectors_dir / "tiny_model_weights.safetensors"))


def four_task_token_set(vectors_dir: Path, folder: Path) -> Path:
    """A copy of the reference set's reduced model (``tiny_model.json`` + its weights) with 4 task tokens, the
    description saying 3 object + 1 position token: a set of the same format whose split the weights leave
    open (every other tensor is the original's)."""
    folder.mkdir(parents=True, exist_ok=True)
    state = load_file(str(vectors_dir / "tiny_model_weights.safetensors"))
    queries = state["backbone.learnable_queries"]
    extra = torch.randn(1, 4, queries.shape[2], generator=torch.Generator().manual_seed(0)) * 0.02
    state["backbone.learnable_queries"] = torch.cat([queries, extra], dim=1)[:, :4].contiguous()
    save_file(state, str(folder / "tiny_model_weights.safetensors"))
    desc = json.loads((vectors_dir / "tiny_model.json").read_text())
    desc["model_kwargs"].update(num_learnable_tokens=4, num_bbox_mask_queries=3, num_heatmap_queries=1)
    (folder / "tiny_model.json").write_text(json.dumps(desc, indent=1))
    return folder


@pytest.fixture(scope="module", params=["reference", "four_task_tokens"])
def described_set(request, vectors_dir: Path, tmp_path_factory) -> tuple[dict, dict[str, torch.Tensor]]:
    """(``tiny_model.json``, its weights) of the reference set as given, and of its 4-task-token variant."""
    folder = vectors_dir if request.param == "reference" else \
        four_task_token_set(vectors_dir, tmp_path_factory.mktemp("four_task_tokens"))
    return (json.loads((folder / "tiny_model.json").read_text()),
            load_file(str(folder / "tiny_model_weights.safetensors")))


def described_split(desc: dict, state: dict[str, torch.Tensor]) -> tuple[int, int] | None:
    """The object / position split of the set's task tokens where the weights leave it open (more than 2
    tokens: every split fits the same weights), read from ``tiny_model.json``'s ``model_kwargs`` as the
    official ``train.py`` reads them; None where the weights fix it (2 tokens: 1 + 1)."""
    if state["backbone.learnable_queries"].shape[1] == 2:
        return None
    split = weights.task_token_split_from_config({"model": desc["model_kwargs"]})
    assert split is not None, "tiny_model.json names no task-token split (model_kwargs.num_*_queries)"
    return split


def official_checkpoint(tiny_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The tiny GAGeo state dict as DeepSpeed bf16 saves it: aliases present, legacy mask-head name."""
    state = {k: v.to(torch.bfloat16) if v.is_floating_point() else v.clone() for k, v in tiny_state.items()}
    state.update(alias_entries(state))
    for key in [k for k in state if ".output_hypernetwork_mlp." in k]:
        state[key.replace(".output_hypernetwork_mlp.", ".output_hypernetworks_mlps.0.")] = state.pop(key)
    return state


def bf16_round(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.to(torch.bfloat16).float() if v.is_floating_point() else v for k, v in state.items()}


class Unsafe:
    """A class that weights_only loading refuses (module-level so that pickle can find it)."""

    def __init__(self, value: int) -> None:
        self.value = value


# ------------------------------------------------------------------------------------------------------
# the official GAGeo checkpoint


def test_official_checkpoint_directory_layout_loads_strictly(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    ckpt_dir = tmp_path / "gageo"
    (ckpt_dir / "pytorch_model").mkdir(parents=True)
    payload = {"module": official_checkpoint(tiny_state), "ds_version": "0.18.2", "global_steps": 7,
               "param_shapes": [{"a": torch.Size([2, 3])}], "optimizer": None}
    torch.save(payload, ckpt_dir / "pytorch_model" / "mp_rank_00_model_states.pt")
    # a lower-priority candidate in the same directory must not be picked
    save_file({"junk": torch.zeros(1)}, str(ckpt_dir / "model.safetensors"))

    report = load_gageo_checkpoint(model, ckpt_dir)

    assert report.ok and not report.dropped and not report.allowed_missing
    assert len(report.loaded) == len(tiny_state)
    n_alias = len(alias_entries(tiny_state))
    assert n_alias == 26 * len({k.split(".")[2] for k in tiny_state if k.startswith("backbone.decoder.")})
    notes = "\n".join(report.notes)
    assert "mp_rank_00_model_states.pt" in notes and "'module'" in notes
    assert f"dropped {n_alias} backbone.masked_blocks" in notes and "checked equal" in notes
    assert "legacy mask-head" in notes and "bfloat16 -> float32" in notes
    got = model.state_dict()
    for key, value in bf16_round(tiny_state).items():
        assert got[key].dtype == (torch.float32 if value.is_floating_point() else value.dtype)
        assert torch.equal(got[key], value), key
    assert "OK" in report.summary() and "FAILED" not in str(report)


@pytest.mark.parametrize("container", ["model", "state_dict", "model_state_dict", None])
def test_official_checkpoint_containers_and_module_prefix(tmp_path, tiny_state, container):
    state = {f"module.{k}": v for k, v in tiny_state.items()}
    payload = state if container is None else {container: state, "epoch": 3}
    torch.save(payload, tmp_path / "pytorch_model.bin")
    got, notes = read_gageo_checkpoint(tmp_path)
    assert set(got) == set(tiny_state)
    assert "stripped 'module.' prefix" in notes
    assert all(torch.equal(got[k], tiny_state[k]) for k in tiny_state)


def test_alias_that_differs_from_decoder_is_refused(tmp_path, tiny_state):
    state = official_checkpoint(tiny_state)
    key = next(k for k in state if k.startswith("backbone.masked_blocks.") and ".block.mlp.fc1.weight" in k)
    state[key] = state[key].clone() + 1
    torch.save({"module": state}, tmp_path / "ckpt.pt")
    with pytest.raises(WeightsError, match="alias .* differs"):
        read_gageo_checkpoint(tmp_path / "ckpt.pt")


def test_alias_only_decoder_tensor_is_recovered(tmp_path, tiny_state):
    state = dict(tiny_state)
    state.update(alias_entries(tiny_state))
    del state["backbone.decoder.1.attn.qkv.weight"]
    torch.save({"module": state}, tmp_path / "ckpt.pt")
    got, notes = read_gageo_checkpoint(tmp_path / "ckpt.pt")
    assert torch.equal(got["backbone.decoder.1.attn.qkv.weight"], tiny_state["backbone.decoder.1.attn.qkv.weight"])
    assert not any("masked_blocks" in k for k in got)
    assert any("taken from their alias" in n for n in notes)


def test_missing_unexpected_and_mismatched_keys_fail_without_touching_the_model(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = dict(tiny_state)
    missing_key = "bbox_head.class_embed.bias"
    del state[missing_key]
    state["bbox_head.extra.weight"] = torch.ones(3)
    # a file tensor one wider than the model's (both shapes taken from the model under test)
    wrong_key = "heatmap_head.query_to_weight.weight"
    model_shape = tuple(model.state_dict()[wrong_key].shape)
    file_shape = (*model_shape[:-1], model_shape[-1] + 1)
    state[wrong_key] = torch.ones(file_shape)
    save_file(state, str(tmp_path / "model.safetensors"))

    with pytest.raises(WeightsError) as err:
        load_gageo_checkpoint(model, tmp_path)
    text = str(err.value)
    assert "FAILED" in text and missing_key in text and "bbox_head.extra.weight" in text
    assert f"{wrong_key}: {file_shape} vs {model_shape}" in text
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())

    report = load_gageo_checkpoint(model, tmp_path, strict=False, dry_run=True)
    assert report.missing == [missing_key]
    assert report.unexpected == ["bbox_head.extra.weight"]
    assert report.mismatched == [(wrong_key, file_shape, model_shape)]


def test_allow_lists_turn_failures_into_reported_drops(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    state = {k: v for k, v in tiny_state.items() if not k.startswith("contrastive_head.")}
    state["ema_shadow.weight"] = torch.ones(2)
    save_file(state, str(tmp_path / "model.safetensors"))
    report = load_gageo_checkpoint(
        model, tmp_path,
        extra_allow_missing=[KeyRule(r"contrastive_head\..*", "trained without the contrastive loss")],
        extra_allow_unexpected=[r"ema_shadow\..*"],
    )
    assert report.ok
    n_contrastive = sum(k.startswith("contrastive_head.") for k in tiny_state)
    assert len(report.allowed_missing) == n_contrastive
    assert {r for _, r in report.allowed_missing} == {"trained without the contrastive loss"}
    assert report.dropped == [("ema_shadow.weight", "allowed by the caller")]
    assert f"allowed missing ({n_contrastive})" in report.summary()


def test_pickle_needs_explicit_opt_in(tmp_path, tiny_state):
    path = tmp_path / "mp_rank_00_model_states.pt"
    torch.save({"module": dict(tiny_state), "ds_config": Unsafe(3)}, path)
    with pytest.raises(WeightsError, match="allow_pickle=True"):
        read_weights_file(path)
    with pytest.raises(WeightsError, match="allow_pickle"):
        read_gageo_checkpoint(path)
    raw = read_weights_file(path, allow_pickle=True)
    assert isinstance(raw["ds_config"], Unsafe) and raw["ds_config"].value == 3
    got, _ = read_gageo_checkpoint(path, allow_pickle=True)
    assert set(got) == set(tiny_state)


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        read_weights_file(tmp_path / "absent.safetensors")
    (tmp_path / "broken.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(WeightsError, match="broken.safetensors"):
        read_weights_file(tmp_path / "broken.safetensors")
    with pytest.raises(WeightsError, match="no GAGeo checkpoint inside"):
        read_gageo_checkpoint(tmp_path)
    torch.save({"optimizer": {"lr": 1.0}, "epoch": 1}, tmp_path / "pytorch_model.bin")
    with pytest.raises(WeightsError, match="no weights found"):
        read_gageo_checkpoint(tmp_path)


# ------------------------------------------------------------------------------------------------------
# π³, SAM2


def pi3_file_from_tiny(tiny_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """π³-named tensors (official π³ prefixes) taken from the tiny GAGeo weights, plus the point / conf
    decoders that GAGeo drops."""
    inverse = [(dst, src) for src, dst in PI3_KEY_MAP]
    out = {}
    for key, value in tiny_state.items():
        for dst, src in inverse:
            if (dst.endswith(".") and key.startswith(dst)) or key == dst:
                out[src + key[len(dst):] if dst.endswith(".") else src] = value.clone()
                break
    out["point_decoder.projects.weight"] = torch.ones(4, 8)
    out["point_head.proj.weight"] = torch.ones(4, 4)
    out["conf_decoder.blocks.0.norm1.weight"] = torch.ones(4)
    out["conf_head.proj.bias"] = torch.ones(1)
    return out


def test_pi3_loader_fills_backbone_and_camera_head_and_drops_dense_heads(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    pi3 = pi3_file_from_tiny(tiny_state)
    save_file(pi3, str(tmp_path / "model.safetensors"))
    report = load_pi3_weights(model, tmp_path / "model.safetensors")
    assert report.ok
    expected = [k for k in tiny_state if re.match(
        r"backbone\.(encoder\.|decoder\.|register_token|image_)|camera_head\.", k)]
    assert sorted(report.loaded) == sorted(expected)
    assert {k for k, _ in report.dropped} == {"point_decoder.projects.weight", "point_head.proj.weight",
                                             "conf_decoder.blocks.0.norm1.weight", "conf_head.proj.bias"}
    got = model.state_dict()
    assert all(torch.equal(got[k], tiny_state[k]) for k in expected)
    # outside the scope: the GAGeo-only parts stay as they were
    assert torch.count_nonzero(got["backbone.learnable_queries"]) == 0
    assert torch.count_nonzero(got["bbox_head.class_embed.weight"]) == 0


def test_pi3_loader_options_and_failures(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    pi3 = pi3_file_from_tiny(tiny_state)
    del pi3["image_mean"], pi3["image_std"]
    save_file(pi3, str(tmp_path / "no_consts.safetensors"))
    report = load_pi3_weights(model, tmp_path / "no_consts.safetensors", camera_head=False)
    assert report.ok
    assert {k for k, _ in report.allowed_missing} == {"backbone.image_mean", "backbone.image_std"}
    assert not any(k.startswith("camera_head.") for k in report.loaded)
    assert any(k.startswith("camera_decoder.") for k, _ in report.dropped)

    broken = pi3_file_from_tiny(tiny_state)
    del broken["decoder.3.ls2.gamma"]
    broken["decoder.0.attn.qkv.weight"] = torch.zeros(3, 3)
    broken["decoder_extra.weight"] = torch.zeros(1)
    save_file(broken, str(tmp_path / "broken.safetensors"))
    with pytest.raises(WeightsError) as err:
        load_pi3_weights(model, tmp_path / "broken.safetensors")
    text = str(err.value)
    assert "backbone.decoder.3.ls2.gamma" in text and "decoder_extra.weight" in text
    assert "backbone.decoder.0.attn.qkv.weight: (3, 3) vs" in text


def test_sam2_prompt_encoder_loader(tmp_path, tiny_state):
    model = TensorTree(tiny_state)
    sam_keys = [k for k in tiny_state if re.match(
        r"prompt_encoder\.(pe_layer|point_embeddings|not_a_point_embed|mask_downscaling|no_mask_embed)\.", k)]
    assert len(sam_keys) == 17
    sam_state = {"sam_" + k: tiny_state[k] + 1 for k in sam_keys}
    sam_state["image_encoder.trunk.pos_embed"] = torch.zeros(1, 4)
    sam_state["sam_mask_decoder.iou_token.weight"] = torch.zeros(1, 4)
    torch.save({"model": sam_state}, tmp_path / "sam2.1_hiera_large.pt")
    report = load_sam2_prompt_encoder_weights(model, tmp_path / "sam2.1_hiera_large.pt")
    assert report.ok and sorted(report.loaded) == sorted(sam_keys) and len(report.dropped) == 2
    assert torch.equal(model.state_dict()[sam_keys[0]], tiny_state[sam_keys[0]] + 1)
    assert torch.count_nonzero(model.state_dict()["prompt_encoder.sparse_proj.0.weight"]) == 0

    del sam_state["sam_prompt_encoder.no_mask_embed.weight"]
    torch.save({"model": sam_state}, tmp_path / "partial.pt")
    with pytest.raises(WeightsError, match="prompt_encoder.no_mask_embed.weight"):
        load_sam2_prompt_encoder_weights(model, tmp_path / "partial.pt")


# ------------------------------------------------------------------------------------------------------
# full-size key maps against the manifests (names and shapes only)


def test_pi3_key_map_covers_every_key_gageo_takes(reference_dir):
    pi3 = read_manifest(reference_dir / "pi3_state_dict.tsv")
    gageo = read_manifest(reference_dir / "gageo_state_dict.tsv")
    mapped, unmatched = map_keys(pi3, PI3_KEY_MAP)
    backbone = [k for k in mapped.values() if k.startswith("backbone.")]
    camera = [k for k in mapped.values() if k.startswith("camera_head.")]
    assert (len(backbone), len(camera)) == (994, 84)  # research/gageo_official.md §8.1
    for src, dst in mapped.items():
        assert dst in gageo, f"{src} -> {dst} is not a GAGeo key"
        assert gageo[dst][0] == pi3[src][0], f"{src}: shape {pi3[src][0]} vs GAGeo {gageo[dst][0]}"
    assert unmatched and all(
        any(rule.matches(k) for rule in weights.PI3_DROPPED) for k in unmatched
    ), "every π³ key GAGeo does not take is dropped by a documented rule"
    # and every GAGeo key of π³ origin is covered
    pi3_origin = [k for k in gageo if re.match(
        r"backbone\.(encoder\.|decoder\.|register_token|image_)|camera_head\.", k)]
    assert sorted(pi3_origin) == sorted(mapped.values())


@pytest.mark.parametrize(
    "manifest,key_map,dropped",
    [("vggt_state_dict.tsv", VGGT_KEY_MAP, weights.VGGT_DROPPED),
     ("worldmirror_state_dict.tsv", WORLDMIRROR_KEY_MAP, weights.WORLDMIRROR_DROPPED)],
)
def test_aggregator_key_maps_route_every_official_key(reference_dir, manifest, key_map, dropped):
    official = read_manifest(reference_dir / manifest)
    mapped, unmatched = map_keys(official, key_map)
    assert all(any(rule.matches(k) for rule in dropped) for k in unmatched), [
        k for k in unmatched if not any(rule.matches(k) for rule in dropped)][:5]
    assert len(set(mapped.values())) == len(mapped)
    assert all(v.startswith("backbone.") for v in mapped.values())
    # the aggregator is taken whole: encoder (minus mask_token), 24 + 24 blocks, special tokens
    n_blocks = sum(".frame_blocks." in k or ".global_blocks." in k for k in official)
    assert sum(".frame_blocks." in v or ".global_blocks." in v for v in mapped.values()) == n_blocks
    assert {"backbone.camera_token", "backbone.register_token"} <= set(mapped.values())


# ------------------------------------------------------------------------------------------------------
# conversion


def test_convert_official_checkpoint_round_trips(tmp_path, described_set):
    desc, tiny_state = described_set
    src = tmp_path / "official"
    (src / "pytorch_model").mkdir(parents=True)
    torch.save({"module": official_checkpoint(tiny_state)}, src / "pytorch_model" / "mp_rank_00_model_states.pt")
    dst = tmp_path / "converted"
    split = described_split(desc, tiny_state)
    split_args = [] if split is None else ["--num-object-tokens", str(split[0]), "--num-position-tokens", str(split[1])]
    if split is not None:  # the weights leave the split open: refused (a clean error, nothing written)
        assert convert.main([str(src), str(dst)]) == 1 and not dst.exists()
    rc = convert.main([str(src), str(dst), *split_args])  # with the strict meta-device check
    assert rc == 0
    settings = json.loads((dst / "gageo_config.json").read_text())
    assert settings["format"] == "gageo-converted-v1" and settings["num_tensors"] == len(tiny_state)
    assert any("checked against the network" in n for n in settings["conversion_notes"])
    if split is not None:
        assert (settings["task_tokens"]["num_object_tokens"], settings["task_tokens"]["num_position_tokens"]) == split
    written = load_file(str(dst / "model.safetensors"))
    assert set(written) == set(tiny_state)
    assert all(written[k].dtype == torch.float32 for k in written if written[k].is_floating_point())
    # the converted directory is itself a valid checkpoint for the loader
    model = TensorTree(tiny_state)
    report = load_gageo_checkpoint(model, dst)
    assert report.ok and len(report.loaded) == len(tiny_state)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in bf16_round(tiny_state).items())
    # no silent overwrite; bad input is a clean error, not a trace
    assert convert.main([str(src), str(dst), "--no-check", *split_args]) == 1
    assert convert.main([str(tmp_path / "absent"), str(tmp_path / "out")]) == 1
    # and the config entry point takes the converted checkpoint too
    reports = weights.load_pretrained(TensorTree(tiny_state), checkpoint=dst)
    assert [r.kind for r in reports] == ["gageo"] and reports[0].ok


def test_inferred_settings_match_the_tiny_model_description(described_set):
    desc, tiny_state = described_set
    kw = desc["model_kwargs"]
    split = described_split(desc, tiny_state)
    if split is None:  # 2 task tokens: the weights fix the split
        settings = weights.infer_gageo_settings(tiny_state)
        assert "weights" in settings["task_tokens"]["from"]
    else:  # the weights leave it open: refused without a split, read from the description with it
        with pytest.raises(WeightsError, match=r"holds \d+ task tokens, and nothing in the weights tells"):
            weights.infer_gageo_settings(tiny_state)
        settings = weights.infer_gageo_settings(tiny_state, run_config={"model": kw})
        assert settings["task_tokens"]["from"] == "run config"
    got, dims = settings["gageo_kwargs"], desc["tiny_cfg"]
    assert got["supervision_layers"] == kw["supervision_layers"]
    assert got["contrastive"] is kw["contrastive"]
    assert got["contrastive_proj_dim"] == kw["contrastive_proj_dim"]
    assert got["contrastive_queue_size"] == kw["contrastive_queue_size"]
    assert (got["num_object_tokens"], got["num_position_tokens"]) == \
        weights.task_token_split_from_config({"model": kw}) == (split or (1, 1))
    assert got["sam_embed_dim"] == kw["sam_embed_dim"] and got["patch_size"] == kw["patch_size"]
    assert (got["embed_dim"], got["depth"], got["num_heads"]) == (dims["dim"], dims["dec_depth"], dims["dec_heads"])
    assert (got["encoder_dim"], got["encoder_depth"]) == (dims["dim"], dims["enc_depth"])
    assert got["camera_out_dim"] == desc["camera_head_out_dim"]
    assert set(settings["undetermined"]) >= {"encoder_heads", "camera_heads", "image_size"}
    # the settings rebuild a network that the weights fit strictly (checked on the meta device)
    report = load_mapped_state_dict(convert.build_network_for_settings(settings), tiny_state,
                                    key_map=None, scope=None, dry_run=True)
    assert report.ok and len(report.loaded) == len(tiny_state)


def test_gageo_manifest_settings_rebuild_the_official_large_network(reference_dir):
    gageo = read_manifest(reference_dir / "gageo_state_dict.tsv")
    fake = {k: torch.empty(shape, device="meta", dtype=torch.int64 if dtype == "int64" else torch.float32)
            for k, (shape, dtype) in gageo.items()}
    canonical, notes = read_gageo_checkpoint({"module": fake}, check_aliases=False)
    assert len(canonical) == len(gageo) - 936 and any("dropped 936" in n for n in notes)
    settings = weights.infer_gageo_settings(canonical)
    got = settings["gageo_kwargs"]
    assert (got["embed_dim"], got["depth"], got["num_heads"], got["image_size"]) == (1024, 36, 16, 518)
    assert got["supervision_layers"] == [4, 11, 17] and got["num_object_tokens"] == 1
    report = load_mapped_state_dict(convert.build_network_for_settings(settings), canonical,
                                    key_map=None, scope=None, dry_run=True)
    assert report.ok and len(report.loaded) == len(gageo) - 936


# the task-token split: (1, Qb + Qh, D) learnable queries, and no other shape depends on Qb / Qh
TOKEN_SPLITS = [(1, 1), (2, 1), (2, 2), (4, 1), (3, 1)]


def tiny_gageo(n_object: int, n_position: int, device: str = "cpu"):
    from gageo.models import build_gageo

    with torch.device(device):
        return build_gageo("tiny", num_object_tokens=n_object, num_position_tokens=n_position)


def n_task_other(n_object: int, n_position: int) -> int:
    """Another valid number of object tokens for the same token count."""
    return n_object - 1 if n_object > 1 else n_object + 1


def official_run_config(n_object: int, n_position: int) -> str:
    """The model part of an official ``config.yaml`` (as ``train.py`` writes it to its output_dir)."""
    return (f"model:\n  decoder_size: large\n  num_bbox_mask_queries: {n_object}\n"
            f"  num_heatmap_queries: {n_position}\n  num_learnable_tokens: 2\n  use_deep_supervision: true\n")


@pytest.mark.parametrize(("n_object", "n_position"), TOKEN_SPLITS, ids=[f"{b}+{h}" for b, h in TOKEN_SPLITS])
def test_task_token_split_comes_from_the_caller_or_config_not_the_weights(n_object, n_position):
    state = tiny_gageo(n_object, n_position, "meta").state_dict()
    n_task = n_object + n_position
    assert tuple(state["backbone.learnable_queries"].shape[:2]) == (1, n_task)
    # every other split of the same token count has exactly the same keys and shapes
    shapes = {k: tuple(v.shape) for k, v in state.items()}
    for other in range(1, n_task):
        alt = tiny_gageo(other, n_task - other, "meta").state_dict()
        assert {k: tuple(v.shape) for k, v in alt.items()} == shapes

    def split_of(settings):
        kw = settings["gageo_kwargs"]
        assert (settings["task_tokens"]["num_object_tokens"], settings["task_tokens"]["num_position_tokens"]) == (
            kw["num_object_tokens"], kw["num_position_tokens"])
        return kw["num_object_tokens"], kw["num_position_tokens"]

    if n_task == 2:  # both kinds need a token: 1 + 1 is the only reading
        settings = weights.infer_gageo_settings(state)
        assert split_of(settings) == (1, 1) and "weights" in settings["task_tokens"]["from"]
    else:
        with pytest.raises(WeightsError, match=rf"ckpt\.pt: .*holds {n_task} task tokens.*num_object_tokens=Qb"):
            weights.infer_gageo_settings(state, source="ckpt.pt")
    given = [dict(num_object_tokens=n_object, num_position_tokens=n_position),
             dict(num_object_tokens=n_object), dict(num_position_tokens=n_position),
             dict(run_config={"model": {"num_bbox_mask_queries": n_object, "num_heatmap_queries": n_position}}),
             dict(run_config={"model": {"net": {"num_object_tokens": n_object,
                                                "num_position_tokens": n_position}}})]
    for kwargs in given:
        settings = weights.infer_gageo_settings(state, **kwargs)
        assert split_of(settings) == (n_object, n_position), kwargs
        net = convert.build_network_for_settings(settings)
        assert (net.num_object_tokens, net.num_position_tokens) == (n_object, n_position)
        report = load_mapped_state_dict(net, state, key_map=None, scope=None, dry_run=True)
        assert report.ok and len(report.loaded) == len(state)
    with pytest.raises(WeightsError, match=f"{n_object + 1} object .* does not fit.*{n_task} task tokens"):
        weights.infer_gageo_settings(state, num_object_tokens=n_object + 1, num_position_tokens=n_position)


@pytest.mark.parametrize(("model_cfg", "split"), [
    ({"num_bbox_mask_queries": 3, "num_heatmap_queries": 1}, (3, 1)),
    ({"num_heatmap_queries": 3}, (1, 3)),  # train.py: a missing num_bbox_mask_queries means 1
    ({"num_bbox_mask_queries": None, "num_learnable_tokens": 4}, (3, 1)),  # the model's legacy rule
    ({"num_bbox_mask_queries": None, "num_learnable_tokens": 4, "num_heatmap_queries": 2}, (2, 2)),
    ({"net": {"num_object_tokens": 2, "num_position_tokens": 2}}, (2, 2)),  # gageo's resolved config
    ({"decoder_size": "large"}, None),  # names no split
])
def test_task_token_split_from_config_reads_the_official_keys(tmp_path, model_cfg, split):
    assert weights.task_token_split_from_config({"model": model_cfg}) == split
    file = tmp_path / "config.yaml"
    file.write_text(json.dumps({"model": model_cfg}))  # JSON is YAML
    assert weights.task_token_split_from_config(file) == split


@pytest.mark.parametrize(("n_object", "n_position"), [(2, 2), (3, 1)], ids=["2+2", "3+1"])
def test_official_run_config_beside_the_checkpoint_fixes_the_split(tmp_path, n_object, n_position):
    from gageo.inference.errors import CheckpointMismatchError
    from gageo.inference.network import load_network
    from gageo.models.presets import preset_kwargs

    torch.manual_seed(0)
    net = tiny_gageo(n_object, n_position).eval()
    state = net.state_dict()
    # the official output layout: <output_dir>/config.yaml, <output_dir>/<tag>/pytorch_model/mp_rank_00_...
    out = tmp_path / "runs" / "gageo"
    (out / "best" / "pytorch_model").mkdir(parents=True)
    torch.save({"module": state}, out / "best" / "pytorch_model" / "mp_rank_00_model_states.pt")

    # without the config (nor a split given) a checkpoint with more than 2 task tokens is refused
    with pytest.raises(CheckpointMismatchError, match=r"mp_rank_00_model_states\.pt: .*4 task tokens.*"
                                                      r"\+net\.num_object_tokens=Qb.*config\.yaml"):
        load_network(out / "best")
    with pytest.raises(WeightsError, match="4 task tokens"):  # one family with the converters' errors
        load_network(out / "best")
    with pytest.raises(WeightsError, match="4 task tokens"):
        weights.convert_gageo_checkpoint(out / "best", tmp_path / "no_config")
    # a split given by the caller is enough
    # what the weights cannot tell besides the split (infer_gageo_settings' `undetermined`)
    preset = preset_kwargs("tiny", "pi3")
    size = {"image_size": net.image_size, "encoder_heads": preset["encoder_heads"],
            "camera_heads": preset["camera_heads"]}
    given = load_network(out / "best", {"num_position_tokens": n_position, **size})
    assert (given.net.num_object_tokens, given.net.num_position_tokens) == (n_object, n_position)

    # a config that disagrees with the weights is refused, naming it
    (out / "config.yaml").write_text(official_run_config(1, 1))
    with pytest.raises(CheckpointMismatchError, match=r"run config .*config\.yaml.*1 object \+ 1 position"):
        load_network(out / "best")

    (out / "config.yaml").write_text(official_run_config(n_object, n_position))
    assert weights.find_official_run_config(out / "best") == out / "config.yaml"
    loaded = load_network(out / "best", size)
    assert loaded.kind == "official"
    assert (loaded.net.num_object_tokens, loaded.net.num_position_tokens) == (n_object, n_position)
    dst = tmp_path / "converted"
    settings = weights.convert_gageo_checkpoint(out / "best", dst,
                                                model_factory=convert.build_network_for_settings)
    assert settings["task_tokens"] == {"num_object_tokens": n_object, "num_position_tokens": n_position,
                                       "from": f"run config {out / 'config.yaml'}"}
    written = json.loads((dst / "gageo_config.json").read_text())["gageo_kwargs"]
    assert (written["num_object_tokens"], written["num_position_tokens"]) == (n_object, n_position)
    converted = load_network(dst, size)
    assert converted.kind == "converted" and converted.net.num_object_tokens == n_object

    # the split changes the outputs, so a wrong guess would not be a harmless relabelling
    s = net.image_size
    inputs = {"query_image": torch.rand(1, 3, s, s), "reference_image": torch.rand(1, 3, s, s),
              "prompt_type": "point", "prompt_point": torch.tensor([[s * 0.4, s * 0.6]])}
    wrong = load_network(out / "best", {"num_object_tokens": n_task_other(n_object, n_position), **size})
    with torch.no_grad():
        ref = net(inputs)
        for candidate in (loaded, given, converted):
            out_c = candidate.net(inputs)
            for key in ("pred_boxes", "heatmap_logits", "position"):
                torch.testing.assert_close(out_c[key], ref[key], msg=lambda m, k=key: f"{k}: {m}")
        out_w = wrong.net(inputs)
    assert out_w["pred_boxes"].shape != ref["pred_boxes"].shape or not torch.allclose(
        out_w["heatmap_logits"], ref["heatmap_logits"])


def test_load_mapped_state_dict_rejects_two_keys_onto_one(tiny_state):
    model = TensorTree({"a.weight": torch.zeros(2)})
    with pytest.raises(WeightsError, match="two file keys map onto a.weight"):
        load_mapped_state_dict(model, {"x.weight": torch.ones(2), "y.weight": torch.ones(2)},
                               key_map=[("x.", "a."), ("y.", "a.")], scope=None)


# ------------------------------------------------------------------------------------------------------
# the real network: the reduced official model through the official-checkpoint loader


def tiny_reference_network(cfg: dict):
    """GAGeo with the hyper-parameters recorded in ``tiny_model.json`` (nothing hard-coded here)."""
    from gageo.models import build_gageo

    dims, kw = cfg["tiny_cfg"], cfg["model_kwargs"]
    return build_gageo(  # the official layout's defaults ("large") for what the file does not record
        "large", image_size=kw["img_size"], patch_size=kw["patch_size"], encoder_dim=dims["dim"],
        encoder_depth=dims["enc_depth"], encoder_heads=dims["enc_heads"], embed_dim=dims["dim"],
        depth=dims["dec_depth"], num_heads=dims["dec_heads"], num_object_tokens=kw["num_bbox_mask_queries"],
        num_position_tokens=kw["num_heatmap_queries"], supervision_layers=kw["supervision_layers"],
        mask_inject_mode=kw["mask_inject_mode"], use_global_attn_mask=kw["use_global_attn_mask"],
        contrastive=kw["contrastive"], contrastive_proj_dim=kw["contrastive_proj_dim"],
        contrastive_queue_size=kw["contrastive_queue_size"], sam_embed_dim=kw["sam_embed_dim"],
        camera_out_dim=cfg["camera_head_out_dim"], camera_heads=cfg["camera_decoder_heads"],
    )


def test_official_layout_checkpoint_reproduces_the_reduced_official_model(tmp_path, vectors_dir, tiny_state):
    cfg = json.loads((vectors_dir / "tiny_model.json").read_text())
    io = load_file(str(vectors_dir / "tiny_model_io.safetensors"))
    # the official DeepSpeed layout, fp32 (so that the comparison is with the stored outputs, not bf16)
    state = dict(tiny_state)
    state.update(alias_entries(tiny_state))
    for key in [k for k in state if ".output_hypernetwork_mlp." in k]:
        state[key.replace(".output_hypernetwork_mlp.", ".output_hypernetworks_mlps.0.")] = state.pop(key)
    assert len(state) == cfg["state_dict_entries_incl_aliases"]
    (tmp_path / "pytorch_model").mkdir()
    torch.save({"module": state, "global_steps": 1}, tmp_path / "pytorch_model" / "mp_rank_00_model_states.pt")

    torch.manual_seed(0)
    model = tiny_reference_network(cfg).eval()
    report = load_gageo_checkpoint(model, tmp_path)
    assert report.ok and len(report.loaded) == cfg["weights_file_keys"]

    inputs = {"query_image": io["in.front_u8"].float() / 255, "reference_image": io["in.sat_u8"].float() / 255,
              "prompt_type": "point", "prompt_point": io["in.point_coords"][:, 0]}
    with torch.no_grad():
        out = model(inputs)
    # README tolerances: boxes / position / rotation atol 1e-5; heatmap logits 5e-4; the rest 1e-4 + 1e-4
    tight = ("pred_boxes", "bbox_scores", "position", "rotation_matrix", "yaw", "pitch", "roll")
    compared = []
    for key, value in out.items():
        ref = io.get(f"out.point.{key}")
        if ref is None or not isinstance(value, torch.Tensor):
            continue
        atol, rtol = (1e-5, 0.0) if key in tight else (5e-4, 1e-4) if key == "heatmap_logits" else (1e-4, 1e-4)
        torch.testing.assert_close(value, ref, atol=atol, rtol=rtol, msg=lambda m, k=key: f"{k}: {m}")
        compared.append(key)
    assert {"pred_boxes", "mask_logits", "heatmap_logits", "position", "rotation_matrix"} <= set(compared)


# ------------------------------------------------------------------------------------------------------
# the encoder alone (DINOv2 files, or the encoder part of any official file)


def test_encoder_loader_reads_dinov2_and_encoder_parts_of_other_files(tmp_path, tiny_state):
    encoder = {k.removeprefix("backbone.encoder."): v for k, v in tiny_state.items()
               if k.startswith("backbone.encoder.")}
    dim = encoder["cls_token"].shape[-1]
    depth = len({k.split(".")[1] for k in encoder if k.startswith("blocks.")})
    # bare DINOv2 checkpoint (with its mask_token), plain and chunked block names
    torch.save({**encoder, "mask_token": torch.zeros(1, dim)}, tmp_path / "dinov2_vits14_reg4_pretrain.pth")
    chunked = {re.sub(r"^blocks\.(\d+)\.", lambda m: f"blocks.0.{m.group(1)}.", k): v for k, v in encoder.items()}
    torch.save(chunked, tmp_path / "chunked.pth")
    for name in ("dinov2_vits14_reg4_pretrain.pth", "chunked.pth"):
        model = TensorTree(tiny_state)
        report = weights.load_encoder_weights(model, tmp_path / name)
        assert report.ok and len(report.loaded) == len(encoder) == 7 + 14 * depth  # tokens, embed, norm + blocks
        assert all(torch.equal(model.state_dict()[f"backbone.encoder.{k}"], v) for k, v in encoder.items())
    assert any("chunked" in n for n in report.notes)
    # the encoder part of a π³ file and of a whole GAGeo state dict
    model = TensorTree(tiny_state)
    report = weights.load_encoder_weights(model, pi3_file_from_tiny(tiny_state))
    assert report.ok and len(report.loaded) == len(encoder)
    assert {r for _, r in report.dropped} == {"not part of the image encoder"}
    report = weights.load_encoder_weights(model, dict(tiny_state), dry_run=True)
    assert report.ok and "backbone.encoder." in report.notes[0]
    # a bare file with something unknown fails; a file without an encoder is a clear error
    torch.save({**encoder, "head.weight": torch.zeros(3, dim)}, tmp_path / "classifier.pth")
    with pytest.raises(WeightsError, match="head.weight"):
        weights.load_encoder_weights(model, tmp_path / "classifier.pth")
    with pytest.raises(WeightsError, match="no DINOv2 encoder found"):
        weights.load_encoder_weights(model, {"decoder.0.norm1.weight": torch.ones(2)})


def test_engine_loader_names_exist():
    """``gageo.engine.run.load_configured_weights`` calls these by name with ``(net, path)``."""
    for name in ("load_gageo_checkpoint", "load_backbone_weights", "load_encoder_weights",
                 "load_sam2_prompt_encoder_weights"):
        assert callable(getattr(weights, name)) and name in weights.__all__


def test_one_generic_loader_reads_the_sources_table(tmp_path, tiny_state):
    """Every per-source loader is ``load_source_weights`` with that source's row of ``SOURCES``; the table
    also names the backbone files (``BACKBONE_FILE_MARKERS``) and the network prefixes conversion reads."""
    assert set(weights.SOURCES) == {"pi3", "vggt", "worldmirror", "sam2", "encoder"}
    assert set(weights.BACKBONE_SOURCES) == {"pi3", "vggt", "worldmirror"}
    assert weights.BACKBONE_FILE_MARKERS == {"visual_geometry_transformer": "worldmirror", "aggregator": "vggt",
                                             "point_decoder": "pi3", "camera_decoder": "pi3"}
    assert weights.SOURCES["pi3"].network_prefix("decoder") == "backbone.decoder."
    pi3 = pi3_file_from_tiny(tiny_state)
    a, b = TensorTree(tiny_state), TensorTree(tiny_state)
    ra = load_pi3_weights(a, pi3, camera_head=False)
    rb = weights.load_source_weights(b, "pi3", pi3, parts={"camera_head": False})
    assert ra == rb and all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in ra.loaded)
    with pytest.raises(WeightsError, match="unknown weights source 'dust3r'"):
        weights.load_source_weights(a, "dust3r", pi3)
    with pytest.raises(WeightsError, match=r"no optional part\(s\) \['priors'\]"):
        weights.load_source_weights(a, "pi3", pi3, parts={"priors": True})


def test_one_error_family():
    """Every weight / checkpoint error is a ``WeightsError``; the file-reading ones keep their own types."""
    for err in (weights.CheckpointFileError, weights.UnsafeCheckpointError, weights.CheckpointReadError):
        assert issubclass(err, WeightsError)


def test_convert_command_takes_the_task_token_split(tmp_path, capsys):
    torch.manual_seed(0)
    state = tiny_gageo(3, 1).state_dict()
    src = tmp_path / "official" / "pytorch_model"
    src.mkdir(parents=True)
    torch.save({"module": state}, src / "mp_rank_00_model_states.pt")  # no config.yaml beside it

    assert convert.main([str(src), str(tmp_path / "unsplit")]) == 1  # 4 task tokens: the split is needed
    assert "4 task tokens" in capsys.readouterr().err
    assert convert.main([str(src), str(tmp_path / "misfit"), "--num-object-tokens", "2",
                         "--num-position-tokens", "1"]) == 1  # 2 + 1 != 4
    assert "does not fit the weights" in capsys.readouterr().err

    for flags, name in ((["--num-object-tokens", "3"], "objects"), (["--num-position-tokens", "1"], "positions"),
                        (["--num-object-tokens", "3", "--num-position-tokens", "1"], "both")):
        dst = tmp_path / name
        assert convert.main([str(src), str(dst), *flags]) == 0, flags  # with the strict meta-device check
        written = json.loads((dst / "gageo_config.json").read_text())
        assert written["task_tokens"] == {"num_object_tokens": 3, "num_position_tokens": 1, "from": "given"}
        kwargs = written["gageo_kwargs"]
        assert (kwargs["num_object_tokens"], kwargs["num_position_tokens"]) == (3, 1)
        assert set(load_file(str(dst / "model.safetensors"))) == set(state)
