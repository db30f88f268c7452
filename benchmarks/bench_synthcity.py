"""SynthCity generation speed: the default laptop dataset end to end, paper-like sizes, and single renders.

Prints (and writes under ``outputs/benchmarks/``) wall time, CPU time, pairs and pairs/s for

* the default laptop dataset (all splits, both setups, seen and unseen cities), with the default
  process count (2 on this machine);
* paper-like sizes (518 px queries / crops, 1280 px raw tiles) on one city, one process;
* one ground view, one drone view and one whole-city satellite render at 112 and 518 px.

    python benchmarks/bench_synthcity.py            # everything (the default dataset takes ~1-3 min)
    python benchmarks/bench_synthcity.py --quick    # skip the full default dataset
    python benchmarks/bench_synthcity.py --smoke    # one small city, renders at 112 once (seconds; the tests)

The roofline header (``roofline.py``) comes first.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, time_call, write_table  # noqa: E402
from roofline import print_header  # noqa: E402


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def generation_case(name: str, settings) -> dict:
    from gageo.synthcity import generate, read_manifest

    with tempfile.TemporaryDirectory(prefix="synthcity_bench_") as tmp:
        cpu0, t0 = _cpu_seconds(), time.perf_counter()
        generate(Path(tmp) / "data", settings, progress=False)
        wall, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
        stats = read_manifest(Path(tmp) / "data")["stats"]
        size_mb = sum(p.stat().st_size for p in (Path(tmp) / "data").rglob("*") if p.is_file()) / 2**20
    pairs = stats["total_pairs"]
    return {"case": name, "size": f"{settings.query_size}/{settings.crop_size}/{settings.raw_size}",
            "pairs": pairs, "wall_s": wall, "cpu_s": cpu, "pairs_per_s": pairs / wall,
            "pairs_per_cpu_s": pairs / cpu, "disk_mb": size_mb,
            "note": " ".join(f"{k}={v}" for k, v in stats["pairs"].items() if v)}


def render_cases(size: int, repeats: int = 5) -> list[dict]:
    import numpy as np

    from gageo.synthcity import SynthCitySettings
    from gageo.synthcity.context import city_context, clear_city_cache
    from gageo.synthcity.render import render_pinhole, render_satellite
    from gageo.synthcity.units import drone_cameras, ground_cameras

    settings = SynthCitySettings(query_size=size, crop_size=size, raw_size=int(round(size * 1280 / 518)))
    t_city = time_call(lambda: (clear_city_cache(), city_context(settings, 0)), repeats=1, warmup=0)["min_s"]
    ctx = city_context(settings, 0)
    rng = np.random.default_rng(0)
    g_cam = next(ground_cameras(ctx, settings, rng))[0]
    d_cam = next(drone_cameras(ctx, settings, rng))[0]
    city = ctx.city
    rows = [{"case": f"city build + satellite render {ctx.sat_cam.size}px", "size": size, "seconds": t_city}]
    for label, cam in (("ground view", g_cam), ("drone view", d_cam)):
        t = time_call(lambda cam=cam: render_pinhole(cam, city.mesh, city.ground, city.light), repeats=repeats)["median_s"]
        rows.append({"case": label, "size": size, "seconds": t, "views_per_s": 1 / t})
    t = time_call(lambda: render_satellite(ctx.sat_cam, city.mesh, city.ground.rgb, city.light),
                  repeats=max(1, min(3, repeats)))
    rows.append({"case": f"satellite render {ctx.sat_cam.size}px", "size": size, "seconds": t["median_s"]})
    return rows


def main() -> None:
    from gageo.synthcity import SynthCitySettings

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the full default dataset")
    parser.add_argument("--smoke", action="store_true", help="one city of 4 + 4 pairs, renders at 112 once")
    args = parser.parse_args()
    print_header(1)
    rows = []
    if args.smoke:
        rows.append(generation_case("smoke, 1 city, 1 process", SynthCitySettings(
            cities=1, unseen_cities=0, ground_pairs_per_city=4, drone_pairs_per_city=4, workers=1)))
        write_table("synthcity_generation", rows, ["case", "size", "pairs", "wall_s", "cpu_s", "pairs_per_s",
                                                   "pairs_per_cpu_s", "disk_mb", "note"],
                    f"SynthCity generation ({machine_note()})")
        write_table("synthcity_render", render_cases(112, repeats=1), ["case", "size", "seconds", "views_per_s"],
                    f"SynthCity single renders, one process ({machine_note()})")
        return
    if not args.quick:
        rows.append(generation_case("default laptop dataset", SynthCitySettings()))
    rows.append(generation_case("laptop, 1 city, 1 process", SynthCitySettings(
        cities=1, unseen_cities=0, ground_pairs_per_city=60, drone_pairs_per_city=60, workers=1)))
    rows.append(generation_case("paper-like, 1 city, 1 process", SynthCitySettings.paper_like(
        cities=1, unseen_cities=0, ground_pairs_per_city=30, drone_pairs_per_city=30, workers=1)))
    write_table("synthcity_generation", rows,
                ["case", "size", "pairs", "wall_s", "cpu_s", "pairs_per_s", "pairs_per_cpu_s", "disk_mb", "note"],
                f"SynthCity generation ({machine_note()})")
    renders = render_cases(112) + render_cases(518)
    write_table("synthcity_render", renders, ["case", "size", "seconds", "views_per_s"],
                f"SynthCity single renders, one process ({machine_note()})")


if __name__ == "__main__":
    main()
