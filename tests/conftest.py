"""Shared fixtures: the repository's experiments.toml and a real SQLite file per test."""

import functools
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import typer.main
import typer.testing
from click.testing import Result
from typer.testing import CliRunner

from ppdac_cli.main import app
from ppdac_core.config import Experiments, load_experiments
from tests.postgres import Server

REPO = Path(__file__).resolve().parents[1]
sys.dont_write_bytecode = False
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
"""Some machines set PYTHONDONTWRITEBYTECODE: then every process the tests start compiled ppdac from source, and
each worker rewrote every test module's asserts anew. The compiled files go to __pycache__, which git ignores."""
os.environ.setdefault("PPDAC_COMPILE", "off")
"""Runs of the paper's budget would compile their losses, 10-20 s each: the suite trains through the plain path,
which tests/test_compiled.py compares the compiled one against."""
typer.testing._get_command = functools.cache(typer.main.get_command)  # built once per app: 0.1 s a call otherwise
runner = CliRunner()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests marked slow (real processes, whole sweeps) start first, so the suite ends on short tests on every worker."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session", autouse=True)
def few_evaluation_episodes(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Commands the tests run, and the `experiments` fixture, read experiments.toml with 4 evaluation episodes.

    An evaluation of 100 episodes of 100 steps costs more than the training
    between two of a test's evaluations; 4 show every behaviour the tests check.
    A command given --config, or a test that sets PPDAC_EXPERIMENTS, reads its own.
    """
    path = tmp_path_factory.mktemp("config") / "experiments.toml"
    text = (REPO / "experiments.toml").read_text()
    assert "eval_episodes = 100" in text
    path.write_text(text.replace("eval_episodes = 100", "eval_episodes = 4", 1))
    os.environ["PPDAC_EXPERIMENTS"] = str(path)
    yield
    os.environ.pop("PPDAC_EXPERIMENTS", None)


@pytest.fixture(scope="session")
def experiments(few_evaluation_episodes: None) -> Experiments:
    """The repository's experiments.toml, with the tests' 4 evaluation episodes."""
    return load_experiments()


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'results' / 'ppdac.db'}"


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[Server]:
    """A real PostgreSQL server for this test process, or a skip that names why there is none."""
    try:
        server = Server()
    except (RuntimeError, OSError, subprocess.SubprocessError) as err:
        pytest.skip(f"no PostgreSQL server: {err}")
    yield server
    server.stop()


@pytest.fixture
def postgres_url(postgres_server: Server) -> Iterator[str]:
    """A new, empty database on the test server, dropped afterwards."""
    url = postgres_server.new_database()
    yield url
    postgres_server.drop(url)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request: pytest.FixtureRequest) -> str:
    """The URL of a new database, once in an SQLite file and once on a PostgreSQL server."""
    return request.getfixturevalue("db_url" if request.param == "sqlite" else "postgres_url")


MINIMAL_TOML = """
[envs.tiny]
kind = "coin"
agents = 2
width = 2
height = 5
levers = [{ self = [0, 0, 0, 1], other = [1, 0, 0, 0] }]
"""
"""The smallest valid experiments.toml: one coin preset, everything else at its default."""


def shipped_database(folder: Path) -> Path:
    """A whole copy of results/reference/ppdac.db in `folder` (the live file may carry its log beside it)."""
    import sqlite3

    copy_path = folder / "ppdac.db"
    with sqlite3.connect(f"file:{REPO / 'results/reference/ppdac.db'}?mode=ro", uri=True) as source:
        with sqlite3.connect(copy_path) as copy:
            source.backup(copy)
    return copy_path


def url(path: Path) -> str:
    """The SQLAlchemy URL of a SQLite file."""
    return f"sqlite:///{path}"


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


@contextmanager
def writes_held(path: str, for_s: float = 1.0) -> Iterator[None]:
    """Hold the SQLite database's write lock while the body runs, and `for_s` after, as another writer would.
    A body that signals a training process blocks it at its next evaluation's write, so the process cannot
    finish its remaining steps (tenths of a second) before the stop reaches it, however slow the machine is to
    deliver a signal or to notice a dead parent."""
    raw = sqlite3.connect(path, isolation_level=None)
    raw.execute("begin immediate")
    try:
        yield
        time.sleep(for_s)
    finally:
        raw.rollback()
        raw.close()
