"""Sibling scripts diff cleanly: each SC script is its base plus the consolidation, and nothing else."""

import difflib
from pathlib import Path

import pytest

ALGORITHMS = Path(__file__).resolve().parent.parent / "algorithms"
PAIRS = [("td3.py", "td3_sc.py"), ("sf.py", "sf_sc.py"), ("dqn.py", "dqn_sc.py"), ("dqn_sf.py", "dqn_sf_sc.py")]
MAX_CHANGED_LINES = 40


def changed_lines(a, b):
    diff = difflib.unified_diff((ALGORITHMS / a).read_text().splitlines(), (ALGORITHMS / b).read_text().splitlines(),
                                lineterm="", n=0)
    return [line for line in diff if line[:1] in "+-" and not line.startswith(("+++", "---"))]


@pytest.mark.parametrize("base, method", PAIRS)
def test_sc_script_differs_from_its_base_only_by_the_method(base, method):
    changes = changed_lines(base, method)
    assert len(changes) <= MAX_CHANGED_LINES, f"diff {base} {method}: {len(changes)} changed lines\n" + "\n".join(changes)
    added = "\n".join(line for line in changes if line.startswith("+"))
    assert "Consolidation(" in added and ".step()" in added  # the method is what the diff shows


def test_the_diff_counter_counts():
    assert changed_lines("td3.py", "td3.py") == []
