"""Input that used to pass silently, or fail with a message that named nothing, now fails loudly and
names what is wrong (issue 32): the launcher's environment variables, the resume records of a run folder."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.utils.launch_env import DistributedEnvError

LAUNCHER_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "WORLD_SIZE", "LOCAL_WORLD_SIZE",
                      "SLURM_PROCID", "SLURM_LOCALID", "SLURM_NODEID", "SLURM_NTASKS")


@pytest.fixture
def clean_env(monkeypatch):
    for name in LAUNCHER_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.mark.parametrize("env, named", [({"RANK": "1"}, "RANK=1"), ({"LOCAL_RANK": "1", "NODE_RANK": "0"}, "LOCAL_RANK=1"),
                                        ({"RANK": "0", "WORLD_SIZE": "2"}, "WORLD_SIZE=2")])
def test_a_single_process_run_refuses_an_environment_naming_another_rank(clean_env, tmp_path, env, named):
    """Run files are written by global rank 0 only: with a stale RANK=1 a one-process run trained and then
    wrote no status.json, metrics.json or results (Lightning's rank_zero_only took its rank from RANK)."""
    from gageo.engine.run import build_trainer

    cfg = compose_config("train", ["trainer.devices=1"], output_dir=tmp_path)
    build_trainer(cfg)  # a clean environment: fine
    for name, value in env.items():
        clean_env.setenv(name, value)
    with pytest.raises(DistributedEnvError, match=rf"one process \(world size 1, rank 0\).*{named}"):
        build_trainer(cfg)


def test_a_non_integer_launcher_variable_is_named(clean_env, tmp_path, capsys):
    from gageo.cli import refuse_bad_command_line
    from gageo.engine.jobs import is_rank_zero, task_wrapper

    clean_env.setenv("NODE_RANK", "abc")
    with pytest.raises(DistributedEnvError, match=r"NODE_RANK='abc' is not a non-negative integer"):
        is_rank_zero()
    job = task_wrapper(lambda cfg: {"x": 1.0})
    with pytest.raises(DistributedEnvError, match=r"NODE_RANK='abc'"):
        job(OmegaConf.create({"paths": {"output_dir": str(tmp_path)}}))
    assert not (tmp_path / "status.json").exists()
    with pytest.raises(SystemExit) as exit_:  # the command line: one line, status 2
        refuse_bad_command_line([], prog="gageo-train")
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("gageo-train: environment variable NODE_RANK='abc'") and len(err.strip().splitlines()) == 1
    clean_env.setenv("NODE_RANK", "-1")
    with pytest.raises(DistributedEnvError, match=r"NODE_RANK='-1'"):
        is_rank_zero()


@pytest.mark.parametrize("status, metrics, message", [
    ('{"status": "finished", "overr', None, r"status\.json is not valid JSON"),
    ('["finished"]', None, r"status\.json: expected a JSON object, got list"),
    ('{"status": "finished", "overrides": "loss=full"}', None, r"status\.json: 'overrides' is 'loss=full'"),
    ('{"status": "finished", "overrides": ["loss=full"]}', '{"val/loss": 1.5, "val/acc', r"metrics\.json is not valid JSON"),
    ('{"status": "finished", "overrides": ["loss=full"]}', '{"val/loss": "1.5"}', r"metrics\.json: values that are not numbers"),
])
def test_a_truncated_run_record_is_refused_by_resume_naming_the_file(tmp_path, status, metrics, message):
    """A torn status.json used to pass for "not finished" (the job then resumed from a last.ckpt that may
    be another job's) and a torn metrics.json raised a bare JSONDecodeError naming no file."""
    from gageo.engine.jobs import finished_attempt
    from gageo.engine.validation import ConfigError

    (tmp_path / "status.json").write_text(status)
    if metrics is not None:
        (tmp_path / "metrics.json").write_text(metrics)
    with pytest.raises(ConfigError, match=rf"resume=true: {tmp_path}/{message}.*move the folder aside"):
        finished_attempt(tmp_path, ["loss=full", "resume=true"])


def test_a_job_resumed_after_its_last_epoch_keeps_its_validation_metrics(tmp_path):
    """Killed in its test phase, a job resumes from a last.ckpt with nothing left to fit: its metrics (and
    metrics.json, and what resume=true returns once it is finished) used to lack every val/* and train/* value."""
    import json
    import math

    from gageo.engine.run import train
    from helpers.tiny import tiny_dataset, tiny_overrides

    root = tiny_dataset(tmp_path / "data")
    run = tmp_path / "run"
    overrides = [*tiny_overrides(root), "debug=limit", "trainer.max_epochs=1", "model.test_prompts=[point]",
                 "resume=true"]
    first = train(compose_config("train", overrides, output_dir=run))
    fit = {k: v for k, v in first.items() if k.startswith(("val/", "train/")) and k != "train/nonfinite_steps"}
    assert any(k.startswith("val/") for k in fit)
    status = json.loads((run / "status.json").read_text())
    (run / "status.json").write_text(json.dumps({**status, "status": "running"}))  # as if killed in test

    def same(metrics):
        return all(math.isclose(metrics[k], v, rel_tol=1e-6) or (math.isnan(v) and math.isnan(metrics[k]))
                   for k, v in fit.items())

    resumed = train(compose_config("train", overrides, output_dir=run))
    assert set(fit) <= set(resumed) and same(resumed)
    assert same(json.loads((run / "metrics.json").read_text()))
    skipped = train(compose_config("train", overrides, output_dir=run))  # finished: the recorded metrics
    assert set(fit) <= set(skipped) and same(skipped)
