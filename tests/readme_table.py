"""The README's failure table ("## When something fails"), read as the tests check it.

Each row's first column quotes the message a user sees: ``"..."`` in a quote stands for any
text, a row may quote several messages (``"a" / "b"``, or ``"a" (or "b", "c")``), and a
parenthesised word at the end of the column says where the message appears (``(install)``: the
install log, ``(*Check*)``: the preferences' Check; none: the panel, or stderr headless). The
tests trigger each row's failure through the project's own code and match what it produced
against these patterns (:func:`assert_produces`): tests/test_readme_failures.py the engine's
rows, tests/blender/test_blender_readme_failures.py the Blender side's (:data:`TRIGGERED_IN`).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
SECTION = "## When something fails"
HEADER = "| message | what to do |"

ENGINE = "tests/test_readme_failures.py"
BLENDER = "tests/blender/test_blender_readme_failures.py"

#: Every row of the table, by its first quoted message, and the test module that triggers it.
#: A row added to the README without a trigger fails both modules' coverage test.
TRIGGERED_IN = {
    "Cannot start: object 'Name': ... non-manifold ...": BLENDER,
    "Cannot start: the scene: image 'Name' has no pixels: its file '...' is missing": BLENDER,
    "object 'Name': its faces have no size to frame ...": ENGINE,
    "texture_res must be an integer in [1, 8192], got ...": ENGINE,
    "the worker's Python ... cannot import 'torch'": ENGINE,
    "NVIDIA driver 470.82.01 is older than the 525.60.13 that torch's CUDA 12.6 build needs: "
    "installing the CPU build": BLENDER,
    "CUDA not usable: driver 550.54, this torch needs 580 or later": BLENDER,
    "Cannot load CLIP model ...: the weights are not in the local cache and cannot be "
    "downloaded": ENGINE,
    "cannot load the CLIP model: Unknown open_clip model ...": ENGINE,
    "out of memory on cuda:0 (..., 0.3 of 79.1 GiB free) rendering 8 views of 512x512 px": ENGINE,
    "the worker exited unexpectedly": BLENDER,
    "the worker stopped responding (nothing for ... s) and was ended; the result so far stays": (
        BLENDER
    ),
    "the worker made no progress for ... s (stuck while ...) and was ended; the result so far "
    "stays": BLENDER,
    "numerically unstable": ENGINE,
    "A generation is already running": BLENDER,
}

_QUOTED = re.compile(r'"([^"]*)"')
# "(install)", "(*Check*)" at the end of the column, once the quotes are taken out.
_WHERE = re.compile(r"\(\s*(\*?)([A-Za-z][A-Za-z ]*)\1\s*\)\s*$")


@dataclass(frozen=True)
class Row:
    """One row of the failure table."""

    cell: str  # the first column as written
    messages: tuple[str, ...]  # the quoted messages, in order
    where: str | None  # "install", "Check"; None: the panel (stderr headless)
    advice: str  # the second column

    @property
    def key(self) -> str:
        return self.messages[0]

    def patterns(self) -> list[re.Pattern[str]]:
        return [message_pattern(text) for text in self.messages]


def message_pattern(text: str) -> re.Pattern[str]:
    """A quoted message as a regular expression: literal text, ``...`` any text (newlines
    too; the spaces around it with it), found anywhere in what the code produced (a panel
    message starts with "Generation failed: ", and may go on with the worker's last log
    lines)."""
    parts = [re.escape(part) for part in re.split(r"\s*\.\.\.\s*", text)]
    return re.compile(".*".join(parts), re.DOTALL)


def _split_row(line: str) -> list[str]:
    line = line.strip()
    if not (line.startswith("|") and line.endswith("|")):
        raise ValueError(f"not a table row: {line!r}")
    return [cell.strip() for cell in line[1:-1].split("|")]


def parse_row(line: str) -> Row:
    cells = _split_row(line)
    if len(cells) != 2:
        raise ValueError(f"a failure row has 2 columns, not {len(cells)}: {line!r}")
    cell, advice = cells
    messages = tuple(_QUOTED.findall(cell))
    if not messages or not all(m.strip() for m in messages):
        raise ValueError(f"a failure row quotes no message: {line!r}")
    rest = _QUOTED.sub("", cell)
    where = _WHERE.search(rest)
    where_text = where.group(2).strip() if where and where.group(2).strip() != "or" else None
    return Row(cell, messages, where_text, advice)


def failure_rows(path: Path | None = None) -> dict[str, Row]:
    """The rows of the README's failure table, by their first quoted message, in order.

    Raises:
        ValueError: the section, its table, or a well-formed row is missing.
    """
    path = path or README
    lines = path.read_text(encoding="utf-8").splitlines()
    try:
        start = lines.index(SECTION)
    except ValueError:
        raise ValueError(f"{path.name} has no section {SECTION!r}") from None
    body = lines[start + 1 :]
    end = next((i for i, line in enumerate(body) if line.startswith("## ")), len(body))
    body = body[:end]
    try:
        header = next(i for i, line in enumerate(body) if line.strip() == HEADER)
    except StopIteration:
        raise ValueError(f"the section {SECTION!r} has no table {HEADER!r}") from None
    if not re.fullmatch(r"\|\s*-+\s*\|\s*-+\s*\|", body[header + 1].strip()):
        raise ValueError(f"the table {HEADER!r} lacks its delimiter row")
    rows: dict[str, Row] = {}
    for line in body[header + 2 :]:
        if not line.strip().startswith("|"):
            break
        row = parse_row(line)
        if row.key in rows:
            raise ValueError(f"two rows quote {row.key!r} first")
        rows[row.key] = row
    if not rows:
        raise ValueError(f"the table {HEADER!r} has no rows")
    return rows


def rows_of(module: str, path: Path | None = None) -> dict[str, Row]:
    """The table's rows that ``module`` (:data:`ENGINE`, :data:`BLENDER`) triggers."""
    rows = failure_rows(path)
    return {key: rows[key] for key, owner in TRIGGERED_IN.items() if owner == module}


def assert_produces(row: Row, produced: Sequence[str], where: str | None = None) -> None:
    """``produced`` holds one message per quoted message of ``row``, in order, each matching
    its pattern; the row's place (``(install)``, ``(*Check*)``) is ``where``."""
    assert row.where == where, f"{row.cell!r}: the README says it appears in {row.where!r}"
    assert len(produced) == len(row.messages), (row.messages, produced)
    for pattern, text in zip(row.patterns(), produced, strict=True):
        assert pattern.search(text), (
            f"the README's {pattern.pattern!r} does not match what the code says: {text!r}"
        )


def row(key: str, path: Path | None = None) -> Row:
    """The row whose first quoted message is ``key``."""
    rows = failure_rows(path)
    assert key in rows, f"the README's failure table has no row quoting {key!r} first"
    return rows[key]


class Triggers:
    """The triggers of one test module: ``@triggers(key, where)`` on a test function that
    provokes the row's failure and returns the messages the code produced, one per quoted
    message; the decorated test then checks them against the README (:func:`assert_produces`).
    """

    def __init__(self, module: str) -> None:
        self.module = module
        self.keys: set[str] = set()

    def __call__(self, key: str, where: str | None = None) -> Callable[[Callable], Callable]:
        def decorate(produce: Callable[..., Sequence[str]]) -> Callable[..., None]:
            self.keys.add(key)

            @functools.wraps(produce)  # pytest reads the fixtures from produce's signature
            def test(*args, **kwargs) -> None:
                produced = produce(*args, **kwargs)
                assert_produces(row(key), produced, where)

            return test

        return decorate

    def assert_covered(self, path: Path | None = None) -> None:
        """The table has exactly the rows of :data:`TRIGGERED_IN`, and this module triggers
        exactly its share of them."""
        table = set(failure_rows(path))
        assert table == set(TRIGGERED_IN), (
            f"rows without a trigger: {sorted(table - set(TRIGGERED_IN))}; "
            f"triggers without a row: {sorted(set(TRIGGERED_IN) - table)}"
        )
        assert self.keys == set(rows_of(self.module, path)), (
            f"{self.module} triggers {sorted(self.keys)}, not {sorted(rows_of(self.module, path))}"
        )
