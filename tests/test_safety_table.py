"""docs/safety.md's issue-23 table names, for every case, the test that proves it: each name must be a test in
this tree."""

from __future__ import annotations

import re

from tests.helpers import ROOT

SECTION = "## Hostile input, round 3 (issue 23)"


def _rows() -> list[str]:
    text = (ROOT / "docs" / "safety.md").read_text(encoding="utf-8")
    sec = text[text.index(SECTION):]
    sec = sec[: sec.index("\n## ", 1)]
    return [ln for ln in sec.splitlines() if re.match(r"\| \d+[a-z]? \|", ln)]


def test_every_issue_23_case_has_a_row_and_a_test_named_in_it():
    rows = _rows()
    assert {re.match(r"\| (\d+)", r).group(1) for r in rows} == {str(i) for i in range(1, 10)}
    for r in rows:
        assert "::test_" in r, r


def test_every_test_the_table_names_exists_in_this_tree():
    missing = []
    for r in _rows():
        current = None
        for path, name in re.findall(r"`(tests/[a-z0-9_]+\.py)?::(test_[a-z0-9_]+)", r):
            current = path or current
            src = (ROOT / current).read_text(encoding="utf-8") if (ROOT / current).is_file() else ""
            if not re.search(rf"^def {name}\(", src, re.M):
                missing.append(f"{current}::{name}")
    assert not missing, missing
