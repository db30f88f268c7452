"""Settings of a SynthCity dataset: one frozen dataclass with documented defaults and its fingerprint.

Every field that changes the generated files enters the fingerprint (a SHA-256 of the canonical JSON of
the settings plus the generator version), so ``ensure_dataset`` can tell whether a folder already holds
the requested dataset. ``workers`` only changes how fast the same bytes are produced and is left out.
The defaults are the laptop preset (112 px queries and crops, 280 px raw satellite tiles); the paper-like
preset (518 / 518 / 1280) is ``SynthCitySettings.paper_like()``. World units are metres. ``version`` is the
dataset version (``DATASET_VERSIONS``): 1 is the original city, written bit for bit as before (its
fingerprint and manifest do not mention the version); 2 adds the symmetry-breaking cues of
``gageo.synthcity.city`` (a colour per façade side, a roof trim, an off-centre roof structure with its
shadow, a door with its doorstep) to the same layout, so that a building's heading shows in both views;
3 marks one side instead of giving each its own hue (an accent on its façades and a wide band on the roof
edge above it, with version 2's roof structure, shadow and door), so that the roof keeps its façades'
colour, as in version 1.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

# Bump when a change to the generator changes its output for the same settings.
GENERATOR_VERSION = "synthcity-6"

_NOT_IN_FINGERPRINT = ("workers",)
# Dataset versions this code writes and reads; what each adds is in the module docstring.
DATASET_VERSIONS = (1, 2, 3)
# Added after synthcity-6: left out of the fingerprint and the manifest at their default, so that every
# dataset written before keeps its fingerprint and its manifest's bytes.
_RECORDED_UNLESS_DEFAULT = {"geotiff": False, "version": 1, "unseen_city_size_m": 0.0}
RAW_TO_CROP = 2.5   # default raw-tile / crop side ratio (the paper: 1280 / 518 = 2.47)


@dataclass(frozen=True)
class SynthCitySettings:
    """What to generate. All lengths in metres, angles in degrees, image sizes in pixels (square)."""

    # dataset version (DATASET_VERSIONS): 1 = the original city, 2 = with symmetry-breaking cues (a hue per
    # side), 3 = with one marked side (the roof keeps its façades' colour)
    version: int = 1
    seed: int = 0
    # cities: `cities` seen cities feed train / val / test, `unseen_cities` other cities feed unseen_test
    cities: int = 8
    unseen_cities: int = 2
    city_size_m: float = 400.0
    # side of the unseen cities (0 = city_size_m): e.g. 1000 for the 1 km² rasters of the area-search
    # evaluation, leaving the seen (training) cities as they are
    unseen_city_size_m: float = 0.0
    # images
    query_size: int = 112          # ground and drone query images
    crop_size: int = 112           # val / test satellite crops (crop_sate) and the training crop side
    raw_size: int = 0              # raw satellite tile (sate/); 0 = round(2.5 x crop_size) (paper: 1280 / 518)
    tile_extent_m: float = 210.0   # ground extent of a raw tile: GSD = tile_extent_m / raw_size
    image_format: str = "jpg"      # "jpg" (as real CMA-Loc) or "png"
    jpeg_quality: int = 95
    # how many pairs per city and setup (approximately: whole views are kept)
    ground_pairs_per_city: int = 300
    drone_pairs_per_city: int = 300
    unseen_pairs_per_city: int = 200   # per setup, for each unseen city
    max_targets_per_view: int = 2
    val_fraction: float = 0.06
    test_fraction: float = 0.12
    # ground cameras: eye height on the street, near-level pitch, standard field of view
    ground_eye_height_m: float = 2.2
    ground_fov_deg: float = 90.0
    ground_elevation_deg: tuple[float, float] = (-3.0, 8.0)   # camera elevation above the horizon
    ground_spacing_m: float = 6.0        # sampling spacing along the streets
    # drone cameras: pitch -45 deg, three yaws 120 deg apart around each location
    drone_altitude_m: tuple[float, float] = (28.0, 40.0)
    drone_fov_deg: float = 60.0
    drone_pitch_deg: float = 45.0        # below the horizon
    # annotation filters
    min_query_area_frac: float = 0.012   # visible mask area / query image area
    min_visible_frac: float = 0.45       # visible / unoccluded projected area in the query
    max_border_cut: float = 0.3          # fraction of the projected extent outside the query image
    min_sat_visible_frac: float = 0.9    # visible roof / footprint in the satellite
    # extras
    triplets: bool = True                # ground -> drone triplets (University-1652 style JSON)
    write_instance_ids: bool = False     # also write uint16 instance-id PNGs under urban/<city>/ids/
    geotiff: bool = False                # also write geo/: city orthophoto GeoTIFFs + footprints (rasterio)
    workers: int = 0                     # processes; 0 = min(2, cpu count). Not in the fingerprint.

    def __post_init__(self) -> None:
        if self.raw_size <= 0:   # resolved here so that the fingerprint sees the actual size
            object.__setattr__(self, "raw_size", int(round(RAW_TO_CROP * self.crop_size)))

    # ------------------------------------------------------------------ helpers
    @property
    def gsd(self) -> float:
        """Satellite ground sampling distance, metres per pixel."""
        return self.tile_extent_m / self.raw_size

    def city_side_m(self, seen: bool) -> float:
        """The side of a seen or unseen city in metres (before rounding to whole satellite pixels)."""
        return self.city_size_m if seen or not self.unseen_city_size_m else self.unseen_city_size_m

    @classmethod
    def paper_like(cls, **overrides: Any) -> SynthCitySettings:
        """Paper-like sizes: 518 px queries and crops cut from 1280 px raw tiles (same ground extent)."""
        base = dict(query_size=518, crop_size=518, raw_size=1280)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_any(cls, settings: SynthCitySettings | Mapping[str, Any] | None) -> SynthCitySettings:
        """Accept a settings object, a plain mapping (e.g. an OmegaConf node) or None (defaults)."""
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        if not isinstance(settings, Mapping) and hasattr(settings, "items"):
            settings = dict(settings.items())
        if not isinstance(settings, Mapping):
            raise TypeError(f"SynthCity settings must be a mapping or SynthCitySettings, got {type(settings)}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"unknown SynthCity setting(s) {unknown}; known: {sorted(known)}")
        values = {}
        for key, value in settings.items():
            default = known[key].default
            if isinstance(default, tuple):
                if isinstance(value, str):
                    value = value.strip("()[] ").split(",")
                value = tuple(float(v) for v in value)
            elif isinstance(default, bool):
                value = _to_bool(key, value)
            elif isinstance(default, int):
                value = int(value)
            elif isinstance(default, float):
                value = float(value)
            values[key] = value
        return cls(**values)

    def validate(self) -> None:
        problems = []
        if self.version not in DATASET_VERSIONS:
            problems.append(f"version must be one of {list(DATASET_VERSIONS)}, got {self.version!r}")
        if self.crop_size > self.raw_size:
            problems.append(f"crop_size ({self.crop_size}) must not exceed raw_size ({self.raw_size})")
        if self.tile_extent_m > self.city_size_m:
            problems.append(f"tile_extent_m ({self.tile_extent_m}) must not exceed city_size_m ({self.city_size_m})")
        if self.unseen_city_size_m and not self.tile_extent_m <= self.unseen_city_size_m <= 1000.0:
            problems.append(f"unseen_city_size_m ({self.unseen_city_size_m}) must be 0 (= city_size_m) or in "
                            f"[tile_extent_m ({self.tile_extent_m}), 1000] (cities sit 1000 m apart on the map)")
        if self.image_format not in ("jpg", "png"):
            problems.append(f"image_format must be 'jpg' or 'png', got {self.image_format!r}")
        if self.cities < 1:
            problems.append("cities must be >= 1")
        if not 0 <= self.val_fraction + self.test_fraction < 1:
            problems.append("val_fraction + test_fraction must be in [0, 1)")
        if self.max_targets_per_view < 1:
            problems.append("max_targets_per_view must be >= 1")
        if problems:
            raise ValueError("invalid SynthCity settings: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    def recorded_dict(self) -> dict[str, Any]:
        """The settings as the manifest records them: without ``workers``, and without the later extras
        that are at their default (``_RECORDED_UNLESS_DEFAULT``)."""
        return {k: v for k, v in self.to_dict().items() if k not in _NOT_IN_FINGERPRINT
                and not (k in _RECORDED_UNLESS_DEFAULT and v == _RECORDED_UNLESS_DEFAULT[k])}

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 chars) of everything that changes the output."""
        payload = self.recorded_dict()
        payload["generator_version"] = GENERATOR_VERSION
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def replace(self, **changes: Any) -> SynthCitySettings:
        return dataclasses.replace(self, **changes)


def default_folder(version: Any) -> str:
    """The folder name a dataset version is generated into by default (under the data folder): ``synthcity``
    for version 1 (as before versions existed), ``synthcity_v<N>`` for the others, so versions sit side by side."""
    try:
        number = int(version)
    except (TypeError, ValueError):
        number = None
    if number not in DATASET_VERSIONS or isinstance(version, bool) or str(number) != str(version).strip():
        raise ValueError(f"data.synthcity.version={version!r}: SynthCity dataset versions are {list(DATASET_VERSIONS)}")
    return "synthcity" if number == 1 else f"synthcity_v{number}"


def _to_bool(key: str, value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
        return value.lower() in ("1", "true", "yes", "on")
    if isinstance(value, int):
        return bool(value)
    raise ValueError(f"SynthCity setting {key!r} must be a boolean, got {value!r}")


__all__ = ["DATASET_VERSIONS", "GENERATOR_VERSION", "SynthCitySettings", "default_folder"]
