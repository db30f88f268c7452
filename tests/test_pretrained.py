"""``gageo.from_pretrained`` / ``save_pretrained``: a saved folder reloads to the same weights; a gageo
Lightning checkpoint, an official GAGeo checkpoint and an official π³ backbone file each become a network;
a Hugging Face repo id resolves from an offline, pre-populated hub cache (the release's
``gageo/mp_rank_00_model_states.pt`` layout converted once, a repo holding a gageo folder read as it is),
and nothing reaches the network (``HF_HUB_OFFLINE=1``)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from gageo.models import GAGeo, build_gageo
from gageo.pretrained import backbone_of_file, from_pretrained, save_pretrained
from gageo.weights import PI3_KEY_MAP

COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=112).eval()
    for p in net.parameters():  # away from the initialisation, so a load must really copy
        p.data.add_(torch.randn_like(p) * 0.01)
    return net


def _same(a: torch.nn.Module, b: torch.nn.Module, prefix: str = "") -> None:
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if k.startswith(prefix)]
    assert keys and all(k in sb for k in keys)
    for k in keys:
        assert torch.equal(sa[k], sb[k]), k


def test_save_then_load_round_trips(net, tmp_path):
    folder = save_pretrained(net, tmp_path / "gageo-tiny")
    assert {p.name for p in folder.iterdir()} == {"model.safetensors", "gageo_config.json", "README.md"}
    settings = json.loads((folder / "gageo_config.json").read_text())
    assert settings["format"] == "gageo" and settings["gageo_kwargs"]["backbone"] == "pi3"
    assert "gageo.from_pretrained" in (folder / "README.md").read_text()
    back = from_pretrained(folder)
    assert isinstance(back, GAGeo) and not back.training
    _same(net, back)
    assert back.settings == net.settings


def test_a_gageo_lightning_checkpoint(net, tmp_path):
    from gageo.config import compose_config
    from gageo.engine.run import build_lit_module, resolved_config

    cfg = compose_config("train", ["size=tiny"])
    module = build_lit_module(cfg.model)
    module.net.load_state_dict(net.state_dict())
    torch.save({"state_dict": module.state_dict(), "gageo_config": resolved_config(cfg)}, tmp_path / "last.ckpt")
    _same(net, from_pretrained(tmp_path / "last.ckpt"))


def test_an_official_gageo_checkpoint(net, tmp_path):
    torch.save({"module": net.state_dict()}, tmp_path / "mp_rank_00_model_states.pt")
    back = from_pretrained(tmp_path / "mp_rank_00_model_states.pt", net_overrides={"image_size": 112})
    _same(net, back)


def test_an_official_pi3_backbone_file(net, tmp_path):
    """π³-named tensors (the official file's prefixes) become the backbone and camera head of a network of
    the requested size; the GAGeo heads keep their initialisation."""
    inverse = [(ours, theirs) for theirs, ours in PI3_KEY_MAP]
    pi3 = {}
    for key, value in net.state_dict().items():
        for ours, theirs in inverse:
            if (ours.endswith(".") and key.startswith(ours)) or key == ours:
                pi3[theirs + key[len(ours):] if ours.endswith(".") else theirs] = value.contiguous()
                break
    pi3["point_decoder.projects.weight"] = torch.ones(4, 8)  # a π³ head GAGeo does not build
    save_file(pi3, str(tmp_path / "model.safetensors"))
    assert backbone_of_file(tmp_path / "model.safetensors") == "pi3"
    back = from_pretrained(tmp_path / "model.safetensors", size="tiny", image_size=112)
    _same(net, back, "backbone.encoder.")
    _same(net, back, "backbone.decoder.")
    _same(net, back, "camera_head.")


def _hub_repo(cache, repo_id: str, files: dict) -> None:
    """A Hugging Face cache entry as the hub client lays it out (refs/main -> snapshots/<commit>/...)."""
    root = cache / f"models--{repo_id.replace('/', '--')}"
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(COMMIT)
    for name, write in files.items():
        target = root / "snapshots" / COMMIT / name
        target.parent.mkdir(parents=True, exist_ok=True)
        write(target)


def test_hub_repo_ids_resolve_offline(net, tmp_path, monkeypatch):
    """Offline as the environment says at the call (the hub client may have been imported before, by another
    test, with the variable unset)."""
    import huggingface_hub  # noqa: F401 - imported first, without HF_HUB_OFFLINE, as in a long test session

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cache = tmp_path / "hub"
    _hub_repo(cache, "cipual/GAGeo", {
        "gageo/mp_rank_00_model_states.pt": lambda p: torch.save({"module": net.state_dict()}, p),
        "README.md": lambda p: p.write_text("release"),
    })
    back = from_pretrained("cipual/GAGeo", cache_dir=cache, net_overrides={"image_size": 112})
    _same(net, back)
    converted = cache / "models--cipual--GAGeo" / "gageo-converted" / COMMIT
    assert (converted / "gageo_config.json").is_file()  # converted once ...
    stamp = (converted / "model.safetensors").stat().st_mtime_ns
    _same(net, from_pretrained("cipual/GAGeo", cache_dir=cache, net_overrides={"image_size": 112}))
    assert (converted / "model.safetensors").stat().st_mtime_ns == stamp  # ... and read from there afterwards

    saved = save_pretrained(net, tmp_path / "saved")
    _hub_repo(cache, "someone/gageo-tiny", {name: (lambda p, n=name: p.write_bytes((saved / n).read_bytes()))
                                            for name in ("model.safetensors", "gageo_config.json")})
    _same(net, from_pretrained("someone/gageo-tiny", cache_dir=cache))


def test_unknown_sources_are_refused_clearly(tmp_path, monkeypatch):
    import huggingface_hub  # noqa: F401 - imported before the variable is set

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError, match="neither a local file"):
        from_pretrained(str(tmp_path / "absent" / "deeper" / "x.ckpt"))
    with pytest.raises(FileNotFoundError, match="owner/absent: not found in the local Hugging Face cache"):
        from_pretrained("owner/absent", cache_dir=tmp_path / "hub")


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_corrupt_safetensors_file_is_a_weights_error_naming_it(net, tmp_path, damage):
    """from_pretrained(file) used to raise safetensors' own SafetensorError, naming no file."""
    from gageo.weights import CheckpointReadError, read_weights_file

    folder = save_pretrained(net, tmp_path / "gageo-tiny")
    file = folder / "model.safetensors"
    file.write_bytes(file.read_bytes()[:100] if damage == "truncated" else b"\x00" * 30)
    for read in (from_pretrained, read_weights_file):
        with pytest.raises(CheckpointReadError, match=rf"{file}: not a readable safetensors file"):
            read(file)


@pytest.mark.parametrize("edit, message", [
    (lambda text, cfg: text[:30], r"not valid JSON"),
    (lambda text, cfg: "[1]", r"expected a JSON object with 'gageo_kwargs', got list"),
    (lambda text, cfg: json.dumps({**cfg, "gageo_kwargs": "x"}), r"'gageo_kwargs' must be an object"),
    (lambda text, cfg: json.dumps({k: v for k, v in cfg.items() if k != "gageo_kwargs"}), r"no 'gageo_kwargs'"),
    (lambda text, cfg: json.dumps({**cfg, "gageo_kwargs": {**cfg["gageo_kwargs"], "depth": "four"}}),
     r"'gageo_kwargs\.depth' is 'four' \(str\); expected an integer"),
    (lambda text, cfg: json.dumps({**cfg, "gageo_kwargs": {**cfg["gageo_kwargs"], "depthh": 4}}),
     r"'gageo_kwargs\.depthh' is not a setting of GAGeo"),
    (lambda text, cfg: json.dumps({**cfg, "gageo_kwargs": {**cfg["gageo_kwargs"], "supervision_layers": [1, "2"]}}),
     r"'gageo_kwargs\.supervision_layers' is \[1, '2'\] \(list\); expected a list of integers"),
])
def test_a_bad_gageo_config_json_names_the_file_and_the_key(net, tmp_path, edit, message):
    """Malformed JSON raised a bare JSONDecodeError, a list an AttributeError, a string depth a TypeError
    about string formatting from deep inside the network's construction."""
    from gageo.weights import WeightsError

    folder = save_pretrained(net, tmp_path / "gageo-tiny")
    config = folder / "gageo_config.json"
    text = config.read_text()
    config.write_text(edit(text, json.loads(text)))
    with pytest.raises(WeightsError, match=rf"{config}: {message}"):
        from_pretrained(folder)


def test_a_network_composed_by_a_config_saves_and_reloads(tmp_path):
    """A config-built network records its flat settings (``model.net.settings``) and saves like a
    ``build_gageo`` one; a part changed without its setting is refused before anything is written."""
    import hydra

    from gageo.config import compose_config

    cfg = compose_config("train", ["task_tokens=obj2"], output_dir=tmp_path / "run")
    torch.manual_seed(0)
    net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    back = from_pretrained(save_pretrained(net, tmp_path / "saved"))
    assert back.settings == net.settings and back.num_object_tokens == 2
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in net.state_dict().items())
    cfg = compose_config("train", ["model.net.camera_head.depth=1"], output_dir=tmp_path / "run")
    changed = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    with pytest.raises(ValueError, match=r"settings do not rebuild its layout.*camera_head"):
        save_pretrained(changed, tmp_path / "changed")
    assert not (tmp_path / "changed").exists()
