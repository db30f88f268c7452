"""``precision=auto``: pick the fastest inference path whose outputs stay within stated bounds on this machine.

The accuracy bounds of a runtime against eager fp32 are stated here once (``BOX_L1_PX_MAX`` ...
``RSS_MAX_RATIO``, with :func:`differences` that measures them); ``benchmarks/bench_runtimes.py`` imports
them. The candidates are the paths the one inference path (``gageo.inference.pipeline.InferencePipeline``)
can run end to end: ``fp32`` and ``bf16`` (``gageo.utils.precision``), bf16 only where it is native (a CPU
with AVX512-BF16 or AMX in ``/proc/cpuinfo``, or a CUDA device that supports it; emulated bf16 is slower
than fp32). The other runtimes of the benchmark are left out, each with its reason in ``LEFT_OUT``.
Calibration runs every candidate through ``InferencePipeline.forward`` on fixed seeded inputs (random query /
reference images and a point prompt at the run's image size, batch 1), the candidates taking turns call by
call so that load from other jobs falls on each alike; it compares each candidate's outputs with fp32's and
keeps the fastest within the bounds, where a candidate less than ``NEAR_TIE`` slower than the fastest and
simpler (earlier in ``CANDIDATES``) wins. :func:`pick` is that decision alone, on given timings and
differences. The choice is cached in a JSON file (default ``$XDG_CACHE_HOME/gageo/runtime_choice.json``, the
user cache the image-check store also falls back to) under a key of the CPU model and flags, the torch
version, the device, the network's settings and a weight fingerprint, the image size, the thread count and
the bounds, so a later run with the same key reads it instead of calibrating again (``recalibrate`` forces
it). Nothing here touches Hydra or module-level state; the network's weights are left as they came (fp32).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

log = logging.getLogger(__name__)

# ---- the bounds a runtime must stay within to be picked (differences from eager fp32, same inputs, batch 1).
# They are about what a user sees, not about bit-exactness: a box or a camera position that moves by less
# than a pixel at the network's input size, and a mask that agrees with fp32's on all but a thin rim, give
# the same answer on a map; a rotation within half a degree is below the pose labels' own accuracy.
BOX_L1_PX_MAX = 2.0  # the 4 coordinates together (cx, cy, w, h): half a pixel each
MASK_IOU_MIN = 0.95  # random weights leave many logits near 0, so a few boundary pixels flip even in bf16
POSITION_PX_MAX = 1.0
ROTATION_DEG_MAX = 0.5
# and it must not need much more memory than eager fp32 (a 2-core laptop-class machine has a few GB); the
# benchmark checks it per process; calibration does not (both candidates here hold at most fp32's weights)
RSS_MAX_RATIO = 2.0
BOUNDS = (f"box <= {BOX_L1_PX_MAX:g} px L1, mask IoU >= {MASK_IOU_MIN:g}, position <= {POSITION_PX_MAX:g} px, "
          f"rotation <= {ROTATION_DEG_MAX:g} deg, peak RSS <= {RSS_MAX_RATIO:g}x eager fp32")

# a candidate this much slower than the fastest (relative) still wins when it is simpler: timings on a
# shared machine move by a few percent between calls, and a simpler path has fewer ways to go wrong
NEAR_TIE = 0.05
# what ``precision`` accepts in predict and the Predictor
PRECISION_CHOICES = ("fp32", "bf16", "auto")
# the candidates of ``auto``, simplest first (the tie rule's order); fp32 is the reference and always one
CANDIDATES = ("fp32", "bf16")
# the benchmark's other runtimes, and why the inference path cannot use them (yet)
LEFT_OUT = {
    "compile": "torch.compile is not wired into the inference path: it calls net.encode and net(NetInputs) "
               "with cached encoder features at varying batch sizes, each shape a new compile (10-20 s for "
               "tiny / small in bench_runtimes.py), paid again in every process",
    "onnxruntime": "the ONNX export (gageo.export.ExportedGAGeo) takes images and a prompt only: no cached "
                   "encoder features, no mask prompt per call, so the pipeline cannot run it end to end",
    "int8_dynamic": "out of the bounds in bench_runtimes.py (rotation 0.51 deg at tiny, peak RSS 2.05x at small)",
}
CACHE_FORMAT = 1
CACHE_FILE_NAME = "runtime_choice.json"
REFERENCE_SEED = 0
REFERENCE_PROMPT = "point"


def check_precision_choice(precision: str) -> str:
    """``precision`` if it is one of ``PRECISION_CHOICES``, else a ``ValueError`` naming the key and them."""
    if precision not in PRECISION_CHOICES:
        raise ValueError(f"precision={precision!r} is not one of {', '.join(PRECISION_CHOICES)}")
    return precision


# ---------------------------------------------------------------------------------------------- bounds
def differences(out: Mapping[str, Any], ref: Mapping[str, Any], image_size: int) -> dict[str, float]:
    """The largest differences of ``out`` from ``ref`` (arrays or tensors ``pred_boxes`` [B,Q,4] normalised,
    ``mask_logits``, ``position`` [B,2] normalised, ``rotation_matrix`` [B,3,3]): ``box_l1_px`` (sum over the
    4 box coordinates of |delta|, in pixels of the input, worst object query), ``mask_iou`` (IoU of the
    thresholded masks), ``position_px`` (camera position distance, pixels) and ``rotation_deg`` (geodesic
    angle between the rotation matrices)."""

    def arr(value: Any) -> np.ndarray:
        if isinstance(value, torch.Tensor):
            value = value.detach().float().cpu().numpy()
        return np.asarray(value, dtype=np.float32)

    o = {k: arr(out[k]) for k in ("pred_boxes", "mask_logits", "position", "rotation_matrix")}
    r = {k: arr(ref[k]) for k in o}
    box = float((np.abs(o["pred_boxes"] - r["pred_boxes"]).sum(-1) * image_size).max())
    a, b = o["mask_logits"] > 0, r["mask_logits"] > 0
    union = float(np.logical_or(a, b).sum())
    iou = float(np.logical_and(a, b).sum()) / union if union else 1.0
    pos = float((np.linalg.norm(o["position"] - r["position"], axis=-1) * image_size).max())
    # geodesic angle from the chord: |R1 - R2|_F = 2 sqrt(2) sin(theta / 2), stable near 0 (arccos of the
    # trace is not: float32 round-off alone reads as ~0.05 deg there)
    chord = np.linalg.norm((o["rotation_matrix"].astype(np.float64) - r["rotation_matrix"]).reshape(-1, 9), axis=-1)
    rot = float(np.degrees(2 * np.arcsin(np.clip(chord / (2 * np.sqrt(2)), 0.0, 1.0))).max())
    return {"box_l1_px": box, "mask_iou": iou, "position_px": pos, "rotation_deg": rot}


def out_of_bounds(diff: Mapping[str, float]) -> list[str]:
    """The accuracy bounds ``diff`` (from :func:`differences`) breaks, each as 'name value vs bound'."""
    broken = []
    if not diff["box_l1_px"] <= BOX_L1_PX_MAX:
        broken.append(f"box {diff['box_l1_px']:.3g} px > {BOX_L1_PX_MAX:g}")
    if not diff["mask_iou"] >= MASK_IOU_MIN:
        broken.append(f"mask IoU {diff['mask_iou']:.3g} < {MASK_IOU_MIN:g}")
    if not diff["position_px"] <= POSITION_PX_MAX:
        broken.append(f"position {diff['position_px']:.3g} px > {POSITION_PX_MAX:g}")
    if not diff["rotation_deg"] <= ROTATION_DEG_MAX:
        broken.append(f"rotation {diff['rotation_deg']:.3g} deg > {ROTATION_DEG_MAX:g}")
    return broken


def within_bounds(diff: Mapping[str, float]) -> bool:
    return not out_of_bounds(diff)


# ---------------------------------------------------------------------------------------------- the decision
@dataclass(frozen=True)
class Trial:
    """One candidate's calibration: median seconds per call, largest differences from fp32, or the error."""

    runtime: str
    seconds: float | None
    differences: dict[str, float] | None
    error: str | None = None


def pick(trials: Sequence[Trial], order: Sequence[str] = CANDIDATES, near_tie: float = NEAR_TIE
         ) -> tuple[str, dict[str, str]]:
    """(the chosen runtime, why each other one was not chosen): the fastest trial within the bounds, or the
    first of ``order`` (simplest first) that is at most ``near_tie`` (relative) slower than it. A trial with
    an error or outside the bounds is never chosen."""
    rank = {name: i for i, name in enumerate(order)}
    reasons: dict[str, str] = {}
    good: list[Trial] = []
    for t in trials:
        if t.error is not None or t.seconds is None or t.differences is None:
            reasons[t.runtime] = f"failed: {t.error or 'no measurement'}"
        elif broken := out_of_bounds(t.differences):
            reasons[t.runtime] = "out of bounds: " + ", ".join(broken)
        else:
            good.append(t)
    if not good:
        raise ValueError("precision=auto: no candidate ran within the bounds (" + "; ".join(
            f"{k}: {v}" for k, v in reasons.items()) + ")")
    fastest = min(good, key=lambda t: t.seconds)  # type: ignore[arg-type, return-value]
    close = [t for t in good if t.seconds <= fastest.seconds * (1 + near_tie)]  # type: ignore[operator]
    chosen = min(close, key=lambda t: (rank.get(t.runtime, len(rank)), t.seconds))
    for t in good:
        if t is chosen:
            continue
        if t in close:
            reasons[t.runtime] = (f"within {near_tie:.0%} of the fastest; {chosen.runtime} is simpler"
                                  if rank.get(chosen.runtime, 0) < rank.get(t.runtime, 0) else "slower")
        else:
            reasons[t.runtime] = f"slower ({t.seconds * 1e3:.1f} ms vs {chosen.seconds * 1e3:.1f} ms)"  # type: ignore[operator]
    return chosen.runtime, reasons


# ---------------------------------------------------------------------------------------------- the machine
def cpu_flags(path: str | Path = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (empty where there is no ``/proc/cpuinfo``)."""
    try:
        text = Path(path).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_model(path: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's processor string."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 runs natively on ``device``: a CUDA device that supports it, or a CPU listing one of
    ``NATIVE_BF16_FLAGS`` (where no flags can be read, torch's own CPU check)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    flags = cpu_flags()
    if not flags:
        from gageo.utils.precision import cpu_supports_bf16

        return cpu_supports_bf16()
    return any(f in flags for f in NATIVE_BF16_FLAGS)


def available_candidates(device: torch.device) -> tuple[list[str], dict[str, str]]:
    """(the candidates of ``auto`` on ``device``, simplest first; {left-out runtime: why})."""
    left_out = dict(LEFT_OUT)
    names = ["fp32"]
    if native_bf16(device):
        names.append("bf16")
    else:
        left_out["bf16"] = ("no native bf16 on this " + ("GPU" if device.type == "cuda" else
                            f"CPU (none of {', '.join(NATIVE_BF16_FLAGS)} in /proc/cpuinfo)")
                            + ": emulated, slower than fp32")
    return names, left_out


# ---------------------------------------------------------------------------------------------- calibration
def reference_inputs(image_size: int, seed: int = REFERENCE_SEED) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fixed inputs of the calibration: seeded random query and reference images [1,3,S,S] in [0, 1] and a
    point prompt (model pixels) in the query's central half."""
    gen = torch.Generator().manual_seed(seed)
    query = torch.rand(1, 3, image_size, image_size, generator=gen)
    reference = torch.rand(1, 3, image_size, image_size, generator=gen)
    point = (0.25 + 0.5 * torch.rand(1, 2, generator=gen)) * image_size
    return query, reference, point


class _PrecisionWeights:
    """Both weight sets of a network, swapped by pointer: the fp32 weights as they came, and the bf16 copies
    ``cast_for_inference`` makes of the matmul layers (so fp32 and bf16 can take turns without a copy of the
    network; ``restore`` puts the fp32 ones back)."""

    def __init__(self, net: nn.Module, names: Sequence[str]) -> None:
        from gageo.utils.precision import cast_for_inference

        self.fp32 = {m: m.weight.data for m in net.modules() if isinstance(getattr(m, "weight", None), torch.Tensor)}
        self.bf16: dict[nn.Module, torch.Tensor] = {}
        if "bf16" in names:
            cast_for_inference(net, "bf16")
            self.bf16 = {m: m.weight.data for m, w in self.fp32.items() if m.weight.data.dtype != w.dtype}
            self.restore()

    def use(self, precision: str) -> None:
        for m, w in (self.bf16 if precision == "bf16" else {m: self.fp32[m] for m in self.bf16}).items():
            m.weight.data = w

    def restore(self) -> None:
        self.use("fp32")


def calibrate(net: nn.Module, image_size: int, device: torch.device, names: Sequence[str] = CANDIDATES,
              repeats: int = 3) -> list[Trial]:
    """Run every candidate of ``names`` through the inference path on :func:`reference_inputs`: one warm-up
    call each, then ``repeats`` rounds of one timed call each in turn; each trial's median seconds and its
    largest differences from fp32's outputs. The network's weights are fp32 again afterwards."""
    from gageo.inference.pipeline import InferencePipeline

    names = list(dict.fromkeys(["fp32", *names]))
    query, reference, point = reference_inputs(image_size)
    weights = _PrecisionWeights(net, names)
    pipelines = {n: InferencePipeline(net, image_size, device, n, cache_size=None) for n in names}
    outputs: dict[str, Any] = {}
    errors: dict[str, str] = {}
    times: dict[str, list[float]] = {n: [] for n in names}

    def call(name: str) -> Any:
        weights.use(name)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        out = pipelines[name].forward(query, reference, REFERENCE_PROMPT, point)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return out, time.perf_counter() - t0

    try:
        for name in names:
            try:
                outputs[name] = call(name)[0]
            except Exception as err:  # noqa: BLE001 - a candidate that cannot run is reported, not fatal
                if name == "fp32":
                    raise
                errors[name] = f"{type(err).__name__}: {err}"
        for _ in range(max(1, int(repeats))):
            for name in names:
                if name not in errors:
                    times[name].append(call(name)[1])
    finally:
        weights.restore()
    trials = []
    for name in names:
        if name in errors:
            trials.append(Trial(name, None, None, errors[name]))
        else:
            trials.append(Trial(name, statistics.median(times[name]),
                                differences(outputs[name], outputs["fp32"], image_size)))
    return trials


# ---------------------------------------------------------------------------------------------- the cache
def default_cache_file() -> Path:
    """``$XDG_CACHE_HOME/gageo/runtime_choice.json`` (``~/.cache/gageo/...``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gageo" / CACHE_FILE_NAME


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def weights_fingerprint(net: nn.Module, values: int = 64) -> str:
    """A cheap fingerprint of the weights (names, shapes, dtypes and the first ``values`` entries of each):
    another checkpoint of the same settings may sit differently close to fp32 in bf16."""
    h = hashlib.sha256()
    for name, p in net.state_dict().items():
        h.update(f"{name}{tuple(p.shape)}{p.dtype}".encode())
        if p.is_floating_point() and p.numel():
            h.update(p.detach().reshape(-1)[:values].float().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_key(net: nn.Module, image_size: int, device: torch.device, names: Sequence[str]) -> dict[str, Any]:
    """What a calibration is valid for (see the module docstring)."""
    settings = getattr(net, "settings", None)
    flags = sorted(cpu_flags())
    return {
        "format": CACHE_FORMAT,
        "cpu": cpu_model(), "cpu_flags": _digest(flags),
        "device": str(device) + (f" {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""),
        "torch": torch.__version__,
        "net_settings": _digest(settings if isinstance(settings, Mapping) else repr(net)),
        "weights": weights_fingerprint(net),
        "image_size": int(image_size),
        "threads": torch.get_num_threads(),
        "bounds": BOUNDS, "near_tie": NEAR_TIE, "candidates": list(names),
    }


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as err:
        log.warning("runtime choice cache %s unreadable (%s); calibrating again", path, err)
        return {}
    return data if isinstance(data, dict) else {}


def _write_cache(path: Path, key_id: str, entry: dict[str, Any]) -> None:
    """Merge ``entry`` into the file at ``path`` atomically (a temporary file, then ``os.replace``)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = _read_cache(path)
        data[key_id] = entry
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".runtime_choice_", suffix=".json")
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1)
        os.replace(tmp, path)
    except OSError as err:  # a read-only home still runs; it only calibrates again next time
        log.warning("runtime choice not cached in %s: %s", path, err)


# ---------------------------------------------------------------------------------------------- the choice
@dataclass
class RuntimeChoice:
    """What ``precision=auto`` picked and why: the chosen ``runtime`` (a precision), every trial, the
    reasons the others were not chosen (``rejected``; ``left_out``: not candidates here), whether it was
    calibrated in this process (``calibrated``; else read from ``cache_file``) and how long that took."""

    runtime: str
    trials: list[Trial]
    rejected: dict[str, str]
    left_out: dict[str, str]
    calibrated: bool
    calibration_s: float
    cache_file: str | None
    key: dict[str, Any] = field(default_factory=dict)

    def trial(self, name: str) -> Trial:
        return next(t for t in self.trials if t.runtime == name)

    def summary(self) -> str:
        """One line: the choice, its time against fp32, its largest differences, how it was decided."""
        chosen, ref = self.trial(self.runtime), self.trial("fp32")
        d = chosen.differences or {}
        how = (f"calibrated in {self.calibration_s:.1f} s" if self.calibrated
               else f"cached calibration ({self.cache_file})")
        others = "; ".join(f"{k}: {v}" for k, v in self.rejected.items())
        return (f"precision=auto picked {self.runtime}: {chosen.seconds * 1e3:.1f} ms vs fp32 "  # type: ignore[operator]
                f"{ref.seconds * 1e3:.1f} ms ({ref.seconds / chosen.seconds:.2f}x) per call at "  # type: ignore[operator]
                f"{self.key.get('image_size')} px, largest differences from fp32: box {d.get('box_l1_px', 0):.3g} "
                f"px L1, mask IoU {d.get('mask_iou', 1):.4g}, position {d.get('position_px', 0):.3g} px, rotation "
                f"{d.get('rotation_deg', 0):.3g} deg (bounds: {BOUNDS}); {how}"
                + (f"; not picked: {others}" if others else "")
                + f"; not candidates: {', '.join(self.left_out)}")

    def to_json(self) -> dict[str, Any]:
        return {"precision": self.runtime, "summary": self.summary(), "trials": [asdict(t) for t in self.trials],
                "rejected": self.rejected, "left_out": self.left_out, "calibrated": self.calibrated,
                "calibration_s": self.calibration_s, "cache_file": self.cache_file, "bounds": BOUNDS,
                "key": self.key}


def choose_runtime(net: nn.Module, image_size: int, device: str | torch.device, *,
                   cache_file: str | Path | None = None, recalibrate: bool = False, repeats: int = 3,
                   use_cache: bool = True) -> RuntimeChoice:
    """The ``precision=auto`` choice for ``net`` (eval mode, fp32 weights, on ``device``) at ``image_size``:
    read from the cache when its key matches (unless ``recalibrate``), else calibrated and stored.
    ``cache_file``: default :func:`default_cache_file`; ``use_cache=False`` neither reads nor writes it."""
    device = torch.device(device)
    names, left_out = available_candidates(device)
    key = cache_key(net, image_size, device, names)
    key_id = _digest(key)
    path = Path(cache_file).expanduser() if cache_file is not None else default_cache_file()
    if use_cache and not recalibrate:
        entry = _read_cache(path).get(key_id)
        if isinstance(entry, dict) and entry.get("key") == key:
            try:
                trials = [Trial(**t) for t in entry["trials"]]
                runtime, rejected = pick(trials, names)
            except (KeyError, TypeError, ValueError) as err:
                log.warning("runtime choice cache %s: entry %s unusable (%s); calibrating again", path, key_id, err)
            else:
                choice = RuntimeChoice(runtime, trials, rejected, left_out, False, float(entry.get(
                    "calibration_s", 0.0)), str(path), key)
                log.info(choice.summary())
                return choice
    t0 = time.perf_counter()
    trials = calibrate(net, image_size, device, names, repeats)
    runtime, rejected = pick(trials, names)
    choice = RuntimeChoice(runtime, trials, rejected, left_out, True, time.perf_counter() - t0,
                           str(path) if use_cache else None, key)
    if use_cache:
        _write_cache(path, key_id, {"key": key, "trials": [asdict(t) for t in trials],
                                    "calibration_s": choice.calibration_s, "precision": runtime,
                                    "written": time.strftime("%Y-%m-%d %H:%M:%S")})
    log.info(choice.summary())
    return choice
