"""``gageo_config.json``, the settings file of a gageo folder (``save_pretrained``, ``gageo.models.convert``),
read with every problem named: the file, the key and what is wrong.

``read_converted_config(path)`` returns the parsed object after checking that it is JSON, that it is an
object, that ``gageo_kwargs`` (the network's flat settings, rebuilt with ``gageo.models.build_gageo``) is an
object whose keys are settings (``gageo.models.presets.SETTINGS``, in today's form after
``gageo.models.presets.upgrade_settings``), and that each value has the type the settings table declares
(``depth: "four"`` used to end deep inside the network's construction in a ``TypeError`` about string
formatting). Types are read from that table, so a new setting needs no change here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gageo.models.presets import SETTINGS, upgrade_settings
from gageo.stored_config import check_stored_config
from gageo.weights.errors import CheckpointReadError

__all__ = ["ConfigFileError", "read_converted_config"]


class ConfigFileError(CheckpointReadError):
    """``gageo_config.json`` is not valid JSON, or a key of it is missing, unknown or of the wrong type."""


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# type (as written in presets.SETTINGS) -> (test, description); unknown types are not checked
_SCALARS = {
    "int": (_is_int, "an integer"),
    "float": (lambda v: _is_int(v) or isinstance(v, float), "a number"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "dict": (lambda v: isinstance(v, dict), "an object"),
    "Sequence[int]": (lambda v: isinstance(v, list) and all(_is_int(x) for x in v), "a list of integers"),
}


def _expected(annotation: str) -> tuple[Any, str] | None:
    """(test, description) for an annotation such as ``int | None``; None when it is not one we know."""
    parts = [p.strip() for p in str(annotation).split("|")]
    optional = "None" in parts
    known = [_SCALARS[p] for p in parts if p != "None" and p in _SCALARS]
    if not known or len(known) != len([p for p in parts if p != "None"]):
        return None
    description = " or ".join(d for _, d in known) + (" or null" if optional else "")
    return (lambda v: (optional and v is None) or any(test(v) for test, _ in known)), description


def _check_kwargs(path: Path, kwargs: Any) -> None:
    if not isinstance(kwargs, dict):
        raise ConfigFileError(f"{path}: 'gageo_kwargs' must be an object of GAGeo settings (build_gageo's), got "
                              f"{type(kwargs).__name__}")
    for key, value in upgrade_settings(kwargs).items():
        if key not in SETTINGS:
            raise ConfigFileError(f"{path}: 'gageo_kwargs.{key}' is not a setting of GAGeo (build_gageo's; known: "
                                  f"{', '.join(sorted(SETTINGS))})")
        expected = _expected(SETTINGS[key][0])
        if expected is not None and not expected[0](value):
            raise ConfigFileError(f"{path}: 'gageo_kwargs.{key}' is {value!r} ({type(value).__name__}); "
                                  f"expected {expected[1]}")


def read_converted_config(path: str | Path) -> dict[str, Any]:
    """The parsed ``gageo_config.json`` at ``path``, checked (module docstring); ``ConfigFileError`` naming
    the file and the key otherwise."""
    path = Path(path)
    try:
        settings = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigFileError(f"{path}: not valid JSON ({err}); it is the settings file of a gageo folder "
                              "(rewrite it with save_pretrained / python -m gageo.models.convert)") from err
    if not isinstance(settings, dict):
        raise ConfigFileError(f"{path}: expected a JSON object with 'gageo_kwargs', got {type(settings).__name__}")
    if "gageo_kwargs" not in settings:
        raise ConfigFileError(f"{path}: no 'gageo_kwargs' (the GAGeo settings)")
    # a foreign _target_ is refused first, by the check every stored config passes (names key and target)
    check_stored_config(settings, path)
    _check_kwargs(path, settings["gageo_kwargs"])
    image_size = settings.get("image_size")
    if image_size is not None and not (_is_int(image_size) and image_size > 0):
        raise ConfigFileError(f"{path}: 'image_size' is {image_size!r}; expected a positive integer")
    return settings
