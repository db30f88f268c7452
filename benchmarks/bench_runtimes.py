"""Inference runtimes side by side: eager fp32 / bf16, torch.compile, ONNX Runtime and dynamic int8, same run.

For each size preset at its native resolution (tiny 112, small 224; large 518 only with ``--large``, it takes
minutes and ~10 GB) the GAGeo forward (batch 1, point prompt, random weights seeded 0, the export wrapper
``gageo.export.ExportedGAGeo``: the tensors-in / tuple-out form every runtime can run) runs under:

* ``eager_fp32``: plain PyTorch, ``torch.inference_mode``; the reference of the differences below;
* ``eager_bf16``: ``precision=bf16`` (``gageo.utils.precision``: bf16 autocast, matmul weights stored in bf16);
* ``compile``: ``torch.compile`` (inductor, default mode); ``prepare_s`` is the first call, compile included;
* ``onnxruntime``: exported once with ``gageo.export.export_onnx`` (its own process: ``export_s``), run by an
  ONNX Runtime CPU session with ``--threads`` intra-op threads (``prepare_s``: session creation); the output
  compared is ``gageo.export.run_onnx``'s (the project's reader, rotation finished in NumPy);
* ``int8_dynamic``: ``torch.ao.quantization.quantize_dynamic`` of the Linear layers (int8 weights, activations
  quantized per call), except the few whose ``.weight`` the network reads (``INT8_KEEP_FP32``).

Each runtime runs in a fresh process (``common.run_isolated``), so its peak RSS is its own: the ONNX Runtime
process loads only the ``.onnx`` file (plus torch, for the inputs and the comparison). Time: the median of
``--repeats`` calls after the warm-up, the runtimes **taking turns** call by call in one more process (all of
them prepared there), so that other jobs on the machine slow each alike (``alone_median_s``: the median in
the runtime's own process; large is timed only that way, see ``ALONE_ONLY``). Differences from eager fp32 on the same fixed inputs: ``box_l1_px``
(sum over the 4 box coordinates of |delta|, in pixels of the input), ``mask_iou`` (IoU of the thresholded
mask with fp32's), ``position_px`` (camera position distance, pixels) and ``rotation_deg`` (geodesic angle
between the rotation matrices). Then the fastest runtime within the bounds below is printed, per call and
for a single call including its preparation (the bounds and ``differences`` live in
``gageo.inference.runtime_choice``, where ``precision=auto`` applies them). OpenVINO is not measured: it is not installed here (see
``OPENVINO_NOTE``). The roofline header (``roofline.py``) comes first; ``gflops`` is the forward's FLOPs
(counted on eager fp32) over each runtime's median time.

    python benchmarks/bench_runtimes.py                 # tiny 112 and small 224, every runtime (~10 min)
    python benchmarks/bench_runtimes.py --large         # and large 518 (long)
    python benchmarks/bench_runtimes.py --smoke         # tiny 112, one call, no compile (the tests)
    python benchmarks/bench_runtimes.py --sizes tiny --runtimes eager_fp32 compile
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402
from roofline import achieved, count_flops, print_header  # noqa: E402

# The bounds a runtime must stay within (differences from eager fp32, same inputs, batch 1) and how the
# differences are measured are stated once, where precision=auto applies them too
from gageo.inference.runtime_choice import (  # noqa: E402
    BOUNDS,
    BOX_L1_PX_MAX,
    MASK_IOU_MIN,
    POSITION_PX_MAX,
    ROTATION_DEG_MAX,
    RSS_MAX_RATIO,
    differences,
)
from gageo.inference.runtime_choice import within_bounds as _accuracy_within_bounds  # noqa: E402

NATIVE = {"tiny": 112, "small": 224, "large": 518}  # small: DINOv2 ViT-S/14's own resolution; large: official
RUNTIMES = ("eager_fp32", "eager_bf16", "compile", "onnxruntime", "int8_dynamic")
PROMPT = "point"
REPEATS = {"tiny": 20, "small": 10, "base": 5, "large": 3}
# sizes timed only in their own processes: all runtimes of large in one process would need ~5 x 4 GB
ALONE_ONLY = ("large",)
# Linear layers left in fp32 by int8_dynamic: the network reads their ``.weight`` tensor itself (its dtype, to
# cast inputs), which a dynamically quantized Linear no longer has (``weight`` is a method there)
INT8_KEEP_FP32 = ("backbone.final_proj", "fc_rot")
# checked on 2026-12-24 with `pip download openvino --no-deps`: this machine's package index has openvino
# 2026.5.1 (cp311, manylinux x86_64), but it is not installed in the project's environment (and is not
# installed by this script); it could be offered as an optional extra beside ``export`` (onnx, onnxruntime)
OPENVINO_NOTE = ("OpenVINO: not available (not installed in this environment; the package index does have "
                 "openvino 2026.5.1, so it could be added as an optional extra; not measured)")


def _net(size: str, image_size: int):
    import torch

    from gageo.models import build_gageo

    torch.manual_seed(0)
    return build_gageo(size=size, image_size=image_size).eval()


def _outputs(values) -> dict:
    """The compared outputs as float32 NumPy arrays (from the wrapper's tuple or run_onnx's dict)."""
    import numpy as np

    from gageo.export import OUTPUT_NAMES

    if not isinstance(values, dict):
        values = dict(zip(OUTPUT_NAMES, values, strict=True))
    keep = ("pred_boxes", "mask_logits", "position", "rotation_matrix")
    return {k: np.asarray(values[k].float().numpy() if hasattr(values[k], "float") else values[k], dtype=np.float32)
            for k in keep}


def export_case(size: str, image_size: int, path: str) -> dict:
    """Export the seeded network to ``path`` (ONNX); the export's wall time."""
    import time

    from gageo.export import export_onnx

    net = _net(size, image_size)
    t0 = time.perf_counter()
    export_onnx(net, path, prompt_type=PROMPT)
    return {"export_s": time.perf_counter() - t0, "onnx_mb": Path(path).stat().st_size / 2**20}


def _prepare(runtime: str, size: str, image_size: int, onnx_path: str | None):
    """(call, context manager factory, prepare_s, inputs) of one runtime on the seeded network."""
    import contextlib
    import copy
    import time
    import warnings

    import torch

    from gageo.export import ExportedGAGeo

    net = _net(size, image_size)
    wrapper = ExportedGAGeo(net, PROMPT).eval()
    inputs = wrapper.example_inputs(batch=1, seed=0)
    ctx = contextlib.nullcontext
    t0 = time.perf_counter()
    if runtime == "eager_fp32":
        call = lambda: wrapper(*inputs)  # noqa: E731
    elif runtime == "eager_bf16":
        from gageo.utils.precision import cast_for_inference, inference_autocast

        cast_for_inference(net, "bf16")

        def ctx():
            return inference_autocast("bf16", "cpu")

        call = lambda: wrapper(*inputs)  # noqa: E731
    elif runtime == "compile":
        compiled = torch.compile(wrapper)
        call = lambda: compiled(*inputs)  # noqa: E731
    elif runtime == "int8_dynamic":
        from torch.ao.quantization import default_dynamic_qconfig, quantize_dynamic

        spec = {name: default_dynamic_qconfig for name, m in net.named_modules()
                if isinstance(m, torch.nn.Linear) and not any(name.endswith(k) for k in INT8_KEEP_FP32)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.ao.quantization's deprecation notice
            qnet = quantize_dynamic(copy.deepcopy(net), spec, dtype=torch.qint8)
        del net
        qwrapper = ExportedGAGeo(qnet, PROMPT).eval()
        call = lambda: qwrapper(*inputs)  # noqa: E731
    elif runtime == "onnxruntime":
        import numpy as np
        import onnxruntime as ort

        from gageo.export import ONNX_OUTPUT_NAMES, finish_rotation

        if onnx_path is None:
            raise ValueError("onnxruntime needs the exported file")
        del net, wrapper
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = torch.get_num_threads()
        opts.inter_op_num_threads = 1
        session = ort.InferenceSession(onnx_path, opts, providers=["CPUExecutionProvider"])
        feed = {i.name: x.numpy().astype(np.float32) for i, x in zip(session.get_inputs(), inputs, strict=True)}

        def call():
            out = dict(zip(ONNX_OUTPUT_NAMES, session.run(list(ONNX_OUTPUT_NAMES), feed), strict=True))
            out["rotation_matrix"] = finish_rotation(out["rotation_raw"])
            return out
    else:
        raise ValueError(f"unknown runtime {runtime!r}; choose from {RUNTIMES}")
    return call, ctx, time.perf_counter() - t0, inputs


def runtime_case(runtime: str, size: str, image_size: int, repeats: int, onnx_path: str | None = None,
                 flops: bool = False) -> dict:
    """One runtime alone in its process: preparation time, first call, median / min of ``repeats`` calls
    (``alone_*``), the outputs of the first call."""
    import time

    import torch

    from gageo.export import run_onnx

    call, ctx, prepare_s, inputs = _prepare(runtime, size, image_size, onnx_path)
    with torch.inference_mode(), ctx():
        t0 = time.perf_counter()
        first = call()
        first_s = time.perf_counter() - t0
        timing = time_call(call, repeats=repeats, warmup=1)
        n_flops = count_flops(call) if flops else None
    if runtime == "onnxruntime":
        first = run_onnx(onnx_path, *inputs)  # what the project's reader returns (its own default session)
    if runtime == "compile":
        prepare_s, first_s = prepare_s + first_s, None  # the first call is the compile
    return {"prepare_s": prepare_s, "first_call_s": first_s, "alone_median_s": timing["median_s"],
            "alone_min_s": timing["min_s"], "flops": n_flops, "outputs": _outputs(first)}


def interleaved_case(size: str, image_size: int, runtimes: list[str], repeats: int,
                     onnx_path: str | None = None) -> dict:
    """Every runtime prepared in one process, then timed taking turns call by call (A B C ... A B C ...), so
    that a machine whose load changes slows each runtime alike: ``{runtime: {"median_s", "min_s"}}``."""
    import statistics
    import time

    import torch

    prepared = {rt: _prepare(rt, size, image_size, onnx_path) for rt in runtimes}
    times: dict[str, list[float]] = {rt: [] for rt in runtimes}
    with torch.inference_mode():
        for call, ctx, _, _ in prepared.values():
            with ctx():
                call()  # compile happens here
                call()
        for _ in range(repeats):
            for rt, (call, ctx, _, _) in prepared.items():
                with ctx():
                    t0 = time.perf_counter()
                    call()
                    times[rt].append(time.perf_counter() - t0)
    return {rt: {"median_s": statistics.median(v), "min_s": min(v)} for rt, v in times.items()}


def within_bounds(row: dict, ref_rss: float | None) -> bool:
    """A row's accuracy within the bounds (``gageo.inference.runtime_choice``) and its peak RSS within
    ``RSS_MAX_RATIO`` of eager fp32's."""
    if row.get("error") or row.get("median_s") is None or "box_l1_px" not in row:
        return False
    ok = _accuracy_within_bounds(row)
    if ref_rss and row.get("peak_rss_mb"):
        ok = ok and row["peak_rss_mb"] <= RSS_MAX_RATIO * ref_rss
    return ok


__all__ = ["BOUNDS", "BOX_L1_PX_MAX", "MASK_IOU_MIN", "POSITION_PX_MAX", "ROTATION_DEG_MAX", "RSS_MAX_RATIO",
           "differences", "main", "within_bounds"]


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["tiny", "small"], choices=sorted(NATIVE))
    parser.add_argument("--large", action="store_true", help="also large at 518 (minutes, ~10 GB)")
    parser.add_argument("--runtimes", nargs="+", default=None, choices=RUNTIMES,
                        help="default: all (--smoke: all but compile, whose first call takes about a minute)")
    parser.add_argument("--repeats", type=int, default=None, help=f"timed calls (default {REPEATS})")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="tiny only, one timed call, no compile (seconds)")
    args = parser.parse_args(argv)
    roof = print_header(args.threads)
    sizes = ["tiny"] if args.smoke else list(dict.fromkeys(args.sizes + (["large"] if args.large else [])))
    runtimes = args.runtimes or [r for r in RUNTIMES if not (args.smoke and r == "compile")]
    if "eager_fp32" not in runtimes:
        runtimes = ["eager_fp32", *runtimes]  # the reference of every difference
    peaks = {"eager_bf16": roof["bf16_gflops"]}
    all_rows: list[dict] = []
    verdicts: list[str] = []
    with tempfile.TemporaryDirectory(prefix="gageo_bench_runtimes_") as tmp:
        for size in sizes:
            res = NATIVE[size]
            repeats = 1 if args.smoke else (args.repeats or REPEATS[size])
            timeout = 3600 if size == "large" else 1800
            rows: list[dict] = []
            export = {}
            if "onnxruntime" in runtimes:
                export = run_isolated(export_case, threads=args.threads, timeout_s=timeout, size=size,
                                      image_size=res, path=str(Path(tmp) / f"{size}.onnx"))
            ref, flops, ref_row = None, None, {}
            for runtime in runtimes:
                row: dict = {"case": f"{size} {res}", "runtime": runtime}
                if runtime == "onnxruntime" and "error" in export:
                    row["error"] = f"export: {export['error']}"
                    rows.append(row)
                    continue
                r = run_isolated(runtime_case, threads=args.threads, timeout_s=timeout, runtime=runtime, size=size,
                                 image_size=res, repeats=repeats, onnx_path=str(Path(tmp) / f"{size}.onnx"),
                                 flops=runtime == "eager_fp32")
                outputs = r.pop("outputs", None)
                row.update({k: v for k, v in r.items() if k != "flops"})
                if runtime == "eager_fp32":
                    ref, flops, ref_row = outputs, r.get("flops"), row
                if runtime == "onnxruntime":
                    row["export_s"], row["export_rss_mb"] = export.get("export_s"), export.get("peak_rss_mb")
                if outputs is not None and ref is not None:
                    row.update(differences(outputs, ref, res))
                rows.append(row)
            timed = [r["runtime"] for r in rows if not r.get("error")]
            turns: dict = {}
            if size not in ALONE_ONLY and len(timed) > 1:
                turns = run_isolated(interleaved_case, threads=args.threads, timeout_s=timeout, size=size,
                                     image_size=res, runtimes=timed, repeats=repeats,
                                     onnx_path=str(Path(tmp) / f"{size}.onnx"))
            for row in rows:
                t = turns.get(row["runtime"]) or {}
                row["median_s"] = t.get("median_s", row.get("alone_median_s"))
                row["min_s"] = t.get("min_s", row.get("alone_min_s"))
                if "error" in turns and not row.get("error"):
                    row["note"] = f"turns: {turns['error']}; times of the process alone"
                got = achieved(flops, row.get("median_s"), peaks.get(row["runtime"], roof["fp32_gflops"]))
                row["gflops"], row["frac_of_peak"] = got.get("achieved_gflops"), got.get("frac_of_peak")
            base, ref_rss = ref_row.get("median_s"), ref_row.get("peak_rss_mb")
            for row in rows:
                if base and row.get("median_s"):
                    row["speedup"] = base / row["median_s"]
                if ref_rss and row.get("peak_rss_mb"):
                    row["rss_vs_fp32"] = row["peak_rss_mb"] / ref_rss
                row["ok"] = "yes" if within_bounds(row, ref_rss) else "no"
                row["one_call_s"] = ((row.get("prepare_s") or 0) + (row.get("export_s") or 0)
                                     + (row.get("first_call_s") or row.get("median_s") or 0)) if row.get("median_s") else None
            all_rows += rows
            good = [r for r in rows if r["ok"] == "yes"]
            if good:
                fast = min(good, key=lambda r: r["median_s"])
                once = min(good, key=lambda r: r["one_call_s"])
                verdicts.append(f"{size} {res}: fastest per call within bounds: {fast['runtime']} "
                                f"({fast['median_s'] * 1e3:.1f} ms, {fast.get('speedup', 1):.2f}x eager fp32); "
                                f"for a single call incl. preparation: {once['runtime']} ({once['one_call_s']:.2f} s)")
            else:
                verdicts.append(f"{size} {res}: no runtime within bounds")
    columns = ["case", "runtime", "median_s", "min_s", "speedup", "alone_median_s", "prepare_s", "export_s",
               "first_call_s", "one_call_s", "peak_rss_mb", "rss_vs_fp32", "box_l1_px", "mask_iou", "position_px",
               "rotation_deg", "ok", "gflops", "frac_of_peak", "note", "error"]
    write_table("runtimes", all_rows, columns,
                f"GAGeo inference runtimes, batch 1, {PROMPT} prompt, random weights, {args.threads} threads "
                f"({machine_note()}); differences against eager_fp32; ok = within bounds ({BOUNDS}); frac_of_peak: "
                f"against the fp32 matmul peak (eager_bf16: the bf16 peak)")
    print(f"bounds: {BOUNDS}")
    for line in verdicts:
        print(line)
    print(OPENVINO_NOTE if importlib.util.find_spec("openvino") is None
          else "OpenVINO: installed, but this script has no OpenVINO path yet (not measured)")
    return all_rows


if __name__ == "__main__":
    main()
