"""report.py: collects run folders into the paper's tables and the figure, labels rows by override,
marks failed / unfinished jobs, and fails clearly on a folder without finished runs."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from scipy.stats import t as scipy_t

from gageo.engine.tables import write_tables
from gageo.metrics.sweep_report import NoFinishedRuns, find_runs, write_report
from report import main as report_main

METRICS = {"macc": 0.4, "acc50": 0.6, "acc75": 0.3, "mask_miou": 0.5, "mdice": 0.6, "aae": 10.0, "me": 2.0,
           "rot_err": 5.0, "pos_err": 7.0, "count": 4}


def _job(folder: Path, num: int, overrides: list[str], status: str, acc50: float | None = None,
         error: str | None = None) -> Path:
    job = folder / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (job / "status.json").write_text(json.dumps({"status": status, "error": error}))
    if acc50 is not None:
        rows = []
        for split in ("seen", "unseen"):
            for setup in ("d2s", "g2s"):
                for prompt in ("point", "box", "mask"):
                    rows.append({"model": "GAGeo", "split": split, "setup": setup, "prompt": prompt,
                                 "metrics": {**METRICS, "acc50": acc50}})
                rows.append({"model": "mean-box", "split": split, "setup": setup, "prompt": "-",
                             "metrics": {**METRICS, "acc50": 0.05}})
        write_tables(rows, job, show=False)
    return job


def test_report_of_a_sweep_marks_failed_and_unfinished(tmp_path):
    sweep = tmp_path / "multirun"
    _job(sweep, 0, ["+experiment=ablation_loss", "loss=grounding"], "finished", acc50=0.25)
    _job(sweep, 1, ["+experiment=ablation_loss", "loss=full"], "finished", acc50=0.75)
    _job(sweep, 2, ["+experiment=ablation_loss", "loss=contrastive"], "failed", error="RuntimeError: boom")
    _job(sweep, 3, ["+experiment=ablation_loss", "loss=deep_supervision"], "running")
    runs = find_runs(sweep)
    assert [r.label for r in runs] == ["loss=grounding", "loss=full", "loss=contrastive", "loss=deep_supervision"]
    assert [r.status for r in runs] == ["finished", "finished", "failed", "unfinished"]

    written = write_report(sweep)
    for name in ("detection", "segmentation", "ablation"):
        assert written[f"{name}.md"].is_file() and written[f"{name}.csv"].is_file()
    assert written["ablation.png"].stat().st_size > 1000
    ablation = written["ablation.md"].read_text()
    assert "loss=grounding" in ablation and "loss=full" in ablation
    assert "**FAILED**: RuntimeError: boom" in ablation and "**UNFINISHED**" in ablation
    assert "mean-box baseline" in ablation
    lines = {line.split(",")[0]: line for line in written["ablation.csv"].read_text().splitlines()}
    assert ",25.00," in lines["loss=grounding"] and ",75.00," in lines["loss=full"]  # Acc@50 in percent
    detection = written["detection.md"].read_text()
    assert detection.count("loss=full") == 2 * 4  # seen / unseen x (3 prompts + baseline)


def test_report_cli_fails_clearly_without_finished_runs(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    _job(sweep, 0, ["loss=full"], "failed", error="ValueError: x")
    assert report_main([str(sweep)]) == 2
    assert "none of the 1 runs finished" in capsys.readouterr().err
    with pytest.raises(NoFinishedRuns):
        write_report(sweep)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert report_main([str(empty)]) == 2


def test_report_of_a_single_run(tmp_path, capsys):
    run = _job(tmp_path, 0, ["trainer.max_epochs=1"], "finished", acc50=0.5)
    assert report_main([str(run)]) == 0
    assert "trainer.max_epochs=1" in (run / "report" / "ablation.md").read_text()


def test_zero_shot_rows_get_their_own_table(tmp_path):
    run = tmp_path / "0"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("- +experiment=zeroshot_g2d\n")
    (run / "status.json").write_text(json.dumps({"status": "finished"}))
    write_tables([{"model": "GAGeo", "split": "seen", "setup": "g2d", "prompt": "point", "metrics": METRICS},
                  {"model": "GAGeo", "split": "test", "setup": "g2s", "prompt": "point", "metrics": METRICS}],
                 run, show=False)
    written = write_report(run)
    zeroshot = written["zeroshot.md"].read_text()
    assert "G→D" in zeroshot and "| test | G→S |" in zeroshot and "40.00" in zeroshot


def test_a_multi_line_failure_stays_one_escaped_cell_with_a_pointer_to_the_log(tmp_path):
    sweep = tmp_path / "multirun"
    _job(sweep, 0, ["loss=full"], "finished", acc50=0.5)
    error = ("DataValidationError: 2 of 9 records are invalid | see below:\n  record 3: `box` has NaN\n"
             "  record 7: <bad> rle")
    failed = _job(sweep, 1, ["loss=grounding"], "failed", error=error)
    (failed / "train.log").write_text("the whole story\n")
    write_report(sweep)
    ablation = (sweep / "report" / "ablation.md").read_text().splitlines()
    table = [line for line in ablation if line.startswith("|")]
    header_cells = table[0].count(" | ")
    failed_lines = [line for line in table if "loss=grounding" in line]
    assert len(failed_lines) == 1, ablation  # the error's newlines did not break the row
    line = failed_lines[0]
    assert line.count(" | ") == header_cells, "an unescaped pipe would add a column"
    assert "DataValidationError: 2 of 9 records are invalid \\| see below: …" in line
    assert "record 3" not in line and "see 1/train.log" in line
    detection = (sweep / "report" / "detection.md").read_text()
    assert sum("loss=grounding" in x for x in detection.splitlines()) == 1


def test_results_tables_say_what_the_data_left_out(tmp_path):
    rows = [{"model": "GAGeo", "split": "seen", "setup": "d2s", "prompt": "point", "metrics": METRICS}]
    report = {"skipped": {"/data/json/test_all.json": {"box outside the image": 2, "bad RLE": 1}},
              "skipped_records": {"/data/json/test_all.json": {"skipped": 2, "total": 40}},
              "unknown_fields": {"/data/json/test_all.json": {"relative_r,,oll": {"count": 4, "nearest": "relative_roll"}}}}
    write_tables(rows, tmp_path, title="t", show=False, data_report=report)
    md = (tmp_path / "results.md").read_text()
    assert "**2 of 40 record(s) skipped**" in md and "bad RLE: 1" in md and "box outside the image: 2" in md
    assert "`relative_r,,oll` x4 (did you mean `relative_roll`?)" in md
    assert json.loads((tmp_path / "results.json").read_text())["data"] == report
    (tmp_path / "clean").mkdir()
    write_tables(rows, tmp_path / "clean", title="t", show=False, data_report={})
    assert "skipped" not in (tmp_path / "clean" / "results.md").read_text()
    assert "data" not in json.loads((tmp_path / "clean" / "results.json").read_text())


def test_seeds_of_one_sweep_point_are_aggregated_and_latex_is_written(tmp_path):
    sweep = tmp_path / "multirun"
    for num, (loss, seed, acc50) in enumerate([("grounding", 0, 0.20), ("grounding", 1, 0.30), ("grounding", 2, 0.40),
                                               ("full", 0, 0.50), ("full", 1, 0.70)]):
        _job(sweep, num, ["+experiment=ablation_loss", f"loss={loss}", f"seed={seed}"], "finished", acc50=acc50)
    _job(sweep, 5, ["+experiment=ablation_loss", "loss=full", "seed=2"], "failed", error="boom")
    written = write_report(sweep)
    seeds = (sweep / "report" / "ablation_seeds.md").read_text()
    grounding = next(line for line in seeds.splitlines() if line.startswith("| loss=grounding"))
    full = next(line for line in seeds.splitlines() if line.startswith("| loss=full"))
    # Acc@50 of the seeds: 20, 30, 40 -> 30.00 ± 10.00; 50, 70 -> 60.00 ± 14.14 (the failed seed not counted)
    assert "| 3 of 3 |" in grounding and "30.00 ± 10.00" in grounding
    assert "| 2 of 3 |" in full and "60.00 ± 14.14" in full
    tex = (sweep / "report" / "ablation_seeds.tex").read_text()
    assert r"\begin{tabular}" in tex and r"30.00 $\pm$ 10.00" in tex and r"loss=grounding" in tex
    assert {"ablation.tex", "detection.tex", "segmentation.tex"} <= set(written)
    assert r"\caption{ablation\_seeds (multirun)}" in tex  # LaTeX specials escaped


def test_each_sweep_point_is_compared_with_the_one_before_over_seeds(tmp_path):
    sweep = tmp_path / "multirun"
    jobs = [("grounding", 0, 0.20), ("grounding", 1, 0.30), ("grounding", 2, 0.40), ("full", 0, 0.50),
            ("full", 1, 0.70), ("contrastive", 0, 0.10)]
    for num, (row, seed, acc50) in enumerate(jobs):
        _job(sweep, num, ["+experiment=ablation_loss", f"+loss_ablation={row}", f"seed={seed}"], "finished",
             acc50=acc50)
    write_report(sweep)
    steps = {line.split(" | ")[0].lstrip("| "): line
             for line in (sweep / "report" / "ablation_steps.md").read_text().splitlines() if " vs " in line}
    full = steps["+loss_ablation=full vs +loss_ablation=grounding"]
    # Welch: means 60 vs 30, variances 200 / 2 and 100 / 3, Welch-Satterthwaite degrees of freedom
    se2 = 200 / 2 + 100 / 3
    dof = se2**2 / ((200 / 2) ** 2 / 1 + (100 / 3) ** 2 / 2)
    pvalue = 2 * scipy_t.sf(30 / math.sqrt(se2), dof)
    assert f"+30.00 (p {pvalue:.3f})" in full and "| 2 vs 3 |" in full
    # equal seeds on both sides (every metric but Acc@50 is the same constant): a difference, no p-value
    assert "| +0.00 |" in full
    # one seed is not enough to compare
    contrastive = steps["+loss_ablation=contrastive vs +loss_ablation=full"]
    assert "(p " not in contrastive and "| 1 vs 2 |" in contrastive


def test_a_step_between_constant_seeds_gets_no_p_value(tmp_path):
    """A count metric on few samples can be the same in every seed of a row (to float rounding: 0.1 + 0.2
    is not 0.3); Welch's t is then infinite and its p of 0 would claim what the seeds cannot show."""
    sweep = tmp_path / "multirun"
    for num, (row, acc50) in enumerate([("grounding", 0.3), ("grounding", 0.1 + 0.2), ("full", 0.5), ("full", 0.5)]):
        _job(sweep, num, ["+experiment=ablation_loss", f"+loss_ablation={row}", f"seed={num % 2}"], "finished",
             acc50=acc50)
    write_report(sweep)
    step = next(line for line in (sweep / "report" / "ablation_steps.md").read_text().splitlines() if " vs " in line)
    assert "| +20.00 |" in step and "(p " not in step, step


def test_no_seed_table_without_repeated_seeds(tmp_path):
    sweep = tmp_path / "multirun"
    _job(sweep, 0, ["loss=grounding"], "finished", acc50=0.2)
    _job(sweep, 1, ["loss=full"], "finished", acc50=0.3)
    written = write_report(sweep)
    assert "ablation_seeds.md" not in written and "ablation_steps.md" not in written


def _zeroshot_job(folder: Path, num: int, overrides: list[str], acc50: float) -> Path:
    job = folder / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (job / "status.json").write_text(json.dumps({"status": "finished"}))
    rows = []
    for split in ("seen", "unseen"):
        rows.append({"model": "GAGeo", "split": split, "setup": "g2d", "prompt": "point",
                     "metrics": {**METRICS, "acc50": acc50}})
        rows.append({"model": "mean-box", "split": split, "setup": "g2d", "prompt": "-",
                     "metrics": {**METRICS, "acc50": 0.02 + 0.01 * (num % 2)}})
    write_tables(rows, job, show=False)
    return job


def test_evaluations_of_a_seeded_sweeps_checkpoints_aggregate_by_the_training_seed(tmp_path, monkeypatch):
    """``eval.py -m +experiment=zeroshot_g2d ckpt_path=<each job's checkpoint>``: each evaluation is
    named by the overrides of the training run its checkpoint came from, so report.py groups them by the
    training sweep's points and seeds (mean ± std, Welch against the point before, the baseline row)."""
    train = tmp_path / "train_sweep"
    jobs = [("grounding", 0), ("grounding", 1), ("grounding", 2), ("full", 0), ("full", 1), ("full", 2)]
    for num, (row, seed) in enumerate(jobs):
        job = train / str(num)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(f"- +experiment=ablation_loss\n- +loss_ablation={row}\n"
                                                       f"- seed={seed}\n")
        (job / "checkpoints").mkdir()
        (job / "checkpoints" / "best_epoch003.ckpt").write_bytes(b"")
    monkeypatch.chdir(tmp_path)  # a relative ckpt_path is read from where the CLI ran, as the CLI did
    evals = tmp_path / "eval_sweep"
    for num, acc50 in enumerate([0.01, 0.02, 0.03, 0.10, 0.12, 0.14]):
        ckpt = Path("train_sweep") / str(num) / "checkpoints" / "best_epoch003.ckpt"
        _zeroshot_job(evals, num, ["+experiment=zeroshot_g2d", f"ckpt_path={ckpt if num % 2 else tmp_path / ckpt}"],
                      acc50)
    _zeroshot_job(evals, 6, ["+experiment=zeroshot_g2d", "ckpt_path=/nowhere/official.ckpt"], 0.5)
    written = write_report(evals)

    lines = {line.split(" | ")[0].lstrip("| "): line for line in written["zeroshot_seeds.md"].read_text().splitlines()}
    # (the official checkpoint's run shares no training override, so ``+experiment=`` stays in the label)
    grounding = lines["trained:+experiment=ablation_loss trained:+loss_ablation=grounding"]
    full = lines["trained:+experiment=ablation_loss trained:+loss_ablation=full"]
    # columns: run, seeds, seen mAcc / Acc@50 / mIoU, unseen mAcc / Acc@50 / mIoU
    assert grounding.split(" | ")[1:4] == ["3 of 3", "40.00 ± 0.00", "2.00 ± 1.00"], grounding
    assert full.split(" | ")[3] == "12.00 ± 2.00", full
    # the mean-box rows of all 7 runs: 2, 3, 2, 3, 2, 3, 2 -> mean 2.43, sample std 0.53
    assert lines["mean-box baseline"].split(" | ")[1:4] == ["7 runs", "40.00 ± 0.00", "2.43 ± 0.53"]
    # a checkpoint outside a gageo run keeps its path as the label, a group of its own
    assert "ckpt_path=/nowhere/official.ckpt" in lines
    step = next(line for line in written["zeroshot_steps.md"].read_text().splitlines()
                if line.startswith("| trained:+experiment=ablation_loss trained:+loss_ablation=full vs "))
    assert "+10.00 (p " in step, step
    runs = json.loads(written["runs.json"].read_text())["runs"]
    assert runs[3]["trained_overrides"] == ["+experiment=ablation_loss", "+loss_ablation=full", "seed=0"]
    assert Path(runs[3]["trained_run"]).resolve() == (train / "3").resolve()
    assert "trained_overrides" not in runs[6]
    # no training metrics in the folder: no ablation seed table of empty columns
    assert "ablation_seeds.md" not in written


def test_evaluations_follow_the_training_sweeps_order_not_the_shells(tmp_path):
    """``ls <sweep>/*/checkpoints/...`` lists job 10 before job 2; the evaluations, numbered in that
    order, still form the seed groups and steps in the training sweep's order."""
    train = tmp_path / "train_sweep"
    rows = ["grounding", "deep_supervision", "contrastive", "full"]
    for num in range(12):
        job = train / str(num)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(f"- +loss_ablation={rows[num // 3]}\n- seed={num % 3}\n")
        (job / "checkpoints").mkdir()
        (job / "checkpoints" / "best.ckpt").write_bytes(b"")
    evals = tmp_path / "eval_sweep"
    for num, name in enumerate(sorted(str(n) for n in range(12))):  # 0, 1, 10, 11, 2, ...
        _zeroshot_job(evals, num, [f"ckpt_path={train / name / 'checkpoints' / 'best.ckpt'}"],
                      0.1 * (int(name) // 3) + 0.01 * (int(name) % 3))
    written = write_report(evals)
    steps = [line.split(" | ")[0].lstrip("| ") for line in written["zeroshot_steps.md"].read_text().splitlines()
             if " vs " in line]
    assert steps == [f"trained:+loss_ablation={b} vs trained:+loss_ablation={a}" for a, b in zip(rows, rows[1:])]
    seeds = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[3]
             for line in written["zeroshot_seeds.md"].read_text().splitlines() if "trained:" in line}
    assert seeds["trained:+loss_ablation=contrastive"] == "21.00 ± 1.00"  # jobs 6, 7, 8


@pytest.mark.parametrize("damage, error", [
    (lambda job: (job / "status.json").write_text("[1, 2]"), r"status\.json: expected a JSON object, got list"),
    (lambda job: (job / "status.json").write_bytes(b"\xff\xfe{"), r"status\.json: not valid JSON"),
    (lambda job: (job / ".hydra" / "overrides.yaml").write_text("a: [\n"), r"\.hydra/overrides\.yaml: not valid YAML"),
    (lambda job: (job / "results.json").write_text("[1]"), r"results\.json: expected a JSON object, got list"),
    (lambda job: (job / "results.json").write_text(json.dumps({"rows": [{"model": "GAGeo"}]})),
     r"results\.json: row 0 has no string 'split', 'setup', 'prompt'"),
    (lambda job: (job / "results.json").write_text(json.dumps({"rows": [
        {"model": "GAGeo", "split": "seen", "setup": "d2s", "prompt": "point", "metrics": {"acc50": "x"}}]})),
     r"results\.json: row 0 \(GAGeo seen d2s\): metrics that are not numbers: \{'acc50': 'x'\}"),
])
def test_a_malformed_job_file_marks_its_run_instead_of_crashing_the_report(tmp_path, damage, error):
    """Each of these used to stop the whole report (AttributeError, UnicodeDecodeError, yaml ParserError,
    KeyError, ValueError), naming no file."""
    sweep = tmp_path / "multirun"
    damage(_job(sweep, 0, ["loss=grounding"], "finished", acc50=0.25))
    _job(sweep, 1, ["loss=full"], "finished", acc50=0.75)
    runs = find_runs(sweep)
    assert runs[0].status == "unreadable" and re.search(error, runs[0].error), runs[0].error
    written = write_report(sweep)
    assert "**UNREADABLE**" in written["ablation.md"].read_text()


def test_a_nan_seed_is_marked_not_averaged_and_does_not_crash_the_figure(tmp_path):
    """A seed whose metric is NaN (null in results.json) crashed the ablation figure (100 * None) and
    would have been left out of its point's mean silently."""
    sweep = tmp_path / "multirun"
    for num, (loss, seed, acc50) in enumerate([("grounding", 0, 0.20), ("grounding", 1, float("nan")),
                                               ("grounding", 2, 0.40), ("full", 0, 0.50), ("full", 1, 0.70)]):
        _job(sweep, num, ["+experiment=ablation_loss", f"loss={loss}", f"seed={seed}"], "finished", acc50=acc50)
    written = write_report(sweep)
    assert written["ablation.png"].stat().st_size > 1000
    seeds = (sweep / "report" / "ablation_seeds.md").read_text()
    grounding = next(line for line in seeds.splitlines() if line.startswith("| loss=grounding"))
    assert "30.00 ± 14.14 (1 NaN)" in grounding  # the mean of 20 and 40, and the NaN seed said
    steps = (sweep / "report" / "ablation_steps.md").read_text()
    assert "(1 NaN)" in steps
