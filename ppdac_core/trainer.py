"""The one training loop every algorithm runs: collect, update, evaluate, record.

Steps count environment transitions over all parallel copies (4 copies x 25
steps = 100 per update). Evaluations happen at every multiple of `eval_every`
and once more at the end if the budget is not a multiple; each is committed to
the database at once.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from envs import VecEnv, make_vec_env
from ppdac_core.algos import ALGORITHMS
from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import RunConfig
from ppdac_core.evaluate import evaluate
from ppdac_core.rollout import RolloutBuffer
from ppdac_core.storage import Database, EvalResult


class NumericalError(RuntimeError):
    """A loss became NaN or infinite; the run cannot continue."""


@dataclass
class Progress:
    """What the loop reports after every update, for progress bars."""

    steps: int
    total_steps: int
    steps_per_second: float
    last_eval: tuple[int, EvalResult] | None


@dataclass
class TrainResult:
    run_id: int
    status: str
    steps: int
    wall_time: float
    error: str | None = None
    evaluations: list[tuple[int, EvalResult]] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else 0.0


def eval_seed(seed: int, index: int) -> int:
    """Independent, reproducible seed for the index-th evaluation of a run."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def build_algorithm(config: RunConfig, env: VecEnv) -> ActorCritic:
    """Seed torch and build the run's algorithm, so its initial networks depend only on the seed.

    One intra-op thread: the matrices are tiny, and more threads only add overhead.
    """
    torch.set_num_threads(1)
    torch.manual_seed(config.train.seed)
    return ALGORITHMS[config.algo](config, env.obs_dim, env.num_actions, env.num_agents)


class Trainer:
    """Owns the environments, the algorithm and the RNGs of one run."""

    def __init__(self, config: RunConfig) -> None:
        train = config.train
        self.config = config
        self.env = make_vec_env(config.env, train.num_envs)
        self.eval_env = make_vec_env(config.env, train.eval_episodes)
        self.algo = build_algorithm(config, self.env)
        self.generator = torch.Generator().manual_seed(train.seed)
        self.buffer = RolloutBuffer(train.n_steps, train.num_envs, self.env.num_agents, self.env.obs_dim)
        self.obs, _ = self.env.reset(seed=train.seed)
        self.steps = 0
        self.evals_done = 0

    def collect(self) -> None:
        """Fill the rollout buffer with n_steps steps of every copy."""
        buf, envs = self.buffer, self.config.train.num_envs
        for t in range(self.config.train.n_steps):
            buf.obs[t] = self.obs
            actions = self.algo.act(torch.from_numpy(self.obs), self.generator).numpy()
            obs, rewards, terminated, truncated, infos = self.env.step(actions)
            buf.actions[t] = actions
            buf.rewards[t] = rewards
            buf.terminated[t] = terminated
            buf.truncated[t] = truncated
            buf.next_obs[t] = obs
            if "final_obs" in infos:
                ended = infos["_final_obs"]
                buf.next_obs[t][ended] = infos["final_obs"][ended]
            buf.ids[t] = np.arange(envs) + (self.steps + t * envs)
            self.obs = obs
        self.steps += self.config.train.batch_steps

    def evaluate(self) -> EvalResult:
        result = evaluate(self.eval_env, self.algo.act, eval_seed(self.config.train.seed, self.evals_done))
        self.evals_done += 1
        return result


def train(
    config: RunConfig,
    db: Database,
    progress: Callable[[Progress], None] | None = None,
) -> TrainResult:
    """Train one run to its step budget, recording it in `db`; returns how it ended.

    Ctrl-C marks the run interrupted and re-raises; any other failure marks it
    failed (with the reason) and re-raises.
    """
    train_cfg = config.train
    run_id = db.start_run(config.algo, config.env_name, train_cfg.seed, config.to_json(), train_cfg.steps)
    start = time.perf_counter()
    result = TrainResult(run_id=run_id, status="running", steps=0, wall_time=0.0)
    try:
        trainer = Trainer(config)
        updates = math.ceil(train_cfg.steps / train_cfg.batch_steps)
        sums: dict[str, float] = defaultdict(float)
        count = 0
        for update in range(updates):
            trainer.collect()
            rollout = trainer.buffer.rollout()
            trainer.algo.observe(rollout)
            if trainer.steps >= train_cfg.warmup_steps:
                metrics = trainer.algo.update(rollout)
                for key, value in metrics.items():
                    if not math.isfinite(value):
                        raise NumericalError(f"{key} became {value} at step {trainer.steps}")
                    sums[key] += value
                count += 1
            every = train_cfg.eval_every
            crossed = trainer.steps // every > (trainer.steps - train_cfg.batch_steps) // every
            if crossed or update == updates - 1:
                evaluation = trainer.evaluate()
                diagnostics = {key: value / count for key, value in sums.items()} if count else {}
                sums.clear()
                count = 0
                db.add_evaluation(
                    run_id, trainer.steps, evaluation, diagnostics, time.perf_counter() - start,
                    trainer.algo.accounting(),
                )
                result.evaluations.append((trainer.steps, evaluation))
            result.steps = trainer.steps
            if progress is not None:
                elapsed = time.perf_counter() - start
                progress(
                    Progress(
                        steps=trainer.steps,
                        total_steps=updates * train_cfg.batch_steps,
                        steps_per_second=trainer.steps / elapsed if elapsed > 0 else 0.0,
                        last_eval=result.evaluations[-1] if result.evaluations else None,
                    )
                )
    except KeyboardInterrupt:
        result.status = "interrupted"
        raise
    except Exception as err:
        result.status = "failed"
        result.error = f"{type(err).__name__}: {err}"
        raise
    else:
        result.status = "finished"
    finally:
        result.wall_time = time.perf_counter() - start
        db.finish_run(run_id, result.status, result.steps, result.wall_time, result.error)
    return result
