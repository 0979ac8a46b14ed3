"""PPDAC's settings and the runs they refuse because PPDAC could never rank in them (docs/algorithms.md,
docs/privacy.md). The learner is `ppdac.py`, the trajectory server `maths/server.py`."""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from typing import Literal

from ppdac_core.config.schema import (
    AlgoSettings, ConfigError, EnvConfig, TrainConfig, check, non_negative, positive, zeta_value,
)
from ppdac_core.maths.privacy import SMALLEST_ZETA
from ppdac_core.maths.server import window_steps


@dataclass(frozen=True)
class PPDACConfig(AlgoSettings):
    """PPDAC's own hyperparameters (docs/algorithms.md)."""

    title: typing.ClassVar[str] = "PPDAC"

    lam: float = field(default=0.5, metadata=check(non_negative, "a number >= 0"))
    """Cooperation factor λ weighting the cooperation advantage."""
    zeta: float = field(default=0.0, metadata=check(zeta_value, f"0, or a number from {SMALLEST_ZETA:g} to 1"))
    """Randomized-response probability ζ."""
    rho: float = field(default=0.25, metadata=check(non_negative, "a number >= 0"))
    """Similarity threshold ρ below which two trajectories tie."""
    trajectory_length: int = field(default=10, metadata=check(positive, "an integer >= 1"))
    """Consecutive steps m of one env copy per trajectory."""
    server_capacity: int = field(default=10_000, metadata=check(positive, "an integer >= 1"))
    """Most recent environment steps whose ids the trajectory server keeps."""
    pairs_per_update: int = field(default=32, metadata=check(positive, "an integer >= 1"))
    """Disjoint trajectory pairs ranked per update."""
    ensemble_size: int = field(default=3, metadata=check(positive, "an integer >= 1"))
    """Reward estimators per agent."""
    coop_critic_coef: float = field(default=0.25, metadata=check(non_negative, "a number >= 0"))
    """Weight of the cooperation critic loss."""
    delta: float = field(default=1e-6, metadata=check(lambda d: 0 < d < 1, "a number in (0, 1)"))
    """δ of the tight ε(δ) the run records for its most-ranked trajectory (privacy accounting only)."""
    max_epsilon: float = field(default=0.0, metadata=check(non_negative, "a number >= 0 (0: no budget)"))
    """Privacy budget per trajectory: ε(δ) a trajectory may spend before the server retires it; 0: none."""
    accountant: Literal["pld", "rdp", "basic"] = "pld"
    """How the budget is charged: the tight PLD accountant, Rényi DP, or basic composition k·ε."""
    estimate_rewards: Literal["at_update", "at_collection"] = "at_update"
    """When r̂ of a rollout's steps is computed: after the update's estimator step, or with the
    estimators the steps were collected under (the authors stored r̂ with each sample)."""
    estimator_precision: Literal["float32", "bfloat16"] = "float32"
    """The dtype of the reward estimators' matrix products (their parameters, gradients and Adam stay float32):
    bfloat16 is several times faster where the CPU multiplies it natively (AVX-512 BF16 or AMX), and emulated,
    far slower, where it does not (docs/performance.md)."""
    pairing: Literal["trajectories", "rows"] = "trajectories"
    """`trajectories`: distinct trajectories of any copies are paired; `rows`: the server keeps rows
    of m ids shared by every copy and pairs pairs_per_update / num_envs rows against as many, each
    row over every copy, so a pair is one copy in two windows, and the row being overwritten can be
    drawn (the authors' server)."""

    def check_run(self, train: TrainConfig, env_name: str, env: EnvConfig, where: str) -> None:
        """Refuse a run whose trajectory server could never draw its pairs: it would train as IAC, silently.

        Every agent ranks the others' trajectories, so there must be two. The server cuts each copy's
        last `window_steps` into trajectories of m steps and draws 2 * pairs_per_update distinct ones;
        the run must also collect that many before its budget ends. The window is the server's own
        (`maths.server.window_steps`), so this check and the server cannot disagree.
        """
        if getattr(env, "rewards", "individual") == "team":
            raise ConfigError(
                f"{where}: ppdac on {env_name}, whose agents share one team reward; allowed: a game with each "
                "agent's own reward (PPDAC's agents rank trajectories by their private rewards), or iac and seac"
            )
        if env.agents < 2:
            raise ConfigError(
                f"{where}: ppdac on {env_name} with {env.agents} agent; allowed: an environment with >= 2 agents "
                "(each agent ranks the others' trajectories)"
            )
        copies, m, needed = train.num_envs, self.trajectory_length, 2 * self.pairs_per_update
        if self.pairing == "rows" and self.pairs_per_update % copies:
            raise ConfigError(
                f"{where}: pairing = \"rows\" asks each pair of rows of all {copies} copies, so pairs_per_update = "
                f"{self.pairs_per_update} cannot be met; allowed: a multiple of num_envs = {copies}"
            )
        if self.pairing == "rows" and self.max_epsilon > 0:
            raise ConfigError(
                f"{where}: pairing = \"rows\" with max_epsilon = {self.max_epsilon:g}: the rows server keeps no budget; "
                "allowed: max_epsilon = 0, or pairing = \"trajectories\""
            )
        if answers_within_budget(self) < 1:  # no budget (max_epsilon = 0) allows every answer
            from ppdac_core.maths.accounting import spent

            allowed = "zeta > 0, or max_epsilon = 0 (no budget)" if self.zeta == 0 else (
                f"max_epsilon >= {spent(self.accountant, self.zeta, 1, self.delta):.4g}, the ε of one answer at zeta = {self.zeta:g} "
                f"({self.accountant} accountant)"
            )
            raise ConfigError(f"{where}: ppdac would never rank: max_epsilon = {self.max_epsilon:g} allows no answer; "
                              f"allowed: {allowed}")
        held = window_steps(copies, self.server_capacity, m) // m * copies  # whole trajectories: rows or not
        if held < needed:
            raise ConfigError(
                f"{where}: ppdac would never rank: with trajectory_length = {m}, server_capacity = {self.server_capacity} "
                f"and num_envs = {copies} the server holds {held} trajectories, and pairs_per_update = "
                f"{self.pairs_per_update} needs {needed}; allowed: server_capacity >= "
                f"{copies * m * math.ceil(needed / copies)}, or pairs_per_update <= {held // 2}"
            )
        last_update = math.ceil(train.steps / train.batch_steps) * train.batch_steps
        if last_update < train.warmup_steps:
            raise ConfigError(
                f"{where}: ppdac would never rank: steps = {train.steps} ends before the first update at warmup_steps = "
                f"{train.warmup_steps}; allowed: steps >= warmup_steps"
            )
        per_copy = last_update // copies
        collected = per_copy // m * copies
        if collected < needed:
            raise ConfigError(
                f"{where}: ppdac would never rank: steps = {train.steps} gives each of {copies} copies {per_copy} steps, "
                f"{collected} trajectories of {m}, and pairs_per_update = {self.pairs_per_update} needs {needed}; "
                f"allowed: steps >= {m * math.ceil(needed / copies) * copies}"
            )


def answers_within_budget(p: PPDACConfig) -> float:
    """How many rankings a trajectory may receive under the run's budget (the accountant is imported only then)."""
    if p.max_epsilon == 0:
        return math.inf
    from ppdac_core.maths.accounting import most_answers_within

    return most_answers_within(p.zeta, p.max_epsilon, p.delta, p.accountant)
