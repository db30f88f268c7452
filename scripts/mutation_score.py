#!/usr/bin/env python
"""Seeded mutation testing of gageo's numeric engine (issue 21); see docs/mutation_testing.md.

Each mutant changes one AST node of one target function (comparison swaps incl. >= / >, arithmetic
swaps, constant tweaks and sign flips, index 0 / -1 swaps, swapped call arguments, ``return None``,
and / or, min / max, argmax / argmin, domain-string swaps such as "point" / "mask"), is written into a
temporary COPY of ``src/`` (never into the working tree) and the module's fast test files run against
that copy (``pytest -x``, per-mutant timeout). A mutant is *killed* when the tests fail, *survives*
when they pass, *timeout* when they run past the limit. ``--planted`` runs the named bugs of the issue
instead and checks that each is caught.

Not part of any default test run. Usage (CPU heavy; one core is enough):

    nice -n 10 .venv/bin/python scripts/mutation_score.py [--max-per-module 40] [--modules criterion,geoloc]
    .venv/bin/python scripts/mutation_score.py --planted
"""

from __future__ import annotations

import argparse
import ast
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# module key -> (file under src/, target functions (qualified names; None = every function), test files)
TARGETS: dict[str, tuple[str, tuple[str, ...] | None, tuple[str, ...]]] = {
    "criterion": ("gageo/losses/criterion.py", None, ("tests/test_criterion_oracles.py", "tests/test_losses.py")),
    "geoloc": ("gageo/metrics/geoloc.py", None, ("tests/test_metric_thresholds.py", "tests/test_metrics.py")),
    "functional": ("gageo/metrics/functional.py", None, ("tests/test_metric_thresholds.py", "tests/test_metrics.py")),
    "stages": ("gageo/losses/stages.py", None, ("tests/test_criterion_oracles.py", "tests/test_losses.py")),
    "box_ops": ("gageo/box_ops.py", None, ("tests/test_metric_thresholds.py", "tests/test_metrics.py",
                                           "tests/test_losses.py")),
    "postprocess": ("gageo/postprocess.py", None, ("tests/test_predictor_postprocess.py", "tests/test_viz.py")),
    "baseline": ("gageo/engine/baseline.py", ("box_mask_logits", "mean_box_outputs"), ("tests/test_step_oracles.py",)),
    "lit_module": ("gageo/engine/lit_module.py",
                   ("GAGeoLitModule.prompts_for", "GAGeoLitModule.eval_loader",
                    "GAGeoLitModule.net_inputs", "GAGeoLitModule.validation_step",
                    "GAGeoLitModule.on_validation_epoch_end", "GAGeoLitModule.test_step",
                    "GAGeoLitModule._test_step", "GAGeoLitModule.on_test_epoch_end"),
                   ("tests/test_step_oracles.py",)),
    # the metric keys, loader placeholders, prompts and result rows those steps use (moved out of lit_module)
    "eval_layout": ("gageo/engine/eval_layout.py", None, ("tests/test_step_oracles.py",)),
    "prediction": ("gageo/inference/prediction.py", ("encode_rle", "heading_from_rotation"),
                   ("tests/test_predictor_postprocess.py",)),
    "pipeline": ("gageo/inference/pipeline.py", ("FeatureCache.features",), ("tests/test_predictor_postprocess.py",)),
    "decode": ("gageo/inference/decode.py", ("decode_answer",), ("tests/test_predictor_postprocess.py",)),
    "predictor": ("gageo/inference/predictor.py", ("Predictor._decode",), ("tests/test_predictor_postprocess.py",)),
}

# the planted bugs of issue 21: (name, file, exact original text, replacement, test files that must fail)
PLANTED: list[tuple[str, str, str, str, tuple[str, ...]]] = [
    ("rotation weight sign flipped (constructor)", "gageo/losses/criterion.py",
     "{k: float(v) for k, v in {**DEFAULT_WEIGHTS", "{k: (-1.0 if k == 'loss_rotation' else 1.0) * float(v) for k, v in {**DEFAULT_WEIGHTS",
     ("tests/test_criterion_oracles.py",)),
    ("rotation weight sign flipped (weighted total)", "gageo/losses/criterion.py",
     "key: self.weights[term] * value",
     "key: (-1.0 if term == 'loss_rotation' else 1.0) * self.weights[term] * value",
     ("tests/test_criterion_oracles.py",)),
    ("Acc@50 threshold 0.50 -> 0.45", "gageo/metrics/functional.py",
     '"acc50": (iou >= 0.50)', '"acc50": (iou >= 0.45)', ("tests/test_metric_thresholds.py",)),
    ("Acc@50 > instead of >=", "gageo/metrics/functional.py",
     '"acc50": (iou >= 0.50)', '"acc50": (iou > 0.50)', ("tests/test_metric_thresholds.py",)),
    ("Acc@75 > instead of >=", "gageo/metrics/functional.py",
     '"acc75": (iou >= 0.75)', '"acc75": (iou > 0.75)', ("tests/test_metric_thresholds.py",)),
    ("mAcc thresholds > instead of >=", "gageo/metrics/functional.py",
     "iou.astype(np.float32)[:, None] >= DET_THRESHOLDS", "iou.astype(np.float32)[:, None] > DET_THRESHOLDS",
     ("tests/test_metric_thresholds.py",)),
    # the one best-query rule of the predictor, the grids and the metrics (their tests run together)
    ("the best object query is query 0", "gageo/postprocess.py",
     "return scores.argmax(dim=1)", "return scores.argmax(dim=1) * 0",
     ("tests/test_predictor_postprocess.py", "tests/test_viz.py", "tests/test_metric_thresholds.py")),
    ("test_step always uses the point prompt", "gageo/engine/lit_module.py",
     "self.net(self.net_inputs(batch, prompt, encoder_features=features))",
     'self.net(self.net_inputs(batch, "point", encoder_features=features))', ("tests/test_step_oracles.py",)),
    ("validation_step uses the mask prompt", "gageo/engine/lit_module.py",
     "self.net_inputs(batch, self.val_prompt, with_contrastive=",
     'self.net_inputs(batch, "mask", with_contrastive=', ("tests/test_step_oracles.py",)),
    ("contrastive query / reference masks swapped", "gageo/models/io.py",
     'masks = (batch["prompt_mask"], batch["target_mask"])', 'masks = (batch["target_mask"], batch["prompt_mask"])',
     ("tests/test_step_oracles.py",)),
    ("baseline row uses the model outputs' box size", "gageo/engine/baseline.py",
     'return {\n        "pred_boxes": box[:, None, :].clone(),',
     'return {\n        "pred_boxes": (box * 0.5)[:, None, :].clone(),', ("tests/test_step_oracles.py",)),
]

COMPARE_SWAPS = {ast.Lt: [ast.LtE, ast.Gt], ast.LtE: [ast.Lt, ast.GtE], ast.Gt: [ast.GtE, ast.Lt],
                 ast.GtE: [ast.Gt, ast.LtE], ast.Eq: [ast.NotEq], ast.NotEq: [ast.Eq], ast.In: [ast.NotIn],
                 ast.NotIn: [ast.In], ast.Is: [ast.IsNot], ast.IsNot: [ast.Is]}
BINOP_SWAPS = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
               ast.Pow: ast.Mult, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd, ast.Mod: ast.FloorDiv}
NAME_SWAPS = {"min": "max", "max": "min", "any": "all", "all": "any"}
ATTR_SWAPS = {"argmax": "argmin", "argmin": "argmax", "minimum": "maximum", "maximum": "minimum",
              "min": "max", "max": "min", "clamp_min": "clamp_max", "sum": "mean", "mean": "sum"}
STRING_SWAPS = {"point": "mask", "box": "point", "mask": "box", "prompt_mask": "target_mask",
                "target_mask": "prompt_mask", "query_image": "reference_image", "reference_image": "query_image",
                "has_pose": "has_rotation", "has_rotation": "has_pose", "position": "camera_position",
                "bbox_scores": "iou_pred"}
SKIP_CALLS = {"warn", "warning", "info", "debug", "error", "log_warning"}


@dataclass
class Mutant:
    module: str
    file: str
    function: str
    index: int  # position of the node in ast.walk order within the function
    variant: int
    line: int
    description: str


def _functions(tree: ast.Module, wanted: tuple[str, ...] | None):
    out = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out.append((node.name, node))
        elif isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    out.append((f"{node.name}.{sub.name}", sub))
    return [(name, fn) for name, fn in out if wanted is None or name in wanted]


def _skipped_ids(fn: ast.AST) -> set[int]:
    """Nodes not worth mutating: docstrings, f-strings, messages of raise / log / warnings calls,
    annotations, default values of parameters."""
    skip: set[int] = set()

    def mark(node):
        for sub in ast.walk(node):
            skip.add(id(sub))

    for node in ast.walk(fn):
        if isinstance(node, ast.JoinedStr):
            mark(node)
        elif isinstance(node, ast.Raise) and node.exc is not None:
            mark(node.exc)
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in SKIP_CALLS:
                mark(node)
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            mark(node)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if node.returns is not None:
                mark(node.returns)
            for arg in [*node.args.args, *node.args.kwonlyargs, *node.args.posonlyargs]:
                if arg.annotation is not None:
                    mark(arg.annotation)
        elif isinstance(node, ast.AnnAssign):
            mark(node.annotation)
    return skip


def _variants(node: ast.AST, parent: ast.AST | None) -> list[str]:
    """Descriptions of the mutations possible at ``node`` (index = variant number)."""
    out: list[str] = []
    if isinstance(node, ast.Compare):
        for k, op in enumerate(node.ops):
            for new in COMPARE_SWAPS.get(type(op), []):
                out.append(f"compare[{k}] {type(op).__name__} -> {new.__name__}")
    elif isinstance(node, ast.BinOp) and type(node.op) in BINOP_SWAPS:
        out.append(f"{type(node.op).__name__} -> {BINOP_SWAPS[type(node.op)].__name__}")
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Not)):
        out.append(f"drop unary {type(node.op).__name__}")
    elif isinstance(node, ast.BoolOp):
        out.append(f"{type(node.op).__name__} -> {'Or' if isinstance(node.op, ast.And) else 'And'}")
    elif isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool):
            out.append(f"{v} -> {not v}")
        elif isinstance(v, (int, float)):
            in_index = isinstance(parent, ast.Subscript) and parent.slice is node
            if in_index and v == 0:
                out.append("index 0 -> -1")
            elif isinstance(v, int):
                out.append(f"{v} -> {v + 1 if v not in (0, 1) else 1 - v}")
            else:
                out.append(f"{v!r} -> {v * 0.9 if v else 1.0!r}")
            if v and not in_index and not isinstance(parent, ast.UnaryOp):
                out.append(f"{v!r} -> {-v!r} (sign)")
        elif isinstance(v, str) and v in STRING_SWAPS:
            out.append(f"{v!r} -> {STRING_SWAPS[v]!r}")
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
        pass
    elif isinstance(node, ast.Call):
        positional = [a for a in node.args if not isinstance(a, ast.Starred)]
        if len(positional) >= 2 and len(positional) == len(node.args):
            out.append("swap call arguments 0 <-> 1")
        if isinstance(node.func, ast.Name) and node.func.id in NAME_SWAPS:
            out.append(f"{node.func.id} -> {NAME_SWAPS[node.func.id]}")
        if isinstance(node.func, ast.Attribute) and node.func.attr in ATTR_SWAPS:
            out.append(f".{node.func.attr} -> .{ATTR_SWAPS[node.func.attr]}")
    elif isinstance(node, ast.Return) and node.value is not None and not (
            isinstance(node.value, ast.Constant) and node.value.value is None):
        out.append("return None")
    if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.UnaryOp) and isinstance(node.slice.op, ast.USub) \
            and isinstance(node.slice.operand, ast.Constant) and node.slice.operand.value == 1:
        out.append("index -1 -> 0")
    return out


def _apply(node: ast.AST, parent: ast.AST | None, variant: int) -> None:
    desc = _variants(node, parent)[variant]
    if isinstance(node, ast.Compare):
        options = [(k, new) for k, op in enumerate(node.ops) for new in COMPARE_SWAPS.get(type(op), [])]
        k, new = options[variant]
        node.ops[k] = new()
    elif isinstance(node, ast.BinOp) and desc.startswith(type(node.op).__name__):
        node.op = BINOP_SWAPS[type(node.op)]()
    elif isinstance(node, ast.BoolOp):
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif isinstance(node, ast.Constant):
        v = node.value
        if desc.endswith("(sign)"):
            node.value = -v
        elif isinstance(v, bool):
            node.value = not v
        elif desc == "index 0 -> -1":
            node.value = -1
        elif isinstance(v, int):
            node.value = v + 1 if v not in (0, 1) else 1 - v
        elif isinstance(v, float):
            node.value = v * 0.9 if v else 1.0
        else:
            node.value = STRING_SWAPS[v]
    elif isinstance(node, ast.Call):
        if desc.startswith("swap"):
            node.args[0], node.args[1] = node.args[1], node.args[0]
        elif isinstance(node.func, ast.Name) and desc.startswith(node.func.id):
            node.func.id = NAME_SWAPS[node.func.id]
        else:
            node.func.attr = ATTR_SWAPS[node.func.attr]
    elif isinstance(node, ast.Return) and desc == "return None":
        node.value = ast.Constant(None)
    elif desc == "index -1 -> 0":
        node.slice = ast.Constant(0)
    elif isinstance(node, ast.UnaryOp) and desc.startswith("drop unary"):
        _replace_in_parent(parent, node, node.operand)
    else:
        raise AssertionError(desc)


def _replace_in_parent(parent: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for field, value in ast.iter_fields(parent):
        if value is old:
            setattr(parent, field, new)
            return
        if isinstance(value, list):
            for i, item in enumerate(value):
                if item is old:
                    value[i] = new
                    return
    raise AssertionError("node not found in its parent")


def _walk_with_parents(fn: ast.AST):
    parents: dict[int, ast.AST] = {}
    for node in ast.walk(fn):
        for child in ast.iter_child_nodes(node):
            parents[id(child)] = node
    for node in ast.walk(fn):
        yield node, parents.get(id(node))


def enumerate_mutants(module: str) -> list[Mutant]:
    rel, wanted, _ = TARGETS[module]
    tree = ast.parse((REPO / "src" / rel).read_text())
    out = []
    for name, fn in _functions(tree, wanted):
        skip = _skipped_ids(fn)
        for index, (node, parent) in enumerate(_walk_with_parents(fn)):
            if id(node) in skip:
                continue
            # a unary minus on a literal is mutated as the literal's sign, not twice
            if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
                variants = []
            else:
                variants = _variants(node, parent)
            for v, desc in enumerate(variants):
                out.append(Mutant(module, rel, name, index, v, getattr(node, "lineno", 0), desc))
    original = ast.unparse(tree)
    return [m for m in out if mutated_source(m) != original]  # e.g. swapping two equal arguments


def mutated_source(m: Mutant) -> str:
    tree = ast.parse((REPO / "src" / m.file).read_text())
    fn = dict(_functions(tree, None))[m.function]
    for index, (node, parent) in enumerate(_walk_with_parents(fn)):
        if index == m.index:
            _apply(node, parent, m.variant)
            break
    ast.fix_missing_locations(tree)
    return ast.unparse(tree)


# ---------------------------------------------------------------------------------------------- running
class Sandbox:
    """A temporary copy of src/ + the test files, with conf/ linked; pytest runs there with the copy
    first on sys.path (PYTHONPATH and pyproject's pythonpath), never the working tree's src/."""

    def __init__(self, with_reference: bool = False) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="gageo-mutants-"))
        shutil.copytree(REPO / "src", self.root / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        ignore = ("__pycache__",) if with_reference else ("__pycache__", "reference")
        shutil.copytree(REPO / "tests", self.root / "tests", ignore=shutil.ignore_patterns(*ignore))
        shutil.copy(REPO / "pyproject.toml", self.root / "pyproject.toml")
        if (REPO / "conf").is_dir() and not (self.root / "conf").exists():  # configs outside the package
            os.symlink(REPO / "conf", self.root / "conf")
        # without --with-reference the official reference data are absent: what the project's own tests
        # catch, not what the comparisons with the official code catch
        self.reference = os.environ.get("GAGEO_REFERENCE_DIR") if with_reference else str(self.root / "no-reference")
        self.originals: dict[str, str] = {}

    def write(self, rel: str, text: str) -> None:
        path = self.root / "src" / rel
        self.originals.setdefault(rel, path.read_text())
        path.write_text(text)

    def restore(self) -> None:
        for rel, text in self.originals.items():
            (self.root / "src" / rel).write_text(text)
        self.originals.clear()

    def run(self, tests: tuple[str, ...], timeout: float) -> tuple[str, float, str]:
        env = {**os.environ, "PYTHONPATH": str(self.root / "src"), "PYTHONDONTWRITEBYTECODE": "1",
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "GAGEO_REQUIRE_REFERENCE": "0"}
        env.pop("GAGEO_REFERENCE_DIR", None)
        if self.reference:
            env["GAGEO_REFERENCE_DIR"] = self.reference
        cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "--no-header", "-W", "ignore",
               *[t for t in tests if (self.root / t).is_file()]]
        start = time.time()
        proc = subprocess.Popen(cmd, cwd=self.root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True)
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            return "timeout", time.time() - start, ""
        status = "survived" if proc.returncode == 0 else "killed"
        if proc.returncode not in (0, 1):  # collection / import error: the mutant broke the module
            status = "killed"
        return status, time.time() - start, out[-600:]

    def close(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def check_sandbox(box: Sandbox) -> None:
    """The tests must import the copy: a deliberately broken copy must fail to import."""
    env = {**os.environ, "PYTHONPATH": str(box.root / "src"), "PYTHONDONTWRITEBYTECODE": "1"}
    code = "import gageo, sys; print(gageo.__file__)"
    where = subprocess.run([sys.executable, "-c", code], cwd=box.root, env=env, capture_output=True, text=True).stdout
    assert where.strip().startswith(str(box.root)), f"the sandbox imports {where!r}, not its copy"
    box.write("gageo/metrics/functional.py", "raise ImportError('deliberate mutant')\n")
    status, _, _ = box.run(("tests/test_metric_thresholds.py",), 300)
    box.restore()
    assert status == "killed", "a deliberately broken copy was not noticed: the tests do not import the copy"


def run_planted(box: Sandbox, timeout: float) -> int:
    failures = 0
    print(f"{'planted bug':50s} result   seconds  tests")
    for name, rel, old, new, tests in PLANTED:
        source = (REPO / "src" / rel).read_text()
        if source.count(old) != 1:
            print(f"{name:50s} ERROR: the original text is not found exactly once in {rel}")
            failures += 1
            continue
        base, _, _ = box.run(tests, timeout)
        if base != "survived":
            print(f"{name:50s} ERROR: {' '.join(tests)} do not pass unmutated ({base})")
            failures += 1
            continue
        box.write(rel, source.replace(old, new))
        status, seconds, out = box.run(tests, timeout)
        box.restore()
        caught = status == "killed"
        failures += not caught
        failed = [line.split(" - ")[0].removeprefix("FAILED ") for line in out.splitlines() if line.startswith("FAILED")]
        print(f"{name:50s} {'CAUGHT' if caught else status.upper():8s} {seconds:6.1f}  {' '.join(tests)}"
              + (f"\n{'':50s} by {failed[0]}" if failed else ""))
    return failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--modules", default=",".join(TARGETS), help=f"comma-separated subset of {list(TARGETS)}")
    parser.add_argument("--max-per-module", type=int, default=40, help="mutants sampled per module (seeded)")
    parser.add_argument("--caps", default="", help="per-module caps, e.g. criterion=45,lit_module=40")
    parser.add_argument("--seed", type=int, default=21)
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds per mutant")
    parser.add_argument("--planted", action="store_true", help="run the issue's planted bugs instead")
    parser.add_argument("--list", action="store_true", help="list the sampled mutants and exit")
    parser.add_argument("--with-reference", action="store_true",
                        help="let the tests see the official reference data (tests/reference or $GAGEO_REFERENCE_DIR)")
    parser.add_argument("--only", default="", help="comma-separated module:line:index:variant to run")
    args = parser.parse_args()

    if args.planted:
        box = Sandbox(args.with_reference)
        try:
            check_sandbox(box)
            failures = run_planted(box, args.timeout)
        finally:
            box.close()
        print(f"{len(PLANTED) - failures}/{len(PLANTED)} planted bugs caught")
        return int(failures > 0)

    caps = {k: int(v) for k, v in (item.split("=") for item in args.caps.split(",") if item)}
    plan: list[Mutant] = []
    for module in args.modules.split(","):
        mutants = enumerate_mutants(module)
        rng = random.Random(f"{args.seed}/{module}")  # a module's sample does not depend on the others
        cap = caps.get(module, args.max_per_module)
        chosen = sorted(rng.sample(range(len(mutants)), min(cap, len(mutants))))
        print(f"{module}: {len(mutants)} mutation sites, {len(chosen)} sampled", flush=True)
        plan += [mutants[i] for i in chosen]
    if args.only:
        keys = set(args.only.split(","))
        plan = [m for m in plan if f"{m.module}:{m.line}:{m.index}:{m.variant}" in keys]
    if args.list:
        for m in plan:
            print(f"{m.module}:{m.line}:{m.index}:{m.variant}  {m.file}:{m.line} {m.function}: {m.description}")
        return 0

    box = Sandbox(args.with_reference)
    results: dict[str, dict[str, list]] = {}
    try:
        check_sandbox(box)
        for module in dict.fromkeys(m.module for m in plan):  # baseline: the unmutated copy passes
            status, seconds, out = box.run(TARGETS[module][2], args.timeout)
            if status != "survived":
                print(f"baseline of {module} does not pass ({status}):\n{out}")
                return 2
            print(f"baseline {module}: tests pass in {seconds:.1f} s", flush=True)
        start = time.time()
        for n, m in enumerate(plan, 1):
            try:
                text = mutated_source(m)
            except Exception as err:  # noqa: BLE001 - an unparsable mutant counts as killed
                status, seconds = "killed", 0.0
                print(f"  cannot build {m}: {err}")
            else:
                box.write(m.file, text)
                status, seconds, _ = box.run(TARGETS[m.module][2], args.timeout)
                box.restore()
            results.setdefault(m.module, {"killed": [], "survived": [], "timeout": []})[status].append(m)
            print(f"[{n}/{len(plan)} {time.time() - start:6.0f}s] {status:8s} {m.file}:{m.line} "
                  f"{m.function}: {m.description} ({seconds:.1f}s)", flush=True)
    finally:
        box.close()

    print("\nmodule        killed survived timeout  score")
    total = {"killed": 0, "survived": 0, "timeout": 0}
    for module, res in results.items():
        counts = {k: len(v) for k, v in res.items()}
        for k in total:
            total[k] += counts[k]
        n = sum(counts.values())
        print(f"{module:12s} {counts['killed']:7d} {counts['survived']:8d} {counts['timeout']:7d}  "
              f"{100 * (counts['killed'] + counts['timeout']) / max(1, n):5.1f} %")
    n = sum(total.values())
    print(f"{'total':12s} {total['killed']:7d} {total['survived']:8d} {total['timeout']:7d}  "
          f"{100 * (total['killed'] + total['timeout']) / max(1, n):5.1f} %")
    survivors = [m for res in results.values() for m in res["survived"]]
    if survivors:
        print("\nsurvivors:")
        for m in survivors:
            print(f"  {m.module}:{m.line}:{m.index}:{m.variant}  src/{m.file}:{m.line} {m.function}: {m.description}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
