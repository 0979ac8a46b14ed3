"""Trained policies after training: a run's stored weights, loaded, played and re-evaluated.

A finished run keeps its final policy (each agent's actor and critic); an
interrupted or stale run still has its latest checkpoint, whose slice for the
run is used instead. Either file is checked to belong to the run and its
database before it is used, exactly as resume checks checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from envs import VecEnv, make_vec_env
from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import RunConfig
from ppdac_core.records.report import t_interval
from ppdac_core.records.storage import CheckpointError, Database, PolicyEvaluation, Run
from ppdac_core.running.checkpoints import check_identity, is_policy_of, load_checkpoint
from ppdac_core.running.trainer import RunLayout, build_algorithm, play_episodes

FINAL = "final policy"


@dataclass(frozen=True)
class StoredPolicy:
    """One run's actor weights (its agents' slices) and where they came from."""

    run_id: int
    config: RunConfig
    actor: dict[str, torch.Tensor]
    steps: int
    """Training steps behind the weights."""
    source: str
    """The final policy, or the checkpoint at some step."""


def load_policy(db: Database, run: Run) -> StoredPolicy:
    """The run's final policy, else its latest checkpoint's slice; CheckpointError when it has neither."""
    config = RunConfig.from_json(run.config)
    if run.policy:
        path = db.policy_dir / Path(run.policy).name
        state = load_checkpoint(path)
        if not is_policy_of(state, db.db_id, run):
            raise CheckpointError(f"policy file {path} is not run {run.id}'s of this database")
        return StoredPolicy(run.id, config, _tensors(state.get("actor"), path), int(state["steps"]), FINAL)
    path = db.checkpoint_path(run)
    if path is None or not path.exists():
        raise CheckpointError(
            f"run {run.id} ({run.status}) has no stored policy: it stopped before its first evaluation, "
            f"or finished before ppdac kept final policies"
        )
    group = db.checkpoint_group(run.checkpoint)
    state = load_checkpoint(path)
    check_identity(state, path, db.db_id, [r.id for r in group], [r.config for r in group])
    try:
        stacked = state["trainer"]["algo"]["modules"][0]
        steps = int(state["trainer"]["steps"])
        agents = next(iter(stacked.values())).shape[0] // len(group)
        member = slice((run.member or 0) * agents, ((run.member or 0) + 1) * agents)
        actor = {key: value[member].clone() for key, value in stacked.items()}
    except (KeyError, TypeError, AttributeError, IndexError, StopIteration) as err:
        raise CheckpointError(f"checkpoint {path} holds no actor for run {run.id} ({type(err).__name__})") from None
    return StoredPolicy(run.id, config, actor, steps, f"checkpoint at step {steps:,}")


def _tensors(value: object, path: Path) -> dict[str, torch.Tensor]:
    if not isinstance(value, dict) or not all(isinstance(v, torch.Tensor) for v in value.values()):
        raise CheckpointError(f"policy file {path} holds no actor weights")
    return value


def playing_algorithm(policy: StoredPolicy, env: VecEnv, device: str = "cpu") -> ActorCritic:
    """The run's algorithm with the stored actor in place, ready to act."""
    algo = build_algorithm([policy.config], env.obs_dim, env.num_actions, env.num_agents, device=device)
    try:
        algo.actor.load_state_dict({k: v.to(algo.device) for k, v in policy.actor.items()})
    except RuntimeError as err:
        raise CheckpointError(f"run {policy.run_id}'s stored actor does not fit its configuration: "
                              f"{str(err).splitlines()[0][:200]}") from None
    algo.sync_acting()
    return algo


def play(
    policy: StoredPolicy,
    episodes: int,
    seed: int,
    device: str = "cpu",
    before_step: Callable[[VecEnv, int, np.ndarray, np.ndarray], None] | None = None,
) -> np.ndarray:
    """Play `episodes` episodes in parallel copies: each episode's per-agent return (episodes, N).

    `before_step(env, t, running, totals)` sees the environment before each step.
    """
    env = make_vec_env(policy.config.env, episodes)
    algo = playing_algorithm(policy, env, device)
    layout = RunLayout(1, episodes, env.num_agents)
    hook = None if before_step is None else (lambda t, running, totals: before_step(env, t, running, totals))
    return play_episodes(algo, env, layout, [seed], hook)


def evaluate_policy(db: Database, run: Run, episodes: int, seed: int, device: str = "cpu") -> PolicyEvaluation:
    """Re-evaluate the run's stored policy and record it (apart from its training curve)."""
    policy = load_policy(db, run)
    returns = play(policy, episodes, seed, device)
    mean, half = t_interval(returns.sum(1).tolist())
    agents = [t_interval(returns[:, i].tolist()) for i in range(returns.shape[1])]
    row = PolicyEvaluation(
        run_id=run.id, source=policy.source, policy_steps=policy.steps, episodes=episodes, seed=seed,
        mean_return=mean, half_width=None if np.isnan(half) else half,
        agent_returns=[m for m, _ in agents], agent_half_widths=[None if np.isnan(h) else h for _, h in agents],
    )
    db.add_policy_evaluation(row)
    return row
