"""Every script in ``benchmarks/`` runs on today's code in a smoke mode (tiny model, one repeat, ``--smoke``
where the script needs one), and what it printed or wrote is read back.

They build the network, criterion and optimizer the way the training run does, so an API change that
breaks them fails here rather than on the day someone measures; a case that fails inside the benchmark's
child process lands in its table's ``error`` column, so the table is read back and checked for the expected
rows and an empty ``error`` column, not just the exit code. Every script prints the roofline header first
(``benchmarks/roofline.py``). No timing is asserted anywhere (only that a time is positive): the machine is
shared. ``run_all.py`` is not run (minutes); its script list is checked against the folder."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
GROUPS = ["matmul", "attention", "norm", "activation", "copy-cast", "other", "total"]


def _run(script: str, *args: str, out: Path, env: dict[str, str] | None = None) -> str:
    env = {**os.environ, "GAGEO_BENCHMARK_DIR": str(out), "OMP_NUM_THREADS": "1", **(env or {})}
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    _check_header(proc.stdout)
    return proc.stdout


def _check_header(out: str) -> None:
    """The roofline header: CPU and flags first, then torch and threads, then the measured matmul peaks."""
    lines = out.splitlines()
    assert lines[0].startswith("CPU: ") and "AVX2 " in lines[0] and "AVX512_BF16 " in lines[0], out[:2000]
    assert lines[1].startswith("torch ") and " threads" in lines[1], out[:2000]
    assert lines[2].startswith("roofline: fp32 matmul") and " bf16 " in lines[2], out[:2000]
    assert ("native" in lines[2]) or ("emulated" in lines[2]) or ("unknown" in lines[2]), lines[2]


def _table(out: Path, name: str) -> list[dict]:
    with open(out / f"{name}.csv") as f:
        return list(csv.DictReader(f))


def _no_errors(rows: list[dict]) -> None:
    assert rows, "empty table"
    for row in rows:
        assert not row.get("error"), row


def _profile_ok(out: Path, name: str, columns: list[str]) -> None:
    rows = _table(out, name)
    assert [r["case"] for r in rows] == GROUPS, rows
    total = rows[-1]
    for col in columns:
        assert float(total[f"{col}_ms"]) > 0, (col, total)
        assert abs(sum(float(r[f"{col}_%"]) for r in rows[:-1]) - 100) < 1e-6, (col, rows)


def test_roofline_helper_facts():
    import sys

    sys.path.insert(0, str(BENCH))
    import roofline

    flags, source = roofline.cpu_flags()
    assert set(flags) == set(roofline.FLAGS) and source
    assert roofline.bf16_is_native({"avx512_bf16": False, "amx_bf16": False}) is False
    assert roofline.bf16_label({"avx512_bf16": False, "amx_bf16": False}).startswith("emulated")
    assert roofline.bf16_label({"avx512_bf16": True, "amx_bf16": False}) == "native: AVX512_BF16"
    assert roofline.bf16_label({"avx512_bf16": True, "amx_bf16": True}) == "native: AMX"
    assert roofline.bf16_is_native({"avx512_bf16": None, "amx_bf16": None}) is None
    # a oneDNN cap below AVX512_CORE_BF16 (the AVX2-only path run on this CPU) is emulated bf16, and says so
    import os
    from unittest import mock

    env = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")}
    with mock.patch.dict(os.environ, {**env, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}, clear=True):
        assert roofline.bf16_is_native({"avx512_bf16": True, "amx_bf16": False}) is False
        assert roofline.bf16_label({"avx512_bf16": True, "amx_bf16": False}) == "emulated: oneDNN capped at AVX2"
        assert roofline.isa_limits() == {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
        assert "capped by ATEN_CPU_CAPABILITY=avx2, ONEDNN_MAX_CPU_ISA=AVX2" in roofline.cpu_line()
    expected = {"aten::addmm": "matmul", "aten::mm": "matmul", "aten::bmm": "matmul",
                "aten::mkldnn_convolution": "matmul", "aten::_scaled_dot_product_flash_attention_for_cpu": "attention",
                "aten::_softmax": "attention", "aten::native_layer_norm": "norm", "aten::gelu": "activation",
                "aten::copy_": "copy-cast", "aten::_to_copy": "copy-cast", "aten::cat": "copy-cast",
                "aten::add": "other", "aten::mul": "other", "aten::topk": "other"}
    assert {k: roofline.op_group(k) for k in expected} == expected
    assert roofline.matmul_peak("fp32", 1, (64, 128), 0.01) > 0 and roofline.matmul_peak("bf16", 1, 128, 0.01) > 0
    assert roofline.achieved(2e9, 0.5, 8.0) == {"gflop": 2.0, "achieved_gflops": 4.0, "frac_of_peak": 0.5}
    assert roofline.achieved(None, 0.5, 8.0) == {}


def test_run_all_lists_every_script_of_the_folder():
    import sys

    sys.path.insert(0, str(BENCH))
    import run_all

    scripts = {p.name for p in BENCH.glob("*.py")}
    assert len(run_all.SCRIPTS) == len(set(run_all.SCRIPTS))
    assert set(run_all.SCRIPTS) == scripts - set(run_all.HELPERS), scripts ^ set(run_all.SCRIPTS)
    assert {p.name for p in BENCH.glob("bench_*.py")} <= set(run_all.SCRIPTS)
    assert set(run_all.QUICK_ARGS) <= set(run_all.SCRIPTS)


def test_bench_matmul_smoke(tmp_path):
    _run("bench_matmul.py", "--smoke", "--threads", "1", out=tmp_path)
    rows = _table(tmp_path, "matmul")
    _no_errors(rows)
    assert [r["case"] for r in rows] == ["fp32 matmul 256", "fp32 matmul 512", "bf16 matmul 256", "bf16 matmul 512"]
    assert all(float(r["gflops"]) > 0 for r in rows) and all(float(r["vs_fp32"]) > 0 for r in rows[2:])


def test_bench_model_smoke_with_flops_and_profile(tmp_path):
    out = _run("bench_model.py", "--smoke", "--threads", "1", out=tmp_path)
    rows = _table(tmp_path, "model_forward")
    _no_errors(rows)
    assert [(r["size"], r["res"], r["prompt"]) for r in rows] == [("tiny", "112", "point")]
    row = rows[0]
    for col in ("latency_s", "bf16_s", "gflop", "achieved_gflops", "frac_of_matmul", "bf16_frac_of_bf16_matmul",
                "peak_rss_mb"):
        assert float(row[col]) > 0, (col, row)
    _profile_ok(tmp_path, "model_profile_tiny_112", ["gageo_fp32", "gageo_bf16"])
    assert "top ops, gageo_fp32:" in out
    scaling = _table(tmp_path, "model_scaling")
    _no_errors(scaling)
    assert [r["case"] for r in scaling] == ["tiny res 112", "tiny batch 1", "tiny batch 2"]
    multi = _table(tmp_path, "multi_prompt")
    _no_errors(multi)
    assert [r["case"] for r in multi] == ["tiny 112"] and float(multi[0]["ratio"]) > 0


def test_bench_train_large_merges_rounds_fastest_time_largest_memory():
    import sys

    sys.path.insert(0, str(BENCH))
    from bench_train_large import merge_rounds

    runs = [{"step_s": 3.0, "forward_s": 1.0, "backward_s": 1.5, "optimizer_s": 0.5, "peak_rss_mb": 100.0, "flops": 7},
            {"step_s": 2.0, "forward_s": 1.2, "backward_s": 0.9, "optimizer_s": 0.4, "peak_rss_mb": 120.0, "flops": 7}]
    merged = merge_rounds(runs)
    assert merged == {"step_s": 2.0, "forward_s": 1.0, "backward_s": 0.9, "optimizer_s": 0.4, "peak_rss_mb": 120.0,
                      "flops": 7, "rounds": 2}
    # a failed round is not hidden: the others are merged and its error is reported
    failed = merge_rounds([runs[0], {"error": "timed out after 3600 s"}])
    assert failed["rounds"] == 1 and failed["step_s"] == 3.0 and failed["error"] == "timed out after 3600 s"
    assert merge_rounds([{"error": "x"}]) == {"error": "x", "rounds": 1}


def test_bench_train_large_smoke(tmp_path):
    # both precisions: bf16 is the paper's bf16-mixed (autocast), emulated where this CPU has no native bf16
    _run("bench_train_large.py", "--smoke", "--threads", "1", "--precisions", "fp32,bf16", out=tmp_path)
    rows = _table(tmp_path, "train_step_large")
    _no_errors(rows)
    assert [r["case"] for r in rows] == [f"gageo {p}{case}" for p in ("fp32", "bf16") for case in (
        "", " + fused AdamW", " + checkpointing true + fused AdamW", " + checkpointing {every:2} + fused AdamW")]
    assert float(rows[0]["step_s"]) > 0 and float(rows[0]["gflop_per_step"]) > 0 and float(rows[0]["frac_of_matmul"]) > 0
    for row in rows:  # the phases of every row: forward + criterion, backward, optimizer step; the floors
        assert all(float(row[k]) > 0 for k in ("forward_s", "backward_s", "optimizer_s")), row
        assert float(row["floor_s"]) > 0, row
        trainable = float(row["trainable_m"])
        assert float(row["state_mb"]) > 12 * trainable * 1e6 / 2**20, row
    _profile_ok(tmp_path, "train_step_large_profile", ["gageo fp32", "gageo bf16"])


def test_bench_runtimes_smoke(tmp_path):
    out = _run("bench_runtimes.py", "--smoke", "--threads", "1", out=tmp_path)
    rows = _table(tmp_path, "runtimes")
    _no_errors(rows)
    assert [(r["case"], r["runtime"]) for r in rows] == [
        ("tiny 112", "eager_fp32"), ("tiny 112", "eager_bf16"), ("tiny 112", "onnxruntime"), ("tiny 112", "int8_dynamic")]
    for row in rows:
        assert float(row["median_s"]) > 0 and float(row["peak_rss_mb"]) > 0 and row["ok"] in ("yes", "no"), row
        assert 0 <= float(row["mask_iou"]) <= 1 and float(row["box_l1_px"]) >= 0, row
    ref = rows[0]
    assert float(ref["box_l1_px"]) == 0 and float(ref["mask_iou"]) == 1 and float(ref["position_px"]) == 0
    assert float(ref["rotation_deg"]) == 0 and ref["ok"] == "yes"
    onnx = rows[2]
    assert float(onnx["export_s"]) > 0 and float(onnx["box_l1_px"]) < 0.01, onnx  # the same graph, float32
    assert "tiny 112: fastest per call within bounds: " in out, out[-3000:]
    assert "OpenVINO: " in out


@pytest.mark.slow
def test_bench_runtimes_compile_smoke(tmp_path):
    """torch.compile's first call takes about a minute here, so it is left out of the default smoke run."""
    _run("bench_runtimes.py", "--smoke", "--threads", "1", "--runtimes", "compile", out=tmp_path)
    rows = _table(tmp_path, "runtimes")
    _no_errors(rows)
    assert [r["runtime"] for r in rows] == ["eager_fp32", "compile"]
    assert float(rows[1]["prepare_s"]) > 0 and float(rows[1]["box_l1_px"]) < 0.1, rows[1]


@pytest.mark.slow
def test_official_forward_case_counts_flops_and_profiles(tmp_path):
    """The official code's side of bench_model's roofline columns, at 56 px (it builds only large: ~4 GB)."""
    import sys

    sys.path.insert(0, str(BENCH))
    from common import run_isolated
    from official import official_dir, official_forward_case

    path = official_dir()
    if path is None:
        pytest.skip(reason="the official release is not on this machine (GAGEO_OFFICIAL_DIR)")
    r = run_isolated(official_forward_case, threads=1, path=str(path), image_size=56, prompt="point", repeats=1,
                     profile=True)
    assert "error" not in r, r
    assert r["latency_s"] > 0 and r["flops"] > 0 and r["profile"]["total_ms"] > 0


def test_bench_dataloader_smoke(tmp_path):
    _run("bench_dataloader.py", "--smoke", out=tmp_path)
    rows = _table(tmp_path, "dataloader")
    assert [r["case"] for r in rows][0] == "train" and len(rows) == 2, rows
    assert all(float(r["samples_per_s"]) > 0 for r in rows)


def test_bench_data_setup_smoke(tmp_path):
    _run("bench_data_setup.py", "--smoke", "--root", str(tmp_path / "data"), out=tmp_path)
    rows = _table(tmp_path, "data_setup")
    _no_errors(rows)
    assert [(r["case"], r["split"]) for r in rows] == [
        (case, split) for case in ("none (records only)", "header, cache cold", "header, cache warm")
        for split in ("train", "val")]
    assert all(int(r["records"]) == 8 for r in rows)
    assert int(rows[-2]["from_cache"]) > 0  # the warm build answered from the cache


def test_bench_synthcity_smoke(tmp_path):
    _run("bench_synthcity.py", "--smoke", out=tmp_path)
    gen = _table(tmp_path, "synthcity_generation")
    assert [r["case"] for r in gen] == ["smoke, 1 city, 1 process"] and int(gen[0]["pairs"]) > 0
    renders = _table(tmp_path, "synthcity_render")
    assert [r["case"].split(" ")[0] for r in renders] == ["city", "ground", "drone", "satellite"]
    assert all(float(r["seconds"]) > 0 for r in renders)


def test_bench_moco_ema_prints_its_table(tmp_path):
    out = _run("bench_moco_ema.py", "--steps", "3", "--in-dim", "32", "--proj-dim", "16", out=tmp_path)
    for case in ("fp32 reference", "reference in bf16", "official (bf16)", "fp32_master (bf16)"):
        assert any(line.startswith(case) for line in out.splitlines()), out
    assert "max |difference| = 0" in out


def test_gpu_check_without_a_gpu_says_so_and_exits_0(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip(reason="this machine has a CUDA device: gpu_check.py would measure it (minutes)")
    out = _run("gpu_check.py", out=tmp_path)
    assert "no CUDA device on this machine: gpu_check.py measured nothing" in out
    assert not (tmp_path / "gpu_check.csv").exists()


def test_bench_train_step_times_both_steps(tmp_path):
    _run("bench_train_step.py", "--steps", "1", "--rounds", "1", "--batches", "2", "--threads", "1",
         "--no-lightning", out=tmp_path)
    with open(tmp_path / "train_step.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["before", "after"], rows
    for row in rows:
        assert not row["error"] and float(row["pairs_per_s"]) > 0, row
        assert float(row["gflop_per_step"]) > 0 and float(row["frac_of_peak"]) > 0, row
    assert rows[0]["gflop_per_step"] == rows[1]["gflop_per_step"]  # the same network and batch
    _profile_ok(tmp_path, "train_step_profile", ["before", "after"])


def test_profile_train_step_accounts_for_the_step(tmp_path):
    out = _run("profile_train_step.py", "--steps", "1", "--batch", "2", "--threads", "1", "--no-ops", out=tmp_path)
    for line in ("## phases of the plain step", "## forward by module, after", "(sum of the parts)"):
        assert line in out, out[-3000:]


def test_profile_train_step_times_make_trains_loader(tmp_path):
    from gageo.synthcity import SynthCitySettings, generate

    data = tmp_path / "synthcity"
    generate(data, SynthCitySettings(cities=1, unseen_cities=1, ground_pairs_per_city=24, drone_pairs_per_city=24,
                                     unseen_pairs_per_city=12, workers=1, seed=7), progress=False)
    out = _run("profile_train_step.py", "--steps", "1", "--batch", "2", "--threads", "1", "--no-ops",
               "--impl", "after", "--data", str(data), out=tmp_path)
    assert "## make train's training loader (num_workers=0):" in out and "per batch of 2" in out, out[-3000:]


def test_profile_epoch_splits_the_epoch_into_training_and_validation(tmp_path):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    out = _run("profile_epoch.py", "--smoke", "--threads", "1", "--profile", out=tmp_path, env={"TMPDIR": str(scratch)})
    assert not list(scratch.glob("gageo_profile_epoch_*"))   # its temporary run folder is removed
    lines = out.splitlines()
    row = lines[lines.index(next(line for line in lines if line.startswith("epoch  train s"))) + 1].split()
    train_s, val_s, other_s, epoch_s = (float(v) for v in row[1:5])
    assert train_s > 0 and val_s > 0 and other_s >= 0
    assert abs(train_s + val_s + other_s - epoch_s) <= 0.15, row  # the parts add up to the epoch (rounding)
    assert "validation_step" in out, out[-3000:]  # the profile of the validation loop names gageo's code


def test_bench_parallel_jobs_times_one_job_and_two_side_by_side(tmp_path):
    _run("bench_parallel_jobs.py", "--steps", "1", "--batch", "2", "--rounds", "1", "--jobs", "2", "--threads", "2",
         out=tmp_path)
    with open(tmp_path / "parallel_jobs.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["jobs"], r["threads_per_job"]) for r in rows] == [("1", "2"), ("2", "1")], rows
    for row in rows:
        assert not row["error"] and float(row["pairs_per_s"]) > 0 and 0 <= float(row["overlap"]) <= 1, row
    assert float(rows[0]["vs_single_job"]) == 1.0


def test_bench_front_door_times_help_beside_import_torch(tmp_path):
    out = _run("bench_front_door.py", "--repeats", "1", out=tmp_path)
    assert out.startswith("CPU: ")  # and the rest of the roofline header (_run)
    with open(tmp_path / "front_door.csv") as f:
        rows = {r["case"]: r for r in csv.DictReader(f)}
    assert {"import torch", "python src/train.py --help", "python src/eval.py --help"} <= set(rows)
    assert all(float(r["median_s"]) > 0 for r in rows.values())
