"""Summarise a mutmut run (``mutmut results --all true`` output) into ``docs/mutation_testing.md``.

Per module: mutants, killed (a timeout counts as killed, as mutmut does), survived, no tests, the raw score
killed / all, and the score without the mutants listed as equivalent in ``scripts/mutation_equivalent.txt``
(one mutant a line: its name, the fingerprint of its diff, ``#`` and the reason after it: a mutant that
behaves like the original for every input the code can get). Then every survivor that is not listed as
equivalent, with its diff, and every STALE entry of that file. mutmut numbers the mutants of a function in
order, so a name points at another mutant once the function's source changes; the fingerprint (the first
12 hex digits of the sha256 of the diff's changed lines, ``fingerprint``) pins the mutant the reason was
written for. An entry whose mutant is gone, whose fingerprint differs from the mutant's diff now, or that
has no fingerprint is STALE: listed with the current diff and not counted as equivalent (re-examine it:
``mutmut show <name>``; ``--fingerprint NAME...`` prints the entry lines to paste). The section
between the ``<!-- mutmut:begin -->`` / ``<!-- mutmut:end -->`` markers of the doc is replaced; the rest of
the doc is kept. Run by ``scripts/mutation_testing.sh``; needs the ``mutants/`` folder of that run.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

BEGIN, END = "<!-- mutmut:begin -->", "<!-- mutmut:end -->"
KILLED = {"killed", "timeout", "segfault", "caught by type check"}
LINE = re.compile(r"^\s*(\S+): (.+?)\s*$")
FINGERPRINT = re.compile(r"^[0-9a-f]{12}$")


def module_of(name: str) -> str:
    """``gageo.box_ops.x_clip_xyxy__mutmut_3`` -> ``gageo.box_ops``."""
    head = name.split("__mutmut_")[0]
    return head.rsplit(".", 1)[0]


@dataclass(frozen=True)
class Equivalent:
    """One entry of the equivalent file: the mutant's name, the fingerprint its reason was written for
    (None: the entry has none) and the reason."""

    name: str
    fingerprint: str | None
    reason: str


def read_equivalent(path: Path) -> dict[str, Equivalent]:
    """``name [fingerprint]  # reason`` per line (``#`` lines are comments). A second field that is not 12
    lower-case hex digits is refused, naming the line."""
    out: dict[str, Equivalent] = {}
    if path.is_file():
        for number, line in enumerate(path.read_text().splitlines(), 1):
            fields, _, reason = line.partition("#")
            words = fields.split()
            if not words:
                continue
            if len(words) > 2 or (len(words) == 2 and not FINGERPRINT.match(words[1])):
                raise ValueError(f"{path}:{number}: expected 'name [12-hex fingerprint]  # reason'; got {line!r}")
            name = words[0]
            out[name] = Equivalent(name, words[1] if len(words) == 2 else None, reason.strip())
    return out


def fingerprint(diff: str) -> str:
    """First 12 hex digits of the sha256 of the diff's changed lines (``mutant_diff``'s output; trailing
    blanks and blank lines ignored), which name neither the file nor the mutant's number."""
    lines = [line.rstrip() for line in diff.splitlines() if line.strip()]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:12]


def stale_reason(entry: Equivalent, statuses: dict[str, str], diff_of: Callable[[str], str]) -> str | None:
    """Why the entry no longer names the mutant its reason was written for (None: it still does)."""
    if entry.name not in statuses:
        return "no such mutant in this run"
    if entry.fingerprint is None:
        return "no fingerprint"
    now = fingerprint(diff_of(entry.name))
    if now != entry.fingerprint:
        return f"fingerprint {entry.fingerprint}, the mutant's diff now {now}"
    return None


def mutant_diff(name: str) -> str:
    try:
        from mutmut.mutation.diff_apply import get_diff_for_mutant

        diff = get_diff_for_mutant(name)
    except Exception as exc:  # a report must not fail on one unreadable mutant
        return f"(diff unavailable: {exc})"
    return "\n".join(line for line in diff.splitlines() if line[:1] in "+-" and line[:3] not in ("+++", "---"))


def main(argv: list[str] | None = None, diff_of: Callable[[str], str] = mutant_diff) -> int:
    """``diff_of``: name -> the mutant's changed lines (mutmut's by default; a seam for the tests)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("--doc", type=Path, default=Path("docs/mutation_testing.md"))
    parser.add_argument("--equivalent", type=Path, default=Path("scripts/mutation_equivalent.txt"))
    parser.add_argument("--no-diffs", action="store_true")
    parser.add_argument("--fingerprint", nargs="+", metavar="NAME",
                        help="print 'NAME  FINGERPRINT  # ' for each mutant (to add to the equivalent file) and stop")
    parser.add_argument("modules", nargs="*", help="only these modules (prefixes); default all")
    args = parser.parse_intermixed_args(argv)
    if args.fingerprint:
        for name in args.fingerprint:
            print(f"{name}  {fingerprint(diff_of(name))}  # ")
        return 0

    statuses: dict[str, str] = {}
    for line in args.results.read_text().splitlines():
        match = LINE.match(line)
        if match:
            statuses[match.group(1)] = match.group(2)
    if args.modules:
        statuses = {k: v for k, v in statuses.items() if any(k.startswith(m + ".") for m in args.modules)}
    statuses = {k: v for k, v in statuses.items() if v != "not checked"}
    equivalent = read_equivalent(args.equivalent)
    if args.modules:
        equivalent = {k: v for k, v in equivalent.items() if any(k.startswith(m + ".") for m in args.modules)}
    stale = {name: why for name, entry in sorted(equivalent.items())
             if (why := stale_reason(entry, statuses, diff_of)) is not None}
    per_module: dict[str, Counter] = defaultdict(Counter)
    survivors: dict[str, list[str]] = defaultdict(list)
    for name, status in sorted(statuses.items()):
        module = module_of(name)
        kind = "killed" if status in KILLED else status
        per_module[module][kind] += 1
        if kind != "killed":
            if name in equivalent and name not in stale:
                per_module[module]["equivalent"] += 1
            else:
                survivors[module].append(name)

    rows = ["| module | mutants | killed | survived | no tests | equivalent | score | score w/o equivalent |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    total: Counter = Counter()
    for module in sorted(per_module):
        c = per_module[module]
        n = sum(v for k, v in c.items() if k != "equivalent")
        total.update(c)
        total["n"] += n
        rows.append(_row(module, n, c))
    rows.append(_row("**all**", total["n"], total))

    lines = [BEGIN, "", "## mutmut (issue 32)", "",
             "Generated by `scripts/mutation_testing.sh` (mutmut " + _version() + "); do not edit by hand. "
             "Score = killed / mutants (a timeout counts as killed); the last column leaves out the mutants "
             "listed in `scripts/mutation_equivalent.txt` (equivalent to the original, each with its reason "
             "and its diff's fingerprint; a STALE entry is not counted).", "",
             *rows, ""]
    remaining = sum(len(v) for v in survivors.values())
    lines += [f"Survivors not marked equivalent: {remaining}.", ""]
    if stale:
        lines += [f"STALE entries of `scripts/mutation_equivalent.txt` (not counted as equivalent): {len(stale)}.",
                  ""]
        for name, why in stale.items():
            lines.append(f"- STALE `{name}` ({why}; {statuses.get(name, 'absent')}): "
                         f"{equivalent[name].reason}")
            if name in statuses and not args.no_diffs:
                lines += ["  ```diff", *("  " + d for d in diff_of(name).splitlines()), "  ```"]
        lines.append("")
    for module in sorted(survivors):
        lines.append(f"### {module}")
        lines.append("")
        untested = Counter(name.split("__mutmut_")[0].rsplit(".", 1)[-1] for name in survivors[module]
                           if statuses[name] == "no tests")
        if untested:
            lines += ["No test reaches: " + ", ".join(f"`{f}` ({n})" for f, n in sorted(untested.items())) + ".", ""]
        for name in survivors[module]:
            if statuses[name] == "no tests":
                continue
            lines.append(f"- `{name}` ({statuses[name]})")
            if not args.no_diffs:
                diff = diff_of(name)
                if diff:
                    lines += ["  ```diff", *("  " + d for d in diff.splitlines()), "  ```"]
        lines.append("")
    lines.append(END)
    section = "\n".join(lines) + "\n"

    doc = args.doc.read_text() if args.doc.is_file() else ""
    if BEGIN in doc and END in doc:
        before, rest = doc.split(BEGIN, 1)
        after = rest.split(END, 1)[1].lstrip("\n")
        doc = before + section + after
    else:
        doc = doc.rstrip("\n") + "\n\n" + section
    args.doc.write_text(doc)
    print("\n".join(rows))
    print(f"survivors not marked equivalent: {remaining}")
    for name, why in stale.items():
        print(f"STALE {name}: {why}")
    return 0


def _row(module: str, n: int, c: Counter) -> str:
    killed, eq = c["killed"], c["equivalent"]
    score = f"{100 * killed / n:.1f}%" if n else "-"
    adjusted = f"{100 * killed / (n - eq):.1f}%" if n - eq else "-"
    return (f"| {module} | {n} | {killed} | {c['survived']} | {c['no tests']} | {eq} | {score} | {adjusted} |")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("mutmut")
    except Exception:
        return "3"


if __name__ == "__main__":
    sys.exit(main())
