"""Selective activation checkpointing: which blocks of a backbone recompute their activations in the backward.

The flat setting ``activation_checkpointing`` (``model.net.settings.activation_checkpointing``) takes one of
these forms; :func:`normalize_checkpointing` checks it and returns its canonical, JSON-ready form, and
:func:`checkpoint_plan` turns it into the blocks of a backbone with ``num_pairs`` frame / global pair-layers:

* ``false`` / ``"none"`` / ``null`` / ``[]``: nothing is recomputed (canonical ``false``);
* ``true`` / ``"all"``: every decoder block, and the image encoder's blocks whenever the encoder trains (a
  frozen encoder runs without an autograd graph, so it has nothing to recompute; canonical ``true``);
* a list of pair-layer indices, e.g. ``[0, 1, 2]``: the frame and global blocks of those pair-layers (the
  indices ``supervision_layers`` uses; canonical: sorted, without repeats);
* ``{"every": k}`` (k >= 1): pair-layers 0, k, 2k, ... (``{"every": 2}`` recomputes half of them).

Every decoder block of one backbone keeps about the same activations (the token count and width are the
same at every depth), so the memory saved is proportional to the number of recomputed pair-layers and the
extra time to the forward cost of those blocks (``scripts/estimate_memory.py`` prints both sides). A
recomputed block keeps only its inputs; the recomputation uses non-reentrant ``torch.utils.checkpoint`` and
replays the same operations on the same inputs, so the gradients equal those without it (there is no dropout
or stochastic depth in GAGeo's blocks; ``tests/test_activation_checkpointing.py`` checks every form).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["CheckpointPlan", "checkpoint_plan", "normalize_checkpointing"]

_FORMS = ("true / 'all', false / 'none', a list of pair-layer indices such as [0, 1, 2], "
          "or {'every': k} with an integer k >= 1")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _refuse(value: Any, why: str) -> ValueError:
    return ValueError(f"activation_checkpointing: {why}; got {value!r} (accepted: {_FORMS})")


def normalize_checkpointing(value: Any) -> bool | list[int] | dict[str, int]:
    """The canonical form of an ``activation_checkpointing`` value (module docstring); a ``ValueError``
    naming the setting and the value for anything else. Mappings and sequences may be OmegaConf containers."""
    if value is None or isinstance(value, bool):
        return bool(value)
    if isinstance(value, str):
        word = value.strip().lower()
        if word in ("none", "false", "off"):
            return False
        if word in ("all", "true", "on"):
            return True
        raise _refuse(value, f"unknown word {value!r}")
    if isinstance(value, Mapping):
        keys = set(value)
        if keys != {"every"}:
            raise _refuse(dict(value), f"a mapping takes the one key 'every', not {sorted(map(str, keys))}")
        k = value["every"]
        if not _is_int(k) or k < 1:
            raise _refuse(dict(value), f"'every' must be an integer >= 1, not {k!r}")
        return {"every": int(k)}
    if isinstance(value, Sequence):
        items = list(value)
        bad = [x for x in items if not _is_int(x) or x < 0]
        if bad:
            raise _refuse(items, f"pair-layer indices must be integers >= 0, not {bad}")
        return sorted(set(int(x) for x in items)) or False
    raise _refuse(value, f"a {type(value).__name__} is none of the accepted forms")


@dataclass(frozen=True)
class CheckpointPlan:
    """Which blocks recompute: decoder pair-layers (``pairs``) and whether the encoder's blocks do."""

    pairs: frozenset[int]
    encoder: bool

    def __bool__(self) -> bool:
        return bool(self.pairs) or self.encoder


def checkpoint_plan(value: Any, num_pairs: int) -> CheckpointPlan:
    """The blocks that ``activation_checkpointing=value`` recomputes in a backbone of ``num_pairs``
    pair-layers; an index outside ``[0, num_pairs - 1]`` is refused, naming the setting and the range."""
    form = normalize_checkpointing(value)
    if form is True:
        return CheckpointPlan(frozenset(range(num_pairs)), encoder=True)
    if form is False:
        return CheckpointPlan(frozenset(), encoder=False)
    if isinstance(form, dict):
        return CheckpointPlan(frozenset(range(0, num_pairs, form["every"])), encoder=False)
    outside = [p for p in form if p >= num_pairs]
    if outside:
        raise ValueError(f"activation_checkpointing: pair-layers {outside} outside [0, {num_pairs - 1}] (the "
                         f"decoder has {num_pairs} frame / global pair-layers); got {form!r}")
    return CheckpointPlan(frozenset(form), encoder=False)
