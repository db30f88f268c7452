"""GAGeo: geometry-aware cross-view object geo-localization.

The package is split the way data flows: ``synthcity`` and ``data`` turn files into typed batches,
``models`` holds pure ``nn.Module``s, ``losses`` and ``metrics`` consume model outputs and batches,
``engine`` wires them into Lightning, and ``viz`` draws results. Importing it has no side effects.

The public API is importable from here: ``GAGeo`` and ``build_gageo`` (the network), ``from_pretrained`` /
``save_pretrained`` (weights folders and official files), ``Predictor`` and ``Prediction`` (your own image
pairs), ``AreaSearcher`` and ``SearchResult`` (a georeferenced orthophoto, needs the ``geo`` extra). They are
loaded on first use (PEP 562), so ``import gageo`` and the command lines' ``--help`` stay free of torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> the module that defines it
_PUBLIC: dict[str, str] = {
    "GAGeo": "gageo.models", "build_gageo": "gageo.models", "NetInputs": "gageo.models", "NetOutputs": "gageo.models",
    "from_pretrained": "gageo.pretrained", "save_pretrained": "gageo.pretrained",
    "Predictor": "gageo.inference", "Prediction": "gageo.inference",
    "AreaSearcher": "gageo.search", "SearchResult": "gageo.search", "SearchSettings": "gageo.search",
}
__all__ = ["AreaSearcher", "GAGeo", "NetInputs", "NetOutputs", "Prediction", "Predictor", "SearchResult",
           "SearchSettings", "__version__", "build_gageo", "from_pretrained", "save_pretrained"]

if TYPE_CHECKING:  # what type checkers and IDEs see
    from gageo.inference import Prediction, Predictor
    from gageo.models import GAGeo, NetInputs, NetOutputs, build_gageo
    from gageo.pretrained import from_pretrained, save_pretrained
    from gageo.search import AreaSearcher, SearchResult, SearchSettings


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'gageo' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
