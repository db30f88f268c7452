"""Target-free training tiles: training samples whose satellite tile provably does not show the referred building.

A departure from the paper (``docs/search.md``, "Presence from target-free tiles"), off by default and under
``scale=paper``: with probability ``rate`` per training sample, ``TargetFreeTileDataset`` replaces the
sample's satellite window by a window of the same city that does not meet the target building's footprint,
so that the box head's objectness learns to say "not here" (``gageo.search`` ranks windows by it). The
query image and its prompts stay the sample's own; the supervision targets that a target-free window does
not have (box, mask, camera, rotation) are marked, never faked: they are NaN, ``has_pose`` /
``has_rotation`` are False, and ``has_target`` is False (``gageo.data.schema``). The criterion then trains
only the objectness term on such a sample (``gageo.losses.criterion``).

Where the negatives come from: the raw satellite tiles (``urban/<city>/sate/``) that the city's training
records reference, cropped like a training window (``crop_size`` raw pixels at an integer offset, resized
to S with the dataset's reader), so a negative has exactly the scale, reader and resampling of a positive
training window. Their placement comes from SynthCity's ``meta/<split>.json`` (per record, in the order of
``json/<split>.json``: the target's ``footprint_world`` and the raw tile's ``satellite_camera``, world
metres): a window is accepted when its ground rectangle is farther than ``margin_px`` satellite pixels from
the footprint polygon (shapely). The georeferenced orthophoto of ``geo/`` (what area search reads) is
optional output of the generator and needs rasterio; the raw tiles are always there. Real CMA-Loc has no
footprints and no tile placement, so the option is refused there, naming the missing file.

Draws are reproducible and resumable like the training crops: the coin and the window come from torch's
global RNG, which the resumable training loader seeds per (seed, epoch, index)
(``gageo.data.resumable_loader.SeededDataset``); with ``rate = 0`` nothing is drawn and every sample is the
wrapped dataset's own, plus ``has_target = True``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from gageo.data.transforms import DataError, image_to_tensor, resize_rgb

log = logging.getLogger(__name__)

__all__ = ["PRESENCE_KINDS", "SUPERVISION_KEYS", "PresenceSettings", "TargetFreeTileDataset", "TileGeometry",
           "TilePlacement"]

PRESENCE_KINDS: tuple[str, ...] = ("off", "target_free_tiles")
# the sample keys a target-free window has no ground truth for (NaN in a negative)
SUPERVISION_KEYS: tuple[str, ...] = ("target_box", "target_mask", "camera_position", "rotation")
META_DIR = "meta"


@dataclass(frozen=True)
class PresenceSettings:
    """``kind``: ``off`` | ``target_free_tiles``; ``rate``: probability in [0, 1] that a training sample is
    target-free; ``margin_px``: least distance, in satellite pixels, between a negative window and the
    target's footprint; ``max_draws``: windows drawn for one sample before giving up (an error naming it)."""

    kind: str = "off"
    rate: float = 0.0
    margin_px: float = 2.0
    max_draws: int = 200

    def __post_init__(self) -> None:
        if self.kind not in PRESENCE_KINDS:
            raise ValueError(f"data.presence.kind must be one of {PRESENCE_KINDS}, got {self.kind!r}")
        if not 0.0 <= float(self.rate) <= 1.0:
            raise ValueError(f"data.presence.rate must lie in [0, 1], got {self.rate}")
        if self.kind == "off" and float(self.rate) != 0.0:
            raise ValueError(f"data.presence.rate={self.rate} with kind 'off': choose presence=target_free_tiles")
        if not float(self.margin_px) >= 0.0:
            raise ValueError(f"data.presence.margin_px must be >= 0, got {self.margin_px}")
        if int(self.max_draws) < 1:
            raise ValueError(f"data.presence.max_draws must be >= 1, got {self.max_draws}")

    @property
    def on(self) -> bool:
        return self.kind != "off"

    @classmethod
    def from_any(cls, value: PresenceSettings | Mapping[str, Any] | None) -> PresenceSettings:
        if value is None:
            return cls()
        if isinstance(value, PresenceSettings):
            return value
        if not isinstance(value, Mapping):
            raise TypeError(f"data.presence must be a mapping (kind, rate, ...), got {type(value).__name__}")
        unknown = sorted(set(value) - {"kind", "rate", "margin_px", "max_draws"})
        if unknown:
            raise ValueError(f"data.presence has unknown key(s) {unknown}; known: kind, rate, margin_px, max_draws")
        return cls(kind=str(value.get("kind", "off")), rate=float(value.get("rate", 0.0)),
                   margin_px=float(value.get("margin_px", 2.0)), max_draws=int(value.get("max_draws", 200)))


@dataclass(frozen=True)
class TilePlacement:
    """A raw satellite tile on the ground: ``file`` (relative to the image root), its top-left corner
    ``origin`` (world x, y in metres; rows run south), ``gsd`` (metres per pixel), ``width`` / ``height`` px."""

    file: str
    origin: tuple[float, float]
    gsd: float
    width: int
    height: int

    def window_polygon(self, x0: int, y0: int, size: int):
        """The ground rectangle (shapely, world metres) of the ``size`` px window at pixel (x0, y0)."""
        from shapely.geometry import box

        left, top = self.origin[0] + x0 * self.gsd, self.origin[1] - y0 * self.gsd
        return box(left, top - size * self.gsd, left + size * self.gsd, top)


class TileGeometry:
    """Per record of a SynthCity split: the target footprint (shapely polygon, world metres) and the
    placement of its raw tile; per city: the distinct raw tiles of its records (``tiles[city]``)."""

    def __init__(self, footprints: list, placements: list[TilePlacement], cities: list[str]) -> None:
        self.footprints = footprints
        self.placements = placements
        self.tiles: dict[str, list[TilePlacement]] = {}
        for city, placement in zip(cities, placements, strict=True):
            known = self.tiles.setdefault(city, [])
            if all(t.file != placement.file for t in known):
                known.append(placement)
        for city in self.tiles:
            self.tiles[city].sort(key=lambda t: t.file)  # file order: independent of record order

    @classmethod
    def of_dataset(cls, dataset: Any) -> TileGeometry:
        """The geometry of a ``CMALocDataset`` read with training crops (raw ``sate`` tiles), from
        ``<root>/meta/<split file>``; a ``DataError`` naming what is missing or inconsistent."""
        from shapely.geometry import Polygon

        if getattr(dataset, "crop", None) != "random" or getattr(dataset, "reference_folder", None) != "sate":
            raise DataError("presence=target_free_tiles needs the training split read with random crops of the raw "
                            f"satellite tiles (crop='random'); got crop={getattr(dataset, 'crop', None)!r}")
        json_file = Path(dataset.json_file)
        meta_file = Path(dataset.root) / META_DIR / json_file.name
        if not meta_file.is_file():
            raise DataError(
                f"presence=target_free_tiles needs per-record ground geometry (each target's building footprint and "
                f"its satellite tile's placement, world metres), which SynthCity writes to {meta_file}; that file "
                f"does not exist (real CMA-Loc has no footprints or tile placement): use presence=off")
        meta = json.loads(meta_file.read_text())
        raw_count = getattr(dataset, "num_records_in_file", None)
        if not isinstance(meta, list) or (raw_count is not None and len(meta) != raw_count):
            raise DataError(f"{meta_file} must list one entry per record of {json_file} "
                            f"({raw_count} records); it has {len(meta) if isinstance(meta, list) else type(meta).__name__}")
        footprints, placements, cities = [], [], []
        for rec in dataset.records:
            entry = meta[rec.index]
            where = f"{meta_file} entry {rec.index} (record {rec.index} of {json_file.name})"
            try:
                camera = entry["satellite_camera"]
                ring = np.asarray(entry["footprint_world"], dtype=np.float64)
                origin = (float(camera["origin_world_top_left"][0]), float(camera["origin_world_top_left"][1]))
                placement = TilePlacement(rec.reference_file, origin, float(camera["gsd_m"]),
                                          int(camera["width"]), int(camera["height"]))
            except (KeyError, TypeError, ValueError, IndexError) as exc:
                raise DataError(f"{where}: no usable footprint_world / satellite_camera ({exc!r})") from exc
            view_city = str(entry.get("view", "")).split("/")[0]
            if view_city and view_city != rec.city:
                raise DataError(f"{where} is of city {view_city!r} but the record is of {rec.city!r}: "
                                f"{meta_file} does not follow {json_file.name}")
            if ring.ndim != 2 or ring.shape[0] < 3 or ring.shape[1] != 2 or not np.isfinite(ring).all():
                raise DataError(f"{where}: footprint_world must be >= 3 finite (x, y) points, got shape {ring.shape}")
            if rec.reference_size is not None and tuple(rec.reference_size) != (placement.width, placement.height):
                raise DataError(f"{where}: satellite_camera is {placement.width}x{placement.height} px but "
                                f"{rec.reference_file} is {rec.reference_size[0]}x{rec.reference_size[1]}")
            footprints.append(Polygon(ring))
            placements.append(placement)
            cities.append(rec.city)
        return cls(footprints, placements, cities)


class TargetFreeTileDataset(Dataset):
    """The training dataset with target-free windows mixed in at ``settings.rate`` (see the module docstring).

    A negative's ``meta['reference_file']`` names the tile it was cut from and the window there,
    ``<tile>@<x0>,<y0>,<size>`` (raw-tile pixels); a positive is the wrapped dataset's sample, unchanged.
    """

    def __init__(self, dataset: Any, settings: PresenceSettings, geometry: TileGeometry | None = None) -> None:
        if not settings.on:
            raise ValueError("TargetFreeTileDataset needs presence settings that are on")
        self.dataset = dataset
        self.settings = settings
        self.geometry = geometry if geometry is not None else TileGeometry.of_dataset(dataset)
        for rec in dataset.records:
            if not self.geometry.tiles.get(rec.city):
                raise DataError(f"record {rec.index} of {dataset.json_file}: no raw tile of city {rec.city!r} known")

    def __len__(self) -> int:
        return len(self.dataset)

    def __getattr__(self, name: str) -> Any:
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def is_negative_draw(self) -> bool:
        """One coin of the global RNG (none at rate 0 or 1: nothing to draw)."""
        rate = float(self.settings.rate)
        if rate <= 0.0:
            return False
        if rate >= 1.0:
            return True
        return bool(torch.rand(()) < rate)

    def negative_window(self, index: int) -> tuple[TilePlacement, int, int]:
        """(tile, x0, y0) of a ``crop_size`` window of the record's city whose ground rectangle is more than
        ``margin_px`` pixels from the record's target footprint; drawn from the global RNG."""
        rec = self.dataset.records[index]
        footprint = self.geometry.footprints[index]
        tiles = self.geometry.tiles[rec.city]
        size = int(self.dataset.crop_size)
        for _ in range(int(self.settings.max_draws)):
            tile = tiles[int(torch.randint(len(tiles), (1,)))]
            if tile.width < size or tile.height < size:
                raise DataError(f"tile {tile.file} ({tile.width}x{tile.height}) is smaller than the {size} px window")
            x0 = int(torch.randint(tile.width - size + 1, (1,)))
            y0 = int(torch.randint(tile.height - size + 1, (1,)))
            if tile.window_polygon(x0, y0, size).distance(footprint) > self.settings.margin_px * tile.gsd:
                return tile, x0, y0
        raise DataError(f"record {rec.index} of {self.dataset.json_file}: no window of city {rec.city!r} "
                        f"{self.settings.margin_px} px clear of the target in {self.settings.max_draws} draws")

    def __getitem__(self, index: int) -> dict:
        negative = self.is_negative_draw()
        sample = self.dataset[index]  # a positive (has_target True), the wrapped dataset's own sample
        if not negative:
            return sample
        tile, x0, y0 = self.negative_window(index)
        size = int(self.dataset.crop_size)
        rec = self.dataset.records[index]
        image = self.dataset._load(rec, "sat_filename (target-free tile)", tile.file, (tile.width, tile.height))
        window = image[y0:y0 + size, x0:x0 + size]
        sample["reference_image"] = image_to_tensor(resize_rgb(window, self.dataset.image_size, self.dataset.library))
        for key in SUPERVISION_KEYS:
            sample[key] = torch.full_like(sample[key], float("nan"))
        sample["has_pose"] = torch.tensor(False)
        sample["has_rotation"] = torch.tensor(False)
        sample["has_target"] = torch.tensor(False)
        sample["meta"] = {**sample["meta"], "reference_file": f"{tile.file}@{x0},{y0},{size}"}
        return sample


def presence_dataset(dataset: Any, settings: PresenceSettings | Mapping[str, Any] | None) -> Any:
    """``dataset`` itself with presence off, else wrapped in a ``TargetFreeTileDataset``."""
    settings = PresenceSettings.from_any(settings)
    if not settings.on:
        return dataset
    wrapped = TargetFreeTileDataset(dataset, settings)
    log.info("presence: target-free tiles at rate %.3g from %d raw tiles of %d cities (%s)", settings.rate,
             sum(len(t) for t in wrapped.geometry.tiles.values()), len(wrapped.geometry.tiles),
             Path(dataset.root) / META_DIR / Path(dataset.json_file).name)
    return wrapped

