"""The README's benchmark tables are exactly what bench/report.py makes of the committed bench/results/*.json:
no number in them was typed by hand, and none is stale after a bench rerun without `python bench/report.py`."""
from __future__ import annotations

import difflib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import report  # noqa: E402


def test_readme_tables_match_results() -> None:
    text = (ROOT / "README.md").read_text()
    rendered = report.render(text)
    diff = "\n".join(difflib.unified_diff(text.splitlines(), rendered.splitlines(), "README.md", "bench/report.py",
                                          lineterm="", n=1))
    assert rendered == text, f"README tables differ from bench/results (run python bench/report.py):\n{diff[:3000]}"


def test_every_table_has_its_markers() -> None:
    text = (ROOT / "README.md").read_text()
    for key, _ in report.TABLES:
        if (ROOT / "bench" / "results" / f"{key}.json").exists():
            assert f"<!-- bench:{key} -->" in text and f"<!-- /bench:{key} -->" in text, key
