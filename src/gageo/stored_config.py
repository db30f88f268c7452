"""Checking a config that came from a file (a checkpoint's ``gageo_config``, a folder's ``gageo_config.json``)
before anything is built from it: ``check_stored_config``.

Hydra's ``instantiate`` calls whatever a ``_target_`` names, so a config read from a checkpoint is code, not
data, unless its targets are checked first; ``weights_only=True`` does not help, since the config itself is
what gets instantiated. Every path that rebuilds a model from a stored config (eval, predict, search,
export, the demo, ``from_pretrained``, ``load_model`` / ``GAGeoLitModule.load_from_checkpoint``) calls
``check_stored_config`` on the whole stored config first. A ``_target_`` anywhere in it (nested, in lists,
``_partial_`` nodes alike) must be one the project's own config tree (``gageo/conf``) uses, or a class or
function defined in ``gageo`` itself; anything else is refused with ``StoredConfigError`` naming the key path
and the target. A stored config is written resolved, so an interpolation (``${...}``, which a resolver such
as ``oc.create`` could turn into a new node with a target at build time) is refused too.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = ["StoredConfigError", "allowed_target", "check_stored_config", "project_targets"]

PROJECT_PACKAGE = "gageo"


class StoredConfigError(ValueError):
    """A stored config names a ``_target_`` (or holds an interpolation) that loading it would run."""


def _targets_in(node: Any) -> Iterator[str]:
    if isinstance(node, Mapping):
        for key, value in node.items():
            if key == "_target_" and isinstance(value, str):
                yield value
            else:
                yield from _targets_in(value)
    elif isinstance(node, list):
        for item in node:
            yield from _targets_in(item)


@functools.cache
def project_targets(conf_dir: str | None = None) -> frozenset[str]:
    """Every ``_target_`` value in the project's config tree (default: the packaged ``gageo/conf``): the
    third-party classes the project itself configures (Lightning's trainer, callbacks, loggers,
    strategies) are exactly these, so the list follows the configs instead of being typed twice."""
    import yaml

    from gageo.config import CONF_DIR

    found: set[str] = set()
    for path in sorted(Path(conf_dir or CONF_DIR).rglob("*.yaml")):
        found.update(_targets_in(yaml.safe_load(path.read_text()) or {}))
    return frozenset(t for t in found if "${" not in t)


def _defined_in_project(target: str) -> bool:
    """True when ``target`` names a class or function whose code lives in ``gageo``. The object is looked up
    (only modules under ``gageo`` can be imported by that), and its own module is checked, so a name that
    merely passes through a gageo module (``gageo.engine.run.Path.touch``) is not taken for the project's."""
    if target != PROJECT_PACKAGE and not target.startswith(PROJECT_PACKAGE + "."):
        return False
    from hydra.utils import get_object

    try:
        obj = get_object(target)
    except Exception:  # noqa: BLE001 - a name that does not resolve is simply not the project's
        return False
    if not (inspect.isclass(obj) or inspect.isfunction(obj)):
        return False
    module = getattr(obj, "__module__", "") or ""
    return module == PROJECT_PACKAGE or module.startswith(PROJECT_PACKAGE + ".")


def allowed_target(target: Any) -> bool:
    """Whether a stored config may name ``target`` (see the module docstring)."""
    return isinstance(target, str) and (target in project_targets() or _defined_in_project(target))


def _walk(node: Any, path: str) -> Iterator[tuple[str, Any, bool]]:
    """(key path, value, is_target) for every leaf and every ``_target_`` under ``node``."""
    if isinstance(node, Mapping):
        for key, value in node.items():
            child = f"{path}.{key}" if path else str(key)
            if key == "_target_":
                yield child, value, True
            else:
                yield from _walk(value, child)
    elif isinstance(node, (list, tuple)):
        for i, item in enumerate(node):
            yield from _walk(item, f"{path}[{i}]")
    else:
        yield path, node, False


def check_stored_config(config: Any, source: str | Path) -> None:
    """Refuse ``config`` (a mapping read from ``source``) unless every ``_target_`` in it is allowed and it
    holds no interpolation; raises ``StoredConfigError`` naming ``source``, the key path and the value.
    Call it before any part of the config is instantiated (or turned into an OmegaConf object)."""
    from omegaconf import OmegaConf

    if OmegaConf.is_config(config):
        config = OmegaConf.to_container(config, resolve=False)
    for key, value, is_target in _walk(config, ""):
        if is_target and not allowed_target(value):
            raise StoredConfigError(
                f"{source}: the stored config names {key}={value!r}, which is not one of gageo's own targets; "
                "loading it would run that code, so it is refused (a checkpoint's config is data: only targets "
                "defined in gageo or used by gageo's conf/ may appear in it)")
        if isinstance(value, str) and "${" in value:
            raise StoredConfigError(
                f"{source}: the stored config holds an interpolation at {key}={value!r}; gageo stores configs "
                "resolved, and an interpolation in one could build objects when it is resolved, so it is refused")
