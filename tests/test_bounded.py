"""Inputs that once hung, ran for minutes or grew without bound: each now runs in bounded time or is one line."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from ppdac_core.config import MOST_STACK, ConfigError, Experiments
from ppdac_core.running.sweep import pack
from tests.conftest import REPO, invoke, refused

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


def test_a_grid_beyond_what_one_command_may_plan_is_refused_before_resolving_a_run(tmp_path: Path) -> None:
    """10^4 points x 3 seeds planned for minutes before the first run; the size is known from the axes alone."""
    values = ",".join(str(i / 1000) for i in range(1000))
    result = invoke("sweep", "grid", "--param", f"lam={values}", "--param", "zeta=0,0.2,0.4", "--steps", "2000",
                    "--db", f"sqlite:///{tmp_path / 'g.db'}")
    refused(result, "3,000 points x 3 seeds = 9,000 runs; allowed: at most 2,000 runs in one command")
    assert not (tmp_path / "g.db").exists()


def test_no_job_stacks_more_than_its_limit(experiments: Experiments) -> None:
    """1,000 stackable runs went to one worker as one stack, which the memory check counted as one run."""
    wanted = [(0.0, experiments.resolve("ppdac", "coin2", {"seed": seed})) for seed in range(1, 41)]
    jobs = pack(wanted, workers=1)
    assert [len(job.configs) for job in jobs] == [14, 13, 13]
    assert sorted(c for job in jobs for c in job.configs) == sorted(c.to_json() for _, c in wanted)


def test_the_memory_check_counts_a_whole_stack(experiments: Experiments, monkeypatch: pytest.MonkeyPatch) -> None:
    import ppdac_core.running.resources as resources

    configs = [experiments.resolve("ppdac", "coin2", {"seed": seed}) for seed in range(1, 41)]
    one = sum(resources.memory_parts(configs[:1]).values())
    stack = sum(resources.memory_parts(configs[:MOST_STACK]).values())
    monkeypatch.setattr(resources, "available_memory", lambda: (one + stack) // 2)
    resources.check_memory(configs[:1])
    with pytest.raises(ConfigError, match=f"per stack of {MOST_STACK} runs"):
        resources.check_memory(configs)


@pytest.mark.parametrize(("url", "shown", "hidden"), [
    ("postgresql://u:pa@zq@localhost/db", "postgresql://u:***@localhost/db", "zq"),
    ("postgresql://localhost/db?password=hunter2&sslmode=require", "password=***&sslmode=require", "hunter2"),
    ("mysql://u:secret@localhost:abc/db", "mysql://u:***@localhost:abc/db", "secret"),
])
def test_passwords_never_show_in_any_part_of_a_url(url: str, shown: str, hidden: str) -> None:
    result = invoke("runs", "--db", url)
    refused(result, shown)
    assert hidden not in result.stderr.replace(shown, "")


@pytest.mark.parametrize(("url", "expected"), [
    ("mysql://u@localhost:abc/db", "is not a database URL (invalid literal"),
    ("sqlite:////", "names a folder"),
])
def test_malformed_urls_are_one_line(url: str, expected: str) -> None:
    refused(invoke("runs", "--db", url), expected)
    refused(invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "100", "--db", url), expected)


@pytest.mark.slow
def test_bench_measures_an_environment_that_only_its_config_file_has(tmp_path: Path) -> None:
    """The measuring processes reloaded the default experiments.toml: an environment of --config was unknown to
    them, a traceback, and its network and env sizes were the default's. Under the default settings (Table 1's)
    SEAC updates every 100 steps: 15 updates in the 1,500 timed steps after the warm-up."""
    text = (REPO / "experiments.toml").read_text()
    start = text.index("[envs.coin2]")
    block = text[start:text.index("\n[", start + 1)].replace("[envs.coin2]", "[envs.mine]")
    config = tmp_path / "mine.toml"
    config.write_text(f"{text}\n{block}\n")
    result = invoke("bench", "--algo", "seac", "--env", "mine", "--config", str(config), "--steps", "1500",
                    "--repeats", "1", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["env"], report["settings"], report["updates"]) == ("mine", "paper", 15)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here")
def test_an_output_on_a_full_device_is_one_line(recorded_db: str) -> None:
    refused(invoke("export", "--out", "/dev/full", "--force", "--db", recorded_db), "cannot write /dev/full",
            "No space left on device")


@pytest.mark.parametrize("command", [["plot"], ["export"], ["show", "1"], ["compare", "run=1", "run=1"]],
                         ids=lambda c: c[0])
def test_a_text_where_a_number_belongs_is_named_as_damage(command: list[str], recorded_db: str) -> None:
    """SQLite keeps any value in any column: a text return ended in a traceback inside a plot or a table."""
    with sqlite3.connect(recorded_db.removeprefix("sqlite:///")) as raw:
        raw.execute("update evaluations set mean_return = 'abc' where id = 1")
    extra = ["--out", str(Path(recorded_db.removeprefix("sqlite:///")).parent / "out")] if command[0] == "plot" else []
    refused(invoke(*command, *extra, "--db", recorded_db), "evaluation 1 of run 1 holds mean_return = 'abc', not a number")


@pytest.fixture
def recorded_db(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'r.db'}"
    assert invoke(*RUN, "--eval-every", "50", "--db", url).exit_code == 0
    return url


def test_ctrl_c_while_the_command_starts_is_one_line() -> None:
    """SIGINT during the second of imports surfaced as a KeyboardInterrupt traceback from inside an import.
    The signal is sent as typer's first module starts to load, deep inside the CLI's imports, however fast
    the machine: a timer fell after the imports on a fast one."""
    code = ("import os, signal, sys\n"
            "def hook(event, args):\n"
            "    if event == 'import' and args[0].startswith('typer'):\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "sys.addaudithook(hook)\n"
            "from ppdac_cli.entry import main; main()")
    out = subprocess.run([sys.executable, "-c", code, "envs"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 130, out.stderr
    assert out.stderr.strip() == "error: interrupted while starting; nothing was written"
