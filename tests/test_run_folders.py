"""Every run gets a run folder of its own: two runs started in the same second (the same timestamp) get two
folders (``<timestamp>`` and ``<timestamp>_1``), created atomically, whether they race in threads or in two
processes; a sweep's jobs still share their one sweep folder; composing a config in Python creates no folder."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

from omegaconf import OmegaConf

from gageo.config import compose_config, new_dir

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}


def test_threads_racing_for_one_name_get_one_folder_each(tmp_path):
    base = str(tmp_path / "runs" / "2026-01-01_00-00-00")
    barrier, got = threading.Barrier(8), []

    def start():
        barrier.wait()  # all at once, as runs started in the same second
        got.append(new_dir(base))

    threads = [threading.Thread(target=start) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got)) == 8 and base in got and all(Path(p).is_dir() for p in got)
    assert sorted(got) == sorted([base] + [f"{base}_{i}" for i in range(1, 8)])


def _hydra_job_dir(config_name: str, key: str) -> Path:
    """What Hydra's ``run_job`` does with a freshly composed config: read the job folder, mkdir it."""
    from hydra import compose, initialize_config_dir

    from gageo.config import CONF_DIR, register_resolvers

    register_resolvers()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name=config_name, return_hydra_config=True)
    folder = Path(str(OmegaConf.select(cfg, key)))
    folder.mkdir(parents=True, exist_ok=True)
    return folder.resolve()


def test_two_starts_in_the_same_second_get_two_folders(tmp_path, monkeypatch):
    """The project's own run and sweep folder names, with Hydra's clock stopped: two starts, two folders."""
    import datetime as dt

    import hydra.core.utils
    from hydra.core.global_hydra import GlobalHydra

    class Stopped(dt.datetime):
        @classmethod
        def now(cls, tz=None):
            return cls(2026, 1, 1, 0, 0, 0)

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(hydra.core.utils, "datetime", Stopped)  # what Hydra's ${now:...} reads
    for key in ("hydra.run.dir", "hydra.sweep.dir"):
        GlobalHydra.instance().clear()
        first = _hydra_job_dir("train", key)
        GlobalHydra.instance().clear()
        second = _hydra_job_dir("train", key)
        assert first != second and first.name == "2026-01-01_00-00-00" and second.name == "2026-01-01_00-00-00_1"
    GlobalHydra.instance().clear()


def test_the_configs_name_run_and_sweep_folders_through_the_resolver(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = compose_config("train")
    hydra = OmegaConf.to_container(cfg.hydra, resolve=False)
    assert hydra["run"]["dir"].startswith("${gageo_new_dir:") and hydra["sweep"]["dir"].startswith("${gageo_new_dir:")
    assert cfg.hydra.run.dir.startswith("outputs/train/runs/") and cfg.hydra.sweep.dir.startswith("outputs/train/multiruns/")
    assert not (tmp_path / "outputs").exists()  # composing is not running: no folder


def test_two_processes_started_at_the_same_second_get_two_folders(tmp_path):
    """Two runs whose run folder is the same name (as two starts within one second) each create their own;
    the second one's log and config never land in the first one's folder."""
    base = (tmp_path / "runs" / "same").as_posix()
    cmd = [sys.executable, str(REPO / "src" / "predict.py"), f"hydra.run.dir=${{gageo_new_dir:{base}}}"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
             for _ in range(2)]
    for p in procs:
        p.communicate(timeout=300)
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == ["same", "same_1"]
    for name in folders:
        assert (tmp_path / "runs" / name / ".hydra" / "config.yaml").is_file()
        assert len(list((tmp_path / "runs" / name).glob("*.log"))) == 1


def test_a_sweeps_jobs_share_one_sweep_folder(tmp_path):
    run = subprocess.run([sys.executable, str(REPO / "src" / "eval.py"), "-m", "seed=1,2"], cwd=tmp_path, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode != 0  # no ckpt_path: each job fails, after its folder was made
    sweeps = list((tmp_path / "outputs" / "eval" / "multiruns").iterdir())
    assert len(sweeps) == 1, sweeps
    assert sorted(p.name for p in sweeps[0].iterdir() if p.is_dir()) == ["0", "1"]
    assert all((sweeps[0] / job / "status.json").is_file() for job in ("0", "1"))
