"""REPRODUCTION.md's result tables are what results/reference/tables.py computes from the shipped database."""

import importlib.util
from pathlib import Path

import pytest

from ppdac_core.records.storage import Database
from tests.conftest import REPO, shipped_database, url


def load_tables():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("reference_tables", REPO / "results/reference/tables.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_every_marked_table_of_reproduction_md_is_the_databases(tmp_path: Path) -> None:
    shipped = shipped_database(tmp_path)
    tables = load_tables()
    made = tables.tables(Database(url(shipped), create=False, readonly=True))
    text = (REPO / "REPRODUCTION.md").read_text(encoding="utf-8")
    marked = {m.group("name"): m.group(3) for m in tables.MARKER.finditer(text)}
    assert len(marked) == 37 and set(marked) <= set(made)
    for name, table in marked.items():
        assert table == made[name], f"REPRODUCTION.md's table {name} is not the database's: run tables.py --update"
    assert tables.update(text, made) == text


def test_an_update_rewrites_only_the_marked_tables() -> None:
    tables = load_tables()
    text = "intro\n<!-- table fig3a -->\n| old |\n<!-- end table -->\nmiddle | not a table\n"
    assert tables.update(text, {"fig3a": "| new |\n"}) == "intro\n<!-- table fig3a -->\n| new |\n<!-- end table -->\nmiddle | not a table\n"


def test_a_p_value_below_a_hundredth_keeps_its_first_digit() -> None:
    """5 seeds against 5 allow p = 1/252, which two decimals printed as 0.00, as if the test had proved certainty."""
    tables = load_tables()
    assert [tables._p(p) for p in (1 / 252, 0.05, 0.35, 1.0)] == ["0.004", "0.05", "0.35", "1.00"]
