"""Area search (issue 22): find the prompted building of a query photo in a whole georeferenced orthophoto
and answer in map coordinates. ``raster`` opens and checks the raster and reads windows (rasterio),
``grid`` lays the overlapping window grid at the model's ground resolution, ``settings`` holds the checked
``SearchSettings``, ``query`` prepares a query and its prompt (and the ``Prior``), ``searcher`` runs GAGeo on
the windows with cached encoder features (``AreaSearcher``), ``coarse`` is its optional cheap first stage,
``result`` is the ``SearchResult`` with the record of each stage, ``geometry`` maps answers to the map and merges
duplicates (shapely), ``batch`` runs many queries through Lightning's predict loop, ``output`` writes
GeoJSON, JSON and the overview PNG, ``evaluate`` measures it on SynthCity's unseen cities, and ``cli`` is the
job behind ``src/search.py``. Needs the ``geo`` extra (rasterio, shapely); see ``docs/search.md``."""

from gageo.search.geometry import Candidate, heading_from_rotation_deg, merge_candidates, polygon_iou
from gageo.search.grid import SearchWindow, axis_offsets, window_grid, window_side_px, windows_near
from gageo.search.query import PreparedQuery, Prior, prepare_query
from gageo.search.raster import AreaRaster, RasterError, map_to_pixel, open_area, pixel_to_map
from gageo.search.result import SearchResult
from gageo.search.searcher import AreaSearcher
from gageo.search.settings import SearchSettings

__all__ = [
    "AreaRaster", "AreaSearcher", "Candidate", "PreparedQuery", "Prior", "RasterError", "SearchResult",
    "SearchSettings", "SearchWindow", "axis_offsets", "heading_from_rotation_deg", "map_to_pixel",
    "merge_candidates", "open_area", "pixel_to_map", "polygon_iou", "prepare_query", "window_grid",
    "window_side_px", "windows_near",
]
