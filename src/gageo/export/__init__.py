"""Export a trained GAGeo network for deployment: ONNX (``onnxruntime``) or ``torch.export``.

A graph has fixed input names and no Python switches, so an export is made for **one prompt type and one
image size S**: ``ExportedGAGeo`` wraps the network with positional tensor inputs ``query_image`` and
``reference_image`` ``[B,3,S,S]`` float RGB in [0, 1] and the prompt (``prompt_point`` ``[B,2]`` (x, y),
``prompt_box`` ``[B,4]`` (x, y, w, h) in S-pixels, or ``prompt_mask`` ``[B,1,S,S]`` {0,1}), and returns
the inference outputs as a tuple in ``OUTPUT_NAMES`` order (shapes and frames as ``GAGeo.forward``
documents them): boxes (normalised cxcywh), objectness scores, mask logits, camera position (normalised
x, y), rotation matrix and position heatmap. ``export_onnx`` / ``export_torch`` write the file;
``python -m gageo.export ckpt=... format=onnx|torch_export`` (``gageo-export``) is the command line.
"""

from __future__ import annotations

from gageo.export.core import (
    ONNX_OUTPUT_NAMES,
    OUTPUT_NAMES,
    ExportedGAGeo,
    export_onnx,
    export_torch,
    finish_rotation,
    run_onnx,
)

__all__ = ["ONNX_OUTPUT_NAMES", "OUTPUT_NAMES", "ExportedGAGeo", "export_onnx", "export_torch", "finish_rotation", "run_onnx"]
