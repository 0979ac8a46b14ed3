"""PPDAC runs that could never rank, refused before they start: they would train as IAC without a word.

The window is the trajectory server's own (`maths.server.window_steps`), so this check and the server
cannot disagree about how many trajectories it holds.
"""

from __future__ import annotations

import math

from ppdac_core.config.schema import ConfigError, PPDACConfig
from ppdac_core.config.stored import RunConfig
from ppdac_core.maths.server import window_steps


def _answers_within_budget(p: PPDACConfig) -> float:
    """How many rankings a trajectory may receive under the run's budget (the accountant is imported only then)."""
    if p.max_epsilon == 0:
        return math.inf
    from ppdac_core.maths.accounting import most_answers_within

    return most_answers_within(p.zeta, p.max_epsilon, p.delta, p.accountant)


def check_protocol_can_run(config: RunConfig, where: str) -> None:
    """Refuse a PPDAC run whose trajectory server could never draw its pairs: it would train as IAC, silently.

    The server cuts each copy's last `window_steps` into trajectories of m
    steps and draws 2 * pairs_per_update distinct ones; the run must also
    collect that many before its budget ends.
    """
    train, p = config.train, config.params
    assert isinstance(p, PPDACConfig)
    copies, m, needed = train.num_envs, p.trajectory_length, 2 * p.pairs_per_update
    if p.pairing == "rows" and p.pairs_per_update % copies:
        raise ConfigError(
            f"{where}: pairing = \"rows\" asks each pair of rows of all {copies} copies, so pairs_per_update = "
            f"{p.pairs_per_update} cannot be met; allowed: a multiple of num_envs = {copies}"
        )
    if p.pairing == "rows" and p.max_epsilon > 0:
        raise ConfigError(
            f"{where}: pairing = \"rows\" with max_epsilon = {p.max_epsilon:g}: the rows server keeps no budget; "
            "allowed: max_epsilon = 0, or pairing = \"trajectories\""
        )
    if p.max_epsilon > 0 and _answers_within_budget(p) < 1:
        from ppdac_core.maths.accounting import spent

        allowed = "zeta > 0, or max_epsilon = 0 (no budget)" if p.zeta == 0 else (
            f"max_epsilon >= {spent(p.accountant, p.zeta, 1, p.delta):.4g}, the ε of one answer at zeta = {p.zeta:g} "
            f"({p.accountant} accountant)"
        )
        raise ConfigError(f"{where}: ppdac would never rank: max_epsilon = {p.max_epsilon:g} allows no answer; "
                          f"allowed: {allowed}")
    held = window_steps(copies, p.server_capacity, m, p.pairing == "rows") // m * copies
    if held < needed:
        raise ConfigError(
            f"{where}: ppdac would never rank: with trajectory_length = {m}, server_capacity = {p.server_capacity} "
            f"and num_envs = {copies} the server holds {held} trajectories, and pairs_per_update = "
            f"{p.pairs_per_update} needs {needed}; allowed: server_capacity >= "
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
            f"{collected} trajectories of {m}, and pairs_per_update = {p.pairs_per_update} needs {needed}; "
            f"allowed: steps >= {m * math.ceil(needed / copies) * copies}"
        )
