"""The export wrapper and the two exporters (see ``gageo.export``).

ONNX has no SVD operator, and the camera head maps its 9-D output to a rotation by SVD. The ONNX graph
therefore stops just before it: it outputs ``rotation_raw`` ``[2B,3,3]`` (the regressor's matrices of the
reference views, then of the query views) instead of ``rotation_matrix``, and ``finish_rotation`` applies
the same orthogonalisation and relative rotation in NumPy (``run_onnx`` does it for you). ``torch.export``
keeps the whole forward.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gageo.extras import require
from gageo.models.io import net_inputs

PROMPT_INPUTS = {"point": "prompt_point", "box": "prompt_box", "mask": "prompt_mask"}
OUTPUT_NAMES = ("pred_boxes", "bbox_scores", "mask_logits", "position", "rotation_matrix", "heatmap")
ONNX_OUTPUT_NAMES = ("pred_boxes", "bbox_scores", "mask_logits", "position", "rotation_raw", "heatmap")


class ExportedGAGeo(nn.Module):
    """``net`` for one prompt type as a function of tensors: (query, reference, prompt) -> outputs tuple.

    ``raw_rotation=True`` (the ONNX form) returns ``rotation_raw`` in place of ``rotation_matrix``."""

    def __init__(self, net: nn.Module, prompt_type: str, raw_rotation: bool = False) -> None:
        super().__init__()
        if prompt_type not in PROMPT_INPUTS:
            raise ValueError(f"prompt_type must be one of {sorted(PROMPT_INPUTS)}, got {prompt_type!r}")
        camera = getattr(net, "camera_head", None)
        if raw_rotation and getattr(camera, "distance_output", False):
            # the geometric position is computed from the orthogonalised rotation, which the ONNX graph
            # leaves to finish_rotation outside it: its position output would be wrong
            raise ValueError("ONNX export of a network with the geometric camera read-out (camera_distance=true) "
                             "is not supported: its position needs the SVD the ONNX graph leaves out; use "
                             "torch.export (python -m gageo.export format=torch_export) for it")
        self.net = net.eval()
        self.prompt_type = prompt_type
        self.image_size = int(net.image_size)
        self.raw_rotation = raw_rotation
        self._raw: list[Tensor] = []

    @property
    def input_names(self) -> tuple[str, str, str]:
        return ("query_image", "reference_image", PROMPT_INPUTS[self.prompt_type])

    @property
    def output_names(self) -> tuple[str, ...]:
        return ONNX_OUTPUT_NAMES if self.raw_rotation else OUTPUT_NAMES

    def example_inputs(self, batch: int = 1, seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
        """Inputs of the right shapes (random images; a prompt inside the image)."""
        g = torch.Generator().manual_seed(seed)
        s = self.image_size
        query, reference = torch.rand(batch, 3, s, s, generator=g), torch.rand(batch, 3, s, s, generator=g)
        if self.prompt_type == "point":
            prompt = torch.rand(batch, 2, generator=g) * s
        elif self.prompt_type == "box":
            xy = torch.rand(batch, 2, generator=g) * s / 2
            prompt = torch.cat([xy, torch.full((batch, 2), s / 4)], dim=1)
        else:
            prompt = torch.zeros(batch, 1, s, s)
            prompt[:, :, s // 4 : s // 2, s // 3 : 2 * s // 3] = 1
        return query, reference, prompt

    def _record(self, m: Tensor) -> Tensor:
        self._raw.append(m.float())
        return m.float()  # what flows on is unused: rotation_raw replaces the rotation outputs

    def forward(self, query_image: Tensor, reference_image: Tensor, prompt: Tensor) -> tuple[Tensor, ...]:
        inputs = net_inputs(query_image, reference_image, self.prompt_type, prompt)
        if not self.raw_rotation:
            out = self.net(inputs, return_aux=False)
            return tuple(out[name] for name in OUTPUT_NAMES)
        regressor = self.net.camera_head.camera_head
        own, regressor.orthogonalize, self._raw = regressor.orthogonalize, self._record, []
        try:
            out = self.net(inputs, return_aux=False)
        finally:
            regressor.orthogonalize = own
        out["rotation_raw"] = self._raw.pop()
        return tuple(out[name] for name in ONNX_OUTPUT_NAMES)


def finish_rotation(raw: np.ndarray) -> np.ndarray:
    """``rotation_raw`` [2B,3,3] -> the relative rotation [B,3,3] (R_refᵀ·R_query), as the camera head:
    rows L2-normalised, A = Mᵀ = U Σ Vᵀ, R = V·diag(1,1,det(V Uᵀ))·Uᵀ per view."""
    m = np.asarray(raw, dtype=np.float64)
    m = m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
    u, _, vh = np.linalg.svd(np.swapaxes(m, -1, -2))
    v = np.swapaxes(vh, -1, -2)
    det = np.linalg.det(v @ np.swapaxes(u, -1, -2))
    v[..., -1] *= det[..., None]
    r = v @ np.swapaxes(u, -1, -2)
    b = r.shape[0] // 2
    return (np.swapaxes(r[:b], -1, -2) @ r[b:]).astype(np.float32)


def export_onnx(net: nn.Module, path: str | Path, prompt_type: str = "point", batch: int = 1,
                opset: int = 18) -> Path:
    """Write ``net`` (eval mode, fixed S, ``prompt_type``, fixed batch) as an ONNX file; returns the path."""
    require("export", "ONNX export")
    wrapper = ExportedGAGeo(net, prompt_type, raw_rotation=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # one protobuf holds at most 2 GB: larger weights (the large preset) go to a side file <path>.data
    weight_bytes = sum(t.numel() * t.element_size() for t in net.state_dict().values())
    with torch.no_grad():
        torch.onnx.export(wrapper, wrapper.example_inputs(batch), str(path), input_names=list(wrapper.input_names),
                          output_names=list(ONNX_OUTPUT_NAMES), opset_version=opset, dynamo=True,
                          external_data=weight_bytes > 1_800_000_000, verbose=False)
    return path


def export_torch(net: nn.Module, path: str | Path, prompt_type: str = "point", batch: int = 1) -> Path:
    """Write ``net`` as a ``torch.export`` program (``torch.export.load(path).module()(*inputs)``)."""
    wrapper = ExportedGAGeo(net, prompt_type)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        program = torch.export.export(wrapper, wrapper.example_inputs(batch))
    torch.export.save(program, str(path))
    return path


def run_onnx(path: str | Path, *inputs: Any) -> dict[str, np.ndarray]:
    """Run an exported ONNX file with ONNX Runtime (CPU) on NumPy / torch inputs; the outputs by name, with
    ``rotation_matrix`` finished from ``rotation_raw`` (``finish_rotation``)."""
    require("export", "checking an ONNX export with ONNX Runtime")
    import onnxruntime as ort  # the optional export extra (checked above)

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    feed = {n: (x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)).astype(np.float32)
            for n, x in zip(names, inputs, strict=True)}
    out = dict(zip(ONNX_OUTPUT_NAMES, session.run(list(ONNX_OUTPUT_NAMES), feed), strict=True))
    out["rotation_matrix"] = finish_rotation(out["rotation_raw"])
    return out
