"""Raw speed of the LBF envs: the native backend, and LBFVecEnv against bare lbforaging envs stepped in a loop.

The native env (envs/lbf_native.py) steps 4 and 1,024 copies of the preset
with pre-drawn random actions, autoresets included; the issue's targets are
1,000,000 env steps/s at 1,024 copies and 100,000 at 4 (lbf2).

The package sides step 4 copies of the lbf2 preset (12x12, 2 players, 2 foods) with the
same pre-drawn random actions for the same number of steps, resetting a copy
when its episode ends (all food eaten or 25 steps). The bare side is the
least work one can do with the package: raw `ForagingEnv`s, each step's
(B, N) action array turned into Python lists (as the wrapper does), no output
arrays, no bookkeeping beyond the step counter. Reports medians over a
few repeats of CPU time, interleaved (alternating which side goes first) so
that drift hits both sides alike.

    python benchmarks/lbf_env_speed.py [--steps 5000] [--repeats 10] [--native-only]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.lbf import LBFVecEnv, copy_seeds, foraging_kwargs  # noqa: E402
from envs.lbf_native import NativeLBFVecEnv  # noqa: E402
from ppdac_core.config import load_experiments  # noqa: E402

NUM_ENVS = 4
clock = time.process_time
"""CPU time of this process: both sides are single-threaded, and unlike wall time it
does not count other programs sharing the machine (2 cores here), which made wall
timings swing by 50% between repeats."""


def bare_run(config, actions: np.ndarray, seed: int) -> float:
    """Seconds to step NUM_ENVS bare ForagingEnvs through `actions` (T, B, N)."""
    from lbforaging.foraging.environment import ForagingEnv

    envs = [ForagingEnv(**foraging_kwargs(config)) for _ in range(NUM_ENVS)]
    for env, s in zip(envs, copy_seeds(seed, NUM_ENVS), strict=True):
        env.reset(seed=s)
    return bare_loop(envs, actions, config.episode_length)


def bare_loop(envs: list, actions: np.ndarray, limit: int) -> float:
    """Seconds to step `envs` one by one through `actions`, resetting each at its end or at `limit`."""
    steps = [0] * len(envs)
    gc.collect()
    start = clock()
    for step_actions in actions:
        acts = step_actions.tolist()
        for b, env in enumerate(envs):
            _obs, _rew, done, _trunc, _info = env.step(acts[b])
            steps[b] += 1
            if done or steps[b] >= limit:
                env.reset()
                steps[b] = 0
    return clock() - start


def timed_steps(env, actions: np.ndarray, seed: int) -> float:
    """Seconds to step a VecEnv, reset with `seed`, through `actions` (T, B, N)."""
    env.reset(seed=seed)
    gc.collect()
    start = clock()
    for step_actions in actions:
        env.step(step_actions)
    return clock() - start


def wrapper_run(config, actions: np.ndarray, seed: int) -> float:
    """Seconds to step one LBFVecEnv of NUM_ENVS copies through `actions` (T, B, N)."""
    return timed_steps(LBFVecEnv(config, NUM_ENVS), actions, seed)


class _ReplayEnv:
    """Stands in for a ForagingEnv at no cost: returns one fixed step result, ends every 40 steps."""

    def __init__(self, env) -> None:
        self.first = env.reset(seed=0)
        self.result = env.step([0] * env.n_agents)
        self.count = 0

    def step(self, actions):
        self.count += 1
        obs, rewards, _, trunc, info = self.result
        return obs, rewards, self.count % 40 == 0, trunc, info

    def reset(self, seed=None):
        return self.first


def bookkeeping_us(config, actions: np.ndarray) -> float:
    """Microseconds per vector step that LBFVecEnv adds on top of its copies' own steps.

    The wrapper's copies are swapped for `_ReplayEnv`s, and the same loop as
    `bare_run` over such stand-ins is subtracted: what is left is the wrapper's
    own work, measured without the package's noisy 80 us steps around it.
    """
    env = LBFVecEnv(config, NUM_ENVS)
    env.envs = [_ReplayEnv(e) for e in env.envs]
    stand_ins = [_ReplayEnv(e) for e in LBFVecEnv(config, NUM_ENVS).envs]
    gc.collect()
    start = clock()
    for step_actions in actions:
        env.step(step_actions)
    wrapped = clock() - start
    bare = bare_loop(stand_ins, actions, config.episode_length)
    return (wrapped - bare) / len(actions) * 1e6


def native_sps(config, copies: int, vector_steps: int, repeats: int) -> float:
    """Median env steps per CPU second of the native env over `repeats` runs of `vector_steps` steps."""
    actions = np.random.default_rng(0).integers(0, 6, size=(vector_steps, copies, config.players))
    times = [timed_steps(NativeLBFVecEnv(config, copies), actions, seed) for seed in range(repeats)]
    return vector_steps * copies / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5_000, help="vector steps per run (each steps 4 copies)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--preset", default="lbf2")
    parser.add_argument("--native-only", action="store_true", help="skip the package's envs")
    args = parser.parse_args()

    config = load_experiments().envs[args.preset].env
    for copies, steps in ((4, args.steps), (1024, max(args.steps // 20, 100))):
        sps = native_sps(config, copies, steps, args.repeats)
        print(f"native, {copies:5d} copies: {sps:12,.0f} env steps/s ({steps} vector steps x {args.repeats}, median CPU time)")
    if args.native_only:
        return
    config = dataclasses.replace(config, backend="lbforaging")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, size=(args.steps, NUM_ENVS, config.players))
    bare, wrapped = [], []
    for rep in range(args.repeats):
        if rep % 2:
            wrapped.append(wrapper_run(config, actions, seed=rep))
            bare.append(bare_run(config, actions, seed=rep))
        else:
            bare.append(bare_run(config, actions, seed=rep))
            wrapped.append(wrapper_run(config, actions, seed=rep))
    env_steps = args.steps * NUM_ENVS
    bare_sps = env_steps / statistics.median(bare)
    wrapped_sps = env_steps / statistics.median(wrapped)
    overhead = (statistics.median(wrapped) / statistics.median(bare) - 1.0) * 100
    print(f"preset {args.preset}, {NUM_ENVS} copies, {args.steps} vector steps x {args.repeats} repeats (medians of CPU time)")
    print(f"bare lbforaging loop: {bare_sps:10.0f} env steps/s")
    print(f"LBFVecEnv:            {wrapped_sps:10.0f} env steps/s")
    print(f"wrapper overhead:     {overhead:+.1f}% (end to end; noise is a few %)")
    extra = statistics.median(bookkeeping_us(config, actions) for _ in range(5))
    bare_step_us = statistics.median(bare) / args.steps * 1e6
    print(
        f"wrapper bookkeeping:  {extra:.1f} us per vector step of {bare_step_us:.0f} us "
        f"= {extra / bare_step_us * 100:.1f}% (copies replaced by free stand-ins)"
    )


if __name__ == "__main__":
    main()
