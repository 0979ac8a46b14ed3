"""The shipped figures are what today's code draws from the shipped database (results/reference/redraw.sh redraws all)."""

from pathlib import Path

import pytest

from tests.conftest import REPO, invoke, shipped_database, url


@pytest.mark.parametrize(("folder", "stem", "first", "last"), [("fig3c", "lbf2", 139, 156), ("fig3b", "coin3", 121, 138)])
def test_a_shipped_figure_redraws_to_the_byte_from_the_shipped_database(
    folder: str, stem: str, first: int, last: int, tmp_path: Path
) -> None:
    shipped = shipped_database(tmp_path)
    runs = [arg for i in range(first, last + 1) for arg in ("--run", str(i))]
    result = invoke("plot", *runs, "--format", "csv", "--out", str(tmp_path / "out"), "--db", url(shipped))
    assert result.exit_code == 0, result.output
    for name in (f"{stem}-summary.csv", f"{stem}.csv"):
        assert (tmp_path / "out" / name).read_bytes() == (REPO / "results/reference" / folder / name).read_bytes(), name
