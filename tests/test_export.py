"""Export for deployment: the tiny preset exported to ONNX and run with ONNX Runtime gives the eager
outputs (boxes, objectness, mask logits, camera position, rotation, heatmap) within 1e-5 (float32 graph
rewrites reorder sums; measured ≈ 1e-6); ``torch.export`` gives them too; the trace-friendly RoPE path is
bitwise the eager one; the command line exports a trained run folder and reports its own check."""

from __future__ import annotations

import re
import subprocess
import sys

import hydra
import numpy as np
import pytest
import torch

from gageo.config import compose_config
from gageo.export import OUTPUT_NAMES, ExportedGAGeo, export_onnx, export_torch, run_onnx
from gageo.models.layers import RoPE2D
from gageo.pretrained import save_pretrained

TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return hydra.utils.instantiate(compose_config("train", ["size=tiny"]).model.net, _convert_="partial").eval()


def _eager(net, kind, inputs):
    with torch.no_grad():
        return dict(zip(OUTPUT_NAMES, (t.numpy() for t in ExportedGAGeo(net, kind)(*inputs)), strict=True))


def _check(exported, eager):
    for name in OUTPUT_NAMES:
        assert exported[name].shape == eager[name].shape, name
        assert np.abs(exported[name] - eager[name]).max() <= TOLERANCE, name


def test_export_command_exports_a_saved_network_and_checks_it(net, tmp_path):
    """``python -m gageo.export ckpt=... format=onnx`` as the README gives it: the ONNX file is written and
    the command's own check (ONNX Runtime against eager on other inputs than the trace's) is within 1e-5."""
    pytest.importorskip("onnxruntime", reason="pip install -e '.[export]'")
    save_pretrained(net, tmp_path / "gageo-tiny")
    out = tmp_path / "gageo_point.onnx"
    run = subprocess.run([sys.executable, "-m", "gageo.export", f"ckpt={tmp_path / 'gageo-tiny'}", "format=onnx",
                          "prompt=point", f"out={out}"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert out.is_file() and f"wrote {out}" in run.stdout
    deltas = {line.split()[0]: float(line.rsplit("=", 1)[1]) for line in run.stdout.splitlines()
              if "max |exported - eager|" in line}
    assert set(deltas) == set(OUTPUT_NAMES)
    assert all(value <= TOLERANCE for value in deltas.values()), deltas


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["point", "box", "mask"])
def test_onnx_runtime_matches_eager(net, kind, tmp_path):
    pytest.importorskip("onnxruntime", reason="pip install -e '.[export]'")
    path = export_onnx(net, tmp_path / f"gageo_{kind}.onnx", kind, batch=2)
    inputs = ExportedGAGeo(net, kind).example_inputs(2, seed=5)  # other inputs than the trace's
    _check(run_onnx(path, *inputs), _eager(net, kind, inputs))


@pytest.mark.slow
def test_torch_export_matches_eager(net, tmp_path):
    path = export_torch(net, tmp_path / "gageo_point.pt2", "point")
    inputs = ExportedGAGeo(net, "point").example_inputs(1, seed=2)
    with torch.no_grad():
        exported = {n: t.numpy() for n, t in zip(OUTPUT_NAMES, torch.export.load(str(path)).module()(*inputs))}
    _check(exported, _eager(net, "point", inputs))


def test_traceable_rope_is_the_eager_rope():
    rope = RoPE2D(100.0)
    x, positions = torch.randn(2, 4, 37, 16), torch.randint(0, 12, (2, 37, 2))
    first, second = x.chunk(2, dim=-1)
    direct = torch.cat((rope._rotate_direct(first, positions[..., 0]), rope._rotate_direct(second, positions[..., 1])),
                       dim=-1)
    assert torch.equal(rope(x, positions), direct)


def test_export_command_line_help_and_errors():
    run = subprocess.run([sys.executable, "-m", "gageo.export", "--help"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "format=onnx|torch_export" in run.stdout
    run = subprocess.run([sys.executable, "-m", "gageo.export", "format=onnx"], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode != 0 and "ckpt=... is required" in run.stderr
    run = subprocess.run([sys.executable, "-m", "gageo.export", "ckpt=/nonexistent.ckpt"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 2 and "/nonexistent.ckpt" in run.stderr


@pytest.mark.parametrize("argv, message", [
    (["prompt=scribble"], r"prompt must be one of point, box, mask, got 'scribble'"),
    (["batch=abc"], r"batch='abc': expected a whole number >= 1"),
    (["batch=0"], r"batch='0': expected a whole number >= 1"),
    (["opset=x"], r"opset='x': expected a whole number >= 1"),
    (["allow_pickle=maybe"], r"allow_pickle must be true or false, got 'maybe'"),
    (["out=/nonexistent/dir/net.onnx"], r"out='/nonexistent/dir/net.onnx': expected a file path in an existing folder"),
    (["batch=1", "batch=2"], r"batch= is given twice"),
])
def test_export_arguments_are_checked_before_the_checkpoint_is_read(tmp_path, capsys, argv, message):
    """A bad batch= / opset= used to end in a bare int() ValueError after the checkpoint load, a bad prompt=
    in a ValueError from the export wrapper, allow_pickle=maybe silently meant false."""
    from gageo.export.__main__ import parse

    ckpt = tmp_path / "model.ckpt"
    ckpt.write_bytes(b"not read: the arguments are refused first")
    with pytest.raises(SystemExit) as exit_:
        parse([f"ckpt={ckpt}", *argv])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and "usage:" in err, err
