"""The Khronos glTF validator, run on a file from the tests.

``make setup`` (and ``make test``) installs its pinned npm package into
``tools/gltf_validator/node_modules``; ``tools/gltf_validator/validate.js`` prints its JSON
report, which :func:`validate` returns as a :class:`Report`. A missing Node.js or validator is
a test failure that says how to get it, never a skip: a .glb nobody validated is not known to
load in a game engine.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / "tools" / "gltf_validator"
SCRIPT = VALIDATOR / "validate.js"
PACKAGE = VALIDATOR / "node_modules" / "gltf-validator" / "package.json"
#: The validator's severities, by their number in the report.
SEVERITIES = ("error", "warning", "info", "hint")


@dataclass(frozen=True)
class Report:
    """A validation report (the validator's JSON, as ``raw``)."""

    raw: dict

    @property
    def counts(self) -> dict[str, int]:
        """Issues per severity: ``{"error": n, "warning": n, "info": n, "hint": n}``."""
        issues = self.raw["issues"]
        keys = ("numErrors", "numWarnings", "numInfos", "numHints")
        return {name: int(issues[key]) for name, key in zip(SEVERITIES, keys, strict=True)}

    def codes(self, severity: str) -> list[str]:
        """The issue codes of one severity (``"info"``, ...), in report order."""
        number = SEVERITIES.index(severity)
        return [m["code"] for m in self.raw["issues"]["messages"] if m["severity"] == number]

    def describe(self) -> str:
        """One line per issue: severity, code, pointer, message (for assertion messages)."""
        lines = [
            f"{SEVERITIES[m['severity']]} {m['code']} at {m.get('pointer', '-')}: {m['message']}"
            for m in self.raw["issues"]["messages"]
        ]
        return "\n".join(lines) or "no issues"


def validate(path: str | Path) -> Report:
    """Validate a .gltf or .glb with the Khronos validator; fails the test (with what to do)
    when Node.js or the validator is missing, or the validator cannot read the file."""
    node = shutil.which("node")
    if node is None:
        pytest.fail("the glTF validator needs Node.js (`node` is not on PATH): install Node.js 18+")
    if not PACKAGE.is_file():
        pytest.fail(f"the glTF validator is not installed in {VALIDATOR}: run `make setup`")
    result = subprocess.run(
        [node, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=120, check=False
    )
    if result.returncode != 0:
        pytest.fail(f"the glTF validator could not validate {path}: {result.stderr.strip()}")
    report = Report(json.loads(result.stdout))
    # The installed validator is the pinned one (an old node_modules would judge by old rules).
    pinned = json.loads((VALIDATOR / "package.json").read_text())["dependencies"]["gltf-validator"]
    assert report.raw["validatorVersion"] == pinned, "run `make setup` to install the pinned one"
    return report


def assert_valid(path: str | Path) -> Report:
    """Validate ``path`` and assert zero errors and zero warnings (infos and hints may be
    there: they are advice, e.g. unused texture coordinates); the report."""
    report = validate(path)
    counts = report.counts
    assert counts["error"] == 0 and counts["warning"] == 0, report.describe()
    return report
