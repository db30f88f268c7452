"""Inference precision: the one switch (``fp32`` | ``bf16``) that predict, eval and area search share.

``bf16`` runs the network under ``torch.autocast`` with bfloat16 (on a CPU with AVX512-BF16 / AMX the
matmuls then use the bf16 units, several times the fp32 rate); the weights stay float32 and the parts the
official code keeps in float32 under autocast (the camera head's orthogonalisation) stay float32. Outputs
are cast back to float32 by the caller before any metric or pixel mapping.
"""

from __future__ import annotations

import contextlib

import torch

INFERENCE_PRECISIONS = ("fp32", "bf16")


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 (AVX512-BF16 or AMX); without it bf16 autocast is emulated."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # older torch
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def check_inference_precision(precision: str, device_type: str) -> str:
    """``precision`` validated for ``device_type`` ("cpu" | "cuda"); a clear error names the option."""
    if precision not in INFERENCE_PRECISIONS:
        raise ValueError(f"precision={precision!r} is not one of {INFERENCE_PRECISIONS}")
    if precision == "bf16" and device_type == "cpu" and not cpu_supports_bf16():
        raise ValueError("precision=bf16 on a CPU without native bf16 (AVX512-BF16 / AMX): it would be "
                         "emulated and slower than fp32; use precision=fp32")
    return precision


def inference_autocast(precision: str, device_type: str):
    """The context to run a forward in: nothing for fp32, bf16 autocast for bf16."""
    check_inference_precision(precision, device_type)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
