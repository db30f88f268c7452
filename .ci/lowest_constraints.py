"""Print pip constraints that pin each direct dependency of gageo (and of the extras named on the command
line) to the lowest release that pyproject.toml allows and that the configured package index offers
(``pip index versions``; the same indexes ``pip install`` uses): "lowest-direct" resolution with pip alone.

torch is left out: its lowest allowed release has no CPU wheel on this machine's package index, so the
lowest-versions job keeps the torch that is installed.

    python .ci/lowest_constraints.py dev geo > constraints-lowest.txt
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
from packaging.requirements import Requirement
from packaging.version import InvalidVersion, Version

KEEP_INSTALLED = {"torch"}


def available_versions(name: str) -> list[Version]:
    run = subprocess.run([sys.executable, "-m", "pip", "index", "versions", name], capture_output=True, text=True)
    match = re.search(r"Available versions:\s*(.+)", run.stdout)
    if run.returncode or not match:
        sys.exit(f"pip index versions {name} failed: {run.stderr.strip() or run.stdout.strip()}")
    versions = []
    for text in match.group(1).split(","):
        try:
            versions.append(Version(text.strip()))
        except InvalidVersion:
            continue
    return versions


def lowest_pins(extras: list[str]) -> list[str]:
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    specs = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            sys.exit(f"pyproject.toml has no extra {extra!r} (known: {', '.join(sorted(optional))})")
        specs += optional[extra]
    pins = []
    for spec in specs:
        req = Requirement(spec)
        if req.name.lower() in KEEP_INSTALLED:
            continue
        if not any(s.operator == ">=" for s in req.specifier):
            sys.exit(f"pyproject.toml: {spec!r} has no lower bound (>=): every dependency must state its floor")
        allowed = [v for v in available_versions(req.name) if req.specifier.contains(v) and not v.is_prerelease]
        if not allowed:
            sys.exit(f"no release of {req.name} on the package index satisfies {req.specifier}")
        pins.append(f"{req.name}=={min(allowed)}")
    return pins


if __name__ == "__main__":
    print("\n".join(lowest_pins(sys.argv[1:])))
