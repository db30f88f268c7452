"""The command lines, as functions an installed package exposes (``gageo-train``, ``gageo-eval``,
``gageo-predict``, ``gageo-report``, ``gageo-synthcity``, ``gageo-export``; see ``[project.scripts]``).

Each Hydra entry (``train``, ``eval``, ``predict``) is its own module so that Hydra names the job after it
(``train.log`` in the run folder) and finds the configs inside the package (``gageo/conf``), from any
folder and from a non-editable install. ``src/train.py`` and friends are thin wrappers around these.
``command_line`` wraps each Hydra entry so that ``refuse_bad_command_line`` runs before Hydra does.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["command_line", "refuse_bad_command_line"]


def _task_names(argv: Sequence[str]) -> list[str]:
    """The ``task_name`` values the command line sets (every value of a sweep); [] when Hydra's parser
    rejects the line (Hydra then reports that itself)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    overrides = [a for a in argv if not a.startswith("-") and "=" in a]
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception:  # noqa: BLE001 - a malformed override is Hydra's to report, with its own message
        return []
    names: list[str] = []
    for override in parsed:
        if override.key_or_group != "task_name":
            continue
        if override.is_sweep_override():
            try:
                names.extend(str(v) for v in override.sweep_string_iterator())
            except Exception:  # noqa: BLE001 - a range / glob sweep: Hydra resolves and checks each value
                continue
        else:
            names.append(str(override.value()))
    return names


def refuse_bad_command_line(argv: Sequence[str] | None = None, prog: str | None = None) -> None:
    """Exit with one line (status 2) when a launcher variable of the environment is not an integer
    (``NODE_RANK=abc``, ``gageo.utils.launch_env``) or a ``task_name=`` on the command line is not one
    folder name.

    ``task_name`` names the run folder, so Hydra checks it (``gageo.config.run_name``) while it resolves
    ``hydra.run.dir``, inside OmegaConf's interpolation machinery: the refusal then comes under a page of
    traceback. Checking the command line first gives the same refusal as one line, before Hydra starts."""
    from gageo.config import run_name
    from gageo.utils.launch_env import DistributedEnvError, check_distributed_env

    try:
        check_distributed_env()
    except DistributedEnvError as err:
        print(f"{prog or 'error'}: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    argv = list(sys.argv[1:] if argv is None else argv)
    for name in _task_names(argv):
        try:
            run_name(name)
        except ValueError as err:
            print(f"{prog or 'error'}: {err}", file=sys.stderr)
            raise SystemExit(2) from None


def command_line(prog: str) -> Callable[[Callable[[], Any]], Callable[[], Any]]:
    """Decorate a ``hydra.main`` entry: check the command line (``refuse_bad_command_line``), then run it."""

    def wrap(hydra_main: Callable[[], Any]) -> Callable[[], Any]:
        @functools.wraps(hydra_main)
        def main() -> Any:
            refuse_bad_command_line(prog=prog)
            return hydra_main()

        return main

    return wrap
