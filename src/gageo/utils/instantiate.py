"""Build Lightning callbacks, loggers and plugins from config nodes: every child node with a
``_target_`` is instantiated; ``null`` / empty nodes give an empty list."""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig, ListConfig


def instantiate_children(node: DictConfig | ListConfig | None, what: str) -> list[Any]:
    """Instantiate every child of ``node`` (a dict of named nodes or a list) that has a ``_target_``."""
    if node is None:
        return []
    children = node.values() if isinstance(node, DictConfig) else node
    built = []
    for child in children:
        if isinstance(child, DictConfig) and "_target_" in child:
            built.append(hydra.utils.instantiate(child))
        elif child is not None and not isinstance(child, DictConfig):
            raise TypeError(f"{what}: expected config nodes with a _target_, got {child!r}")
    return built
