"""Backbone variants of GAGeo; all implement :class:`gageo.models.backbones.base.GeoBackbone`.

``get_backbone_class(name)`` resolves ``pi3``, ``vggt`` and ``worldmirror`` (the latter two are imported
lazily from their modules, which define one ``GeoBackbone`` subclass each).
"""

from __future__ import annotations

import importlib
import inspect

from gageo.models.backbones.base import GeoBackbone, directional_keep_mask
from gageo.models.backbones.pi3 import Pi3Backbone

__all__ = ["GeoBackbone", "Pi3Backbone", "directional_keep_mask", "get_backbone_class", "BACKBONE_NAMES"]

BACKBONE_NAMES: tuple[str, ...] = ("pi3", "vggt", "worldmirror")


def get_backbone_class(name: str) -> type[GeoBackbone]:
    """The backbone class for ``name`` (``pi3`` | ``vggt`` | ``worldmirror``)."""
    if name == "pi3":
        return Pi3Backbone
    if name not in BACKBONE_NAMES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {BACKBONE_NAMES}")
    module = importlib.import_module(f"gageo.models.backbones.{name}")
    explicit = getattr(module, "BACKBONE_CLASS", None)
    if explicit is not None:
        return explicit
    found = [
        obj for _, obj in inspect.getmembers(module, inspect.isclass)
        if issubclass(obj, GeoBackbone) and obj is not GeoBackbone and obj.__module__ == module.__name__
    ]
    if len(found) != 1:
        raise ImportError(f"gageo.models.backbones.{name} must define exactly one GeoBackbone subclass "
                          f"(or BACKBONE_CLASS); found {[c.__name__ for c in found]}")
    return found[0]
