"""scripts/mutation_report.py: an equivalent entry counts only while its fingerprint matches the mutant's
diff; a changed diff, a vanished mutant or a missing fingerprint is listed as STALE (doc and stdout) and
counted as a survivor. Pure: a fake ``mutmut results`` file and fake diffs through ``main``'s ``diff_of``
seam, no mutmut run."""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "mutation_report.py"


def load_report():
    spec = importlib.util.spec_from_file_location("mutation_report_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


report = load_report()

DIFFS = {
    "gageo.m.x_f__mutmut_1": "-    y = x.astype(np.float64)\n+    y = x.astype(None)",
    "gageo.m.x_f__mutmut_2": "-    return a + b\n+    return a - b",
    "gageo.m.x_f__mutmut_3": "-    n = reshape(-1)\n+    n = reshape(-2)",
    "gageo.m.x_f__mutmut_4": "-    k = 1\n+    k = 2",
    "gageo.m.x_g__mutmut_1": "-    z = 0\n+    z = None",
}
RESULTS = """\
    gageo.m.x_f__mutmut_1: survived
    gageo.m.x_f__mutmut_2: killed
    gageo.m.x_f__mutmut_3: survived
    gageo.m.x_f__mutmut_4: survived
    gageo.m.x_g__mutmut_1: survived
    gageo.other.x_h__mutmut_1: not checked
"""


def sha12(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def test_the_fingerprint_is_the_sha256_of_the_changed_lines_ignoring_trailing_blanks():
    diff = DIFFS["gageo.m.x_f__mutmut_1"]
    assert report.fingerprint(diff) == sha12(diff)
    assert report.fingerprint("  \n" + diff.replace("\n", "   \n") + "\n") == sha12(diff)
    assert report.fingerprint(DIFFS["gageo.m.x_f__mutmut_2"]) != sha12(diff)


def test_stale_entries_are_listed_and_not_counted(tmp_path, capsys):
    results = tmp_path / "results.txt"
    results.write_text(RESULTS)
    equivalent = tmp_path / "equivalent.txt"
    f1, f3 = report.fingerprint(DIFFS["gageo.m.x_f__mutmut_1"]), report.fingerprint(DIFFS["gageo.m.x_f__mutmut_3"])
    equivalent.write_text(
        "# comment line\n"
        f"gageo.m.x_f__mutmut_1  {f1}  # astype(None) is astype(float64)\n"  # matches: equivalent
        f"gageo.m.x_f__mutmut_4  {f3}  # reshape(-2): written for what is now mutmut_3\n"  # renumbered: stale
        "gageo.m.x_g__mutmut_1  # no fingerprint yet\n"  # old format: stale
        f"gageo.m.x_f__mutmut_9  {f1}  # a mutant that is gone\n"  # vanished: stale
    )
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n")
    asked = []

    def fake_diff(name: str) -> str:
        asked.append(name)
        return DIFFS[name]

    assert report.main([str(results), "--doc", str(doc), "--equivalent", str(equivalent)], diff_of=fake_diff) == 0
    text = doc.read_text()
    assert text.startswith("intro\n")
    # 4 mutants of gageo.m (the "not checked" one is left out), 1 killed, 4 survived, 1 equivalent
    assert "| gageo.m | 5 | 1 | 4 | 0 | 1 | 20.0% | 25.0% |" in text
    assert "Survivors not marked equivalent: 3." in text
    assert "STALE entries of `scripts/mutation_equivalent.txt` (not counted as equivalent): 3." in text
    f4 = report.fingerprint(DIFFS["gageo.m.x_f__mutmut_4"])
    assert (f"- STALE `gageo.m.x_f__mutmut_4` (fingerprint {f3}, the mutant's diff now {f4}; survived): "
            "reshape(-2): written for what is now mutmut_3") in text
    assert "- STALE `gageo.m.x_g__mutmut_1` (no fingerprint; survived): no fingerprint yet" in text
    assert "- STALE `gageo.m.x_f__mutmut_9` (no such mutant in this run; absent): a mutant that is gone" in text
    assert "  +    k = 2" in text  # the stale mutant's current diff, to re-examine it
    # the matching entry is not a survivor; the stale ones are
    survivors = text.split("### gageo.m", 1)[1]
    assert "`gageo.m.x_f__mutmut_1`" not in survivors
    assert "- `gageo.m.x_f__mutmut_4` (survived)" in survivors and "- `gageo.m.x_g__mutmut_1` (survived)" in survivors
    assert "gageo.m.x_f__mutmut_9" not in asked  # a vanished mutant's diff is never asked for
    out = capsys.readouterr().out
    assert f"STALE gageo.m.x_f__mutmut_4: fingerprint {f3}, the mutant's diff now {f4}" in out

    # a second report replaces the section, keeps the rest
    equivalent.write_text(f"gageo.m.x_f__mutmut_1  {f1}  # astype(None)\n")
    report.main([str(results), "--doc", str(doc), "--equivalent", str(equivalent), "--no-diffs"], diff_of=fake_diff)
    again = doc.read_text()
    assert again.count(report.BEGIN) == 1 and again.startswith("intro\n") and "STALE entries" not in again


def test_entries_of_unselected_modules_are_not_checked(tmp_path):
    results = tmp_path / "results.txt"
    results.write_text(RESULTS)
    equivalent = tmp_path / "equivalent.txt"
    equivalent.write_text("gageo.other.x_h__mutmut_7  # another module's entry, not in this run\n")
    doc = tmp_path / "doc.md"
    report.main([str(results), "--doc", str(doc), "--equivalent", str(equivalent), "gageo.m"], diff_of=DIFFS.get)
    assert "STALE entries" not in doc.read_text()


def test_a_malformed_fingerprint_is_refused_with_the_line(tmp_path):
    equivalent = tmp_path / "equivalent.txt"
    equivalent.write_text("# header\ngageo.m.x_f__mutmut_1  abc  # too short\n")
    with pytest.raises(ValueError, match=r"equivalent.txt:2: expected 'name \[12-hex fingerprint\]  # reason'"):
        report.read_equivalent(equivalent)


def test_fingerprint_mode_prints_entry_lines(tmp_path, capsys):
    assert report.main(["unused", "--fingerprint", "gageo.m.x_f__mutmut_2"], diff_of=DIFFS.get) == 0
    assert capsys.readouterr().out == f"gageo.m.x_f__mutmut_2  {sha12(DIFFS['gageo.m.x_f__mutmut_2'])}  # \n"
