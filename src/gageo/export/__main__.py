"""``python -m gageo.export ckpt=CKPT format=onnx|torch_export [prompt=point] [out=FILE] [batch=1]``.

Loads any checkpoint ``predict.py`` takes (a gageo run folder or ``.ckpt``, a converted or official GAGeo
checkpoint), exports it for one prompt type at its own image size, then runs the exported file on random
inputs beside the inference pipeline's PyTorch forward and prints the largest difference of each output
(ONNX through ONNX Runtime; ``gageo.export.check``). A progress bar on stderr follows the three steps (load,
export, check). The file goes to ``out=`` when given, else into a run folder of its own,
``outputs/export/runs/<timestamp>/gageo_<prompt>_<size>.onnx`` (``.pt2``), made as the other commands make
theirs (``gageo.config.new_dir``: atomically, ``<timestamp>_1`` when another export took the name).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

USAGE = __doc__.splitlines()[0].strip("`. ")
KEYS = {"ckpt": None, "format": "onnx", "prompt": "point", "out": None, "batch": "1", "opset": "18",
        "allow_pickle": "false"}


PROMPTS = ("point", "box", "mask")
BOOLEANS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def _refuse(message: str) -> None:
    """A bad command line: the message and the usage on stderr, status 2 (as argparse does)."""
    print(f"error: {message}\nusage: {USAGE}", file=sys.stderr)
    raise SystemExit(2)


def _positive_int(args: dict[str, str], key: str) -> None:
    try:
        ok = int(args[key]) >= 1
    except ValueError:
        ok = False
    if not ok:
        _refuse(f"{key}={args[key]!r}: expected a whole number >= 1")


def parse(argv: list[str]) -> dict[str, str]:
    """The ``key=value`` arguments, every one checked before the (slow) checkpoint load: a bad value ends
    with one line naming the key, what it got and what it accepts, and the usage."""
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        raise SystemExit(0)
    args = dict(KEYS)
    seen: set[str] = set()
    for token in argv:
        key, sep, value = token.partition("=")
        if not sep or key not in KEYS:
            _refuse(f"expected key=value with key in {sorted(KEYS)}, got {token!r}")
        if key in seen:
            _refuse(f"{key}= is given twice ({token!r}); give each key once")
        seen.add(key)
        args[key] = value
    if not args["ckpt"]:
        _refuse("ckpt=... is required")
    if not Path(args["ckpt"]).expanduser().exists():
        _refuse(f"ckpt={args['ckpt']!r}: no such file or folder")
    if args["format"] not in ("onnx", "torch_export"):
        _refuse(f"format must be onnx or torch_export, got {args['format']!r}")
    if args["prompt"] not in PROMPTS:
        _refuse(f"prompt must be one of {', '.join(PROMPTS)}, got {args['prompt']!r}")
    _positive_int(args, "batch")
    _positive_int(args, "opset")
    if args["allow_pickle"].lower() not in BOOLEANS:
        _refuse(f"allow_pickle must be true or false, got {args['allow_pickle']!r}")
    if args["out"] is not None:
        out = Path(args["out"]).expanduser()
        if not args["out"] or out.is_dir() or not out.parent.is_dir():
            _refuse(f"out={args['out']!r}: expected a file path in an existing folder")
    return args


STEPS = ("load", "export", "check")


def output_path(args: dict[str, str], image_size: int) -> Path:
    """``out=`` when given, else ``gageo_<prompt>_<size><suffix>`` in a new ``outputs/export/runs/<timestamp>``."""
    if args["out"]:
        return Path(args["out"]).expanduser()
    from gageo.config import new_dir

    run = Path(new_dir(f"outputs/export/runs/{datetime.now().strftime('%Y-%m-%d_%H-%M-%S')}"))
    suffix = ".onnx" if args["format"] == "onnx" else ".pt2"
    return run / f"gageo_{args['prompt']}_{image_size}{suffix}"


@contextmanager
def step_progress(steps: tuple[str, ...] = STEPS) -> Iterator[Callable[[str], None]]:
    """A rich progress bar over ``steps`` on stderr; the context gives ``start(step)``, which counts the steps
    before it as done. The bar ends full when the block does, where it got to when the block fails."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(TextColumn("[bold]export[/] {task.description:6s}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), console=Console(stderr=True), redirect_stdout=False, redirect_stderr=False)
    task = bar.add_task(steps[0], total=len(steps))

    def start(step: str) -> None:
        bar.update(task, completed=steps.index(step), description=step)

    with bar:
        yield start
        bar.update(task, completed=len(steps), description="done")


def main(argv: list[str] | None = None) -> int:
    from gageo.export import export_onnx, export_torch
    from gageo.export.check import export_differences
    from gageo.inference import PredictError, load_network
    from gageo.weights import WeightsError

    args = parse(list(sys.argv[1:] if argv is None else argv))
    batch = int(args["batch"])
    try:
        with step_progress() as start:
            start("load")
            loaded = load_network(args["ckpt"], allow_pickle=BOOLEANS[args["allow_pickle"].lower()])
            start("export")
            out = output_path(args, loaded.image_size)
            started = time.time()
            if args["format"] == "onnx":
                export_onnx(loaded.net, out, args["prompt"], batch=batch, opset=int(args["opset"]))
            else:
                export_torch(loaded.net, out, args["prompt"], batch=batch)
            seconds = time.time() - started
            start("check")
            deltas = export_differences(loaded.net, out, args["format"], args["prompt"], batch)
    except (PredictError, WeightsError) as err:  # a checkpoint that cannot be used: the message, status 2
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) in {seconds:.1f} s: prompt "
          f"{args['prompt']}, image size {loaded.image_size}, batch {batch}")
    for name, value in deltas.items():
        print(f"  {name:16s} max |exported - eager| = {value:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
