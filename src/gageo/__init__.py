"""GAGeo: geometry-aware cross-view object geo-localization.

The package is split the way data flows: ``synthcity`` and ``data`` turn files into typed batches,
``models`` holds pure ``nn.Module``s, ``losses`` and ``metrics`` consume model outputs and batches,
``engine`` wires them into Lightning, and ``viz`` draws results. Importing it has no side effects.
"""

__version__ = "0.1.0"
