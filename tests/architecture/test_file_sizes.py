"""No product module passes 500 lines: a file that long holds more than one job (the house's rule;
split it by concern, as services/serving/done_rule.py left closed_loop.py)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MAX_LINES = 500


def test_no_product_file_passes_500_lines():
    too_long = {
        str(path.relative_to(REPO)): n
        for package in ("services", "api", "worker", "handeye")
        for path in (REPO / package).rglob("*.py")
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not too_long, f"split these by concern (lines): {too_long}"
