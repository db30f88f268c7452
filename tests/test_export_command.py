"""``gageo-export`` (issue 33 item 7): without ``out=`` the file goes into a run folder of its own,
``outputs/export/runs/<timestamp>[_N]/``, made by ``gageo.config.new_dir`` as the Hydra commands' folders are
(two exports in one second get two folders); with ``out=`` it goes there and no run folder is made; a rich
progress bar on stderr follows load, export and check, and stops where a failure stopped the command.
The checkpoint loader is replaced by a small stub network, so ``torch.export`` and the check take a second."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from torch import nn

import gageo.inference
from gageo.export import OUTPUT_NAMES
from gageo.export.__main__ import main
from gageo.inference import PredictInputError
from gageo.inference.network import LoadedNetwork

RUN_NAME = re.compile(r"\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d(_\d+)?")


class TinyStub(nn.Module):
    """The export wrapper's output contract from a few tensor operations."""

    image_size = 28

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.tensor(0.5))

    def forward(self, inputs, return_aux=None):
        query, reference = inputs["query_image"], inputs["reference_image"]
        b = query.shape[0]
        level = (query * self.weight + reference).mean(dim=(1, 2, 3))
        return {"pred_boxes": torch.sigmoid(level)[:, None, None].expand(b, 1, 4).clone(),
                "bbox_scores": torch.sigmoid(level)[:, None], "mask_logits": reference[:, :1] - query[:, :1],
                "position": torch.stack([level, -level], -1),
                "rotation_matrix": torch.eye(3).expand(b, 3, 3) * level[:, None, None],
                "heatmap": reference[:, 0] * self.weight}


@pytest.fixture()
def stub_checkpoint(tmp_path, monkeypatch) -> Path:
    ckpt = tmp_path / "stub.ckpt"
    ckpt.write_bytes(b"read by the stub loader only")
    monkeypatch.setattr(gageo.inference, "load_network",
                        lambda *args, **kwargs: LoadedNetwork(TinyStub().eval(), "official", ckpt, 28))
    monkeypatch.chdir(tmp_path)
    return ckpt


def _written(stdout: str) -> Path:
    return Path(re.search(r"^wrote (\S+) ", stdout, re.MULTILINE).group(1))


def test_export_goes_into_a_new_run_folder_each_time(stub_checkpoint, capsys):
    written = []
    for _ in range(2):
        assert main([f"ckpt={stub_checkpoint}", "format=torch_export"]) == 0
        out = capsys.readouterr().out
        written.append(_written(out))
        deltas = {line.split()[0]: float(line.rsplit("=", 1)[1]) for line in out.splitlines() if "|exported" in line}
        assert set(deltas) == set(OUTPUT_NAMES) and max(deltas.values()) <= 1e-6
    runs = sorted(Path("outputs/export/runs").iterdir())
    assert len(runs) == 2 and all(RUN_NAME.fullmatch(run.name) for run in runs)
    assert sorted(path.parent for path in written) == runs            # one folder per export, never shared
    assert all(path.name == "gageo_point_28.pt2" and path.is_file() for path in written)


def test_an_explicit_out_is_used_and_no_run_folder_is_made(stub_checkpoint, tmp_path, capsys):
    target = tmp_path / "mine" / "net.pt2"
    target.parent.mkdir()
    assert main([f"ckpt={stub_checkpoint}", "format=torch_export", "prompt=box", f"out={target}"]) == 0
    assert _written(capsys.readouterr().out) == target and target.is_file()
    assert not Path("outputs").exists()


def test_the_progress_bar_follows_load_export_check(stub_checkpoint, capsys):
    assert main([f"ckpt={stub_checkpoint}", "format=torch_export"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"export done\s.*3/3", err), err                 # the bar ends full, on stderr


def test_a_failed_load_stops_the_bar_there_and_makes_no_run_folder(stub_checkpoint, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise PredictInputError("not a GAGeo checkpoint")

    monkeypatch.setattr(gageo.inference, "load_network", refuse)
    assert main([f"ckpt={stub_checkpoint}", "format=torch_export"]) == 2
    captured = capsys.readouterr()
    assert re.search(r"export load\s.*0/3", captured.err) and "error: not a GAGeo checkpoint" in captured.err
    assert captured.out == "" and not Path("outputs").exists()
