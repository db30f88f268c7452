"""GAGeo models: the network (:class:`GAGeo`), its size presets (:func:`build_gageo`), backbones, heads and
shared building blocks (``gageo.models.layers``). Models are pure ``nn.Module``s that know nothing of
Hydra or Lightning."""

from gageo.models.gageo import PROMPT_TYPES, QUIRKS, GAGeo, build_gageo
from gageo.models.presets import PRESETS, SIZES, preset_kwargs

__all__ = ["GAGeo", "QUIRKS", "PROMPT_TYPES", "PRESETS", "SIZES", "build_gageo", "preset_kwargs"]
