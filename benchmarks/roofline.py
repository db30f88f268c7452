"""The roofline printed at the top of every benchmark: which CPU, what it can do, and where a model's time goes.

``print_header(threads)`` prints, first thing, the CPU model, the instruction-set flags that decide the
speed of fp32 / bf16 matmuls here (AVX2, AVX512F, AVX512_BF16, AMX_BF16, AMX_TILE; from ``/proc/cpuinfo``,
else from torch's own CPU probe), the torch version, its CPU capability and thread count, and this
machine's fp32 and bf16 matmul peak measured **now** (a square matmul repeated for a fraction of a second,
cached per process and thread count): a machine shared with other jobs lowers that peak and the benchmark
alike, so the fractions of peak below are taken in the same run, never against a figure from another day.
bf16 is measured everywhere and labelled ``emulated`` where the CPU has neither AVX512_BF16 nor AMX (oneDNN
then converts to fp32 around each multiply, and bf16 is usually slower than fp32).

The model benchmarks add ``count_flops`` (``torch.utils.flop_counter.FlopCounterMode`` on one call) and
``profile_groups`` (``torch.profiler``, self CPU time of one call grouped as matmul / attention / norm /
activation / copy-cast / other), printed with ``common.write_profile_table``.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

# the flags that decide which matmul kernels oneDNN / the torch CPU kernels can use
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
# square matmul sizes of the peak measurement; the peak is the best of them. 1024² alone is not enough: with
# other jobs sharing the L3 cache, its three 4 MB fp32 matrices ran at 50 GFLOP/s here while 512² ran at ~200
# and the small model's own Linear layers at ~140 (2026-12-24), so a 1024²-only "peak" read as 2.8x exceeded
PEAK_SIZES = (512, 1024)
PEAK_BUDGET_S = 0.08  # per dtype and size; the whole header costs ~0.3-0.5 s
SAMPLE_S = 0.02  # one timed sample (several matmuls where one is shorter)
PROFILE_BUDGET_S = 1.0  # profiled calls of a fast model: as many as fit in this (a slow one: one call)
GROUPS = ("matmul", "attention", "norm", "activation", "copy-cast", "other")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``sysctl`` on macOS; else ``platform``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    if sys.platform == "darwin":
        try:
            return subprocess.run(["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True,
                                  timeout=5).stdout.strip() or platform.machine()
        except (OSError, subprocess.SubprocessError):
            pass
    return platform.processor() or platform.machine() or "unknown CPU"


def _torch_probe() -> dict[str, bool | None]:
    """The same flags from torch's cpuinfo probe (works where ``/proc/cpuinfo`` does not)."""
    try:
        import torch

        cpu = torch._C._cpu
        probes = {"avx2": "_is_avx2_supported", "avx512f": "_is_avx512_supported",
                  "avx512_bf16": "_is_avx512_bf16_supported", "amx_tile": "_is_amx_tile_supported"}
        out: dict[str, bool | None] = {k: (bool(getattr(cpu, fn)()) if hasattr(cpu, fn) else None)
                                       for k, fn in probes.items()}
        out["amx_bf16"] = out["amx_tile"]  # torch probes the tile unit; the bf16 instructions come with it
        return out
    except Exception:
        return dict.fromkeys(FLAGS)


@functools.lru_cache(maxsize=1)
def cpu_flags() -> tuple[dict[str, bool | None], str]:
    """({flag: present, or None where unknown}, where the flags came from)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                present = set(line.split(":", 1)[1].split())
                return {f: f in present for f in FLAGS}, "/proc/cpuinfo"
    except OSError:
        pass
    return _torch_probe(), "torch cpuinfo probe"


def isa_limits() -> dict[str, str]:
    """The instruction-set caps set in this environment (``ATEN_CPU_CAPABILITY`` for torch's own kernels,
    ``ONEDNN_MAX_CPU_ISA`` for oneDNN's matmuls and convolutions): with ``avx2`` / ``AVX2`` a benchmark runs
    the AVX2-only path of a CPU without AVX512 or native bf16, on this machine's cores, caches and clocks."""
    from gageo.utils.precision import ONEDNN_ISA_ENVS

    return {env: os.environ[env] for env in ("ATEN_CPU_CAPABILITY", *ONEDNN_ISA_ENVS) if os.environ.get(env)}


def bf16_is_native(flags: Mapping[str, bool | None] | None = None) -> bool | None:
    """True where the CPU multiplies bf16 in hardware (AVX512_BF16 or AMX) and oneDNN may use it, False where
    oneDNN emulates it (no such unit, or a ``ONEDNN_MAX_CPU_ISA`` cap below it), None where the flags are
    unknown."""
    from gageo.utils.precision import onednn_cap_excludes_bf16

    flags = flags if flags is not None else cpu_flags()[0]
    if onednn_cap_excludes_bf16():
        return False
    if flags.get("avx512_bf16") or flags.get("amx_bf16"):
        return True
    if flags.get("avx512_bf16") is None and flags.get("amx_bf16") is None:
        return None
    return False


def bf16_label(flags: Mapping[str, bool | None] | None = None) -> str:
    flags = flags if flags is not None else cpu_flags()[0]
    native = bf16_is_native(flags)
    if native is None:
        return "bf16 support unknown"
    if not native:
        from gageo.utils.precision import onednn_isa_cap

        cap = onednn_isa_cap()
        if cap and (flags.get("avx512_bf16") or flags.get("amx_bf16")):
            return f"emulated: oneDNN capped at {cap}"
        return "emulated: no AVX512_BF16 / AMX"
    return "native: " + ("AMX" if flags.get("amx_bf16") else "AVX512_BF16")


@functools.cache
def matmul_peak(dtype: str = "fp32", threads: int | None = None, sizes: tuple[int, ...] = PEAK_SIZES,
                budget_s: float = PEAK_BUDGET_S) -> float:
    """GFLOP/s of the best of repeated ``n x n`` matmuls in ``dtype`` ("fp32" | "bf16"), ``budget_s`` seconds
    per size ``n`` in ``sizes``, at ``threads`` torch threads (None: as set); measured once per process."""
    if isinstance(sizes, int):
        sizes = (sizes,)
    return max(_matmul_rate(dtype, threads, n, budget_s) for n in sizes)


def _matmul_rate(dtype: str, threads: int | None, n: int, budget_s: float) -> float:
    import torch

    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        dt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
        g = torch.Generator().manual_seed(0)
        a = torch.randn(n, n, generator=g).to(dt)
        b = torch.randn(n, n, generator=g).to(dt)
        t0 = time.perf_counter()
        for _ in range(2):
            a @ b
        # several matmuls per sample, so that each sample lasts ~SAMPLE_S whatever the dtype's speed: a
        # best-of over very short samples would pick the rare quiet moments of a shared machine
        inner = max(1, round(SAMPLE_S / max((time.perf_counter() - t0) / 2, 1e-6)))
        best = float("inf")
        start = time.perf_counter()
        while True:
            t0 = time.perf_counter()
            for _ in range(inner):
                a @ b
            t1 = time.perf_counter()
            best = min(best, (t1 - t0) / inner)
            if t1 - start > budget_s:
                break
        return 2 * n**3 / best / 1e9
    finally:
        torch.set_num_threads(old)


@functools.cache
def roofline(threads: int | None = None) -> dict[str, Any]:
    """The facts the header prints, as a dict (measured once per process and thread count)."""
    import torch

    flags, source = cpu_flags()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:
        capability = "unknown"
    return {
        "cpu": cpu_model(), "cores": os.cpu_count(), "flags": flags, "flags_source": source,
        "torch": torch.__version__, "capability": capability, "mkldnn": torch.backends.mkldnn.is_available(),
        "threads": threads or torch.get_num_threads(),
        "fp32_gflops": matmul_peak("fp32", threads), "bf16_gflops": matmul_peak("bf16", threads),
        "bf16_native": bf16_is_native(flags), "bf16_label": bf16_label(flags),
    }


def cpu_line() -> str:
    """``CPU: <model> (<cores> cores); AVX2 yes, ...`` without measuring anything (no torch import)."""
    flags, source = cpu_flags()
    shown = ", ".join(f"{f.upper()} {'?' if v is None else ('yes' if v else 'no')}" for f, v in flags.items())
    limits = isa_limits()
    capped = ("; instruction sets capped by " + ", ".join(f"{k}={v}" for k, v in limits.items())
              + " (this CPU's cores and caches, a lesser CPU's kernels)") if limits else ""
    return f"CPU: {cpu_model()} ({os.cpu_count()} cores); {shown} ({source}){capped}"


def header_lines(threads: int | None = None) -> list[str]:
    r = roofline(threads)
    ratio = r["bf16_gflops"] / r["fp32_gflops"]
    return [
        cpu_line(),
        f"torch {r['torch']} (CPU capability {r['capability']}, oneDNN {'on' if r['mkldnn'] else 'off'}), "
        f"{r['threads']} threads",
        f"roofline: fp32 matmul peak {r['fp32_gflops']:.1f} GFLOP/s; bf16 {r['bf16_gflops']:.1f} GFLOP/s "
        f"({r['bf16_label']}; {ratio:.2f}x fp32), measured now: best of {' and '.join(f'{n}²' for n in PEAK_SIZES)}, "
        f"~{PEAK_BUDGET_S:.2f} s each (other jobs on this machine lower it and the benchmark alike)",
    ]


def print_header(threads: int | None = None) -> dict[str, Any]:
    """Print the roofline header (flushed, so it comes before any child process's output); returns it."""
    for line in header_lines(threads):
        print(line, flush=True)
    return roofline(threads)


def peak_for(precision: str, threads: int | None = None) -> float:
    """The matmul peak a ``precision`` ("fp32" | "bf16" | anything else: fp32) case is measured against."""
    return matmul_peak("bf16" if precision == "bf16" else "fp32", threads)


# ---------------------------------------------------------------------------------------------- model side
def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn`` (``FlopCounterMode``: matmuls, convolutions and attention; a backward
    inside the call is counted too)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def op_group(name: str) -> str:
    """The group of a profiler event name (``aten::addmm`` -> matmul, ...)."""
    n = name.lower()
    if "attention" in n or "softmax" in n or n.endswith("::sdpa"):
        return "attention"
    if any(k in n for k in ("mm", "linear", "conv", "matmul", "einsum", "dot", "mkldnn", "quantized::")):
        return "matmul"
    if "norm" in n:
        return "norm"
    if any(k in n for k in ("gelu", "relu", "silu", "sigmoid", "tanh", "erf", "hardswish", "elu")):
        return "activation"
    if n in ("aten::to", "aten::type_as") or any(k in n for k in ("copy", "clone", "contiguous", "cat", "stack", "cast",
                            "convert", "index", "gather", "scatter", "pad", "repeat", "expand", "fill",
                            "zero", "empty", "reshape", "view", "permute", "transpose", "slice", "select",
                            "split", "unbind", "narrow")):
        return "copy-cast"
    return "other"


def profile_groups(fn: Callable[[], Any], calls: int | None = None, top: int = 5,
                   budget_s: float = PROFILE_BUDGET_S) -> dict[str, Any]:
    """Self CPU time of ``calls`` calls of ``fn`` under ``torch.profiler``, per call: ``{"groups": {group:
    ms}, "total_ms", "calls", "top": [(op, ms), ...]}`` (the profiler adds a little per op; shares are what
    to read). ``calls=None``: as many as fit in ``budget_s`` (one call timed first; 1 to 20), so that one
    descheduled op on a shared machine does not decide a small model's table."""
    from torch.profiler import ProfilerActivity, profile

    if calls is None:
        t0 = time.perf_counter()
        fn()
        calls = int(min(20, max(1, budget_s / max(time.perf_counter() - t0, 1e-6))))
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    groups = dict.fromkeys(GROUPS, 0.0)
    ops = []
    for e in prof.key_averages():
        ms = e.self_cpu_time_total / 1e3 / calls
        if ms <= 0:
            continue
        groups[op_group(e.key)] += ms
        ops.append((e.key, ms))
    ops.sort(key=lambda kv: -kv[1])
    return {"groups": groups, "total_ms": sum(groups.values()), "calls": calls, "top": ops[:top]}


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MB (take it before ``profile_groups``: the profiler's
    records would count as the case's memory)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def achieved(flops: float | None, seconds: float | None, peak_gflops: float | None) -> dict[str, float]:
    """``{"gflop", "achieved_gflops", "frac_of_peak"}`` of ``flops`` done in ``seconds`` (empty if unknown)."""
    if not flops or not seconds:
        return {}
    out = {"gflop": flops / 1e9, "achieved_gflops": flops / 1e9 / seconds}
    if peak_gflops:
        out["frac_of_peak"] = out["achieved_gflops"] / peak_gflops
    return out



if __name__ == "__main__":
    print_header(int(sys.argv[1]) if len(sys.argv) > 1 else None)
