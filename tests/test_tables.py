"""The result tables in docs/BENCHMARKS.md and README.md are what docs/make_tables.py makes
from the committed per-episode CSVs (docs/bench/*.csv): a number in them is a number the
CSVs hold."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("make_tables", ROOT / "docs" / "make_tables.py")
make_tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(make_tables)


@pytest.mark.parametrize("doc, names", [
    ("docs/BENCHMARKS.md", {"all-planners", "all-planners-paired", "one-step",
                            "one-step-paired"}),
    ("README.md", {"readme"}),
])
def test_tables_are_made_from_the_csvs(doc, names):
    text = (ROOT / doc).read_text()
    found = {m.group(2) for m in make_tables.BLOCK.finditer(text)}
    assert names <= found and found <= set(make_tables.TABLES)
    assert make_tables.render(text) == text, (
        f"{doc}: a table differs from the CSVs; run python docs/make_tables.py --write")


def test_a_changed_number_is_caught():
    text = "<!-- table:readme -->\n" + make_tables.table_readme() + "\n<!-- /table -->"
    assert make_tables.render(text) == text
    assert make_tables.render(text.replace("18.13", "18.12")) != text.replace("18.13", "18.12")


def test_an_empty_block_is_filled():
    text = "before\n<!-- table:readme -->\n<!-- /table -->\nafter"
    made = make_tables.render(text)
    assert made == ("before\n<!-- table:readme -->\n" + make_tables.table_readme()
                    + "\n<!-- /table -->\nafter")
    assert make_tables.render(made) == made
