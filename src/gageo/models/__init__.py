"""GAGeo models: the network (:class:`GAGeo`, assembled from its parts), the factory that builds the parts from
flat settings and size presets (:func:`build_gageo`, ``gageo.models.presets``), its typed inputs and outputs
(``gageo.models.io``), backbones, heads and shared building blocks (``gageo.models.layers``). Models are pure
``nn.Module``s that know nothing of Hydra or Lightning."""

from gageo.models.build import build_gageo
from gageo.models.gageo import QUIRKS, GAGeo
from gageo.models.io import PROMPT_TYPES, NetInputs, NetOutputs, batch_net_inputs, net_inputs
from gageo.models.presets import PRESETS, SETTINGS, SIZES, preset_kwargs

__all__ = ["GAGeo", "QUIRKS", "PROMPT_TYPES", "PRESETS", "SETTINGS", "SIZES", "NetInputs", "NetOutputs",
           "batch_net_inputs", "build_gageo", "net_inputs", "preset_kwargs"]
