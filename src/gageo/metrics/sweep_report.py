"""Collect finished runs (a run folder or a Hydra multirun folder) into the paper's tables and figure.

Each run folder written by ``gageo.engine.run`` holds ``status.json`` (running / finished / failed),
``results.json`` (a ``ResultsTable``), ``metrics.json`` and Hydra's ``.hydra/overrides.yaml``. A run is
labelled by the overrides that distinguish it from the other runs of the folder (e.g. ``loss=grounding``),
so every row says which override produced it; an evaluation of a checkpoint that a gageo training run
wrote is labelled by that run's overrides (``trained:seed=1``), so the evaluations of a seeded sweep's
checkpoints aggregate by seed as the sweep does. Failed and unfinished runs keep their row, marked, with
the error; a folder without any finished run raises ``NoFinishedRuns``.

Outputs (``<folder>/report/``): ``detection``, ``segmentation`` (every run x split x prompt, the setups
side by side), ``ablation`` (one row per run: the headline metrics of the seen test with point prompts,
plus the mean-box baseline), ``ablation_seeds`` (when a sweep point ran with several ``seed=`` values: one
row per point, mean ± sample std over its finished seeds), ``ablation_steps`` (with those: each point
against the one before it, the difference of the seed means and Welch's p-value), ``zeroshot`` (G->D and
CVOGL rows, when present; ``zeroshot_seeds`` and ``zeroshot_steps`` the same two aggregations of them,
with the baselines, when they ran with several seeds), each as
Markdown, CSV and LaTeX (booktabs), and ``ablation.png`` (mAcc and Acc@50 per run and setup). It reads
run folders only (no engine import); cells are rendered with the helpers of ``gageo.metrics.results``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gageo.metrics.results import (
    LAYOUTS,
    SETUP_TITLES,
    STATUS_FILE,
    Column,
    csv_text,
    format_value,
    markdown_table,
    order_setups,
    put_metrics,
    setup_header,
    spread_setups,
)
from gageo.metrics.run_files import RunRecord, read_run

# (metric key, column title, percent, decimals): every report cell has 2 decimals
ABLATION_COLUMNS: tuple[Column, ...] = (("macc", "mAcc", True, 2), ("acc50", "Acc@50", True, 2),
                                        ("mask_miou", "mIoU", True, 2), ("rot_err", "RotErr°", False, 2),
                                        ("pos_err", "PosErr px", False, 2))
# zero-shot rows have no camera pose (the ground->drone triplets and CVOGL carry none)
ZEROSHOT_COLUMNS: tuple[Column, ...] = ABLATION_COLUMNS[:3]
# how a label names the overrides of the training run an evaluation's checkpoint came from
TRAINED_PREFIX = "trained:"


class NoFinishedRuns(RuntimeError):
    """The folder holds no finished run."""


def find_runs(folder: str | Path) -> list[RunRecord]:
    """Run folders in ``folder``: itself if it is a run, else every job sub-folder (multirun), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    if (folder / STATUS_FILE).is_file() or (folder / ".hydra").is_dir():
        candidates = [folder]
    else:
        candidates = sorted((p for p in folder.iterdir() if p.is_dir() and ((p / ".hydra").is_dir()
                            or (p / STATUS_FILE).is_file())), key=lambda p: _job_order(p)[1:])
    runs = [read_run(p) for p in candidates]
    if len(runs) > 1 and all(r.trained_run is not None for r in runs):
        # evaluations of a sweep's checkpoints come in the training sweep's order (``ls`` lists job 10
        # before job 2), so the seed groups and the steps between them follow the training sweep
        runs.sort(key=lambda r: _job_order(r.trained_run))
    _label(runs)
    return runs


def _job_order(path: Path) -> tuple[str, int, str]:
    return (str(path.resolve().parent), len(path.name), path.name)


def _label_tokens(run: RunRecord) -> list[str]:
    """An evaluation of a gageo run's checkpoint is named by that run's overrides (``trained:seed=1``)
    instead of the checkpoint's path, so evaluations of a seeded sweep group by seed as the sweep did."""
    if run.trained_overrides is None:
        return list(run.overrides)
    own = [o for o in run.overrides if not o.lstrip("+~").startswith("ckpt_path=")]
    return own + [TRAINED_PREFIX + o for o in run.trained_overrides]


def _label(runs: Sequence[RunRecord]) -> None:
    """Label each run by its distinguishing overrides (all of them for a single run)."""
    tokens = [_label_tokens(r) for r in runs]
    sets = [set(t) for t in tokens]
    common = set.intersection(*sets) if len(sets) > 1 else set()
    for run, own_tokens in zip(runs, tokens):
        own = [o for o in own_tokens if o not in common]
        run.label = " ".join(own) if own else (run.path.name if len(runs) > 1 else "(defaults)")


def failure_cell(run: RunRecord, limit: int = 160) -> str:
    """A failed / unfinished run's reason as one Markdown-safe line (first line of the error, pipes and
    backticks escaped, cut at ``limit`` characters) with a pointer to where the whole story is."""
    lines = [line.strip() for line in (run.error or "").splitlines() if line.strip()]
    text = " ".join(lines[0].split()) if lines else ""
    if len(lines) > 1:
        text += " …"
    if len(text) > limit:
        text = text[: limit - 1].rstrip() + "…"
    text = text.replace("\\", "\\\\").replace("|", "\\|").replace("`", "\\`").replace("<", "&lt;")
    logs = sorted(run.path.glob("*.log"))
    where = (logs[0] if logs else run.path / STATUS_FILE).relative_to(run.path.parent)
    pointer = f"see {where}" + (" and the traceback in status.json" if logs and run.error else "")
    return f"{text} ({pointer})" if text else f"({pointer})"


def _latex(header: Sequence[str], lines: Sequence[Sequence[str]], caption: str) -> str:
    """A booktabs ``tabular`` of the same cells (escaped; Markdown bold and escapes undone)."""
    def cell(value: Any) -> str:
        text = str(value).replace("**", "").replace("\\|", "|").replace("\\`", "`").replace("&lt;", "<")
        for char, repl in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("$", r"\$"), ("#", r"\#"),
                           ("_", r"\_"), ("{", r"\{"), ("}", r"\}"), ("~", r"\textasciitilde{}"),
                           ("^", r"\textasciicircum{}")):
            text = text.replace(char, repl)
        return text.replace("±", r"$\pm$").replace("→", r"$\to$").replace("°", r"$^\circ$").replace("–", "--")

    rows = [" & ".join(cell(h) for h in header) + r" \\"] + [" & ".join(cell(x) for x in line) + r" \\"
                                                           for line in lines]
    return "\n".join([r"\begin{table}[t]", r"\centering", rf"\caption{{{cell(caption)}}}",
                      r"\begin{tabular}{" + "l" * 2 + "r" * (len(header) - 2) + "}", r"\toprule", rows[0],
                      r"\midrule", *rows[1:], r"\bottomrule", r"\end{tabular}", r"\end{table}", ""])


def _without_seed(label: str) -> str:
    return " ".join(t for t in label.split()
                    if not t.removeprefix(TRAINED_PREFIX).lstrip("+~").startswith("seed=")) or "(defaults)"


def _seed_groups(runs: Sequence[RunRecord]) -> dict[str, list[RunRecord]]:
    """Runs grouped by their label without ``seed=`` (the run's own, or that of the training run an
    evaluation's checkpoint came from), in the order the sweep's folders come."""
    groups: dict[str, list[RunRecord]] = {}
    for run in runs:
        groups.setdefault(_without_seed(run.label), []).append(run)
    return groups


@dataclass(frozen=True)
class _Metric:
    """One column of a seed table: one metric of the rows of one (split, setup, prompt)."""

    title: str
    split: str
    setup: str
    prompt: str
    key: str
    percent: bool


def _ablation_metrics(runs: Sequence[RunRecord], split: str, prompt: str) -> list[_Metric]:
    return [_Metric(f"{SETUP_TITLES.get(setup, setup)} {title}", split, setup, prompt, key, percent)
            for setup in _setups(runs, ("g2d",)) for key, title, percent, _ in ABLATION_COLUMNS]


def _is_zeroshot(row: dict[str, Any]) -> bool:
    """Ground->drone triplets (setup g2d) and CVOGL (splits other than seen / unseen)."""
    return row["setup"] == "g2d" or row["split"] not in ("seen", "unseen")


def _zeroshot_metrics(runs: Sequence[RunRecord]) -> list[_Metric]:
    """mAcc, Acc@50 and mask mIoU of every zero-shot (split, setup, prompt) the GAGeo rows have, in the
    order they come; the prompt is named only when there are several."""
    cases = list(dict.fromkeys((row["split"], row["setup"], row["prompt"]) for r in runs if r.finished
                               for row in r.rows if row["model"] == "GAGeo" and _is_zeroshot(row)))
    several = len({prompt for _, _, prompt in cases}) > 1
    return [_Metric(" ".join([split, SETUP_TITLES.get(setup, setup)] + ([prompt] if several else []) + [title]),
                    split, setup, prompt, key, percent)
            for split, setup, prompt in cases for key, title, percent, _ in ZEROSHOT_COLUMNS]


def _raw_values(members: Sequence[RunRecord], metric: _Metric, model: str = "GAGeo") -> list[float]:
    """One metric of one sweep point, a value per finished run (NaN where the run recorded NaN / null): its
    ``model`` row of the metric's split and setup (and prompt: baselines take none, so any)."""
    return [math.nan if row["metrics"].get(metric.key) is None else float(row["metrics"][metric.key])
            * (100 if metric.percent else 1) for r in members if r.finished
            for row in r.rows if row["model"] == model and row["split"] == metric.split
            and row["setup"] == metric.setup and (model != "GAGeo" or row["prompt"] == metric.prompt)
            and metric.key in row["metrics"]]


def _values(members: Sequence[RunRecord], metric: _Metric, model: str = "GAGeo") -> list[float]:
    """The finite values of ``_raw_values`` (a NaN seed is counted by ``_nan_note``, not averaged)."""
    return [v for v in _raw_values(members, metric, model) if math.isfinite(v)]


def _nan_note(members: Sequence[RunRecord], metric: _Metric, model: str = "GAGeo") -> str:
    """`` (k NaN)`` when k finished runs recorded no finite value of the metric, so a mean over fewer
    seeds than the seeds column says is marked, not silent."""
    missing = sum(not math.isfinite(v) for v in _raw_values(members, metric, model))
    return f" ({missing} NaN)" if missing else ""


def _mean_std(values: Sequence[float]) -> str:
    import statistics

    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.fmean(values):.2f} ± {statistics.stdev(values):.2f}"


def seed_table(runs: Sequence[RunRecord], split: str = "seen", prompt: str = "point",
               metrics: Sequence[_Metric] | None = None, baselines: bool = False
               ) -> tuple[list[str], list[list[str]]] | None:
    """The sweep points aggregated over seeds: runs whose labels differ only in ``seed=`` form one row,
    each metric as mean ± sample standard deviation over the finished seeds (n given); the columns are
    the ablation's headline metrics of ``split`` / ``prompt`` unless ``metrics`` says otherwise. With
    ``baselines``, one more row per baseline model, over every finished run of the folder (a seeded
    sample can move it a little). None when no sweep point has more than one seed."""
    groups = _seed_groups(runs)
    if all(len(g) < 2 for g in groups.values()):
        return None
    metrics = _ablation_metrics(runs, split, prompt) if metrics is None else metrics
    if not metrics:
        return None
    header = ["run", "seeds"] + [m.title for m in metrics]
    lines = [[label, f"{sum(r.finished for r in members)} of {len(members)}"]
             + [_mean_std(_values(members, m)) + _nan_note(members, m) for m in metrics]
             for label, members in groups.items()]
    if baselines:
        models = dict.fromkeys(row["model"] for r in runs if r.finished for row in r.rows if row["model"] != "GAGeo")
        for model in models:
            counted = [r for r in runs if r.finished and any(row["model"] == model for row in r.rows)]
            lines.append([f"{model} baseline", f"{len(counted)} runs"]
                         + [_mean_std(_values(counted, m, model)) + _nan_note(counted, m, model) for m in metrics])
    return header, lines


def _constant(values: Sequence[float]) -> bool:
    return all(math.isclose(v, values[0], rel_tol=1e-9, abs_tol=1e-12) for v in values)


def seed_step_table(runs: Sequence[RunRecord], split: str = "seen", prompt: str = "point",
                    metrics: Sequence[_Metric] | None = None) -> tuple[list[str], list[list[str]]] | None:
    """What each sweep point changes against the point before it (the sweep's order: for the loss
    ablation, the component that row adds), measured over seeds: per metric the difference of the seed
    means and the two-sided p-value of Welch's t-test (unequal variances) on the seed values. A
    difference is told apart from the seed-to-seed spread only when p is small; with 3 seeds a row only
    a large, steady difference reaches p < 0.05. Pairs where either point has fewer than 2 finished
    seeds get "–"; None when no pair has 2 on both sides. Columns as in ``seed_table``."""
    import statistics

    from scipy.stats import ttest_ind

    groups = list(_seed_groups(runs).items())
    metrics = _ablation_metrics(runs, split, prompt) if metrics is None else metrics
    header = ["step", "seeds"] + [m.title for m in metrics]
    lines: list[list[str]] = []
    compared = False
    for (before, old), (after, new) in zip(groups, groups[1:]):
        line = [f"{after} vs {before}", f"{sum(r.finished for r in new)} vs {sum(r.finished for r in old)}"]
        for metric in metrics:
            a, b = _values(new, metric), _values(old, metric)
            note = _nan_note(new, metric) + _nan_note(old, metric)
            if len(a) < 2 or len(b) < 2:
                line.append("–" + note)
                continue
            compared = True
            delta = statistics.fmean(a) - statistics.fmean(b)
            if _constant(a) and _constant(b):
                # every seed the same on both sides (a count metric on few samples can be): Welch's t
                # would be infinite and p 0, which says nothing about the seed-to-seed spread
                line.append(f"{delta:+.2f}{note}")
                continue
            pvalue = float(ttest_ind(a, b, equal_var=False).pvalue)
            line.append((f"{delta:+.2f}" if math.isnan(pvalue) else f"{delta:+.2f} (p {pvalue:.3f})") + note)
        lines.append(line)
    return (header, lines) if compared else None


def _setups(runs: Sequence[RunRecord], exclude: Sequence[str] = ()) -> list[str]:
    return order_setups(row["setup"] for r in runs for row in r.rows if row["setup"] not in exclude)


def layout_table(runs: Sequence[RunRecord], columns: Sequence[Column],
                 exclude_setups: Sequence[str] = ("g2d",)) -> tuple[list[str], list[list[str]]]:
    """One line per (run, model, split, prompt), setups side by side; failed runs get a marked line."""
    setups = _setups(runs, exclude_setups)
    header = ["run", "model", "split", "prompt"] + setup_header(setups, columns)
    lines: list[list[str]] = []
    for run in runs:
        if not run.finished:
            lines.append([run.label, f"**{run.status.upper()}**", failure_cell(run), ""] + ["–"] * (len(header) - 4))
            continue
        entries = (((run.label, row["model"], row["split"], row["prompt"]), row["setup"], row["metrics"])
                   for row in run.rows if row["setup"] in setups and row["split"] in ("seen", "unseen"))
        lines.extend(spread_setups(entries, setups, columns))
    return header, lines


def ablation_table(runs: Sequence[RunRecord], split: str = "seen", prompt: str = "point") -> tuple[list[str], list[list[str]]]:
    """One line per run (+ the mean-box baseline of the first finished run): headline metrics per setup."""
    setups = _setups(runs, ("g2d",))
    header = ["run", "status"] + setup_header(setups, ABLATION_COLUMNS)
    lines: list[list[str]] = []
    baseline: list[str] | None = None
    for run in runs:
        line = [run.label, run.status if not run.finished else "finished"] + ["–"] * (len(header) - 2)
        if not run.finished:
            line[1] = f"**{run.status.upper()}**: {failure_cell(run)}"
        for row in run.rows:
            if row["split"] != split or row["setup"] not in setups:
                continue
            is_base = row["model"] != "GAGeo"
            if not is_base and row["prompt"] != prompt:
                continue
            target = line
            if is_base:
                if baseline is None:
                    baseline = ["mean-box baseline", "reference"] + ["–"] * (len(header) - 2)
                target = baseline if baseline[0] == "mean-box baseline" and run is _first_finished(runs) else None
                if target is None:
                    continue
            put_metrics(target, 2 + setups.index(row["setup"]) * len(ABLATION_COLUMNS), ABLATION_COLUMNS, row["metrics"])
        lines.append(line)
    if baseline is not None:
        lines.append(baseline)
    return header, lines


def _first_finished(runs: Sequence[RunRecord]) -> RunRecord | None:
    return next((r for r in runs if r.finished), None)


def zeroshot_table(runs: Sequence[RunRecord]) -> tuple[list[str], list[list[str]]] | None:
    """Zero-shot rows: ground->drone triplets (setup g2d) and CVOGL (splits other than seen / unseen)."""
    rows = [(run, row) for run in runs for row in run.rows if _is_zeroshot(row)]
    if not rows:
        return None
    header = ["run", "model", "split", "setup", "prompt", "mAcc", "Acc@50", "mIoU"]
    lines = [[run.label, row["model"], row["split"], SETUP_TITLES.get(row["setup"], row["setup"]), row["prompt"],
              *(format_value(row["metrics"].get(key), True) for key in ("macc", "acc50", "mask_miou"))]
             for run, row in rows]
    return header, lines


def ablation_figure(runs: Sequence[RunRecord], path: Path, split: str = "seen", prompt: str = "point") -> Path | None:
    """Bar chart: mAcc and Acc@50 (seen test, point prompt) per run and setup; failed runs marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    setups = _setups(runs, ("g2d",))
    if not setups:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(4 + 1.2 * len(runs), 3.6), squeeze=False)
    width = 0.8 / len(setups)
    for ax, (key, title) in zip(axes[0], (("macc", "mAcc (%)"), ("acc50", "Acc@50 (%)"))):
        for j, setup in enumerate(setups):
            values = []
            for run in runs:
                match = [row for row in run.rows if row["model"] == "GAGeo" and row["split"] == split
                         and row["setup"] == setup and row["prompt"] == prompt]
                value = match[0]["metrics"].get(key) if match else 0.0
                values.append(math.nan if value is None else 100 * value)  # NaN (null): no bar, not a crash
            xs = [i + (j - (len(setups) - 1) / 2) * width for i in range(len(runs))]
            ax.bar(xs, values, width=width, label=SETUP_TITLES.get(setup, setup))
        ax.set_xticks(range(len(runs)))
        ax.set_xticklabels([r.label if r.finished else f"{r.label}\n[{r.status}]" for r in runs],
                           rotation=20, ha="right", fontsize=8)
        ax.set_title(f"{title}, {split} test, {prompt} prompt", fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(folder: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Write the tables and the figure for ``folder``; returns the written paths."""
    runs = find_runs(folder)
    if not runs:
        raise NoFinishedRuns(f"{folder}: no run folders found (expected status.json or .hydra/ in it or its sub-folders)")
    if not any(r.finished for r in runs):
        states = ", ".join(f"{r.path.name}: {r.status}" for r in runs)
        raise NoFinishedRuns(f"{folder}: none of the {len(runs)} runs finished with results ({states})")
    out = Path(out_dir) if out_dir is not None else Path(folder) / "report"
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    tables = {
        "detection": layout_table(runs, [(k, t, p, 2) for k, t, p, _ in LAYOUTS["detection"]]),
        "segmentation": layout_table(runs, [(k, t, p, 2) for k, t, p, _ in LAYOUTS["segmentation"]]),
        "ablation": ablation_table(runs),
    }
    zeroshot = zeroshot_table(runs)
    if zeroshot is not None:
        tables["zeroshot"] = zeroshot
    seeds = seed_table(runs)
    if seeds is not None:
        tables["ablation_seeds"] = seeds
    steps = seed_step_table(runs)
    if steps is not None:
        tables["ablation_steps"] = steps
    zeroshot_metrics = _zeroshot_metrics(runs)
    if zeroshot_metrics:
        zeroshot_seeds = seed_table(runs, metrics=zeroshot_metrics, baselines=True)
        if zeroshot_seeds is not None:
            tables["zeroshot_seeds"] = zeroshot_seeds
        zeroshot_steps = seed_step_table(runs, metrics=zeroshot_metrics)
        if zeroshot_steps is not None:
            tables["zeroshot_steps"] = zeroshot_steps
    for name, (header, lines) in tables.items():
        (out / f"{name}.md").write_text(f"## {name}\n\nsource: {Path(folder).resolve()}\n\n"
                                        + markdown_table(header, lines))
        (out / f"{name}.csv").write_text(csv_text(header, lines))
        (out / f"{name}.tex").write_text(_latex(header, lines, f"{name} ({Path(folder).name})"))
        for kind in ("md", "csv", "tex"):
            written[f"{name}.{kind}"] = out / f"{name}.{kind}"
    figure = ablation_figure(runs, out / "ablation.png")
    if figure is not None:
        written["ablation.png"] = figure
    summary = {"runs": [{"path": str(r.path), "label": r.label, "status": r.status, "error": r.error,
                         **({"trained_run": str(r.trained_run), "trained_overrides": r.trained_overrides}
                            if r.trained_run is not None else {})}
                        for r in runs]}
    (out / "runs.json").write_text(json.dumps(summary, indent=2))
    written["runs.json"] = out / "runs.json"
    return written
