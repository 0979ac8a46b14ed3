"""Shared fixtures: the repository's experiments.toml and a real SQLite file per test."""

from pathlib import Path

import pytest

from ppdac_core.config import Experiments, load_experiments

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def experiments() -> Experiments:
    return load_experiments(REPO / "experiments.toml")


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'results' / 'ppdac.db'}"
