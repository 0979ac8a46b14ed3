"""How far a stacked PPDAC update is from what this machine allows, measured rather than taken from a note.

    python benchmarks/floor.py --runs 8
    python benchmarks/floor.py & python benchmarks/floor.py    # both cores, as a 15-run sweep uses them

One process and one thread (a 15-run sweep puts 8 runs in each of two), the
real objects, interleaved repeats: medians for the loop, the best repeat for
the floors (a floor is what the machine can do; noise only slows it). It
times every phase of the trainer's loop for R stacked PPDAC coin2 runs:
collect, observe, query (server draws, rankings, targets), the estimators'
step, and the actor-critic update, and counts their FLOPs with
torch.profiler. Then it times the estimators' matrix products alone: the same
bmm calls, several member chunkings, into buffers made beforehand, without
bias, ReLU, loss, autograd or Adam; and the bare env's steps of one rollout.

The floor of an update is those products, the rest of the update's FLOPs at
the same rate, and the bare env, with nothing else: no elementwise pass, no
optimiser, no acting, no Python. No float32 implementation on this machine
can beat it, so a target above it is out of reach here.
"""

from __future__ import annotations

from itertools import pairwise
import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from envs import make_vec_env
from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.config import load_experiments
from ppdac_core.running.trainer import Trainer


def product_calls(algo: PPDAC, x: torch.Tensor, chunk: int) -> tuple[Callable[[], None], float]:
    """Every bmm of the estimators' forward and backward on input x (G*E, S, K), `chunk` members per call,
    and their FLOPs.

    The shapes are the chain's (`_ReluChain`); the first layer's input needs no
    gradient, so it has no input-gradient product.
    """
    weights = [layer.weight.detach() for layer in algo.estimators.linears]
    members, samples = x.shape[:2]
    sizes = [x.shape[-1], *(w.shape[-1] for w in weights)]
    acts = [x] + [x.new_empty(members, samples, n) for n in sizes[1:]]
    grads = [torch.randn(members, samples, n) for n in sizes[1:]]
    weight_grads = [torch.empty_like(w) for w in weights]
    chunks = [slice(lo, lo + chunk) for lo in range(0, members, chunk)]

    def run() -> None:
        for c in chunks:
            for i, w in enumerate(weights):
                torch.bmm(acts[i][c], w[c], out=acts[i + 1][c])
            for i in reversed(range(len(weights))):
                torch.bmm(acts[i][c].transpose(1, 2), grads[i][c], out=weight_grads[i][c])
                if i > 0:
                    torch.bmm(grads[i][c], weights[i][c].transpose(1, 2), out=grads[i - 1][c])

    pairs = list(pairwise(sizes))
    flops = 2 * members * samples * (2 * sum(a * b for a, b in pairs) + sum(a * b for a, b in pairs[1:]))
    return run, float(flops)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def flops_of(fn: Callable[[], object]) -> float:
    """FLOPs of the matrix products `fn` runs, as torch.profiler counts them."""
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        fn()
    return float(sum(event.flops for event in prof.key_averages() if event.flops))


def count(text: str) -> int:
    """A positive integer option, else argparse's one-line usage error."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer >= 1")
    return int(text)


def steps_per_second(text: str) -> float:
    """A positive number of env steps/s, else argparse's one-line usage error."""
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: a number > 0")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=count, default=8, help="PPDAC coin2 runs stacked in the process")
    parser.add_argument("--repeats", type=count, default=7, help="rounds of the interleaved measurements")
    parser.add_argument("--updates", type=count, default=20, help="updates per round")
    parser.add_argument("--target", type=steps_per_second, default=100_000, help="aggregate env steps/s asked for")
    parser.add_argument("--processes", type=count, default=2, help="processes the target is spread over")
    args = parser.parse_args()
    torch.set_num_threads(1)
    experiments = load_experiments()
    configs = [experiments.resolve("ppdac", "coin2", {"seed": s, "steps": 10**8}) for s in range(args.runs)]
    trainer = Trainer(configs)
    algo = trainer.algo
    assert isinstance(algo, PPDAC)
    for _ in range(max(30, configs[0].train.warmup_steps // configs[0].train.batch_steps)):
        trainer.collect()
        rollout = trainer.rollout()
        algo.observe(rollout)
        algo.update(rollout)

    round_ = algo.query()
    assert round_ is not None
    update_flops = flops_of(algo.query) + flops_of(lambda: algo.train_estimators(round_[0], round_[2]))
    update_flops += flops_of(lambda: ActorCritic.update(algo, rollout))
    obs, actions, _ = algo.history.lookup(round_[0])
    x = algo.estimator_input(obs, actions)
    chunk_sizes = sorted({size for size in (1, 3, 6, 12, 24) if size < x.shape[0]} | {x.shape[0]})
    products = {size: product_calls(algo, x, size) for size in chunk_sizes}
    estimator_flops = products[1][1]
    a, b = torch.randn(6, 640, 64), torch.randn(6, 64, 64)
    bare_flops = 2 * 6 * 640 * 64 * 64
    env = make_vec_env(configs[0].env, trainer.env.num_envs)
    env.reset(seed=list(range(args.runs)))
    steps_per_update = configs[0].train.n_steps
    env_actions = np.random.default_rng(0).integers(0, env.num_actions, (steps_per_update, env.num_envs, env.num_agents))

    def bare_env() -> None:
        for step_actions in env_actions:
            env.step(step_actions)

    phases = ("collect", "observe", "query", "estimators", "actor-critic")
    times: dict[str, list[float]] = {p: [] for p in phases}
    product_ms: dict[int, list[float]] = {size: [] for size in chunk_sizes}
    bare_ms, env_ms = [], []
    for _ in range(args.repeats):
        sums = dict.fromkeys(phases, 0.0)
        for _ in range(args.updates):
            marks = [time.perf_counter()]
            trainer.collect()
            rollout = trainer.rollout()
            marks.append(time.perf_counter())
            algo.observe(rollout)
            marks.append(time.perf_counter())
            round_ = algo.query()
            marks.append(time.perf_counter())
            if round_ is not None:
                algo.train_estimators(round_[0], round_[2])
            marks.append(time.perf_counter())
            ActorCritic.update(algo, rollout)
            marks.append(time.perf_counter())
            for phase, (lo, hi) in zip(phases, pairwise(marks), strict=True):
                sums[phase] += (hi - lo) / args.updates
        for phase in phases:
            times[phase].append(sums[phase] * 1e3)
        for size, (run, _) in products.items():
            product_ms[size].append(median_ms(run, 5))
        bare_ms.append(median_ms(lambda: [torch.bmm(a, b) for _ in range(50)], 5) / 50)
        env_ms.append(median_ms(bare_env, 5))

    ms = {p: statistics.median(v) for p, v in times.items()}
    total = sum(ms.values())
    best = min(chunk_sizes, key=lambda size: min(product_ms[size]))
    floor = min(product_ms[best])
    bare = min(bare_ms)
    env_floor = min(env_ms)
    bare_rate = bare_flops / bare / 1e6
    steps = 100 * args.runs
    rest = total - ms["estimators"]
    ceiling = steps / (rest + floor) * 1e3
    budget = steps / (args.target / args.processes) * 1e3
    print(f"{args.runs} stacked PPDAC coin2 runs, one thread, medians of {args.repeats} rounds of {args.updates} updates")
    print(f"one update ({steps} env steps): {total:.2f} ms = {steps / total * 1e3:,.0f} env steps/s, "
          f"{update_flops / 1e9:.3f} GFLOP = {update_flops / total / 1e6:.0f} GFLOP/s")
    for p in phases:
        print(f"  {p:13s} {ms[p]:7.2f} ms  {ms[p] / total:5.1%}")
    print(f"bare bmm (6, 640, 64) @ (6, 64, 64): {bare * 1e3:.0f} us, {bare_rate:.0f} GFLOP/s")
    print(f"estimators' products alone ({estimator_flops / 1e9:.3f} GFLOP), by members per call:")
    for size in chunk_sizes:
        t = min(product_ms[size])
        print(f"  {size:3d}: {t:6.2f} ms  {estimator_flops / t / 1e6:4.0f} GFLOP/s")
    print(f"the estimators' step takes {ms['estimators'] / floor:.2f}x its products' best ({best} per call)")
    print(f"with the step at that time, the loop would do {ceiling:,.0f} env steps/s ({ceiling * total / steps / 1e3:.2f}x)")
    products_rate = estimator_flops / floor
    least = floor + (update_flops - estimator_flops) / products_rate + env_floor
    print(f"floor: the estimators' products ({floor:.2f} ms), the rest's {(update_flops - estimator_flops) / 1e9:.3f} "
          f"GFLOP at their rate ({(update_flops - estimator_flops) / products_rate:.2f} ms) and the bare env's "
          f"{steps_per_update} steps of {env.num_envs} copies ({env_floor:.2f} ms), nothing else: {least:.2f} ms, "
          f"{steps / least * 1e3:,.0f} env steps/s")
    print(f"target {args.target:,.0f} over {args.processes} processes: {budget:.2f} ms per update, so the whole loop "
          f"at {update_flops / budget / 1e6:.0f} GFLOP/s ({update_flops / budget / 1e6 / bare_rate:.0%} of the bare bmm), "
          f"against {estimator_flops / floor / 1e6:.0f} for the estimators' products alone; "
          f"{budget - floor:.2f} ms would be left for what takes {rest:.2f} ms now")


if __name__ == "__main__":
    main()
