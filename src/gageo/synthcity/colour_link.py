"""How well the referred building's colour in the query points to it in the satellite tile.

A cross-view model first finds the queried building in the tile, and the cheapest cue it has is colour: in
version 1 a roof's colour goes with its façades' (``gageo.synthcity.city``), so the query's target pixels
and the tile's target pixels look alike. This measures that link per record of a generated folder, in the
CMA-Loc files it holds (``json/<split>.json`` and the images): the mean RGB of the target's query pixels
(its ``mono_segmentation``) against the mean RGB of the target's tile pixels (``sate_segmentation``), and
the share of the tile's ``block`` × ``block`` pixel blocks whose mean colour lies nearer to the query's
than the target's own does. 0 means no part of the tile looks more like the query than the target; about
0.5 means the colour says nothing. ``scripts/synthcity_colour_link.py`` prints it per dataset version and
setup; ``docs/synthcity.md`` has the figures.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LinkSample", "nearer_share", "colour_link_samples", "summarize"]

BLOCK_PX = 16


@dataclass(frozen=True)
class LinkSample:
    setup: str           # "drone" or "ground" (the record's task_type)
    colour_distance: float   # |mean query target RGB - mean tile target RGB|, RGB in [0, 1]
    nearer_share: float  # share of tile blocks nearer in colour to the query's target than the tile's target


def nearer_share(query_rgb: np.ndarray, query_mask: np.ndarray, tile_rgb: np.ndarray, tile_mask: np.ndarray,
                 block: int = BLOCK_PX) -> tuple[float, float]:
    """(colour distance of the target between the views, share of the tile's blocks nearer to the query's
    target colour than that). Images [H,W,3] float in [0, 1]; masks [H,W] bool, each with a pixel set; the
    tile is cut to whole blocks from its top-left corner."""
    for name, image, mask in (("query", query_rgb, query_mask), ("tile", tile_rgb, tile_mask)):
        if image.ndim != 3 or image.shape[2] != 3 or mask.shape != image.shape[:2]:
            raise ValueError(f"{name}: image {image.shape} and mask {mask.shape} do not match ([H,W,3] and [H,W])")
        if not mask.any():
            raise ValueError(f"{name}: the target mask is empty")
    h, w = tile_rgb.shape[0] // block * block, tile_rgb.shape[1] // block * block
    if h == 0 or w == 0:
        raise ValueError(f"tile {tile_rgb.shape[:2]} is smaller than one {block} px block")
    query_colour = query_rgb[query_mask].mean(0)
    target_colour = tile_rgb[tile_mask].mean(0)
    blocks = tile_rgb[:h, :w].reshape(h // block, block, w // block, block, 3).mean((1, 3)).reshape(-1, 3)
    distance = float(np.linalg.norm(query_colour - target_colour))
    share = float((np.linalg.norm(blocks - query_colour, axis=1) < distance).mean())
    return distance, share


def _image(root: Path, city: str, name: str) -> np.ndarray:
    from PIL import Image

    hits = [p for p in (root / "urban" / city).glob(f"*/{name}")]
    if len(hits) != 1:
        raise FileNotFoundError(f"{root / 'urban' / city}: {len(hits)} files named {name!r} (expected one)")
    with Image.open(hits[0]) as image:
        return np.asarray(image.convert("RGB"), np.float32) / 255.0


def colour_link_samples(root: str | Path, split: str = "val_all", block: int = BLOCK_PX) -> Iterator[LinkSample]:
    """One ``LinkSample`` per record of ``<root>/json/<split>.json`` (a SynthCity or CMA-Loc folder). A record
    whose mask does not fit its image raises naming the file and the record."""
    from pycocotools import mask as mask_utils

    root = Path(root)
    path = root / "json" / f"{split}.json"
    for i, record in enumerate(json.loads(path.read_text())):
        query = _image(root, record["city"], record["mono_filename"])
        tile = _image(root, record["city"], record["sat_filename"])
        masks = [mask_utils.decode(record[key]).astype(bool) for key in ("mono_segmentation", "sate_segmentation")]
        try:
            distance, share = nearer_share(query, masks[0], tile, masks[1], block)
        except ValueError as exc:
            raise ValueError(f"{path} record {i} ({record['mono_filename']}): {exc}") from None
        yield LinkSample("ground" if record["task_type"] == "ground" else "drone", distance, share)


def summarize(samples: list[LinkSample]) -> dict[str, dict[str, float]]:
    """Per setup: records, median colour distance, median and mean nearer share."""
    out: dict[str, dict[str, float]] = {}
    for setup in sorted({s.setup for s in samples}):
        mine = [s for s in samples if s.setup == setup]
        share = np.array([s.nearer_share for s in mine])
        out[setup] = {"records": len(mine), "distance_median": float(np.median([s.colour_distance for s in mine])),
                      "nearer_share_median": float(np.median(share)), "nearer_share_mean": float(share.mean())}
    return out
