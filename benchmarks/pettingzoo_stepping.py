"""Stepping a PettingZoo preset's copies in a loop (what envs/pettingzoo.py does) against one worker process per
copy, random actions, same seeds: which is faster on this machine.

    python benchmarks/pettingzoo_stepping.py --env rware_tiny2 --copies 4 --steps 2000

A worker process pays a pipe round trip per step and copy; it wins only when a copy's step costs more than that
and there are cores to spare beside the learner.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from multiprocessing.connection import Connection

import numpy as np

from ppdac_core.config import load_experiments
from ppdac_core.config.pettingzoo import make


def _actions(agents: list[str], copies: int, actions: int) -> list[list[dict[str, int]]]:
    rng = np.random.default_rng(0)
    return [[{a: int(rng.integers(actions)) for a in agents} for _ in range(copies)] for _ in range(64)]


def _serve(conn: Connection, entry: str, kwargs: str, seed: int) -> None:
    env = make(entry, kwargs)
    env.reset(seed=seed)
    while (actions := conn.recv()) is not None:
        conn.send(_step(env, actions))


def _step(env: object, actions: dict[str, int]) -> np.ndarray:
    """One step's observations, flattened; an ended episode starts again at once, as ppdac's copies do."""
    observations = env.step(actions)[0]  # type: ignore[attr-defined]
    if not env.agents:  # type: ignore[attr-defined]
        observations = env.reset()[0]  # type: ignore[attr-defined]
    return np.concatenate([np.ravel(o) for o in observations.values()])


def in_a_loop(entry: str, kwargs: str, copies: int, steps: int, plan: list[list[dict[str, int]]]) -> float:
    envs = [make(entry, kwargs) for _ in range(copies)]
    for seed, env in enumerate(envs):
        env.reset(seed=seed)
    start = time.perf_counter()
    for i in range(steps):
        np.stack([_step(env, actions) for env, actions in zip(envs, plan[i % 64], strict=True)])
    return steps * copies / (time.perf_counter() - start)


def in_processes(entry: str, kwargs: str, copies: int, steps: int, plan: list[list[dict[str, int]]]) -> float:
    pipes = [mp.Pipe() for _ in range(copies)]
    workers = [mp.Process(target=_serve, args=(theirs, entry, kwargs, seed)) for seed, (_, theirs) in enumerate(pipes)]
    for worker in workers:
        worker.start()
    start = time.perf_counter()
    for i in range(steps):
        for (ours, _), actions in zip(pipes, plan[i % 64], strict=True):
            ours.send(actions)
        np.stack([ours.recv() for ours, _ in pipes])
    rate = steps * copies / (time.perf_counter() - start)
    for ours, _ in pipes:
        ours.send(None)
    for worker in workers:
        worker.join()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="rware_tiny2")
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    config = load_experiments().envs[args.env].env
    probe = make(config.entry, config.kwargs)
    plan = _actions(list(probe.possible_agents), args.copies, config.num_actions)
    loop = in_a_loop(config.entry, config.kwargs, args.copies, args.steps, plan)
    processes = in_processes(config.entry, config.kwargs, args.copies, args.steps, plan)
    print(f"{args.env}, {args.copies} copies: a loop {loop:,.0f} env steps/s; a process per copy {processes:,.0f} "
          f"env steps/s ({processes / loop:.2f}x)")


if __name__ == "__main__":
    main()
