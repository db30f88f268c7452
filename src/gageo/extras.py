"""The optional extras of the package and the one check that names the missing one.

Features outside the main job need packages that ``pip install -e .`` does not bring (``pyproject.toml``'s
``[project.optional-dependencies]``). Each such feature calls :func:`require` before its first use of them, so
a user without the extra reads which extra to install, not a bare ``ModuleNotFoundError`` from deep inside.
The check looks modules up without importing them (cheap enough for every call).
"""

from __future__ import annotations

import importlib.util

__all__ = ["EXTRAS", "MissingExtraError", "require"]

# extra -> the modules it provides that gageo imports
EXTRAS: dict[str, tuple[str, ...]] = {
    "geo": ("rasterio", "shapely"),
    "demo": ("gradio",),
    "export": ("onnx", "onnxruntime", "onnxscript"),
    "deepspeed": ("deepspeed",),
    "tensorboard": ("tensorboard",),
    "wandb": ("wandb",),
    "parallel": ("hydra_plugins.hydra_joblib_launcher",),
    "submitit": ("hydra_plugins.hydra_submitit_launcher",),
}


class MissingExtraError(ImportError):
    """A feature was used without the optional extra that provides its packages."""


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a stand-in module without a spec
        return False


def require(extra: str, feature: str) -> None:
    """Raise :class:`MissingExtraError` naming ``extra`` when any of its modules is not installed."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; the extras are {sorted(EXTRAS)}")
    missing = [m for m in EXTRAS[extra] if not _installed(m)]
    if missing:
        raise MissingExtraError(f"{feature} needs the optional '{extra}' extra ({', '.join(missing)} not "
                                f"installed): pip install -e '.[{extra}]'  (or pip install 'gageo[{extra}]')")
