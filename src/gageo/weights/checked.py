"""The checked load: map a file's keys onto a network's, check everything, only then copy.

``load_mapped_state_dict`` is the one place where weights enter a network. It maps the keys of a state dict
onto the network's parameter / buffer names (a ``KeyMap``), checks the result **before** touching the model
and refuses the load unless every missing, unexpected or shape-mismatched key is on an explicit allow-list
(``KeyRule``s: the ``dropped`` / ``may_be_absent`` tables of each source in ``gageo.weights.sources``, plus
whatever the caller adds with ``extra_allow_*``). Dtypes are cast to the network's (noted). Each load
returns a ``LoadReport`` and logs its summary; a failed strict load raises ``WeightsError`` holding it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from gageo.weights.errors import WeightsError

__all__ = ["KeyMap", "KeyRule", "LoadReport", "load_mapped_state_dict", "map_keys"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeyRule:
    """An allow-list entry: keys that fully match ``pattern`` (a regex) are tolerated, for ``reason``."""

    pattern: str
    reason: str

    def matches(self, key: str) -> bool:
        return re.fullmatch(self.pattern, key) is not None


def _rules(items: Iterable[KeyRule | str] | None, default_reason: str) -> tuple[KeyRule, ...]:
    """Accept KeyRules or bare regex strings (given by a caller, so the reason says so)."""
    out = []
    for item in items or ():
        out.append(item if isinstance(item, KeyRule) else KeyRule(str(item), default_reason))
    return tuple(out)


def _first_rule(key: str, rules: Sequence[KeyRule]) -> KeyRule | None:
    for rule in rules:
        if rule.matches(key):
            return rule
    return None


@dataclass
class LoadReport:
    """What one load did. ``ok`` is False when any key is missing / unexpected / mismatched without
    being allow-listed; such a load raises ``WeightsError`` (unless ``strict=False``) before the model
    is modified.

    * ``loaded``: model keys that received a tensor;
    * ``missing``: model keys in the load's scope that the file does not provide;
    * ``unexpected``: file keys (after the key map) with no place in the model;
    * ``mismatched``: ``(model key, file shape, model shape)``;
    * ``allowed_missing`` / ``dropped``: the tolerated ones, as ``(key, reason)``;
    * ``notes``: conversions applied (prefix strip, renames, dtype casts, alias checks).
    """

    source: str
    kind: str
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    allowed_missing: list[tuple[str, str]] = field(default_factory=list)
    dropped: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self, max_keys: int = 20) -> str:
        def listing(title: str, keys: Sequence[Any]) -> list[str]:
            if not keys:
                return []
            rows = [f"  {title} ({len(keys)}):"]
            rows += [f"    {k}" for k in keys[:max_keys]]
            if len(keys) > max_keys:
                rows.append(f"    ... and {len(keys) - max_keys} more")
            return rows

        def grouped(title: str, pairs: Sequence[tuple[str, str]]) -> list[str]:
            if not pairs:
                return []
            counts: dict[str, int] = {}
            for _, reason in pairs:
                counts[reason] = counts.get(reason, 0) + 1
            return [f"  {title} ({len(pairs)}):"] + [f"    {n} x {r}" for r, n in counts.items()]

        status = "OK" if self.ok else "FAILED"
        lines = [f"[{self.kind}] {self.source}: {status}, {len(self.loaded)} tensors loaded"]
        lines += listing("missing (not allow-listed)", self.missing)
        lines += listing("unexpected (not allow-listed)", self.unexpected)
        lines += listing(
            "shape mismatch (key: file vs model)",
            [f"{k}: {tuple(a)} vs {tuple(b)}" for k, a, b in self.mismatched],
        )
        lines += grouped("allowed missing", self.allowed_missing)
        lines += grouped("dropped on purpose", self.dropped)
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def raise_if_failed(self) -> None:
        if not self.ok:
            raise WeightsError(
                self.summary()
                + "\n(extend the allow-list with extra_allow_missing= / extra_allow_unexpected= only if "
                "these keys are meant to stay unloaded)"
            )


# A key map is an ordered sequence of (source, destination). A source ending in "." (or the empty string,
# which matches every key) is a prefix (the rest of the key is kept); any other source is an exact key. The
# first matching entry wins; a destination of None drops the key on purpose (it must then also match a
# DROPPED rule to be reported as dropped).
KeyMap = Sequence[tuple[str, str | None]]


def map_keys(keys: Iterable[str], key_map: KeyMap) -> tuple[dict[str, str], list[str]]:
    """Apply ``key_map``: returns ``{source key: model key}`` and the source keys no entry matched."""
    mapped: dict[str, str] = {}
    unmatched: list[str] = []
    for key in keys:
        for src, dst in key_map:
            is_prefix = src == "" or src.endswith(".")
            if (is_prefix and key.startswith(src)) or key == src:
                if dst is not None:
                    mapped[key] = dst + key[len(src) :] if is_prefix else dst
                else:
                    unmatched.append(key)
                break
        else:
            unmatched.append(key)
    return mapped, unmatched


def load_mapped_state_dict(
    model: nn.Module,
    state: Mapping[str, Tensor],
    *,
    key_map: KeyMap | None,
    scope: Sequence[str] | None,
    dropped: Sequence[KeyRule] = (),
    may_be_absent: Sequence[KeyRule] = (),
    extra_allow_missing: Iterable[KeyRule | str] | None = None,
    extra_allow_unexpected: Iterable[KeyRule | str] | None = None,
    strict: bool = True,
    dry_run: bool = False,
    source: str = "<state dict>",
    kind: str = "weights",
    notes: Sequence[str] = (),
) -> LoadReport:
    """Map ``state`` onto ``model``'s state dict, check it, then copy the tensors in.

    ``key_map``: see ``KeyMap`` (None = identity). ``scope``: regexes of the model keys this file is meant
    to cover (None = every key); those not provided are *missing*. ``dropped``: file keys tolerated without
    a destination; ``may_be_absent``: model keys in scope that the file may lack. Shapes must match
    exactly; dtypes are cast to the model's (e.g. bf16 -> fp32, noted in the report). With ``strict`` a
    failed check raises ``WeightsError`` and leaves the model untouched; ``dry_run`` only checks (works on
    a meta-device model).
    """
    dropped_rules = tuple(dropped) + _rules(extra_allow_unexpected, "allowed by the caller")
    absent_rules = tuple(may_be_absent) + _rules(extra_allow_missing, "allowed by the caller")
    report = LoadReport(source=str(source), kind=kind, notes=list(notes))
    target = model.state_dict(keep_vars=True)

    if key_map is None:
        mapped, unmatched = {k: k for k in state}, []
    else:
        mapped, unmatched = map_keys(state.keys(), key_map)
    for key in unmatched:
        rule = _first_rule(key, dropped_rules)
        if rule is None:
            report.unexpected.append(key)
        else:
            report.dropped.append((key, rule.reason))

    to_copy: dict[str, Tensor] = {}
    casts: dict[tuple[torch.dtype, torch.dtype], int] = {}
    for src_key, dst_key in mapped.items():
        value = state[src_key]
        if dst_key not in target:
            rule = _first_rule(src_key, dropped_rules)
            if rule is None:
                report.unexpected.append(src_key if src_key == dst_key else f"{src_key} -> {dst_key}")
            else:
                report.dropped.append((src_key, rule.reason))
            continue
        have = target[dst_key]
        if tuple(value.shape) != tuple(have.shape):
            report.mismatched.append((dst_key, tuple(value.shape), tuple(have.shape)))
            continue
        if value.dtype != have.dtype:
            if value.is_floating_point() != have.is_floating_point():
                report.mismatched.append((dst_key, tuple(value.shape), tuple(have.shape)))
                report.notes.append(f"{dst_key}: dtype {value.dtype} cannot go into {have.dtype}")
                continue
            casts[(value.dtype, have.dtype)] = casts.get((value.dtype, have.dtype), 0) + 1
        if dst_key in to_copy:
            raise WeightsError(f"{source}: two file keys map onto {dst_key} (check the key map)")
        to_copy[dst_key] = value

    scope_rules = None if scope is None else [re.compile(p) for p in scope]
    for key in target:
        if key in to_copy:
            continue
        if scope_rules is not None and not any(r.fullmatch(key) for r in scope_rules):
            continue
        if any(m[0] == key for m in report.mismatched):
            continue
        rule = _first_rule(key, absent_rules)
        if rule is None:
            report.missing.append(key)
        else:
            report.allowed_missing.append((key, rule.reason))

    for (src_dtype, dst_dtype), n in casts.items():
        report.notes.append(f"cast {n} tensors {src_dtype} -> {dst_dtype}")
    report.loaded = sorted(to_copy)

    if strict:
        report.raise_if_failed()
    if not dry_run:
        with torch.no_grad():
            for key, value in to_copy.items():
                dest = target[key]
                if dest.is_meta:
                    raise WeightsError(f"{kind}: {key} is on the meta device; use dry_run=True to check only")
                dest.copy_(value.to(dtype=dest.dtype))
    log.info("%s", report.summary())
    return report
