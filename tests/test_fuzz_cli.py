"""Adversarial values in every command's options, drawn by hypothesis: exit 0, 1 or 2, never a traceback; a
refusal is one line on stderr and leaves every existing file byte-identical."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import invoke

ODD = st.sampled_from([
    "", " ", "0", "-1", "1.5", "nan", "inf", "-inf", "1e309", "1e-320", "9" * 30, "ζ", "🙂", "a,b", "1,,2", ",",
    "..", "/", "../x", "%00", "=", "a=b", "lr=", "lr=nan", "hidden=[]", "hidden=[1e30]", "seed=-1", "x" * 300,
    "sqlite://", "sqlite:////", "postgresql://u:p@@h:x/d", "file:x?mode=ro",
]) | st.text(max_size=12).filter(lambda s: "\x00" not in s)

SLOTS = {
    "run --steps": lambda v: ["run", "--algo", "iac", "--env", "coin2", "--eval-every", "100", "--steps", v],
    "run --seed": lambda v: ["run", "--algo", "iac", "--env", "coin2", "--steps", "100", "--seed", v],
    "run --set": lambda v: ["run", "--algo", "iac", "--env", "coin2", "--steps", "100", "--set", v],
    "run --env": lambda v: ["run", "--algo", "iac", "--steps", "100", "--env", v],
    "run --algo": lambda v: ["run", "--env", "coin2", "--steps", "100", "--algo", v],
    "plot --env": lambda v: ["plot", "--env", v],
    "export --out": lambda v: ["export", "--force", "--out", v],
    "show": lambda v: ["show", v],
    "runs --status": lambda v: ["runs", "--status", v],
    "compare": lambda v: ["compare", f"run={v}", "run=1"],
    "privacy-eps --zeta": lambda v: ["privacy-eps", "--zeta", v],
    "privacy-eps --times": lambda v: ["privacy-eps", "--zeta", "0.4", "--times", v],
    "privacy-eps --delta": lambda v: ["privacy-eps", "--zeta", "0.4", "--times", "3", "--delta", v],
    "render --episodes": lambda v: ["render", "1", "--out", "x.gif", "--force", "--episodes", v],
    "--db": lambda v: ["runs", "--db", v],
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz")
    assert invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "200", "--eval-every", "100",
                  "--db", f"sqlite:///{folder / 'ppdac.db'}").exit_code == 0
    with sqlite3.connect(folder / "ppdac.db") as raw:
        raw.execute("pragma wal_checkpoint(truncate)")
    return folder


def digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*")
            if p.is_file() and not p.name.endswith(("-wal", "-shm"))}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(slot=st.sampled_from(sorted(SLOTS)), value=ODD)
def test_adversarial_option_values(slot: str, value: str, recorded: Path, tmp_path_factory: pytest.TempPathFactory,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    work = tmp_path_factory.mktemp("case")
    shutil.copytree(recorded, work, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*-wal", "*-shm"))
    monkeypatch.chdir(work)
    args = SLOTS[slot](value)
    if slot != "--db":
        args += ["--db", f"sqlite:///{work / 'ppdac.db'}"]
    before = digests(work)
    result = invoke(*args)
    assert result.exit_code in (0, 1, 2), (args, result.output)
    assert "Traceback" not in result.output, (args, result.output)
    assert result.exception is None or isinstance(result.exception, SystemExit), (args, repr(result.exception))
    if result.exit_code == 2:
        typer_usage = result.stderr.startswith("Usage:")  # Typer's own parsing: its usage panel
        assert typer_usage or len(result.stderr.strip().splitlines()) == 1, (args, result.stderr)
        after = digests(work)
        assert {k: v for k, v in after.items() if k in before} == before, args
