"""Input a hostile or careless user gives: each is one line on stderr, exit status 2, and nothing written.

Every case drives the real CLI (Typer's runner) on real SQLite files under
tmp_path; a database that is damaged, read-only, locked or shared with
outputs; integers beyond what SQLite stores; names from a config file or a
database that would lead a file outside its folder; URLs with passwords.
"""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.dialects import registry
from sqlalchemy.dialects.sqlite.pysqlite import SQLiteDialect_pysqlite
from sqlalchemy.engine import URL

from ppdac_core.config import ConfigError, RunConfig, load_experiments
from ppdac_core.records import storage
from tests.conftest import REPO, frozen, invoke, refused, url, writes_held
from tests.test_data_safety import no_wait

TINY = ["--steps", "200", "--eval-every", "100"]
RUN = ["run", "--algo", "iac", "--env", "coin2", *TINY]
SWEEP = ["sweep", "lambda", "--seeds", "1", "--steps", "1200", "--eval-every", "400", "--workers", "1"]
"""PPDAC needs 640 steps before its first ranking at the default sizes."""


def rows(path: Path, table: str = "runs") -> int:
    """Rows of `table` (0 where the file or the table does not exist)."""
    if not path.exists():
        return 0
    with sqlite3.connect(path) as raw:
        if not raw.execute("select 1 from sqlite_master where name = ?", (table,)).fetchone():
            return 0
        return raw.execute(f"select count(*) from {table}").fetchone()[0]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database with one finished run and a one-value sweep, built once; tests use copies."""
    path = tmp_path_factory.mktemp("recorded") / "ppdac.db"
    for args in (RUN, [*SWEEP, "--values", "0"]):
        result = invoke(*args, "--db", f"sqlite:///{path}")
        assert result.exit_code == 0, result.output
    with sqlite3.connect(path) as raw:
        raw.execute("pragma wal_checkpoint(truncate)")
    return path


@pytest.fixture
def copy(recorded: Path, tmp_path: Path) -> Path:
    target = tmp_path / "work" / "ppdac.db"
    target.parent.mkdir()
    shutil.copy(recorded, target)
    return target


# Clean errors

@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--steps", str(10**30)], "steps = 1000000000000000000000000000000"),
        (["--seed", str(10**20)], "seed = 100000000000000000000"),
        (["--set", "hidden=[1e30]"], "hidden = 1e+30"),
        (["--set", "env.episode_length=9223372036854775808"], "episode_length = 9223372036854775808"),
    ],
)
def test_integers_beyond_sqlite_are_refused(args: list[str], expected: str, tmp_path: Path) -> None:
    db = tmp_path / "x.db"
    refused(invoke("run", "--algo", "iac", "--env", "coin2", *args, "--db", url(db)), expected, "2**63 - 1")
    assert not db.exists()


def test_preset_budget_beyond_sqlite_is_refused(tmp_path: Path) -> None:
    text = (REPO / "experiments.toml").read_text().replace("budget = 10_000_000", "budget = 1e32", 1)
    (tmp_path / "big.toml").write_text(text)
    db = tmp_path / "x.db"
    result = invoke("run", "--algo", "iac", "--env", "coin2", "--config", str(tmp_path / "big.toml"), "--db", url(db))
    refused(result, "budget = 1e+32", "2**63 - 1")
    assert not db.exists()


def test_huge_ids_name_no_run(copy: Path) -> None:
    refused(invoke("show", str(10**30), "--db", url(copy)), f"no run {10**30}")
    refused(invoke("resume", str(2**63), "--db", url(copy)), f"no run {2**63}")
    refused(invoke("plot", "--run", str(10**20), "--out", str(copy.parent / "p"), "--db", url(copy)), "no run")


@pytest.mark.parametrize("command", [
    ["runs"], ["show", "1"], ["resume", "1"], ["delete", "1", "--yes"], ["thin", "1", "--yes"], ["sweeps"], ["plot"],
    ["export"],
    ["compare", "algo=ppdac", "algo=iac"], ["eval", "1"], ["render", "1", "--out", "episode.gif"],
    ["privacy-eps", "--run", "1"],
])
def test_a_mistyped_database_is_named_and_never_created(command: list[str], tmp_path: Path) -> None:
    db = tmp_path / "typo" / "ppdac.db"
    refused(invoke(*command, "--db", url(db)), f"no database at {db}", "run, sweep and reproduce create one")
    assert not db.parent.exists()
    refused(invoke(*command, "--db", "nonsense"), "--db 'nonsense' is not a database URL")


def test_non_utf8_config_is_refused(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_bytes(b"[train]\nlr = 1e-3 # caf\xe9\n")
    for command in (["envs"], [*RUN, "--db", url(tmp_path / "x.db")], [*SWEEP, "--db", url(tmp_path / "x.db")]):
        refused(invoke(*command, "--config", str(tmp_path / "bad.toml")), "0xe9", "UTF-8")
    assert not (tmp_path / "x.db").exists()


def test_read_only_database_is_refused_before_training(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = rows(copy)
    monkeypatch.chdir(copy.parent)
    ro = f"sqlite:///file:{copy}?mode=ro&uri=true"
    refused(invoke(*RUN, "--db", ro), "read-only")
    refused(invoke(*SWEEP, "--values", "5", "--db", ro), "read-only")
    assert rows(copy) == before
    assert not (copy.parent / "file:").exists(), "the URI's 'file:' prefix became a folder"
    listing = invoke("runs", "--db", ro)
    assert listing.exit_code == 0 and "coin2" in listing.stdout


@pytest.fixture
def immutable(copy: Path) -> Iterator[Path]:
    """The database file made immutable."""
    with frozen(copy):
        yield copy


def test_unwritable_database_file_is_refused_before_training(immutable: Path) -> None:
    before = rows(immutable)
    refused(invoke(*RUN, "--db", url(immutable)), "read-only")
    assert rows(immutable) == before


@pytest.mark.parametrize("folder", ["checkpoints", "policies"])
def test_unwritable_checkpoint_folder_is_refused_before_training(folder: str, copy: Path) -> None:
    before = rows(copy)
    (copy.parent / folder).write_text("a file where the folder should be")
    refused(invoke(*RUN, "--db", url(copy)), f"{copy.parent / folder}: cannot write")
    refused(invoke(*SWEEP, "--values", "5", "--db", url(copy)), f"{copy.parent / folder}: cannot write")
    assert rows(copy) == before and rows(copy, "sweeps") == 1


def damaged(path: Path, kind: str) -> Path:
    """`path` made into a damaged database: random bytes, text, or a real one with its tables' pages overwritten."""
    if kind == "random":
        path.write_bytes(bytes(range(256)) * 16)
    elif kind == "text":
        path.write_text("these are my notes, not a database\n")
    else:
        with sqlite3.connect(path) as raw:
            pages = [p for (p,) in raw.execute("select rootpage from sqlite_master where name in ('runs', 'sweeps')")]
            size = raw.execute("pragma page_size").fetchone()[0]
        data = bytearray(path.read_bytes())
        for page in pages:
            data[(page - 1) * size:page * size] = b"\xa5" * size
        path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("kind", ["random", "text", "pages"])
@pytest.mark.parametrize("command", [["sweeps"], ["runs"], ["show", "1"], ["plot"], ["export"], RUN])
def test_damaged_database_is_one_line(kind: str, command: list[str], copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused at once: a damaged file is no other process's half-made database, and no retry mends it."""
    monkeypatch.setattr(storage.time, "sleep", no_wait)
    damaged(copy, kind)
    before = copy.read_bytes()
    out = ["--out", str(copy.parent / ("out.csv" if command == ["export"] else "plots"))]
    result = invoke(*command, *(out if command[0] in ("plot", "export") else []), "--db", url(copy))
    refused(result, f"database '{url(copy)}'")
    assert copy.read_bytes() == before


@pytest.mark.parametrize(
    "damage",
    [
        "update sweeps set \"values\" = 'not json'",
        "update runs set started_at = 'yesterday'",
        "update runs set config = '{'",
    ],
)
@pytest.mark.parametrize("command", [["sweeps"], ["runs"], ["show", "1"], ["plot"]])
def test_damaged_values_in_rows_are_one_line(damage: str, command: list[str], copy: Path) -> None:
    with sqlite3.connect(copy) as raw:
        raw.execute(damage)
    result = invoke(*command, *(["--out", str(copy.parent / "plots")] if command == ["plot"] else []), "--db", url(copy))
    if result.exit_code == 0:  # this command never reads the damaged column
        return
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith((f"error: database '{url(copy)}' holds a value that cannot be read", "error: stored run config")), line


def test_plot_out_naming_a_file_is_refused(copy: Path) -> None:
    target = copy.parent / "figure.png"
    target.write_text("keep me")
    refused(invoke("plot", "--out", str(target), "--db", url(copy)), f"--out {target} is a file")
    reproduce = ["reproduce", "fig3a", "--steps", "1200", "--seeds", "1", "--workers", "1", "--out", str(target)]
    refused(invoke(*reproduce, "--db", url(copy)), f"--out {target / 'fig3a'}: cannot write there")
    assert target.read_text() == "keep me" and rows(copy) == 2


def test_export_out_naming_a_folder_is_refused(copy: Path) -> None:
    refused(invoke("export", "--out", str(copy.parent), "--db", url(copy)), f"--out {copy.parent} is a folder")


def test_export_never_overwrites_without_force_nor_the_database(copy: Path) -> None:
    target = copy.parent / "curves.csv"
    target.write_text("keep me")
    refused(invoke("export", "--out", str(target), "--db", url(copy)), "exists", "--force")
    assert target.read_text() == "keep me"
    assert invoke("export", "--out", str(target), "--force", "--db", url(copy)).exit_code == 0
    assert target.read_text() != "keep me"
    before = copy.read_bytes()
    for name in ("ppdac.db", "ppdac.db-wal"):
        refused(invoke("export", "--out", str(copy.parent / name), "--force", "--db", url(copy)), "is the database")
    summary = copy.parent / "s-summary.csv"
    summary.write_text("keep me")
    refused(invoke("export", "--sweep", "1", "--out", str(copy.parent / "s.csv"), "--db", url(copy)), f"{summary} exists")
    assert summary.read_text() == "keep me" and not (copy.parent / "s.csv").exists()
    assert copy.read_bytes() == before


def test_plot_never_writes_over_the_database(copy: Path) -> None:
    db = copy.rename(copy.parent / "coin2.csv")
    before = db.read_bytes()
    refused(invoke("plot", "--format", "csv", "--out", str(db.parent), "--db", url(db)), "coin2.csv is the database")
    assert db.read_bytes() == before


def test_a_write_lock_held_too_long_is_one_line(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PPDAC_DB_TIMEOUT", "0.2")
    before = rows(copy)
    with writes_held(str(copy), for_s=0):
        refused(invoke(*RUN, "--db", url(copy)), "is locked", "0.2 s", "PPDAC_DB_TIMEOUT")
        refused(invoke(*SWEEP, "--values", "5", "--db", url(copy)), "is locked")
    assert rows(copy) == before


def test_bad_busy_timeout_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PPDAC_DB_TIMEOUT", "soon")
    (tmp_path / "x.db").touch()  # an empty file is an empty SQLite database
    refused(invoke("runs", "--db", url(tmp_path / "x.db")), "PPDAC_DB_TIMEOUT='soon'", "allowed")


@pytest.mark.parametrize(
    "command",
    [
        RUN,
        [*SWEEP, "--values", "0"],
        ["reproduce", "fig3a", "--steps", "1200", "--seeds", "1", "--workers", "1"],
    ],
)
def test_settings_beyond_memory_are_refused_before_anything_is_written(command: list[str], tmp_path: Path) -> None:
    toml = tmp_path / "huge.toml"
    toml.write_text((REPO / "experiments.toml").read_text().replace("height = 9", "height = 1_000_000"))
    db = tmp_path / "x.db"
    out = ["--out", str(tmp_path / "p")] if command[0] == "reproduce" else []
    result = invoke(*command, "--config", str(toml), "--db", url(db), *out)
    refused(result, "height 1000000", "GiB of memory", "available")
    assert not db.exists() and not (tmp_path / "checkpoints").exists()
    refused(invoke(*RUN, "--set", "env.height=100000", "--db", url(db)), "GiB of memory")
    assert not db.exists()


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        ([*SWEEP[:-2], "--values", "0", "--workers", str(10**20)], "--workers 100000000000000000000; allowed"),
        ([*SWEEP[:2], "--seeds", str(10**20), "--values", "0"], "--seeds 100000000000000000000; allowed"),
        (["reproduce", "fig3a", "--seeds", "100000"], "--seeds 100000; allowed"),
        (["reproduce", "fig3a", "--workers", "0"], "--workers 0; allowed"),
        (["bench", "--steps", str(10**30)], "2**63 - 1"),
        (["bench", "--processes", str(10**6)], "--processes 1000000; allowed"),
        (["bench", "--processes", "3", "--runs", "2"], "--processes 3 for --runs 2; allowed: at most one process per run"),
    ],
)
def test_counts_beyond_reason_are_refused_up_front(command: list[str], expected: str, tmp_path: Path) -> None:
    db = ["--db", url(tmp_path / "x.db")] if command[0] != "bench" else []
    refused(invoke(*command, *db), expected)
    assert not (tmp_path / "x.db").exists()


def test_a_large_lbf_grid_is_checked_at_once_and_refused_for_memory(tmp_path: Path) -> None:
    command = ["run", "--algo", "iac", "--env", "lbf2", *TINY, "--set", "env.size=1000000", "--db", url(tmp_path / "x.db")]
    refused(invoke(*command), "size 1000000", "GiB of memory")
    assert not (tmp_path / "x.db").exists()


# Rejected input leaves no rows

@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ("nan", "nan is not finite"),
        ("inf", "inf is not finite"),
        ("1e400", "inf is not finite"),
        ("-1", "lam = -1.0; allowed: a number >= 0"),
        (",,", "gives no value"),
        ("", "gives no value"),
        ("0,0.5,0", "0 is repeated"),
        ("0,x", "--values '0,x'"),
    ],
)
def test_bad_sweep_values_write_nothing(values: str, expected: str, copy: Path) -> None:
    refused(invoke(*SWEEP, "--values", values, "--db", url(copy)), expected)
    assert rows(copy, "sweeps") == 1 and rows(copy) == 2


def test_bad_trajectory_length_writes_nothing(copy: Path) -> None:
    result = invoke(*SWEEP[:1], "trajectory-length", *SWEEP[2:], "--values", "2.5", "--db", url(copy))
    refused(result, "trajectory_length = 2.5")
    assert rows(copy, "sweeps") == 1


def test_repeated_sweep_values_in_a_config_file_are_refused(tmp_path: Path) -> None:
    toml = tmp_path / "x.toml"
    toml.write_text((REPO / "experiments.toml").read_text().replace("values = [0, 0.25, 0.5, 1, 2]", "values = [0, 0.5, 0]"))
    refused(invoke("envs", "--config", str(toml)), "sweeps.rho.values", "distinct")


def test_ppdac_on_one_agent_is_refused_before_any_row(copy: Path) -> None:
    one = ["--set", "env.agents=1"]
    refused(invoke("run", "--algo", "ppdac", "--env", "coin2", *TINY, *one, "--db", url(copy)), ">= 2 agents")
    refused(invoke(*SWEEP, "--values", "0", "--env", "coin1_selfish", "--db", url(copy)), ">= 2 agents")
    assert rows(copy) == 2 and rows(copy, "sweeps") == 1


# Paths

@pytest.mark.parametrize("name", ["../escape", "a/b", ".hidden", "", "x y"])
def test_preset_names_that_are_not_file_names_are_refused(name: str, tmp_path: Path) -> None:
    toml = tmp_path / "x.toml"
    toml.write_text((REPO / "experiments.toml").read_text().replace("[envs.coin2]", f'[envs."{name}"]', 1))
    refused(invoke("envs", "--config", str(toml)), "bad preset name", "allowed")


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"env_name": "../../escape"}, "env_name = '../../escape'; allowed: a preset name"),
        ({"algo": "dqn"}, "algo = 'dqn'; allowed: iac, seac, ppdac"),
        ({"train": None}, "not a run configuration"),
    ],
)
def test_stored_configs_are_checked_when_read_back(change: dict, expected: str) -> None:
    stored = json.loads(load_experiments(REPO / "experiments.toml").resolve("iac", "coin2").to_json())
    stored = {k: v for k, v in (stored | change).items() if v is not None}
    with pytest.raises(ConfigError, match=re.escape(expected)):
        RunConfig.from_json(json.dumps(stored))


def test_names_from_the_database_cannot_lead_outside_the_output_folder(copy: Path) -> None:
    with sqlite3.connect(copy) as raw:
        raw.execute("update runs set env = '../../escape' where sweep_id is null")
        raw.execute("update sweeps set param = '../../../up', env = '/abs'")
    out = copy.parent / "plots"
    result = invoke("plot", "--format", "all", "--out", str(out), "--db", url(copy))
    assert result.exit_code == 0, result.output
    written = {p for p in copy.parent.parent.rglob("*") if p.is_file() and not p.name.startswith(copy.name)}
    assert written and all(p.parent == out for p in written), written
    assert len(written) == 8


# Passwords

class PasswordSQLite(SQLiteDialect_pysqlite):
    """SQLite behind a URL with a user and password, as a server database's URL has them."""

    supports_statement_cache = True

    def create_connect_args(self, url: URL):  # type: ignore[no-untyped-def]
        return super().create_connect_args(URL.create(url.drivername, database=url.database, query=url.query))


registry.register("sqlite.withpassword", __name__, "PasswordSQLite")


def test_passwords_are_masked_everywhere(copy: Path) -> None:
    secret = f"sqlite+withpassword://ann:hunter2@localhost/{copy}"
    for command in (["show", "1"], ["export", "--out", str(copy.parent / "c.csv")], [*SWEEP, "--values", "0"]):
        result = invoke(*command, "--db", secret)
        assert result.exit_code == 0 and "hunter2" not in result.output, (command, result.output)
    printing_the_url = [
        ["runs"], ["sweeps"], ["show", "99"], ["resume", "99"], ["plot", "--env", "maze"],
        ["plot", "--sweep", "9"], ["export", "--out", str(copy)], RUN,
    ]
    for command in printing_the_url:
        result = invoke(*command, "--db", secret)
        assert "hunter2" not in result.output, (command, result.output)
        assert "ann:***@localhost" in result.output, (command, result.output)
    for bad in ("postgresql://ann:hunter2@localhost:1/x", "nonsense://ann:hunter2@", "sqlite://ann:hunter2@/x.db"):
        result = invoke("runs", "--db", bad)
        refused(result, "ann:***@")
        assert "hunter2" not in result.output
