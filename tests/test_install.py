"""gageo as an installed package: the wheel built from this checkout installs into a fresh virtual
environment outside the checkout, and its console scripts run from an empty folder — ``gageo-train
debug=fdr`` (a real, if tiny, train / validate / test run whose configs come from inside the package) and
``gageo-predict`` on a saved network — with no access to the checkout's ``src/`` or ``conf/``. Dependencies
come from this environment's site-packages (added as a plain path: its editable gageo finder is not run),
so nothing is downloaded."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gageo.models import build_gageo
from gageo.pretrained import save_pretrained
from helpers.tiny import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ("gageo-train", "gageo-eval", "gageo-predict", "gageo-search", "gageo-report", "gageo-synthcity",
           "gageo-export", "gageo-demo")


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    build = tmp_path_factory.mktemp("build")
    # built from a copy of what the package is made of: setuptools writes build/ and *.egg-info beside its
    # sources, which must not land in the checkout
    source = build / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(REPO / name, source / name)
    shutil.copytree(REPO / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    wheel_dir = build / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheel_dir), str(source)], check=True, capture_output=True, text=True, timeout=600,
                   cwd=build)
    wheel = next(wheel_dir.glob("gageo-*.whl"))
    env_dir = build / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True, timeout=120)
    site = Path(subprocess.run([str(env_dir / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # the dependencies: this environment's site-packages as a plain path entry (its .pth files, the
    # editable gageo among them, are not processed from there)
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # without PYTHONPATH: a checkout's src/ on it (PYTHONPATH=src pytest) shows pip the editable install's
    # gageo.egg-info, and pip then skips the wheel as "already installed"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(env_dir / "bin" / "python"), "install", "-q",
                    "--no-deps", "--no-index", str(wheel)], check=True, capture_output=True, text=True, timeout=600,
                   env=_clean_env())
    return env_dir


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "1"
    return env


def test_the_installed_package_is_the_wheel_not_the_checkout(venv, tmp_path):
    where = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import gageo, gageo.conf, importlib.resources as r; print(gageo.__file__); "
                            "print(r.files('gageo.conf').joinpath('train.yaml').is_file())"],
                           cwd=tmp_path, capture_output=True, text=True, env=_clean_env(), check=True)
    path, has_config = where.stdout.split()
    assert str(REPO) not in path and str(venv) in path
    assert has_config == "True"
    for script in SCRIPTS:
        assert (venv / "bin" / script).is_file(), script


def test_console_scripts_run_from_an_empty_folder(venv, tmp_path):
    data = tiny_dataset(tmp_path / "data")
    work = tmp_path / "empty"
    work.mkdir()
    env = _clean_env()
    train = subprocess.run([str(venv / "bin" / "gageo-train"), *tiny_overrides(data), "debug=fdr",
                            "model.test_prompts=[point]"], cwd=work, capture_output=True, text=True, env=env,
                           timeout=900)
    assert train.returncode == 0, train.stderr[-3000:]
    runs = list((work / "outputs" / "debug" / "runs").iterdir())
    assert len(runs) == 1 and json.loads((runs[0] / "status.json").read_text())["status"] == "finished"
    assert (runs[0] / "results.md").is_file() and (runs[0] / "train.log").is_file()

    torch.manual_seed(0)
    save_pretrained(build_gageo(size="tiny", image_size=112), work / "gageo-tiny")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(work / "q.jpg"), rng.integers(0, 256, (90, 120, 3), dtype=np.uint8))
    cv2.imwrite(str(work / "r.png"), rng.integers(0, 256, (150, 150, 3), dtype=np.uint8))
    predict = subprocess.run([str(venv / "bin" / "gageo-predict"), "ckpt_path=gageo-tiny", "query=q.jpg",
                              "reference=r.png", "prompt.point=[60,45]"], cwd=work, capture_output=True,
                             text=True, env=env, timeout=600)
    assert predict.returncode == 0, predict.stderr[-3000:]
    results = list((work / "outputs" / "predict").rglob("*.json"))
    assert any("box_xyxy" in p.read_text() for p in results), results


@pytest.mark.parametrize("script", ["gageo-train", "gageo-eval", "gageo-predict", "gageo-report", "gageo-synthcity",
                                    "gageo-export"])
def test_every_console_script_has_help(venv, tmp_path, script):
    run = subprocess.run([str(venv / "bin" / script), "--help"], cwd=tmp_path, capture_output=True, text=True,
                         env=_clean_env(), timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert len(run.stdout.strip().splitlines()) >= 3
