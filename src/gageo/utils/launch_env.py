"""The launcher's environment, read the one careful way: the rank / world-size variables that launchers set
(torchrun, SLURM, Lightning's own).

``check_distributed_env`` refuses one that is not a non-negative integer, naming it, before Lightning or the
engine read it with a bare ``int()``. ``check_single_process_rank`` refuses a single-process trainer in an
environment that names another rank (a stale ``RANK=1`` exported in a shell, a launcher that started
several processes of a one-device run): every run file is written by global rank 0 only, so such a run
would train and then silently write no status, metrics or results. No torch import: the command lines
run this before anything heavy is loaded.
"""

from __future__ import annotations

import os

__all__ = ["DistributedEnvError", "check_distributed_env", "check_single_process_rank", "env_int"]

# the variables launchers set; the ranks first (a non-zero one means "not the first process")
RANK_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID", "SLURM_LOCALID", "SLURM_NODEID")
SIZE_VARIABLES = ("WORLD_SIZE", "LOCAL_WORLD_SIZE", "SLURM_NTASKS")


class DistributedEnvError(ValueError):
    """A launcher variable of the environment that is not an integer, or that disagrees with the trainer."""


def env_int(name: str) -> int | None:
    """The environment variable ``name`` as a non-negative integer (None when unset or empty)."""
    value = os.environ.get(name)
    if value is None or not value.strip():
        return None
    try:
        number = int(value.strip())
    except ValueError:
        number = -1
    if number < 0:
        raise DistributedEnvError(
            f"environment variable {name}={value!r} is not a non-negative integer; it is a distributed "
            "launcher's process rank or count (torchrun, SLURM, Lightning): fix it, or unset it for a "
            "single-process run")
    return number


def check_distributed_env() -> dict[str, int]:
    """Every launcher variable that is set, as integers (``DistributedEnvError`` naming a bad one)."""
    values = {name: env_int(name) for name in (*RANK_VARIABLES, *SIZE_VARIABLES)}
    return {name: value for name, value in values.items() if value is not None}


def check_single_process_rank(world_size: int) -> None:
    """Refuse a trainer of ``world_size`` 1 when the environment names another rank or a larger world."""
    if int(world_size) > 1:
        return
    env = check_distributed_env()
    stale = [f"{name}={env[name]}" for name in RANK_VARIABLES if env.get(name)]
    if env.get("WORLD_SIZE", 1) > 1:
        stale.append(f"WORLD_SIZE={env['WORLD_SIZE']}")
    if stale:
        raise DistributedEnvError(
            f"this trainer runs one process (world size 1, rank 0), but the environment says {', '.join(stale)}: "
            "run files are written by global rank 0 only, so this run would write no status, metrics or "
            "results. Unset the stale variable(s) for a single-process run, or give the trainer as many "
            "devices / nodes as the launcher started processes (e.g. trainer.devices=N)")
