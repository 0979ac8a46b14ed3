"""Vectorised evaluation: all episodes of one evaluation run side by side in parallel copies."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from envs import VecEnv
from ppdac_core.storage import EvalResult

Policy = Callable[[torch.Tensor, torch.Generator], torch.Tensor]


def evaluate(env: VecEnv, act: Policy, seed: int) -> EvalResult:
    """Run one episode in each of env's copies with the sampled policy `act`.

    `seed` fixes the environment and the action draws, so an evaluation depends
    only on the policy and the seed, never on what training did to the RNGs.
    """
    generator = torch.Generator().manual_seed(seed)
    obs, _ = env.reset(seed=seed)
    totals = np.zeros((env.num_envs, env.num_agents))
    running = np.ones(env.num_envs, bool)
    while running.any():
        actions = act(torch.from_numpy(obs), generator).numpy()
        obs, rewards, terminated, truncated, _ = env.step(actions)
        totals += rewards * running[:, None]
        running &= ~(terminated | truncated)
    team = totals.sum(1)
    return EvalResult(
        episodes=env.num_envs,
        mean_return=float(team.mean()),
        std_return=float(team.std()),
        agent_returns=[float(x) for x in totals.mean(0)],
    )
