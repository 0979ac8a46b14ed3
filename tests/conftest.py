"""Shared fixtures: the repository's experiments.toml and a real SQLite file per test."""

import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from click.testing import Result
from typer.testing import CliRunner

from ppdac_cli.main import app

from ppdac_core.config import Experiments, load_experiments

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="session")
def experiments() -> Experiments:
    return load_experiments(REPO / "experiments.toml")


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'results' / 'ppdac.db'}"


def invoke(*args: str) -> Result:
    """The real CLI through Typer's runner, stdout and stderr apart."""
    return runner.invoke(app, list(args))


def refused(result: Result, *expected: str) -> None:
    """One error line naming what was wrong, exit status 2, no traceback."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    assert result.stdout == "", result.stdout
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    for text in expected:
        assert text in result.stderr, result.stderr


@contextmanager
def frozen(path: Path) -> Iterator[Path]:
    """`path` made immutable (chattr +i), which stops root too; the test is skipped where that is not allowed."""
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode:
        pytest.skip("chattr +i is not available here")
    try:
        yield path
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)
