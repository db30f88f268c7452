"""Command line of SynthCity: ``python -m gageo.synthcity [generate|preview|stats] key=value ...``.

* ``generate`` (default): ``out=<folder>`` plus any ``SynthCitySettings`` field as ``key=value``
  (``cities=8 seed=0 query_size=518 ...``; ``paper=true`` starts from the paper-like sizes; ``version=2`` /
  ``version=3`` the dataset versions with symmetry-breaking cues). Existing output with the same settings
  fingerprint is reused unless ``force=true``; a folder of another dataset version is refused unless
  ``force=true``.
* ``preview``: ``out=<folder> split=test n=12 file=<png>`` writes a contact sheet (default
  ``<out>/preview_<split>.png``).
* ``stats``: prints the manifest statistics of ``out``.
* ``cvogl``: ``out=<SynthCity folder> dest=<folder>`` writes the optional CVOGL / CVOGL-Seg-style export
  of the val / test / unseen records (``gageo.synthcity.cvogl_export``).
* ``geotiff``: ``out=<SynthCity folder> [cities=A,B]`` writes the georeferenced ``geo/`` outputs (city
  orthophoto GeoTIFFs, footprint GeoJSON, map-frame records) into an existing folder
  (``gageo.synthcity.geotiff.ensure_orthophotos``; needs the ``geo`` extra). ``generate geotiff=true``
  writes them during generation.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from gageo.synthcity.generate import ensure_dataset, generate
from gageo.synthcity.manifest import read_manifest
from gageo.synthcity.settings import SynthCitySettings

_COMMANDS = ("generate", "preview", "stats", "cvogl", "geotiff")


def _help() -> str:
    from dataclasses import fields

    lines = [__doc__.strip(), "", "SynthCitySettings fields (key=value for generate):"]
    lines += [f"  {f.name} = {f.default!r}" for f in fields(SynthCitySettings)]
    return "\n".join(lines)


def _parse(argv: list[str]) -> tuple[str, dict[str, str]]:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(_help())
        raise SystemExit(0)
    command = "generate"
    if argv and argv[0] in _COMMANDS:
        command, argv = argv[0], argv[1:]
    args = {}
    for item in argv:
        if "=" not in item:
            raise SystemExit(f"synthcity: expected key=value, got {item!r} (commands: {', '.join(_COMMANDS)})")
        key, value = item.split("=", 1)
        args[key.lstrip("+").strip()] = value.strip()
    return command, args


def _truthy(value: str) -> bool:
    return value.lower() in ("1", "true", "yes", "on")


def main(argv: list[str] | None = None) -> int:
    command, args = _parse(list(sys.argv[1:] if argv is None else argv))
    if "out" not in args:
        raise SystemExit("synthcity: out=<folder> is required")
    out = Path(args.pop("out"))
    if command == "preview":
        from gageo.synthcity.preview import contact_sheet

        split = args.pop("split", "test")
        png = contact_sheet(out, args.pop("file", out / f"preview_{split}.png"), split=split,
                            n=int(args.pop("n", 12)), seed=int(args.pop("seed", 0)))
        print(png)
        return 0
    if command == "cvogl":
        from gageo.synthcity.cvogl_export import export_cvogl

        if "dest" not in args:
            raise SystemExit("synthcity cvogl: dest=<folder> is required")
        print(export_cvogl(out, Path(args.pop("dest"))))
        return 0
    if command == "geotiff":
        from gageo.synthcity.geotiff import ensure_orthophotos

        cities = [c for c in args.pop("cities", "").split(",") if c] or None
        try:
            print(ensure_orthophotos(out, cities))
        except (FileNotFoundError, ValueError, ImportError) as exc:
            raise SystemExit(f"synthcity geotiff: {exc}") from exc
        return 0
    if command == "stats":
        try:
            manifest = read_manifest(out)
        except ValueError as exc:   # a dataset version this gageo does not know
            raise SystemExit(f"synthcity: {exc}") from exc
        if manifest is None:
            raise SystemExit(f"synthcity: no SynthCity manifest in {out}")
        print(json.dumps(manifest.get("stats", {}), indent=1))
        return 0
    force = _truthy(args.pop("force", "false"))
    paper = _truthy(args.pop("paper", "false"))
    try:
        base = SynthCitySettings.paper_like().to_dict() if paper else {}
        settings = SynthCitySettings.from_any(base | args)
        settings.validate()
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"synthcity: {exc}") from exc
    t0 = time.perf_counter()
    try:
        (generate if force else ensure_dataset)(out, settings)
    except ValueError as exc:   # a folder of another or an unknown dataset version
        raise SystemExit(f"synthcity: {exc}") from exc
    print(f"{out} ({settings.fingerprint()}) ready in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
