"""Record problems and the errors that carry them: the vocabulary every reader's set-up checks share.

A ``RecordProblem`` names the annotation file, the record index, the field, a short reason (the category
counted in skip summaries) and a message; ``DataValidationError`` lists them when a reader refuses its
file. ``ON_BAD_RECORD`` / ``UNKNOWN_FIELDS`` are the accepted policies, and ``process_rank`` tells the
checks whether this process is the one that logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from gageo.data.transforms import DataError

ON_BAD_RECORD = ("raise", "skip")
UNKNOWN_FIELDS = ("warn", "error")
SKIP_ADVICE = "to drop them, pass data.on_bad_record=skip on the command line, or on_bad_record='skip' in Python"

@dataclass(frozen=True)
class RecordProblem:
    """One reason why one record cannot be used."""

    file: str
    index: int
    field: str
    reason: str  # short category used in the skip summary
    message: str

    def __str__(self) -> str:
        return f"{self.file}: record {self.index}: field '{self.field}': {self.message}"


class DataValidationError(DataError):
    """Raised at set-up time when records are bad and ``on_bad_record="raise"`` (or have unknown fields and
    ``unknown_fields="error"``). ``advice`` replaces the default hint (how to skip bad records)."""

    def __init__(self, problems: list[RecordProblem], total: int, advice: str | None = None) -> None:
        self.problems = problems
        shown = "\n  ".join(str(p) for p in problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        n_bad = len({(p.file, p.index) for p in problems})
        super().__init__(
            f"{n_bad} of {total} records are invalid ({advice or SKIP_ADVICE}):\n  {shown}{more}"
        )


def process_rank() -> int:
    """Global rank of this process (torch.distributed when initialised, else the launcher's env), 0 alone."""
    try:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return int(dist.get_rank())
    except Exception:  # pragma: no cover - a broken torch.distributed must not break validation
        pass
    for name in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        value = os.environ.get(name, "")
        if value.isdigit():
            return int(value)
    return 0
