"""SynthCity: the embedded procedural cross-view city generator that writes real CMA-Loc-format data.

A city (street layout, extruded buildings, trees; see ``city``) is rendered by a vectorised z-buffer
rasterizer (``render``) from a nadir orthographic satellite camera and from perspective drone and ground
cameras (``camera``, which also fixes the rotation convention); ``annotate`` turns instance-id images
into COCO RLE masks, boxes and points; ``context`` renders a city's satellite image and draws its spatial
split, ``units`` samples and writes the views of one city x setup, and ``generate`` runs the units into
the official CMA-Loc layout and schema plus ground -> drone triplets, seeded and fingerprinted so that
``ensure_dataset`` reuses an existing output; ``preview`` draws a contact sheet; ``symmetry`` measures
how often a building's satellite image leaves its heading undetermined (dataset version 2's cues are in
``city``; ``settings`` documents the versions). ``python -m
gageo.synthcity`` is the command line.
"""

from gageo.synthcity.generate import ensure_dataset, generate, is_complete
from gageo.synthcity.manifest import SPLIT_FILES, read_manifest
from gageo.synthcity.settings import GENERATOR_VERSION, SynthCitySettings

__all__ = ["GENERATOR_VERSION", "SPLIT_FILES", "SynthCitySettings", "ensure_dataset", "generate",
           "is_complete", "read_manifest"]
