"""Inference precision: the one switch (``fp32`` | ``bf16``) that predict, eval and area search share.

``bf16`` runs the network under ``torch.autocast`` with bfloat16 (on a CPU with AVX512-BF16 / AMX the
matmuls then use the bf16 units, several times the fp32 rate); the parts the official code keeps in
float32 under autocast (the camera head's pose regression and orthogonalisation) stay float32. For repeated
inference :func:`cast_for_inference` stores the Linear / Conv weights in bf16 once: autocast would cast
them to bf16 at every call anyway (for ``large`` that cast alone costs seconds a forward), so the results
are those of plain autocast. Outputs are cast back to float32 (:func:`outputs_to_float32`) before any
metric or pixel mapping.
"""

from __future__ import annotations

import contextlib
import os

import torch

INFERENCE_PRECISIONS = ("fp32", "bf16")
# the one override of the refusal of bf16 on a CPU without native bf16: bf16 then runs emulated (the same
# autocast, several times slower than fp32); for rehearsing a bf16 recipe on any CPU, never for speed
EMULATE_BF16_ENV = "GAGEO_EMULATE_BF16"


# oneDNN's instruction-set cap, read when oneDNN starts (``DNNL_MAX_CPU_ISA`` is its older name): capped below
# AVX512_CORE_BF16, oneDNN leaves the bf16 units unused and emulates bf16 even on a CPU that has them. With
# ``ATEN_CPU_CAPABILITY=avx2`` beside it, this is how a benchmark runs the AVX2-only path on a newer CPU.
ONEDNN_ISA_ENVS = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")
_ONEDNN_ISAS_WITHOUT_BF16 = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI")


def onednn_isa_cap() -> str | None:
    """The oneDNN instruction-set cap set in the environment (upper case), or None (no cap: ``ALL``)."""
    for env in ONEDNN_ISA_ENVS:
        value = os.environ.get(env, "").strip().upper()
        if value and value not in ("ALL", "DEFAULT"):
            return value
    return None


def onednn_cap_excludes_bf16() -> bool:
    """Whether :func:`onednn_isa_cap` is below AVX512_CORE_BF16, so that bf16 runs emulated on any CPU."""
    return onednn_isa_cap() in _ONEDNN_ISAS_WITHOUT_BF16


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 (AVX512-BF16 or AMX) and oneDNN may use it (no cap below
    AVX512_CORE_BF16, :func:`onednn_cap_excludes_bf16`); without it bf16 autocast is emulated."""
    if onednn_cap_excludes_bf16():
        return False
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # older torch
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def bf16_emulation_requested() -> bool:
    """Whether ``GAGEO_EMULATE_BF16`` asks to run bf16 on a CPU without native bf16 (``1`` / ``true`` / ``yes``)."""
    return os.environ.get(EMULATE_BF16_ENV, "").strip().lower() in ("1", "true", "yes")


def check_inference_precision(precision: str, device_type: str) -> str:
    """``precision`` validated for ``device_type`` ("cpu" | "cuda"); a clear error names the option."""
    if precision not in INFERENCE_PRECISIONS:
        raise ValueError(f"precision={precision!r} is not one of {INFERENCE_PRECISIONS}")
    if precision == "bf16" and device_type == "cpu" and not cpu_supports_bf16() and not bf16_emulation_requested():
        raise ValueError("precision=bf16 on a CPU without native bf16 (AVX512-BF16 / AMX): it would be "
                         f"emulated and slower than fp32; use precision=fp32 (or {EMULATE_BF16_ENV}=1 to "
                         "emulate it anyway)")
    return precision


def inference_autocast(precision: str, device_type: str):
    """The context to run a forward in: nothing for fp32, bf16 autocast for bf16."""
    check_inference_precision(precision, device_type)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16)


_MATMUL_MODULES = (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d)


def cast_for_inference(net: torch.nn.Module, precision: str) -> torch.nn.Module:
    """For ``bf16``: cast, in place, the weights of the Linear / Conv modules that autocast would cast at every
    call to bfloat16, except those a module lists in ``float32_submodules`` (layers that run with autocast
    off). Norms, free parameters and buffers stay float32, as under autocast. ``fp32``: nothing. The network
    must then be run under :func:`inference_autocast` of the same precision."""
    if precision != "bf16":
        return net
    keep: set[int] = set()
    for module in net.modules():
        for name in getattr(module, "float32_submodules", ()):
            keep.update(id(m) for m in getattr(module, name).modules())
    for module in net.modules():
        if isinstance(module, _MATMUL_MODULES) and id(module) not in keep:
            module.weight.data = module.weight.data.to(torch.bfloat16)
    return net


def outputs_to_float32(value):
    """Every floating tensor of a (nested dict / list / tuple of) network output(s) as float32."""
    if isinstance(value, torch.Tensor):
        return value.float() if value.is_floating_point() and value.dtype != torch.float32 else value
    if isinstance(value, dict):
        return {k: outputs_to_float32(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(outputs_to_float32(v) for v in value)
    return value
