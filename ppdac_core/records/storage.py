"""The run repository: every read and write of the results database, and its creation and migration.

Every evaluation is committed the moment it is measured, so a crash loses at
most the work since the last one. The default is an SQLite file under results/;
any SQLAlchemy URL works. The tables are `models`, connections `engine`, the
liveness of processes `processes`; their names are re-exported here, the
records layer's one interface.
"""

from __future__ import annotations

import json
import math
import os
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import (
    ColumnElement,
    String,
    and_,
    create_engine,
    delete,
    func,
    insert,
    inspect,
    select,
    text,
    type_coerce,
    update,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, selectinload
from sqlalchemy.orm.attributes import set_committed_value

from ppdac_core import __version__
from ppdac_core.config import INT64, RunConfig
from ppdac_core.records.engine import (
    DEFAULT_URL, CheckpointError, DatabaseError, checkpoint_dir_for, display_url, first_line, make_engine, read_only,
    sqlite_file,
)
from ppdac_core.records.models import (
    RUN_STATUSES, Base, Evaluation, Meta, NewRun, PolicyEvaluation, PrivacyAccount, Run, Sweep, utcnow,
)
from ppdac_core.records.processes import (
    HOST, STALE_AFTER_S, WRITER_MARK, is_stale, mark_is_dead, process_alive, process_gone, process_started,
    writer_mark,
)

__all__ = [
    "DEFAULT_URL", "HOST", "MAX_ID", "RUN_STATUSES", "SCHEMA_VERSION", "STALE_AFTER_S", "CheckpointError", "Database",
    "DatabaseError", "EvalResult", "Evaluation", "EvaluationRow", "Meta", "NewRun", "PolicyEvaluation",
    "PrivacyAccount", "Run", "RunsTaken", "StoredEvaluation", "Sweep", "TakenOver", "checkpoint_dir_for", "display_url",
    "first_line", "is_stale",
    "lock", "process_alive", "process_started", "sqlite_file", "utcnow",
]

SCHEMA_VERSION = 3
"""Every schema change so far adds nullable columns (and tables), which opening a database brings forward."""
MAX_ID = INT64[1]
"""The largest row id a database holds; a larger one names no row."""


class _BeingCreated(RuntimeError):
    """ppdac's tables seen in the moment between another process creating them and marking them: look again."""


class RunsTaken(DatabaseError):
    """Runs this process was about to train that another live process is training, or that have finished."""

    def __init__(self, configs: set[str], run_ids: Sequence[int]) -> None:
        super().__init__(f"runs {', '.join(map(str, run_ids))} are already trained by another process or finished")
        self.configs = configs
        """The configurations (as JSON) that are taken."""


TASK_MARK = "task:"
"""Key prefix of the meta rows by which a cluster task says which process runs it: task:TOKEN -> JSON of its pid,
host, driver (PID:HOST) and time."""


class TakenOver(DatabaseError):
    """Runs this process trains that another process has since resumed (their node was declared lost): this
    process must stop writing them. Nothing of the write that found it out is kept."""

    def __init__(self, run_ids: Sequence[int]) -> None:
        super().__init__(f"runs {', '.join(map(str, run_ids))} were taken over by another process; this one stopped "
                         "without writing them further")
        self.run_ids = list(run_ids)


def _owned(run_ids: Sequence[int]) -> ColumnElement[bool]:
    """Rows of `run_ids` that this process still trains: running, under its host and process id."""
    return and_(Run.id.in_(run_ids), Run.status == "running", Run.host == HOST, Run.pid == os.getpid())


def _fence(session: Session, run_ids: Sequence[int]) -> None:
    """TakenOver, with the session's transaction rolled back, unless this process still trains all of `run_ids`."""
    owned = set(session.scalars(select(Run.id).where(_owned(run_ids))))
    if owned != set(run_ids):
        session.rollback()
        raise TakenOver(sorted(set(run_ids) - owned))


def _mark_writer(session: Session) -> None:
    """Record, in the session's transaction, that this process writes runs from now (see `_check_writers`)."""
    session.merge(Meta(key=writer_mark(), value=utcnow().isoformat(" ", "seconds")))


@dataclass(frozen=True)
class Found:
    """What a read-only look at a database found: its tables' columns, ppdac's schema version and the database's id."""

    tables: dict[str, set[str]]
    version: int | None
    db_id: str | None
    meta_rows: int = 0

    def being_created(self) -> bool:
        """Whether this is the one moment of ppdac creating a database: `meta` made, its first rows not yet committed.

        ppdac creates `meta` alone and commits the schema version and id before any other table,
        so tables of any other name, or a `meta` with rows but no version, are someone else's.
        """
        return self.tables.keys() == {"meta"} and self.meta_rows == 0 and self.version is None

    def lacking(self) -> bool:
        """Whether a table or column of today's schema is missing (a migration has something to add)."""
        return any(table.name not in self.tables or {c.name for c in table.columns} - self.tables[table.name]
                   for table in Base.metadata.sorted_tables)


@dataclass(frozen=True)
class EvalResult:
    """What one evaluation measured."""

    episodes: int
    mean_return: float
    std_return: float
    agent_returns: list[float]


@dataclass(frozen=True)
class EvaluationRow:
    """One run's share of a group's evaluation: what it measured, its training diagnostics and privacy account."""

    run_id: int
    result: EvalResult
    diagnostics: dict[str, Any]
    accounts: Sequence[dict[str, float]] = ()


@dataclass(frozen=True, slots=True)
class StoredEvaluation:
    """An evaluation as `Database.runs` reads it: the row's values without the ORM's bookkeeping, and its two JSON
    columns decoded only when read. Both made reading a campaign's 10^5 evaluations (for a plot or a table)
    several times slower than the query itself."""

    id: int
    run_id: int
    step: int
    episodes: int
    mean_return: float
    std_return: float
    wall_time: float
    stored_agent_returns: str | list[float]
    stored_diagnostics: str | dict[str, Any] | None

    @property
    def agent_returns(self) -> list[float]:
        """Each agent's mean return."""
        return _decoded(self.stored_agent_returns)

    @property
    def diagnostics(self) -> dict[str, Any]:
        """Training diagnostics averaged since the previous evaluation."""
        return _decoded(self.stored_diagnostics) or {}


def _decoded(value: Any) -> Any:
    """A JSON column read as text: SQLite gives the text, a server's driver may give it decoded already."""
    return json.loads(value) if isinstance(value, str) else value


STORED_EVALUATION_COLUMNS = ("id", "run_id", "step", "episodes", "mean_return", "std_return", "wall_time")
"""The columns a `StoredEvaluation` takes as they are, in its fields' order; the two JSON columns follow."""


MIGRATE_ATTEMPTS = 10
"""Tries at creating or updating the schema: processes that open one new database at once race to create it."""

MERGED_MARK = "merged:"
"""Meta key prefix under which a database records each database merged into it (by that database's id)."""


def _columns(model: type[Base], own: Iterable[str]) -> tuple[str, ...]:
    """The columns of `model` a merge copies: all but those that are the receiving database's `own`."""
    return tuple(c.key for c in model.__table__.columns if c.key not in set(own))


RUN_COPIED = _columns(Run, ("id", "status", "sweep_id", "checkpoint", "member", "policy", "pid", "error"))
"""A run's columns a merge copies; its id, sweep, checkpoint, policy file and process are the receiver's own."""
EVALUATION_COPIED = _columns(Evaluation, ("id", "run_id"))
PRIVACY_COPIED = _columns(PrivacyAccount, ("run_id",))
POLICY_EVALUATION_COPIED = _columns(PolicyEvaluation, ("id", "run_id"))
SWEEP_COPIED = _columns(Sweep, ("id",))

IDS_PER_QUERY = 900
"""Run ids bound in one IN list: under SQLite's oldest limit of 999 variables a statement."""


class Database:
    """A connection to the results database; creates the schema on first use.

    With `create` false (commands that only read, or act on runs already
    recorded) a SQLite file that does not exist is a DatabaseError, so a
    mistyped --db is named rather than left behind as a new empty database.
    """

    def __init__(self, url: str = DEFAULT_URL, create: bool = True, readonly: bool = False, given_as: str = "--db") -> None:
        self.url = url
        self.given_as = given_as
        """Where the user gave the URL (--db, or an argument such as SRC), as errors name it."""
        self.create = create
        self.readonly = readonly
        """Commands that only read open an SQLite file read-only: a reader needs no write permission and never
        folds the WAL into the main file, so a log left by a killed writer stays there to be seen."""
        self.engine = make_engine(url, create, readonly, given_as)
        self.file = sqlite_file(url)
        wal = self.file.with_name(self.file.name + "-wal") if self.file is not None else None
        self.wal_present = wal is not None and wal.exists() and wal.stat().st_size > 0
        for attempt in range(MIGRATE_ATTEMPTS):
            try:
                self._migrate(last=attempt == MIGRATE_ATTEMPTS - 1)
                break
            except (SQLAlchemyError, _BeingCreated) as err:
                if attempt == MIGRATE_ATTEMPTS - 1 or not _racing(err):
                    raise _unusable(url, err, given_as) from None
                time.sleep(0.1)
        self.warnings = self._check_writers()
        """What a user should know before trusting this database's contents (a lost write-ahead log)."""

    def _migrate(self, last: bool = True) -> None:
        """Decide from a read-only look whether this is ppdac's database, then write only if it needs it.

        A database with tables of its own but no ppdac schema version is
        refused before anything is written, whatever its tables are named; an
        empty one becomes ppdac's only for a command that creates databases;
        one from a newer ppdac is refused; an older one is brought forward by
        creating the tables and columns it lacks. A current database is only read.
        """
        found = self._look()
        shown = display_url(self.url)
        if not found.tables and not self.create:
            raise DatabaseError(f"{self.given_as} {shown!r} is empty, not a ppdac database; allowed: an existing ppdac database "
                                "(run, sweep and reproduce create one)")
        if found.being_created() and not last:
            raise _BeingCreated("ppdac's meta table without its schema version: another process is creating it")
        if found.tables and found.version is None:
            raise DatabaseError(
                f"database {shown!r} holds other tables ({', '.join(sorted(found.tables)[:5])}) and is not a ppdac "
                f"database (it has no ppdac schema version); ppdac changes nothing in it: give a new or a ppdac database"
            )
        if found.version is not None and found.version > SCHEMA_VERSION:
            raise DatabaseError(
                f"database {shown!r} has schema version {found.version}, written by a newer ppdac; "
                f"this ppdac {__version__} reads versions up to {SCHEMA_VERSION}"
            )
        for table in Base.metadata.sorted_tables:
            present = found.tables.get(table.name)
            missing = [c.name for c in table.columns if present is not None and c.name not in present and not c.nullable]
            if missing:
                raise DatabaseError(f"database {shown!r}: table {table.name} lacks the required column {missing[0]}; "
                                    "it is not a ppdac database and is left as it is")
        if found.db_id is not None and found.version == SCHEMA_VERSION and not found.lacking():
            self.db_id = found.db_id
            return
        engine = make_engine(self.url, self.create, False, self.given_as) if self.readonly else self.engine
        try:
            if engine.dialect.name == "sqlite":  # set once, kept by the file: writers no longer block readers
                with engine.connect() as conn:
                    conn.exec_driver_sql("PRAGMA journal_mode = WAL")
            Base.metadata.create_all(engine, tables=[Meta.__table__])  # first: it marks the other tables ppdac's
            with Session(engine) as session:
                session.merge(Meta(key="schema_version", value=str(SCHEMA_VERSION)))
                if session.get(Meta, "db_id") is None:
                    session.add(Meta(key="db_id", value=uuid.uuid4().hex))
                session.commit()
                self.db_id = session.get_one(Meta, "db_id").value
            """This database's own identity: checkpoints and policies carry it, so no other database's are used."""
            Base.metadata.create_all(engine)
            _add_missing_columns(engine, self.url)
        finally:
            if engine is not self.engine:
                engine.dispose()

    def _look(self) -> Found:
        """What the database holds, read without writing (an SQLite file through a read-only connection)."""
        path = self.file
        if path is not None and (not path.exists() or path.stat().st_size == 0):
            return Found({}, None, None)
        engine = self.engine
        if path is not None and not self.readonly:
            engine = create_engine("sqlite://", creator=read_only(path))
        try:
            inspector = inspect(engine)
            tables = {name: {c["name"] for c in inspector.get_columns(name)} for name in inspector.get_table_names()}
            facts: dict[str, str] = {}
            rows = 0
            if "meta" in tables:
                with engine.connect() as conn:
                    rows = conn.execute(select(func.count()).select_from(text("meta"))).scalar_one()
                    if {"key", "value"} <= tables["meta"]:
                        facts = {str(k): str(v) for k, v in conn.execute(
                            select(Meta.key, Meta.value).where(Meta.key.in_(("schema_version", "db_id"))))}
        finally:
            if engine is not self.engine:
                engine.dispose()
        raw = facts.get("schema_version")
        if raw is not None and not raw.isdigit():
            raise DatabaseError(f"database {display_url(self.url)!r}: its meta table is damaged (schema version "
                                f"{raw[:40]!r}, not a number)")
        return Found(tables, int(raw) if raw is not None else None, facts.get("db_id"), rows)

    def _check_writers(self) -> list[str]:
        """Warnings about the write-ahead log, from the marks writers leave in meta until they close.

        A writer marks itself (and folds the log into the main file) when it
        starts runs, and unmarks itself when it has closed them. A mark of a
        process that is gone, with no log beside the file, means what that
        process committed since it started lives in a log that was deleted or
        never copied. A writing command records that, so it stays said.
        """
        if self.file is None:
            return []
        with self.engine.connect() as conn:
            marks = dict(conn.execute(select(Meta.key, Meta.value).where(
                Meta.key.startswith(WRITER_MARK, autoescape=True) | (Meta.key == "wal_lost"))).all())
        lost = marks.pop("wal_lost", None)
        dead = {key: since for key, since in marks.items() if mark_is_dead(key, since)}
        if dead and not self.wal_present:
            key, since = min(dead.items(), key=lambda item: item[1])
            pid, host = key.removeprefix(WRITER_MARK).split(":", 1)
            lost = (f"its write-ahead log {self.file.name}-wal is missing, yet process {pid} on {host}, which wrote "
                    f"to it from {since} UTC, never closed it: what it committed since may be lost")
        if dead and not self.readonly:
            with self.session() as session:
                session.execute(delete(Meta).where(Meta.key.in_(dead)))
                if lost is not None:
                    session.merge(Meta(key="wal_lost", value=lost[:256]))
                session.commit()
        return [f"database {display_url(self.url)!r}: {lost}"] if lost else []

    def checkpoint_wal(self) -> None:
        """Fold an SQLite database's write-ahead log into its main file, so the .db alone holds what is committed.

        PASSIVE: as much as no other process's open snapshot holds back, without waiting. A blocking
        checkpoint would stall every closing group of a sweep behind the other workers' writes.
        """
        if self.file is not None and not self.readonly:
            with self.engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)")

    def release(self) -> None:
        """This process has closed its runs here: drop its writer's mark once none is left running, fold the log."""
        with self.session() as session:
            mine = session.scalar(select(func.count()).select_from(Run).where(
                Run.status == "running", Run.host == HOST, Run.pid == os.getpid()))
            if not mine:
                session.execute(delete(Meta).where(Meta.key == writer_mark()))
                session.commit()
        self.checkpoint_wal()

    @property
    def checkpoint_dir(self) -> Path:
        """Checkpoints live beside an SQLite file, else under $PPDAC_FILES/checkpoints (default results/)."""
        return checkpoint_dir_for(self.url)

    @property
    def policy_dir(self) -> Path:
        """Finished runs' final policies, beside the checkpoints."""
        return self.checkpoint_dir.parent / "policies"

    def file_stem(self, run_id: int) -> str:
        """The name stem of run `run_id`'s files: unique across databases sharing a folder."""
        return f"{self.db_id[:12]}-run-{run_id}"

    def heartbeat(self, run_ids: Sequence[int]) -> None:
        """Say the runs are alive (a run whose heartbeat stops is shown as stale)."""
        with self.session() as session:
            _fence(session, run_ids)
            session.execute(update(Run).where(Run.id.in_(run_ids)).values(heartbeat_at=utcnow()))
            session.commit()

    def close_dead_runs(self) -> list[int]:
        """Mark interrupted every run still called running whose process is gone; returns their ids."""
        with self.session() as session:
            dead = [run for run in session.scalars(select(Run).where(Run.status == "running")) if is_stale(run)]
            for run in dead:
                run.status, run.finished_at = "interrupted", utcnow()
                run.error = f"its process ({run.pid} on {run.host}) stopped without closing it"
            session.commit()
            return [run.id for run in dead]

    def note_not_resumed(self, run_ids: Sequence[int], reason: str) -> None:
        """Say on a stopped attempt why it was started again rather than resumed (`ppdac runs` shows it)."""
        with self.session() as session:
            session.execute(
                update(Run).where(Run.id.in_(run_ids), Run.status.in_(("interrupted", "failed")))
                .values(error=f"not resumed: {reason}"[:2000])
            )
            session.commit()

    def mark_task(self, token: str, driver: str) -> None:
        """Say that the cluster task `token`, sent by the process `driver` (PID:HOST), runs in this process, so that
        its driver can close the runs it leaves behind if the task's node is lost, and a later driver on the
        driver's host can close them if the driver itself was killed (the task's process may be on another host,
        where no one here can see it die)."""
        value = {"pid": os.getpid(), "host": HOST, "driver": driver, "since": utcnow().isoformat()}
        with self.session() as session:
            session.merge(Meta(key=f"{TASK_MARK}{token}", value=json.dumps(value)))
            session.commit()

    def release_task(self, token: str, reason: str | None = None) -> list[int]:
        """Forget the task `token`; with a `reason` (its node was lost), first close as interrupted, with that reason,
        the runs its process was training. Returns those runs' ids; their checkpoints let any node resume them, and
        the fence on every write stops the old process, should it still be alive, from writing them again."""
        with self.session() as session:
            lock(session)
            mark = session.get(Meta, f"{TASK_MARK}{token}")
            closed = [] if mark is None else _close_task(session, mark, reason)
            session.commit()
            return closed

    def release_orphaned_tasks(self) -> list[int]:
        """Close, as interrupted, the runs of cluster tasks whose driver was on this host and is gone: Ray stops a
        driver's tasks with it, wherever they ran. Returns those runs' ids."""
        with self.session() as session:
            if session.scalar(select(func.count()).select_from(Meta).where(Meta.key.startswith(TASK_MARK))) == 0:
                return []
            lock(session)
            closed: list[int] = []
            for mark in list(session.scalars(select(Meta).where(Meta.key.startswith(TASK_MARK)))):
                task = _task_of(mark)
                if task is None:
                    continue
                pid, host = task["driver"].split(":", 1)
                if host == HOST and process_gone(int(pid), datetime.fromisoformat(task["since"])):
                    reason = f"its driver (process {pid} on {host}) stopped, and Ray stopped its task with it"
                    closed += _close_task(session, mark, reason)
            session.commit()
            return closed

    def record_failed(self, configs: Sequence[str], sweep: tuple[int, Sequence[float]] | None, reason: str) -> None:
        """Record runs that could not even start (their node could not open this database) as failed, with the
        reason, so that `ppdac runs` says what happened where the node itself could not."""
        ids = self.start_runs(new_runs([RunConfig.from_json(text) for text in configs], sweep))
        for run_id in ids:
            self.finish_run(run_id, "failed", 0, 0.0, reason)

    def set_checkpoint(self, run_ids: Sequence[int], name: str) -> None:
        """Point the group's runs at their checkpoint file (a name in `checkpoint_dir`), each with its member index."""
        with self.session() as session:
            for member, run_id in enumerate(run_ids):
                run = session.get_one(Run, run_id)
                run.checkpoint, run.member = name, member
            session.commit()

    def checkpoint_path(self, run: Run) -> Path | None:
        """Where the run's checkpoint file is (names are relative to the database's folder), if it has one."""
        return self.checkpoint_dir / Path(run.checkpoint).name if run.checkpoint else None

    def stored_configs(self, run_ids: Sequence[int]) -> list[str]:
        """The runs' configurations as this database holds them ("" for a run it lacks): a checkpoint's and a
        policy's claim to be theirs is checked against these texts."""
        with self.session() as session:
            texts = dict(session.execute(select(Run.id, Run.config).where(Run.id.in_(run_ids))).all())
        return [texts.get(i, "") for i in run_ids]

    def sweep_of(self, run_id: int) -> tuple[int, float] | None:
        """The sweep a run belongs to and its swept value, if it belongs to one."""
        with self.session() as session:
            run = session.get(Run, run_id)
            if run is None or run.sweep_id is None or run.sweep_value is None:
                return None
            return run.sweep_id, run.sweep_value

    def checkpoint_group(self, name: str) -> list[Run]:
        """The runs that share the checkpoint file `name`, in their stacking order (member index)."""
        with self.session() as session:
            return list(session.scalars(select(Run).where(Run.checkpoint == name).order_by(Run.member)))

    def checkpoint_of(self, run_id: int) -> Path | None:
        """Where the run's checkpoint file is, if the run exists and has one."""
        with self.session() as session:
            run = session.get(Run, run_id)
            return self.checkpoint_path(run) if run is not None else None

    def set_policy(self, run_id: int, name: str) -> None:
        """Record the file (a name in `policy_dir`) that holds a finished run's final policy."""
        with self.session() as session:
            session.get_one(Run, run_id).policy = name
            session.commit()

    def delete_runs(self, run_ids: Sequence[int], sweep_id: int | None = None) -> list[Path]:
        """Remove runs with everything recorded of them (and the sweep, if given) in one transaction.

        Returns their checkpoint and policy files, for the caller to remove once the rows are gone.
        """
        with self.session() as session:
            runs = session.scalars(select(Run).where(Run.id.in_(run_ids))).all()
            files = [path for run in runs for path in (self.checkpoint_path(run),
                     self.policy_dir / Path(run.policy).name if run.policy else None) if path is not None]
            for run in runs:
                session.delete(run)
            if sweep_id is not None:
                session.execute(delete(Sweep).where(Sweep.id == sweep_id))
            session.commit()
        return list(dict.fromkeys(files))

    def thin(self, run_ids: Sequence[int], every: int, last: int) -> tuple[int, int]:
        """Drop the evaluations of finished runs that are neither at a multiple of `every` steps nor among each
        run's `last`, in one transaction; returns (evaluations removed, evaluations there were).

        The kept set is recorded with a run that lost evaluations. Thinning again keeps what both thinnings
        keep: multiples of the least common multiple of the two spacings, and the fewer last evaluations.
        """
        removed = total = 0
        with self.session() as session:
            lock(session)
            runs = session.scalars(select(Run).where(Run.id.in_(run_ids))).all()
            unfinished = [r.id for r in runs if r.status != "finished"]
            if unfinished:
                raise DatabaseError(f"run {unfinished[0]} has not finished; only finished runs are thinned "
                                    "(their curve is complete)")
            for run in runs:
                spacing = math.lcm(every, run.thinned_every or every)
                kept_last = min(last, run.thinned_last or last)
                total += session.scalar(select(func.count()).where(Evaluation.run_id == run.id)) or 0
                tail = session.scalars(select(Evaluation.step).where(Evaluation.run_id == run.id).order_by(
                    Evaluation.step.desc()).offset(kept_last - 1).limit(1)).first()
                gone = 0 if tail is None else session.execute(delete(Evaluation).where(
                    Evaluation.run_id == run.id, Evaluation.step < tail, Evaluation.step % spacing != 0)).rowcount
                if gone or run.thinned_every:  # a run that lost nothing keeps every evaluation it made: no record
                    run.thinned_every, run.thinned_last = spacing, kept_last
                removed += gone
            session.commit()
        return removed, total

    def size(self) -> int | None:
        """An SQLite database's size in bytes as its pages count it (what the file holds once its log is folded in:
        while other processes read, the main file keeps its old size a while); None for a server."""
        if self.file is None:
            return None
        with self.engine.connect() as conn:
            pages, page = (conn.exec_driver_sql(f"PRAGMA {name}").scalar_one() for name in ("page_count", "page_size"))
        return int(pages) * int(page)

    def compact(self) -> None:
        """Give an SQLite file's free pages back to the file system (VACUUM): deleted rows alone leave its size.

        In WAL mode the rewritten file is in the log until a checkpoint folds it in, hence the one after.
        """
        if self.file is not None:
            with self.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
                conn.exec_driver_sql("VACUUM")
            self.checkpoint_wal()

    def add_policy_evaluation(self, row: PolicyEvaluation) -> int:
        """Record a re-evaluation of a stored policy; returns its id."""
        with self.session() as session:
            session.add(row)
            session.commit()
            return row.id

    def reopen(self, run_ids: Sequence[int], step: int) -> None:
        """Mark runs running again from `step` in this process, dropping any evaluation recorded after it.

        Refused with RunsTaken, changing nothing, if one of them has finished or is running in a live
        process meanwhile (checked under the write lock, as in `start_runs`).
        """
        with self.session() as session:
            lock(session)
            _refuse_trained(session.scalars(select(Run).where(Run.id.in_(run_ids))))
            session.execute(delete(Evaluation).where(Evaluation.run_id.in_(run_ids), Evaluation.step > step))
            session.execute(
                update(Run).where(Run.id.in_(run_ids)).values(
                    status="running", steps_done=step, finished_at=None, error=None, heartbeat_at=utcnow(),
                    host=HOST, pid=os.getpid(),
                )
            )
            _mark_writer(session)
            session.commit()
        self.checkpoint_wal()

    def session(self) -> Session:
        return Session(self.engine, expire_on_commit=False)

    def start_runs(self, runs: Sequence[NewRun], exclusive: bool = False) -> list[int]:
        """Record new runs as running, in one transaction; returns their ids.

        With `exclusive`, nothing is written if a run of one of these configurations (in the same sweep)
        has finished or is running in a live process: RunsTaken says which. The check and the write hold
        the database's write lock together, so two processes that planned the same runs never both start one.
        """
        with self.session() as session:
            if exclusive:
                lock(session)
                wanted = {(r.config, r.sweep_id) for r in runs}
                existing = session.scalars(select(Run).where(Run.config.in_({c for c, _ in wanted})))
                _refuse_trained(r for r in existing if (r.config, r.sweep_id) in wanted)
            rows = [
                Run(
                    algo=r.algo, env=r.env, seed=r.seed, config=r.config, total_steps=r.total_steps,
                    status="running", heartbeat_at=utcnow(), sweep_id=r.sweep_id, sweep_value=r.sweep_value,
                    host=HOST, pid=os.getpid(), thinned_every=r.thinned_every, thinned_last=r.thinned_last,
                )
                for r in runs
            ]
            session.add_all(rows)
            _mark_writer(session)
            session.commit()
        self.checkpoint_wal()
        return [row.id for row in rows]

    def add_evaluations(self, step: int, wall_time: float, rows: Sequence[EvaluationRow]) -> None:
        """Commit the evaluations a group made at `step`, each run's progress and privacy account, in one
        transaction: one commit per evaluation instead of one per run, and the group's runs never disagree.

        Plain bulk statements, not the ORM's per-row merge and get: a sweep evaluating every 1,000 steps
        writes 10^4 times per run, and the ORM's SELECTs before each write were most of each write's cost.
        """
        if not rows:
            return
        run_ids = [row.run_id for row in rows]
        evaluations = [
            {
                "run_id": row.run_id, "step": step, "episodes": row.result.episodes,
                "mean_return": row.result.mean_return, "std_return": row.result.std_return,
                "agent_returns": row.result.agent_returns, "diagnostics": row.diagnostics, "wall_time": wall_time,
            }
            for row in rows
        ]
        accounts = [
            {"run_id": row.run_id, **{k: _finite(v) for k, v in account.items()}} for row in rows for account in row.accounts
        ]
        with self.session() as session:
            _fence(session, run_ids)
            session.execute(insert(Evaluation), evaluations)
            if accounts:
                session.execute(delete(PrivacyAccount).where(PrivacyAccount.run_id.in_(run_ids)))
                session.execute(insert(PrivacyAccount), accounts)
            session.execute(update(Run).where(Run.id.in_(run_ids)).values(steps_done=step, heartbeat_at=utcnow()))
            session.commit()

    def finish_run(
        self, run_id: int, status: str, steps_done: int, wall_time: float, error: str | None = None
    ) -> None:
        """Close a run with its final status and speed; one that another process has taken over stays its."""
        assert status in RUN_STATUSES, status
        with self.session() as session:
            run = session.get_one(Run, run_id)
            if (run.status, run.host, run.pid) != ("running", HOST, os.getpid()):
                return
            run.status = status
            run.steps_done = steps_done
            run.finished_at = utcnow()
            run.wall_time = wall_time
            run.steps_per_second = steps_done / wall_time if wall_time > 0 else None
            run.error = None if error is None else error.replace("\x00", "\\x00")  # a server's text holds no NUL
            session.commit()

    def runs(
        self,
        algo: str | None = None,
        env: str | None = None,
        evaluations: bool = True,
        ids: Sequence[int] | None = None,
    ) -> Sequence[Run]:
        """Runs in id order (only `ids` if given), with their evaluations loaded unless `evaluations` is false.

        Without evaluations a run is a row; with them a database of 10^7-step
        runs reads some 500 rows per run, so listing and selecting take runs
        without and load evaluations for the chosen ones only.
        """
        query = select(Run).order_by(Run.id)
        if evaluations:
            query = query.options(selectinload(Run.privacy))
        if algo is not None:
            query = query.where(Run.algo == algo)
        if env is not None:
            query = query.where(Run.env == env)
        with self.session() as session:
            if ids is None:
                found = session.scalars(query).all()
            else:
                wanted = sorted(set(ids))
                found = [
                    run for lo in range(0, len(wanted), IDS_PER_QUERY)
                    for run in session.scalars(query.where(Run.id.in_(wanted[lo:lo + IDS_PER_QUERY])))
                ]
            if evaluations:
                self._attach_evaluations(session, found)
        if evaluations:
            self._check_numbers(found)
        return found

    @staticmethod
    def _attach_evaluations(session: Session, runs: Sequence[Run]) -> None:
        """Give each run its evaluations in step order, read as plain rows (`StoredEvaluation`)."""
        table = Evaluation.__table__
        columns = [table.c[name] for name in STORED_EVALUATION_COLUMNS]
        columns += [type_coerce(table.c.agent_returns, String), type_coerce(table.c.diagnostics, String)]
        found: dict[int, list[StoredEvaluation]] = {run.id: [] for run in runs}
        ids = sorted(found)
        for lo in range(0, len(ids), IDS_PER_QUERY):
            query = select(*columns).where(table.c.run_id.in_(ids[lo:lo + IDS_PER_QUERY]))
            for row in session.execute(query.order_by(table.c.run_id, table.c.step)):
                found[row[1]].append(StoredEvaluation(*row))
        for run in runs:
            set_committed_value(run, "evaluations", found[run.id])

    def _check_numbers(self, runs: Sequence[Run]) -> None:
        """A one-line DatabaseError for an evaluation whose numbers are not numbers (SQLite keeps any value in
        any column, and a text there used to end in a traceback deep in a plot)."""
        for run in runs:
            for e in run.evaluations:
                for name in ("step", "episodes", "mean_return", "std_return", "wall_time"):
                    value = getattr(e, name)
                    if not _is_number(value):
                        raise DatabaseError(f"database {display_url(self.url)!r}: evaluation {e.id} of run {run.id} "
                                            f"holds {name} = {str(value)[:40]!r}, not a number; it is damaged")

    def last_returns(self) -> dict[int, float]:
        """Each evaluated run's latest mean return, by run id, read without the other evaluations."""
        latest = select(Evaluation.run_id, func.max(Evaluation.step).label("step")).group_by(Evaluation.run_id).subquery()
        query = select(Evaluation.run_id, Evaluation.mean_return).join(
            latest, (Evaluation.run_id == latest.c.run_id) & (Evaluation.step == latest.c.step)
        )
        with self.session() as session:
            returns = {run_id: value for run_id, value in session.execute(query)}
        damaged = next(((i, v) for i, v in returns.items() if not _is_number(v)), None)
        if damaged is not None:
            raise DatabaseError(f"database {display_url(self.url)!r}: run {damaged[0]}'s latest evaluation holds "
                                f"mean_return = {str(damaged[1])[:40]!r}, not a number; it is damaged")
        return returns

    def sweeps(self) -> list[Sweep]:
        """Every recorded sweep and grid, oldest first."""
        with self.session() as session:
            return list(session.scalars(select(Sweep).order_by(Sweep.id)))

    def sweep_id(self, wanted: Sweep) -> int:
        """The id of the recorded sweep (or grid) with `wanted`'s settings, values, seeds and axes; else `wanted`'s,
        added now. Under the write lock: two processes planning one sweep at once find one row, not make two."""
        with self.session() as session:
            lock(session)
            found = _recorded_sweep(session, wanted)
            if found is not None:
                return found.id
            session.add(wanted)
            session.commit()
            return wanted.id

    def sweep_runs(self, sweep_id: int) -> list[Run]:
        """A sweep's runs, oldest attempt first."""
        with self.session() as session:
            return list(session.scalars(select(Run).where(Run.sweep_id == sweep_id).order_by(Run.id)))

    def attempts(self, configs: Iterable[str], sweep_id: int | None = None) -> list[Run]:
        """Every recorded run of these configurations (within the sweep, if one is named), the furthest first."""
        with self.session() as session:
            query = select(Run).where(Run.config.in_(set(configs)))
            if sweep_id is not None:
                query = query.where(Run.sweep_id == sweep_id)
            return list(session.scalars(query.order_by(Run.steps_done.desc(), Run.id)))

    def finished_runs(self) -> list[Run]:
        """Every finished run with all that is recorded of it (evaluations, privacy accounts, policy evaluations
        and its sweep), oldest first: what `ppdac merge` copies."""
        query = select(Run).where(Run.status == "finished").order_by(Run.id).options(
            selectinload(Run.evaluations), selectinload(Run.privacy), selectinload(Run.policy_evaluations),
            selectinload(Run.sweep),
        )
        with self.session() as session:
            found = list(session.scalars(query))
        self._check_numbers(found)
        return found

    def unfinished_count(self) -> int:
        """Runs not finished (running, failed, interrupted): a merge leaves them to finish where they ran."""
        with self.session() as session:
            return session.scalar(select(func.count()).select_from(Run).where(Run.status != "finished")) or 0

    def merged_from(self, db_id: str) -> str | None:
        """When the database of id `db_id` was merged into this one (`ppdac merge`), if it was."""
        with self.session() as session:
            row = session.get(Meta, MERGED_MARK + db_id)
            return row.value if row is not None else None

    def merge(
        self, source_id: str, runs: Sequence[Run], write_files: Callable[[Mapping[int, int]], list[Path]]
    ) -> dict[int, int]:
        """Copy another database's finished `runs` (loaded with their evaluations, privacy accounts and policy
        evaluations) into this one in one transaction, with their sweeps; returns source id -> new id.

        Under the write lock it first refuses, writing nothing, a run whose configuration (seed included)
        already finished here: a seed may count once. `write_files(ids)` writes the runs' files (their
        policies under their new ids) after the rows have ids and before the commit; if anything fails, the
        files it wrote are removed and nothing is committed, so the database is as it was. The source's id
        is recorded, so it is never merged twice.
        """
        written: list[Path] = []
        with self.session() as session:
            lock(session)
            if session.get(Meta, MERGED_MARK + source_id) is not None:
                raise DatabaseError(f"database {source_id[:12]} was merged into {display_url(self.url)!r} already")
            configs = {r.config: r for r in runs}
            twice = session.scalars(select(Run).where(Run.config.in_(configs), Run.status == "finished")).first()
            if twice is not None:
                theirs = configs[twice.config]
                raise DatabaseError(
                    f"run {theirs.id} of database {source_id[:12]} and run {twice.id} of {display_url(self.url)!r} are "
                    f"seed {twice.seed} of one {twice.algo} configuration on {twice.env}; a seed may count once: "
                    "delete one of them first (ppdac delete)"
                )
            sweeps: dict[int, Sweep] = {}
            copies: list[tuple[Run, Run]] = []
            for run in runs:
                sweep = None
                if run.sweep is not None:
                    sweep = sweeps.get(run.sweep.id) or _recorded_sweep(session, run.sweep) or Sweep(
                        **{c: getattr(run.sweep, c) for c in SWEEP_COPIED})
                    sweeps[run.sweep.id] = sweep
                copy = Run(**{c: getattr(run, c) for c in RUN_COPIED}, sweep=sweep, status="finished")
                copy.evaluations = [Evaluation(**{c: getattr(e, c) for c in EVALUATION_COPIED}) for e in run.evaluations]
                copy.privacy = [PrivacyAccount(**{c: getattr(a, c) for c in PRIVACY_COPIED}) for a in run.privacy]
                copy.policy_evaluations = [PolicyEvaluation(**{c: getattr(e, c) for c in POLICY_EVALUATION_COPIED})
                                           for e in run.policy_evaluations]
                session.add(copy)
                copies.append((run, copy))
            session.merge(Meta(key=MERGED_MARK + source_id, value=utcnow().isoformat(" ", "seconds")))
            session.flush()
            ids = {run.id: copy.id for run, copy in copies}
            try:
                written = write_files(ids)
                for run, copy in copies:
                    copy.policy = f"{self.file_stem(copy.id)}-policy.pt" if run.policy else None
                session.commit()
            except BaseException:
                for path in written:
                    path.unlink(missing_ok=True)
                raise
        self.checkpoint_wal()
        return ids

    def check_writable(self) -> None:
        """Fail before training if the database cannot take a write: a read-only file, a write lock held too long,
        a damaged table.

        The probe reads the tables training appends to, rewrites one row unchanged
        and rolls back, so it leaves nothing behind.
        """
        with self.engine.connect() as conn:
            for table in (Run, Sweep):
                conn.execute(select(func.max(table.id)))
            conn.execute(update(Meta).where(Meta.key == "schema_version").values(value=Meta.value))
            conn.rollback()

    def run(self, run_id: int) -> Run:
        """A run with its evaluations loaded; a one-line DatabaseError if there is none."""
        with self.session() as session:
            run = None
            if 0 < run_id <= MAX_ID:
                run = session.get(Run, run_id, options=[
                    selectinload(Run.evaluations), selectinload(Run.privacy), selectinload(Run.policy_evaluations),
                ])
            if run is None:
                last = session.scalars(select(Run.id).order_by(Run.id.desc()).limit(1)).first()
                known = f"runs 1 to {last}" if last else "no runs yet"
                raise DatabaseError(f"no run {run_id} in {display_url(self.url)}; this database has {known}")
        self._check_numbers([run])
        return run


def _add_missing_columns(engine: Engine, url: str) -> None:
    """Add every nullable column the models have and the tables lack (an older schema, or a pre-release of
    this one); a missing column that may not be NULL is refused rather than guessed."""
    inspector = inspect(engine)
    with engine.begin() as conn:
        for table in Base.metadata.sorted_tables:
            present = {column["name"] for column in inspector.get_columns(table.name)}
            for column in table.columns:
                if column.name in present:
                    continue
                if not column.nullable:
                    raise DatabaseError(f"database {display_url(url)!r}: table {table.name} lacks the "
                                        f"required column {column.name}; it cannot be migrated")
                kind = column.type.compile(dialect=engine.dialect)
                conn.execute(text(f'ALTER TABLE {table.name} ADD COLUMN "{column.name}" {kind}'))


RACES = ("already exists", "unique constraint", "database is locked", "database table is locked")
"""What SQLite says when another process creates the same new database at the same moment: worth a retry."""


def _unusable(url: str, err: BaseException, given_as: str) -> DatabaseError:
    """The one line for a database that cannot be opened; a server's missing database is named as such, since a
    server database is made with the server's own tools (createdb), never by ppdac."""
    name = make_url(url).database
    if sqlite_file(url) is None and name and f'database "{name}" does not exist' in str(err):
        return DatabaseError(f"{given_as} {display_url(url)!r}: the server has no database {name!r}; allowed: an existing "
                             f"database (create it on the server first, e.g. `createdb {name}`)")
    return DatabaseError(f"database {display_url(url)!r} cannot be used: {first_line(err)}")


def _racing(err: BaseException) -> bool:
    """Whether opening failed because another process is creating the database now (a retry will find it made),
    not because the file is damaged or not a database at all (which no retry mends)."""
    return isinstance(err, _BeingCreated) or any(race in str(err).lower() for race in RACES)


def _recorded_sweep(session: Session, wanted: Sweep) -> Sweep | None:
    """The recorded sweep (or grid) with `wanted`'s settings, values, seeds and axes, if there is one."""
    query = select(Sweep).where(
        Sweep.param == wanted.param, Sweep.algo == wanted.algo, Sweep.env == wanted.env,
        Sweep.steps == wanted.steps, Sweep.fingerprint == wanted.fingerprint,
    )
    for row in session.scalars(query):
        if list(row.values) == list(wanted.values) and list(row.seeds) == list(wanted.seeds) and row.axes == wanted.axes:
            return row
    return None


def _task_of(mark: Meta) -> dict[str, Any] | None:
    """A task mark's process, host, driver and time; None for a mark of another form (it is not closed)."""
    try:
        task = json.loads(mark.value)
        return task if {"pid", "host", "driver", "since"} <= task.keys() else None
    except (ValueError, AttributeError):
        return None


def _close_task(session: Session, mark: Meta, reason: str | None) -> list[int]:
    """Delete a task's mark; with a `reason`, first close the runs its process trains as interrupted with it."""
    task = _task_of(mark)
    left: list[Run] = []
    if task is not None and reason is not None:
        left = list(session.scalars(select(Run).where(Run.status == "running", Run.host == task["host"],
                                                      Run.pid == task["pid"])))
    for run in left:
        run.status, run.finished_at, run.error = "interrupted", utcnow(), reason
    session.delete(mark)
    return [run.id for run in left]


def new_runs(
    configs: Sequence[RunConfig], sweep: tuple[int, Sequence[float]] | None = None, thinned: tuple[int, int] | None = None
) -> list[NewRun]:
    """The rows that start these runs, in a sweep (its id, and each run's value) if given, and recorded as
    thinned to (every, last) if they will evaluate only what `ppdac thin` keeps."""
    every, last = thinned or (None, None)
    return [
        NewRun(c.algo, c.env_name, c.train.seed, c.to_json(), c.train.steps,
               sweep_id=sweep[0] if sweep else None, sweep_value=sweep[1][r] if sweep else None,
               thinned_every=every, thinned_last=last)
        for r, c in enumerate(configs)
    ]


def lock(session: Session) -> None:
    """Take the database's write lock at once, for a check and a write that no other process may come between.

    A no-op update of the schema-version row: SQLite's first write of a transaction waits for the write
    lock (the busy timeout) and then reads the newest data; a server's row lock serialises the same way.
    """
    session.execute(update(Meta).where(Meta.key == "schema_version").values(value=Meta.value))


def _refuse_trained(runs: Iterable[Run]) -> None:
    """RunsTaken naming those of `runs` that finished or run in a live process: not to be started or resumed again."""
    taken = [r for r in runs if r.status == "finished" or (r.status == "running" and not is_stale(r))]
    if taken:
        raise RunsTaken({r.config for r in taken}, [r.id for r in taken])


def _is_number(value: object) -> bool:
    """Whether a stored value is a number (SQLite keeps any value in any column; a bool is no measurement)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: float) -> float | None:
    """SQL has no ∞: store it as NULL."""
    return None if value == float("inf") else value


