"""The stacked state every algorithm trains in: environments, networks and rollouts of a group of runs.

A `Trainer` holds a group of R runs that differ only in their seeds (and, for
PPDAC, in λ, ρ or ζ) as one batched computation: their networks are stacked
along the member dimension and their environment copies step together. A
single run is a group of one. Every random number a run sees (initial weights,
environment, action noise, server draws, answer noise) comes from its own
seed, so a run gives the same evaluations stacked or alone. `GroupRun`
(`ppdac_core.running.group`) drives it through a run's phases and records it.

Steps count environment transitions of one run over its parallel copies (4
copies x 25 steps = 100 per update). Evaluations happen at every multiple of
`eval_every` and once more at the end if the budget is not a multiple.
"""

from __future__ import annotations

import ctypes
import math
import sys
from collections.abc import Callable, Sequence

import numpy as np
import torch

from envs import VecEnv, make_vec_env
from ppdac_core.algos.learners import ALGORITHMS
from ppdac_core.algos.base import ActorCritic, gumbel
from ppdac_core.config import ConfigError, RunConfig, TrainConfig, group_key
from ppdac_core.config.compiling import compile_mode
from ppdac_core.maths import rng
from ppdac_core.maths.compiled import compiler_available
from ppdac_core.maths.rollout import Rollout, RolloutBuffer
from ppdac_core.records.storage import EvalResult
from ppdac_core.running.threads import match_blas_threads

ACTION_NOISE = 1
"""Purpose id of the action-noise streams (the environment's own are purpose 0)."""


def crosses_evaluation(train: TrainConfig, steps: int) -> bool:
    """Whether the update that ends at `steps` is the first to reach a multiple of eval_every (the loop evaluates)."""
    return steps // train.eval_every > (steps - train.batch_steps) // train.eval_every


def evaluation_steps(train: TrainConfig, steps: int) -> list[int]:
    """The steps, up to `steps`, at which the loop evaluates on its grid (the last update's extra one aside)."""
    batch = train.batch_steps
    return [k * batch for k in range(1, steps // batch + 1) if crosses_evaluation(train, k * batch)]


def skipped_evaluations(train: TrainConfig, every: int, last: int) -> frozenset[int]:
    """The steps of a run's grid at which it makes no evaluation: none (`every` 0), or all but those `ppdac thin
    --every N --keep-last L` would keep of the whole grid, the multiples of `every` and the last `last`.

    A skipped evaluation still counts (`Trainer.skip_evaluation`): the evaluations made get the seeds they have
    on the whole grid, so their numbers are those of a run that made every one and was thinned afterwards.
    """
    if not every:
        return frozenset()
    end = math.ceil(train.steps / train.batch_steps) * train.batch_steps
    grid = evaluation_steps(train, end)
    grid = grid if grid[-1:] == [end] else [*grid, end]
    return frozenset(step for step in grid[:-last] if step % every)


def eval_seed(seed: int, index: int) -> int:
    """Independent, reproducible seed for the index-th evaluation of a run."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


class RunLayout:
    """Maps environment arrays (R*B, N, ...) to the member-major arrays the learner takes (B, R*N, ...),
    and to the copy-major ones acting takes (R*N, B, ...), with any number of leading (time) axes."""

    def __init__(self, runs: int, copies: int, agents: int) -> None:
        self.runs, self.copies, self.agents = runs, copies, agents

    def to_members(self, x: np.ndarray, lead: int = 0) -> np.ndarray:
        """(*lead, R*B, N, ...) -> (*lead, B, R*N, ...)."""
        if self.runs == 1:  # (B, N, ...) already: the reshapes below would return it, at 3 us a call
            return x
        head, rest = x.shape[:lead], x.shape[lead + 2:]
        grouped = x.reshape(*head, self.runs, self.copies, self.agents, *rest).swapaxes(lead, lead + 1)
        return grouped.reshape(*head, self.copies, self.runs * self.agents, *rest)

    def to_env(self, x: np.ndarray) -> np.ndarray:
        """(B, R*N, ...) -> (R*B, N, ...)."""
        if self.runs == 1:
            return x
        rest = x.shape[2:]
        grouped = x.reshape(self.copies, self.runs, self.agents, *rest).swapaxes(0, 1)
        return grouped.reshape(self.runs * self.copies, self.agents, *rest)

    def to_acting(self, x: np.ndarray, lead: int = 0) -> np.ndarray:
        """(*lead, R*B, N, ...) -> (*lead, R*N, B, ...): each member's copies as the rows of its own product."""
        if self.runs == 1:
            return x.swapaxes(lead, lead + 1)
        head, rest = x.shape[:lead], x.shape[lead + 2:]
        grouped = x.reshape(*head, self.runs, self.copies, self.agents, *rest).swapaxes(lead + 1, lead + 2)
        return grouped.reshape(*head, self.runs * self.agents, self.copies, *rest)

    def from_acting(self, x: np.ndarray) -> np.ndarray:
        """(R*N, B) actions -> (R*B, N), as the environment takes them."""
        if self.runs == 1:
            return x.T
        return x.reshape(self.runs, self.agents, self.copies).swapaxes(1, 2).reshape(self.runs * self.copies, self.agents)

    def flags(self, x: np.ndarray) -> np.ndarray:
        """Per-copy flags of every step (T, R*B) as per-member flags (T, B, R*N)."""
        per_run = x.reshape(len(x), self.runs, self.copies).swapaxes(1, 2)
        return np.repeat(per_run, self.agents, axis=2)


def resolve_device(name: str) -> torch.device:
    """`--device` as a torch device this machine has: cpu, or cuda / cuda:N where torch sees CUDA."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name!r}; allowed: cpu, cuda, cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {name!r}: torch {torch.__version__} sees no CUDA device here; allowed: cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def keep_freed_memory() -> None:
    """Have glibc keep freed blocks for reuse rather than hand them back to the OS.

    An update allocates and frees megabytes of activations (8 MB per layer for 8
    stacked PPDAC runs' estimators). By default glibc serves such blocks with
    fresh mmaps or trims them off the heap, and the page faults of touching new
    memory then cost a quarter of the update. Peak memory is unchanged; elsewhere
    than glibc this does nothing.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 32 * 2**20)
    libc.mallopt(m_trim_threshold, 2**30)


COMPILE_FROM = 1_000_000
"""Steps from which a run's gradients are compiled when PPDAC_COMPILE is auto.

Compiling takes 25-70 s at the start and then saves 1-3 ms an update of 100
steps (docs/performance.md), so a shorter run would not win back its cost.
"""


def checked_compile_mode() -> str:
    """$PPDAC_COMPILE, refusing `on` where inductor finds no C++ compiler: the run would silently train plainly."""
    mode = compile_mode()
    if mode == "on" and not compiler_available():
        raise ConfigError("PPDAC_COMPILE=on: torch.compile finds no C++ compiler here (g++, or $CXX); allowed: auto, off")
    return mode


def compiles(train: TrainConfig, device: torch.device) -> bool:
    """Whether a group of runs of `train` computes its losses through torch.compile here (ppdac_core/maths/compiled.py).

    Under `auto` only where it is worth it and works: on the CPU, where inductor
    finds a C++ compiler. Under `on` everywhere, a device's compiler left to torch.
    """
    mode = checked_compile_mode()
    if mode == "auto":
        return device.type == "cpu" and train.steps >= COMPILE_FROM and compiler_available()
    return mode == "on"


def build_algorithm(
    configs: Sequence[RunConfig],
    obs_dim: int,
    num_actions: int,
    num_agents: int,
    threads: int = 1,
    device: torch.device | str = "cpu",
) -> ActorCritic:
    """Build the group's algorithm with each run's networks initialised from its own seed.

    One intra-op thread by default: a single run's matrices are tiny and more
    threads only add overhead; a large stacked group may gain from more.
    Networks are initialised on the CPU (the same weights on every device),
    then the learner moves to `device`, and its losses are compiled where `compiles` says.
    """
    torch.set_num_threads(threads)
    match_blas_threads(threads)
    keep_freed_memory()
    cls = ALGORITHMS[configs[0].algo]
    singles = []
    for config in configs:
        torch.manual_seed(config.train.seed)
        singles.append(cls([config], obs_dim, num_actions, num_agents))
    if len(singles) == 1:
        group = singles[0]
    else:
        group = cls(configs, obs_dim, num_actions, num_agents)
        with torch.no_grad():
            modules = zip(group.stacked_modules(), *(s.stacked_modules() for s in singles), strict=True)
            for stacked, *parts in modules:
                for target, *sources in zip(stacked.parameters(), *(p.parameters() for p in parts), strict=True):
                    target.copy_(torch.cat(sources))
    group.to(device)
    if compiles(configs[0].train, group.device):
        group.compile()
    return group


class Trainer:
    """Owns the environments, the algorithm and the random streams of a group of runs."""

    def __init__(self, configs: Sequence[RunConfig], threads: int = 1, device: torch.device | str = "cpu") -> None:
        if len({group_key(c) for c in configs}) != 1:
            raise ConfigError("runs trained together must differ only in seed, lam, rho or zeta")
        first = configs[0]
        train = first.train
        self.configs = list(configs)
        self.seeds = [c.train.seed for c in configs]
        runs = len(configs)
        self.env: VecEnv = make_vec_env(first.env, runs * train.num_envs)
        self.eval_env: VecEnv = make_vec_env(first.env, runs * train.eval_episodes)
        n = self.env.num_agents
        self.layout = RunLayout(runs, train.num_envs, n)
        self.eval_layout = RunLayout(runs, train.eval_episodes, n)
        self.algo = build_algorithm(configs, self.env.obs_dim, self.env.num_actions, n, threads, device)
        self.noise_keys = rng.stream_keys(self.seeds, train.num_envs, ACTION_NOISE)
        self.buffer = RolloutBuffer(train.n_steps, train.num_envs, runs * n, self.env.obs_dim)
        self.staged = self.buffer if runs == 1 else RolloutBuffer(train.n_steps, runs * train.num_envs, n, self.env.obs_dim)
        """Where `collect` writes each step: the buffer itself for one run, else arrays in the environment's layout."""
        self.obs, _ = self.env.reset(seed=self.seeds)
        self.steps = 0
        """Environment steps of each run so far."""
        self.evals_done = 0

    def state_dict(self) -> dict:
        """Everything needed to continue exactly: counters, observations, env and algorithm state."""
        return {
            "steps": self.steps,
            "evals_done": self.evals_done,
            "obs": torch.from_numpy(self.obs.copy()),
            "env": self.env.state_dict(),
            "algo": self.algo.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.steps, self.evals_done = state["steps"], state["evals_done"]
        self.obs = state["obs"].numpy().copy()
        self.env.load_state_dict(state["env"])
        restarted = getattr(self.env, "restarted", None)  # an env that cannot save a game starts its next episodes
        if restarted is not None:
            self.obs = restarted
        self.algo.load_state_dict(state["algo"])

    def rollout(self) -> Rollout:
        """The collected rollout, on the learner's device."""
        return self.buffer.rollout().to(self.algo.device)

    def collect(self) -> None:
        """Fill the rollout buffer with n_steps steps of every copy of every run.

        Steps are written in the environment's layout and regrouped member-major
        once per rollout (one copy per array, not one per step); a single run's
        layouts coincide, so its steps go straight into the buffer.
        """
        buf, layout, copies = self.buffer, self.layout, self.layout.copies
        steps = self.configs[0].train.n_steps
        first = self.steps // copies
        noise = np.ascontiguousarray(
            layout.to_acting(action_noise(self.noise_keys, first, steps, (layout.agents, self.env.num_actions)), 1))
        staged = self.staged
        ended = np.empty((2, steps, self.env.num_envs), bool)  # terminated, truncated per copy: made per member below
        for t in range(steps):
            staged.obs[t] = self.obs
            actions = act(self.algo, layout, self.obs, noise[t])
            obs, staged.rewards[t], ended[0, t], ended[1, t], infos = self.env.step(actions)
            staged.actions[t] = actions
            staged.next_obs[t] = obs
            if "final_obs" in infos:
                np.copyto(staged.next_obs[t], infos["final_obs"], where=infos["_final_obs"][:, None, None])
            self.obs = obs
        if staged is not buf:
            for name in ("obs", "next_obs", "actions", "rewards"):
                getattr(buf, name)[:] = layout.to_members(getattr(staged, name), 1)
        buf.terminated[:], buf.truncated[:] = layout.flags(ended[0]), layout.flags(ended[1])
        buf.ids[:] = np.arange(first * copies, (first + steps) * copies).reshape(steps, copies)
        self.steps += self.configs[0].train.batch_steps

    def skip_evaluation(self) -> None:
        """Pass an evaluation of the grid without making it (`skipped_evaluations`): the next one keeps its seed."""
        self.evals_done += 1

    def evaluate(self, alive: Callable[[], None] | None = None) -> list[EvalResult]:
        """One episode in each evaluation copy; every run's result depends only on its seed and policy.

        `alive()` is called before every step: an evaluation of many long episodes can outlast a heartbeat.
        """
        seeds = [eval_seed(seed, self.evals_done) for seed in self.seeds]
        self.evals_done += 1
        layout, env = self.eval_layout, self.eval_env
        before_step = (lambda _t, _running, _totals: alive()) if alive is not None else None
        per_run = play_episodes(self.algo, env, layout, seeds, before_step).reshape(
            layout.runs, layout.copies, env.num_agents)
        return [
            EvalResult(
                episodes=layout.copies,
                mean_return=float(run.sum(1).mean()),
                std_return=float(run.sum(1).std()),
                agent_returns=[float(x) for x in run.mean(0)],
            )
            for run in per_run
        ]


def action_noise(keys: np.ndarray, first: int, steps: int, shape: tuple[int, int]) -> np.ndarray:
    """Gumbel noise (steps, len(keys), N, A) of steps first .. first + steps - 1, in one draw.

    The same numbers as drawing each step's on its own: a draw depends only on
    its stream's key and counter.
    """
    counters = np.repeat(np.arange(first, first + steps, dtype=np.uint64), len(keys))
    uniform = rng.uniform(np.tile(keys, steps), counters, site=0, shape=shape)
    return gumbel(uniform).reshape(steps, len(keys), *shape)


def act(algo: ActorCritic, layout: RunLayout, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Every run's sampled actions (R*B, N) for observations (R*B, N, D) and Gumbel noise already in acting's
    layout (R*N, B, A): a rollout regroups its whole draw once (`RunLayout.to_acting`)."""
    return layout.from_acting(algo.act_gumbel(layout.to_acting(obs), noise))


def play_episodes(
    algo: ActorCritic,
    env: VecEnv,
    layout: RunLayout,
    seeds: Sequence[int],
    before_step: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> np.ndarray:
    """One episode in every copy of `env`, each run's copies seeded by its seed: per-agent totals (R*B, N).

    `before_step(t, running, totals)` sees the environment before each step
    (for drawing episodes); a copy's episode ends at its first termination or
    truncation.
    """
    keys = rng.stream_keys(seeds, layout.copies, ACTION_NOISE)
    obs, _ = env.reset(seed=list(seeds))
    totals = np.zeros((env.num_envs, env.num_agents))
    running = np.ones(env.num_envs, bool)
    t = 0
    while running.any():
        if before_step is not None:
            before_step(t, running, totals)
        noise = layout.to_acting(action_noise(keys, t, 1, (layout.agents, env.num_actions))[0])
        obs, rewards, terminated, truncated, _ = env.step(act(algo, layout, obs, noise))
        totals += rewards * running[:, None]
        running &= ~(terminated | truncated)
        t += 1
    return totals
