"""``python -m gageo.export ckpt=CKPT format=onnx|torch_export [prompt=point] [out=FILE] [batch=1]``.

Loads any checkpoint ``predict.py`` takes (a gageo run folder or ``.ckpt``, a converted or official GAGeo
checkpoint), exports it for one prompt type at its own image size, then runs the exported file on random
inputs beside eager PyTorch and prints the largest difference of each output (ONNX through ONNX Runtime).
"""

from __future__ import annotations

import sys
import time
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


def main(argv: list[str] | None = None) -> int:
    import numpy as np
    import torch

    from gageo.export import OUTPUT_NAMES, ExportedGAGeo, export_onnx, export_torch, run_onnx
    from gageo.inference import PredictError, load_network
    from gageo.weights import WeightsError

    args = parse(list(sys.argv[1:] if argv is None else argv))
    try:
        loaded = load_network(args["ckpt"], allow_pickle=BOOLEANS[args["allow_pickle"].lower()])
    except (PredictError, WeightsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    suffix = ".onnx" if args["format"] == "onnx" else ".pt2"
    out = Path(args["out"] or f"gageo_{args['prompt']}_{loaded.image_size}{suffix}")
    batch = int(args["batch"])
    started = time.time()
    if args["format"] == "onnx":
        export_onnx(loaded.net, out, args["prompt"], batch=batch, opset=int(args["opset"]))
    else:
        export_torch(loaded.net, out, args["prompt"], batch=batch)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) in {time.time() - started:.1f} s: prompt "
          f"{args['prompt']}, image size {loaded.image_size}, batch {batch}")
    wrapper = ExportedGAGeo(loaded.net, args["prompt"])
    inputs = wrapper.example_inputs(batch, seed=1)
    with torch.no_grad():
        eager = dict(zip(OUTPUT_NAMES, (t.numpy() for t in wrapper(*inputs)), strict=True))
    if args["format"] == "onnx":
        exported = run_onnx(out, *inputs)
    else:
        with torch.no_grad():
            exported = dict(zip(OUTPUT_NAMES, (t.numpy() for t in torch.export.load(str(out)).module()(*inputs)),
                                strict=True))
    for name in OUTPUT_NAMES:
        print(f"  {name:16s} max |exported - eager| = {float(np.abs(exported[name] - eager[name]).max()):.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
