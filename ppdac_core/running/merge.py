"""`ppdac merge SRC... --into DST`: one database of the finished runs that several machines recorded apart.

Each source is opened read-only and changes in nothing. Its finished runs are
copied with their evaluations, privacy accounts, policy evaluations and sweeps,
and their final policies are rewritten to the destination's identity under their
new run ids (policies are read back without unpickling, as every checkpoint is).
Unfinished runs stay where they ran: finish or resume them there, then merge
again, since a source once merged is recorded by its id and never merged twice.
A seed of one configuration may count once: a finished configuration found in
two sources, or in a source and the destination, is refused before anything is
written. Each source goes in one transaction, so a merge that is killed leaves
the destination as it was before that source.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ppdac_core.records.storage import Database, DatabaseError, Run, display_url
from ppdac_core.running.checkpoints import is_policy_of, load_checkpoint, save_checkpoint


@dataclass(frozen=True)
class Merged:
    """What one source gave: runs copied, runs left behind unfinished, or the date it was merged before."""

    source: str
    merged: int
    left: int
    before: str | None = None


def open_sources(urls: Sequence[str]) -> list[Database]:
    """Every source, opened read-only and checked before anything is written: each a ppdac database, none twice."""
    sources = [Database(url, create=False, readonly=True, given_as="SRC") for url in urls]
    seen: dict[str, str] = {}
    for db in sources:
        if db.db_id in seen:
            raise DatabaseError(f"{display_url(db.url)!r} and {seen[db.db_id]!r} are one database (id {db.db_id[:12]})")
        seen[db.db_id] = display_url(db.url)
    return sources


def check_seeds_once(sources: Sequence[tuple[Database, Sequence[Run]]], held: Mapping[str, tuple[str, int]]) -> None:
    """Refuse a finished configuration (seed included) that two sources hold, or a source and `held` (config ->
    where, run id: the destination's)."""
    seen = dict(held)
    for db, runs in sources:
        for run in runs:
            if run.config in seen:
                where, other = seen[run.config]
                raise DatabaseError(
                    f"run {run.id} of {display_url(db.url)!r} and run {other} of {where} are seed {run.seed} of one "
                    f"{run.algo} configuration on {run.env}; a seed may count once: merge one of them"
                )
            seen[run.config] = (repr(display_url(db.url)), run.id)


def merge(urls: Sequence[str], into_url: str, ready: Callable[[Database], None] = lambda db: None) -> list[Merged]:
    """Merge each source's finished runs into the database at `into_url`; sources merged before are skipped.

    Everything that can be refused is refused before the destination is opened, created or written: a new
    destination is made only for a merge that goes ahead. `ready(into)` is called once it is open, before
    the first write (the command checks there that it can take writes).
    """
    sources = open_sources(urls)
    runs = {db.db_id: db.finished_runs() for db in sources}
    check_seeds_once([(db, runs[db.db_id]) for db in sources], {})
    into = Database(into_url, given_as="--into")
    for db in sources:
        if db.db_id == into.db_id:
            raise DatabaseError(f"{display_url(db.url)!r} is the destination itself; allowed: other databases")
    before = {db.db_id: into.merged_from(db.db_id) for db in sources}
    fresh = [db for db in sources if before[db.db_id] is None]
    check_seeds_once([(db, runs[db.db_id]) for db in fresh],
                     {r.config: ("the destination", r.id) for r in into.finished_runs()})
    ready(into)
    results = []
    for db in sources:
        if db not in fresh:
            results.append(Merged(display_url(db.url), 0, 0, before[db.db_id]))
            continue
        mine = runs[db.db_id]
        into.merge(db.db_id, mine, lambda ids, db=db, mine=mine: _copy_policies(db, mine, into, ids))
        results.append(Merged(display_url(db.url), len(mine), db.unfinished_count()))
    return results


def _copy_policies(source: Database, runs: Sequence[Run], into: Database, ids: Mapping[int, int]) -> list[Path]:
    """Each run's final policy, checked as the source's own and written again as the destination's (new id).

    A failure part-way removes the files already written here before it is raised.
    """
    written: list[Path] = []
    try:
        for run in runs:
            if not run.policy:
                continue
            path = source.policy_dir / Path(run.policy).name
            state = load_checkpoint(path)
            if not is_policy_of(state, source.db_id, run):
                raise DatabaseError(f"policy file {path} is not run {run.id}'s of {display_url(source.url)!r}; "
                                    "nothing was merged")
            target = into.policy_dir / f"{into.file_stem(ids[run.id])}-policy.pt"
            save_checkpoint(target, {**state, "db_id": into.db_id, "run_id": ids[run.id]})
            written.append(target)
    except BaseException:
        for target in written:
            target.unlink(missing_ok=True)
        raise
    return written
