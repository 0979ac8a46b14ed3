"""The results database's tables as SQLAlchemy 2.0 typed ORM models, and the records a training group hands it.

`Run` is one training run (its configuration as JSON, status, progress and process), with its
`Evaluation`s, per-agent `PrivacyAccount`s and `PolicyEvaluation`s; `Sweep` groups the runs of a sweep
or grid; `Meta` holds the schema version, the database's own id and the marks of live writers.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from ppdac_core import __version__

RUN_STATUSES = ("running", "finished", "failed", "interrupted")


def utcnow() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


@dataclass(frozen=True)
class NewRun:
    """A run to record as started: what `Database.start_runs` writes."""

    algo: str
    env: str
    seed: int
    config: str
    total_steps: int
    sweep_id: int | None = None
    sweep_value: float | None = None
    thinned_every: int | None = None
    thinned_last: int | None = None
    """Set for a run that evaluates only what `ppdac thin --every thinned_every` keeps (a sweep's `keep_every`)."""


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[float]: JSON}


class Meta(Base):
    """Key-value facts about the database itself (its schema version)."""

    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String, primary_key=True)
    value: Mapped[str] = mapped_column(String)


class Sweep(Base):
    """An ablation: one hyperparameter over several values (or a grid over several), each with several seeds."""

    __tablename__ = "sweeps"
    id: Mapped[int] = mapped_column(primary_key=True)
    param: Mapped[str] = mapped_column(String)
    """The swept parameter as the user names it: lambda, trajectory-length, rho or zeta."""
    key: Mapped[str] = mapped_column(String)
    """The configuration key it sets (lam, trajectory_length, rho, zeta)."""
    algo: Mapped[str] = mapped_column(String)
    env: Mapped[str] = mapped_column(String)
    values: Mapped[list[float]] = mapped_column(JSON)
    seeds: Mapped[list[float]] = mapped_column(JSON)
    steps: Mapped[int] = mapped_column(BigInteger)
    fingerprint: Mapped[str | None] = mapped_column(String)
    """Digest of everything the sweep's runs share (the full configuration but seed and swept value)."""
    axes: Mapped[list[list[Any]] | None] = mapped_column(JSON)
    """A grid's axes, [[key, [values...]], ...], whose Cartesian product its points are; NULL for a one-parameter sweep."""
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    runs: Mapped[list[Run]] = relationship(back_populates="sweep", order_by="Run.id")


class Run(Base):
    """One training run of one algorithm on one environment with one seed."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(primary_key=True)
    algo: Mapped[str] = mapped_column(String, index=True)
    env: Mapped[str] = mapped_column(String, index=True)
    seed: Mapped[int] = mapped_column(BigInteger)
    config: Mapped[str] = mapped_column(Text)
    """The fully resolved RunConfig as JSON."""
    status: Mapped[str] = mapped_column(String, default="running")
    started_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime)
    total_steps: Mapped[int] = mapped_column(BigInteger)
    """Steps the run was asked for."""
    steps_done: Mapped[int] = mapped_column(BigInteger, default=0)
    wall_time: Mapped[float | None] = mapped_column(Float)
    steps_per_second: Mapped[float | None] = mapped_column(Float)
    ppdac_version: Mapped[str] = mapped_column(String, default=__version__)
    error: Mapped[str | None] = mapped_column(Text)
    sweep_id: Mapped[int | None] = mapped_column(ForeignKey("sweeps.id", ondelete="SET NULL"), index=True)
    sweep_value: Mapped[float | None] = mapped_column(Float)
    """The swept parameter's value, for runs that belong to a sweep."""
    sweep: Mapped[Sweep | None] = relationship(back_populates="runs")
    checkpoint: Mapped[str | None] = mapped_column(String)
    """File name of the latest checkpoint of the run's (stacked) group, in the database's checkpoint folder."""
    member: Mapped[int | None] = mapped_column(Integer)
    """The run's index in its group's checkpoint."""
    policy: Mapped[str | None] = mapped_column(String)
    """File name of a finished run's final policy, in the database's policy folder."""
    host: Mapped[str | None] = mapped_column(String)
    pid: Mapped[int | None] = mapped_column(Integer)
    """Host and process training the run, so a dead process is noticed at once."""
    thinned_every: Mapped[int | None] = mapped_column(BigInteger)
    thinned_last: Mapped[int | None] = mapped_column(Integer)
    """After `ppdac thin`, or from the start for a sweep's `keep_every`: the run keeps (or makes) only the
    evaluations at multiples of `thinned_every` steps and its last `thinned_last` (NULL: every evaluation),
    so a shared database can stay small while the final score stays that of the full curve (the area under
    it is then measured on the kept points)."""
    evaluations: Mapped[list[Evaluation]] = relationship(
        back_populates="run", cascade="all, delete-orphan", order_by="Evaluation.step"
    )
    privacy: Mapped[list[PrivacyAccount]] = relationship(
        back_populates="run", cascade="all, delete-orphan", order_by="PrivacyAccount.agent"
    )
    policy_evaluations: Mapped[list[PolicyEvaluation]] = relationship(
        back_populates="run", cascade="all, delete-orphan", order_by="PolicyEvaluation.id"
    )


class Evaluation(Base):
    """The return of the current policies over many episodes at one point of training."""

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("run_id", "step"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step: Mapped[int] = mapped_column(BigInteger)
    episodes: Mapped[int] = mapped_column(BigInteger)
    mean_return: Mapped[float] = mapped_column(Float)
    """Total return (summed over agents), averaged over episodes."""
    std_return: Mapped[float] = mapped_column(Float)
    agent_returns: Mapped[list[float]] = mapped_column(JSON)
    """Each agent's mean return."""
    diagnostics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    """Training diagnostics averaged since the previous evaluation."""
    wall_time: Mapped[float] = mapped_column(Float)
    run: Mapped[Run] = relationship(back_populates="evaluations")


class PrivacyAccount(Base):
    """What one agent of a PPDAC run has revealed: its answers' ε and how often data was ranked."""

    __tablename__ = "privacy_accounts"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    agent: Mapped[int] = mapped_column(Integer, primary_key=True)
    zeta: Mapped[float] = mapped_column(Float)
    epsilon: Mapped[float | None] = mapped_column(Float)
    """Per-ranking ε; NULL means ∞ (ζ = 0, no privacy)."""
    rankings: Mapped[int] = mapped_column(BigInteger)
    """Ranking queries this agent answered."""
    most_ranked: Mapped[int] = mapped_column(BigInteger)
    """Times the most-ranked trajectory was ranked."""
    composed_epsilon: Mapped[float | None] = mapped_column(Float)
    """ε of the most-ranked trajectory by basic composition; NULL means ∞."""
    histogram: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    """How often trajectories were ranked: times ranked (as a string) -> number of trajectories."""
    delta: Mapped[float | None] = mapped_column(Float)
    tight_epsilon: Mapped[float | None] = mapped_column(Float)
    """ε(δ) of the most-ranked trajectory by the PLD accountant (dp-accounting); NULL means ∞."""
    budget_retired: Mapped[int | None] = mapped_column(BigInteger)
    """Trajectories the server retired because the next ranking would have taken them past max_epsilon."""
    run: Mapped[Run] = relationship(back_populates="privacy")


class PolicyEvaluation(Base):
    """A stored policy re-evaluated after training (`ppdac eval`): kept apart from the training curve."""

    __tablename__ = "policy_evaluations"
    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    source: Mapped[str] = mapped_column(String)
    """Which weights: the final policy, or a checkpoint's."""
    policy_steps: Mapped[int] = mapped_column(BigInteger)
    """Training steps behind the weights evaluated."""
    episodes: Mapped[int] = mapped_column(BigInteger)
    seed: Mapped[int] = mapped_column(BigInteger)
    mean_return: Mapped[float] = mapped_column(Float)
    """Total return (summed over agents), averaged over episodes."""
    half_width: Mapped[float | None] = mapped_column(Float)
    """Half-width of its 95% Student-t interval; NULL for one episode."""
    agent_returns: Mapped[list[float]] = mapped_column(JSON)
    agent_half_widths: Mapped[list[float]] = mapped_column(JSON)
    run: Mapped[Run] = relationship(back_populates="policy_evaluations")
