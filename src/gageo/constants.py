"""Names shared by every layer, defined once here so that data, models, engine, viz and demo import them
from a module that imports nothing: ``PROMPT_TYPES``, the prompt types of the paper in their canonical
order (the order of the test loaders, the qualitative grids and the demo's prompt choices)."""

from __future__ import annotations

PROMPT_TYPES: tuple[str, ...] = ("point", "box", "mask")

__all__ = ["PROMPT_TYPES"]
