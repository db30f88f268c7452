"""What happens to the problems found: raise, or skip and summarise; and the report of unknown record fields.

``resolve_bad_records`` applies ``on_bad_record`` (``"raise"``: a ``DataValidationError`` listing the
problems; ``"skip"``: the bad records are dropped and one WARNING says how many and why; on the command
line ``data.on_bad_record=skip``); ``skip_counts`` is that summary as data. ``unknown_field_report``
counts, per annotation file, every record key its reader's schema does not know (e.g. a misspelled
``relative_r,,oll``) with the nearest known name (``difflib.get_close_matches``; ``relative_r,,oll`` ->
``relative_roll``): ``unknown_fields="warn"`` logs one WARNING per file, ``"error"`` raises a
``DataValidationError`` naming the file, the record index and the field. The counts are returned so that
``GeoLocDataModule.data_report`` can publish them.
"""

from __future__ import annotations

import difflib
import logging
import os
from collections import Counter
from collections.abc import Iterable

from gageo.data.validation.problems import (
    ON_BAD_RECORD,
    UNKNOWN_FIELDS,
    DataValidationError,
    RecordProblem,
    process_rank,
)

log = logging.getLogger(__name__)

def resolve_bad_records(
    problems: list[RecordProblem], total: int, on_bad_record: str, source: str
) -> set[int]:
    """Raise (``"raise"``) or log a summary and return the indices to drop (``"skip"``)."""
    if on_bad_record not in ON_BAD_RECORD:
        raise ValueError(f"on_bad_record must be one of {ON_BAD_RECORD}, got {on_bad_record!r}")
    if not problems:
        return set()
    if on_bad_record == "raise":
        raise DataValidationError(problems, total)
    bad = {p.index for p in problems}
    reasons = Counter(p.reason for p in problems)
    summary = ", ".join(f"{reason}: {count}" for reason, count in reasons.most_common())
    log.warning("%s: skipping %d of %d records (%s)", source, len(bad), total, summary)
    return bad


def skip_counts(problems: Iterable[RecordProblem]) -> dict[str, int]:
    """Problems per reason (``RecordProblem.reason``), most frequent first: the skip summary as data."""
    return dict(Counter(p.reason for p in problems).most_common())


_WARNED_UNKNOWN: set[tuple] = set()  # (file, size, mtime_ns, fields): warn once per file and process


def unknown_field_report(
    records: list, known: Iterable[str], source: str, mode: str = "warn", reader: str = "record"
) -> dict[str, dict]:
    """Count the keys of ``records`` (the dict ones) that are not in ``known``; report them once per file.

    Returns ``{field: {"count": records holding it, "nearest": closest known name or None}}`` (empty when
    every key is known). ``mode="warn"``: one WARNING for the file (rank 0; once per file and process
    while the file is unchanged); ``"error"``: ``DataValidationError`` with one problem per (record,
    unknown field), each naming ``source``, the record index and the field.
    """
    if mode not in UNKNOWN_FIELDS:
        raise ValueError(f"unknown_fields must be one of {UNKNOWN_FIELDS}, got {mode!r}")
    known = frozenset(known)
    counts: Counter[str] = Counter()
    first: dict[str, list[int]] = {}
    for index, record in enumerate(records):
        if not isinstance(record, dict):
            continue
        for key in record:
            if key not in known:
                counts[key] += 1
                first.setdefault(key, []).append(index)
    if not counts:
        return {}
    names = sorted(known)
    report = {
        str(key): {"count": int(count), "nearest": next(iter(difflib.get_close_matches(str(key), names, n=1)), None)}
        for key, count in sorted(counts.items(), key=lambda kv: (-kv[1], str(kv[0])))
    }

    def hint(key: str) -> str:
        nearest = report[key]["nearest"]
        return f"did you mean '{nearest}'?" if nearest else "no known field is close"

    if mode == "error":
        problems = [
            RecordProblem(source, index, str(key), "unknown field", f"unknown {reader} field ({hint(key)})")
            for key, indices in first.items()
            for index in indices
        ]
        problems.sort(key=lambda p: (p.index, p.field))
        raise DataValidationError(
            problems, len(records),
            advice="data.unknown_fields=error: fix the field names, or pass data.unknown_fields=warn to ignore them",
        )
    try:
        st = os.stat(source)
        stamp: tuple = (st.st_size, st.st_mtime_ns)
    except (OSError, ValueError):
        stamp = ()
    key = (str(source), stamp, tuple(report))
    if key not in _WARNED_UNKNOWN:
        _WARNED_UNKNOWN.add(key)
        listing = "; ".join(
            f"'{k}' in {v['count']} record{'s' if v['count'] != 1 else ''} ({hint(k)})" for k, v in report.items()
        )
        (log.warning if process_rank() == 0 else log.debug)(
            "%s: %d unknown %s field%s, ignored (data.unknown_fields=error makes them fatal): %s",
            source, len(report), reader, "s" if len(report) != 1 else "", listing,
        )
    return report
