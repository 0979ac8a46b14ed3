"""Inputs that once hung, ran for minutes or grew without bound: each now runs in bounded time or is one line."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import invoke, refused

RUN = ["run", "--algo", "iac", "--env", "coin2", "--steps", "100"]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["fifo", "device", "folder", "huge"])
def test_a_configuration_that_is_not_a_small_regular_file_is_refused_at_once(kind: str, tmp_path: Path) -> None:
    """Reading a FIFO blocked until a writer came, /dev/zero never ended."""
    path = {"fifo": tmp_path / "pipe.toml", "device": Path("/dev/zero"), "folder": tmp_path,
            "huge": tmp_path / "huge.toml"}[kind]
    if kind == "fifo":
        os.mkfifo(path)
    if kind == "huge":
        path.write_text("#" * (2**20 + 1))
    expected = {"fifo": "not a regular file", "device": "not a regular file", "folder": "a folder",
                "huge": "1,048,577 bytes; allowed: a TOML file of at most 1,048,576 bytes"}[kind]
    refused(invoke(*RUN, "--config", str(path), "--db", f"sqlite:///{tmp_path / 'r.db'}"), expected)
    assert not (tmp_path / "r.db").exists()


def test_configuration_from_the_environment_is_named_and_an_empty_one_ignored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PPDAC_EXPERIMENTS", "no-such.toml")
    refused(invoke("envs"), "PPDAC_EXPERIMENTS='no-such.toml': cannot read (missing)")
    monkeypatch.setenv("PPDAC_EXPERIMENTS", "")  # was read as ".", a folder
    assert invoke("envs").exit_code == 0
