"""The export check: an exported file run beside PyTorch on the same inputs, output by output.

The PyTorch side is the inference pipeline's forward (``gageo.inference.pipeline.InferencePipeline.forward``,
float32, without the feature cache, so the network encodes inside its forward as the exported graph does):
the export is held against the path every front end (predict, the demo, area search) runs, not against a
copy of it. ``run_exported`` runs an ONNX file with ONNX Runtime (``run_onnx``, the rotation finished in
NumPy) or a ``torch.export`` program; ``export_differences`` gives the largest |exported - eager| per output
on inputs other than the trace's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gageo.export.core import OUTPUT_NAMES, ExportedGAGeo, run_onnx
from gageo.inference.pipeline import InferencePipeline

__all__ = ["eager_reference", "export_differences", "run_exported"]


def eager_reference(net: nn.Module, prompt_type: str, inputs: tuple[Tensor, Tensor, Tensor]) -> dict[str, np.ndarray]:
    """The pipeline's float32 outputs for (query images, reference images, prompts), in ``OUTPUT_NAMES``."""
    pipeline = InferencePipeline(net.eval(), int(net.image_size), next(net.parameters()).device, cache_size=None)
    query, reference, prompt = inputs
    out = pipeline.forward(query, reference, prompt_type, prompt)
    return {name: out[name].cpu().numpy() for name in OUTPUT_NAMES}  # type: ignore[literal-required]


def run_exported(path: str | Path, export_format: str, inputs: tuple[Any, ...]) -> dict[str, np.ndarray]:
    """The outputs of an exported file (``onnx`` or ``torch_export``) by name."""
    if export_format == "onnx":
        return run_onnx(path, *inputs)
    with torch.no_grad():
        outputs = torch.export.load(str(path)).module()(*inputs)
    return dict(zip(OUTPUT_NAMES, (t.numpy() for t in outputs), strict=True))


def export_differences(net: nn.Module, path: str | Path, export_format: str, prompt_type: str, batch: int,
                       seed: int = 1) -> dict[str, float]:
    """max |exported - eager| of every output on random inputs (``seed``; the trace used seed 0)."""
    inputs = ExportedGAGeo(net, prompt_type).example_inputs(batch, seed=seed)
    eager = eager_reference(net, prompt_type, inputs)
    exported = run_exported(path, export_format, inputs)
    return {name: float(np.abs(exported[name] - eager[name]).max()) for name in OUTPUT_NAMES}
