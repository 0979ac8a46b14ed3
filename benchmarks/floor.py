"""How far a training update is from what this machine allows, measured rather than taken from a note.

    python benchmarks/floor.py --runs 8                     # stacked PPDAC coin2 runs
    python benchmarks/floor.py --algo iac --runs 1          # one IAC run (or seac)
    python benchmarks/floor.py & python benchmarks/floor.py    # both cores, as a 15-run sweep uses them
    python benchmarks/floor.py --json                       # one JSON line, for benchmarks/perf_table.py
    python benchmarks/floor.py --products bfloat16          # PPDAC's opt-in bfloat16 estimators, and their floor
    python benchmarks/floor.py --runs 1 --compiled          # the loop's losses compiled, as a run's are

One process and one thread (a 15-run sweep puts 8 runs in each of two), the
real objects, interleaved repeats: medians for the loop, the best repeat for
the floors (a floor is what the machine can do; noise only slows it). It
times every phase of the trainer's loop for R stacked coin2 runs (collect,
then for PPDAC observe, query, the estimators' step and the actor-critic
update; for IAC and SEAC the update) and counts their FLOPs with
torch.profiler. Then it times the update's dominant matrix products alone:
the same bmm calls (PPDAC: the estimators' chain, several member chunkings;
IAC and SEAC: the actor's and critic's chains on the rollout), into buffers
made beforehand, without bias, ReLU, loss, autograd or Adam; and the bare
env's steps of one rollout.

The floor of an update is those products, the rest of the update's FLOPs at
the same rate, and the bare env, with nothing else: no elementwise pass, no
optimiser, no acting, no Python. No float32 implementation on this machine
can beat it, so a target above it is out of reach here. With `--products
bfloat16` the loop runs PPDAC's opt-in bfloat16 estimators and the floor times
their products in bfloat16 (the rest of the update's FLOPs still at the
float32 products' rate): no implementation of that path can beat it.

Every round also pairs its loop with the float32 floor timed right after it
(`Floor.paired`). This machine switches between two speeds, some 1.5 times
apart, every few seconds; the best floor of all rounds comes from the faster
speed, while a loop timed once may come from either. A pair's two sides share
one speed.
"""

from __future__ import annotations

from itertools import pairwise
import argparse
import json
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from envs import make_vec_env
from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.maths.rollout import Rollout
from ppdac_core.maths.nets import StackedMLP
from ppdac_core.config import load_experiments
from ppdac_core.running.trainer import Trainer


def product_calls(weights: list[torch.Tensor], x: torch.Tensor, chunk: int) -> tuple[Callable[[], None], float]:
    """Every bmm of a stacked chain's forward and backward with `weights` (G, in, out) on input x (G, S, K),
    `chunk` members per call, and their FLOPs.

    The shapes are `_ReluChain`'s; the first layer's input needs no gradient,
    so it has no input-gradient product.
    """
    members, samples = x.shape[:2]
    sizes = [x.shape[-1], *(w.shape[-1] for w in weights)]
    acts = [x] + [x.new_empty(members, samples, n) for n in sizes[1:]]
    grads = [torch.randn(members, samples, n).to(x.dtype) for n in sizes[1:]]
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


def chain_weights(network: StackedMLP) -> list[torch.Tensor]:
    return [layer.weight.detach() for layer in network.linears]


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


@dataclass(frozen=True)
class Floor:
    """One measurement: the loop's phases (ms per update, medians) and the floor (ms per update, best)."""

    algo: str
    runs: int
    env_steps: int
    rollout_steps: int
    copies: int
    phases: dict[str, float]
    update_gflop: float
    products_ms: float
    products_gflop: float
    rest_ms: float
    env_ms: float
    bare_bmm_gflops: float
    products: str = "float32"
    """The dtype of the estimators' products, in the loop and in the floor (PPDAC's `estimator_precision`)."""
    paired: tuple[float, ...] = ()
    """Per round, the float32 floor timed in that round over the loop timed just before it: both in the same
    seconds, which on a machine that changes speed from one second to the next the best floor and a median loop
    are not."""

    @property
    def loop_ms(self) -> float:
        return sum(self.phases.values())

    @property
    def floor_ms(self) -> float:
        return self.products_ms + self.rest_ms + self.env_ms

    def steps_per_second(self, ms: float) -> float:
        return self.env_steps / ms * 1e3


def count_products(
    algo: ActorCritic, rollout: Rollout, dtype: torch.dtype = torch.float32
) -> tuple[float, torch.Tensor, dict, list[int]]:
    """The update's FLOPs, the dominant chain's input, its products' calls for each member chunking (PPDAC's
    estimators' in `dtype`), the chunkings."""
    if isinstance(algo, PPDAC):
        round_ = algo.query()
        assert round_ is not None
        update_flops = flops_of(algo.query) + flops_of(lambda: algo.train_estimators(round_[0], round_[2]))
        update_flops += flops_of(lambda: ActorCritic.update(algo, rollout))
        obs, actions = algo.history.obs_at(round_[0]), algo.history.actions_at(round_[0])
        x = algo.estimator_input(obs, actions)
        chunk_sizes = sorted({size for size in (1, 3, 6, 12, 24) if size < x.shape[0]} | {x.shape[0]})
        weights = [w.to(dtype) for w in chain_weights(algo.estimators)]
        chains = {size: [product_calls(weights, x.to(dtype), size)] for size in chunk_sizes}
    else:
        update_flops = flops_of(lambda: algo.update(rollout))
        x = rollout.obs.flatten(0, 1).transpose(0, 1).contiguous()
        chains = {algo.members: [product_calls(chain_weights(net), x, algo.members) for net in (algo.actor, algo.critic)]}
        chunk_sizes = [algo.members]
    return update_flops, x, chains, chunk_sizes


@contextmanager
def plain_losses(algo: ActorCritic) -> Iterator[None]:
    """The learner's gradients taken uncompiled for a while: inductor turns some small products into loops that
    torch.profiler does not count, and the floor counts every FLOP of the update. `compile` set the compiled
    ones on the instance, over the methods that take them through autograd."""
    fast = {name: algo.__dict__.pop(name) for name in ("gradient", "estimator_gradient") if name in algo.__dict__}
    try:
        yield
    finally:
        algo.__dict__.update(fast)


def measure(
    algo_name: str, runs: int, repeats: int, updates: int, products: str = "float32", compiled: bool = False
) -> tuple[Floor, dict[int, float]]:
    """The loop and its floor for `runs` stacked coin2 runs of `algo_name`; also the products' best ms by chunking.

    With `compiled` the loop computes its losses through torch.compile, as a run of the paper's budget does.
    """
    torch.set_num_threads(1)
    experiments = load_experiments()
    precision = {"estimator_precision": products} if products != "float32" else {}
    configs = [experiments.resolve(algo_name, "coin2", {"seed": s, "steps": 10**8, **precision}) for s in range(runs)]
    trainer = Trainer(configs)
    algo = trainer.algo
    if compiled:
        algo.compile()
    for _ in range(max(30, configs[0].train.warmup_steps // configs[0].train.batch_steps)):
        trainer.collect()
        rollout = trainer.rollout()
        algo.observe(rollout)
        algo.update(rollout)

    with plain_losses(algo):
        update_flops, x, chains, chunk_sizes = count_products(algo, rollout)
    low = count_products(algo, rollout, getattr(torch, products))[2] if products != "float32" else {}
    timed = {(dtype, size): (lambda calls=calls: [run() for run, _ in calls])
             for dtype, family in (("float32", chains), (products, low)) for size, calls in family.items()}
    products_flops = sum(flops for _, flops in chains[chunk_sizes[0]])
    a, b = torch.randn(6, 640, 64), torch.randn(6, 64, 64)
    bare_flops = 2 * 6 * 640 * 64 * 64
    env = make_vec_env(configs[0].env, trainer.env.num_envs)
    env.reset(seed=list(range(runs)))
    steps_per_update = configs[0].train.n_steps
    env_actions = np.random.default_rng(0).integers(0, env.num_actions, (steps_per_update, env.num_envs, env.num_agents))

    def bare_env() -> None:
        for step_actions in env_actions:
            env.step(step_actions)

    def ppdac_phases(rollout: object) -> list[float]:
        marks = [time.perf_counter()]
        algo.observe(rollout)
        marks.append(time.perf_counter())
        round_ = algo.query()
        marks.append(time.perf_counter())
        if round_ is not None:
            algo.train_estimators(round_[0], round_[2])
        marks.append(time.perf_counter())
        ActorCritic.update(algo, rollout)
        marks.append(time.perf_counter())
        return [hi - lo for lo, hi in pairwise(marks)]

    def update_phase(rollout: object) -> list[float]:
        start = time.perf_counter()
        algo.observe(rollout)
        algo.update(rollout)
        return [time.perf_counter() - start]

    learn, learning = (("observe", "query", "estimators", "actor-critic"), ppdac_phases) if isinstance(algo, PPDAC) \
        else (("update",), update_phase)
    phases = ("collect", *learn)
    times: dict[str, list[float]] = {p: [] for p in phases}
    product_ms: dict[tuple[str, int], list[float]] = {key: [] for key in timed}
    bare_ms, env_ms, paired = [], [], []
    rest_share = (update_flops - products_flops) / products_flops  # the rest's FLOPs run at the products' rate
    for _ in range(repeats):
        sums = dict.fromkeys(phases, 0.0)
        for _ in range(updates):
            start = time.perf_counter()
            trainer.collect()
            rollout = trainer.rollout()
            spent = [time.perf_counter() - start, *learning(rollout)]
            for phase, seconds in zip(phases, spent, strict=True):
                sums[phase] += seconds / updates
        for phase in phases:
            times[phase].append(sums[phase] * 1e3)
        for key, run in timed.items():
            product_ms[key].append(median_ms(run, 5))
        bare_ms.append(median_ms(lambda: [torch.bmm(a, b) for _ in range(50)], 5) / 50)
        env_ms.append(median_ms(bare_env, 5))
        float32_ms = min(v[-1] for (dtype, _), v in product_ms.items() if dtype == "float32")
        paired.append((float32_ms * (1 + rest_share) + env_ms[-1]) / sum(sums.values()) / 1e3)

    best = {size: min(v) for (dtype, size), v in product_ms.items() if dtype == products}
    floor = min(best.values())
    float32_ms = min(min(v) for (dtype, _), v in product_ms.items() if dtype == "float32")
    return Floor(
        algo=algo_name, runs=runs, env_steps=configs[0].train.batch_steps * runs, rollout_steps=steps_per_update,
        copies=env.num_envs,
        phases={p: statistics.median(v) for p, v in times.items()}, update_gflop=update_flops / 1e9,
        products_ms=floor, products_gflop=products_flops / 1e9, rest_ms=rest_share * float32_ms,
        env_ms=min(env_ms), bare_bmm_gflops=bare_flops / min(bare_ms) / 1e6, products=products, paired=tuple(paired),
    ), best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=("ppdac", "iac", "seac"), default="ppdac")
    parser.add_argument("--runs", type=count, default=8, help="coin2 runs stacked in the process")
    parser.add_argument("--repeats", type=count, default=7, help="rounds of the interleaved measurements")
    parser.add_argument("--updates", type=count, default=20, help="updates per round")
    parser.add_argument("--target", type=steps_per_second, default=100_000, help="aggregate env steps/s asked for")
    parser.add_argument("--processes", type=count, default=2, help="processes the target is spread over")
    parser.add_argument("--products", choices=("float32", "bfloat16"), default="float32",
                        help="PPDAC's estimators' products: the loop's estimator_precision and the floor's dtype")
    parser.add_argument("--compiled", action="store_true", help="the loop's losses through torch.compile, as a run's")
    parser.add_argument("--json", action="store_true", help="print the measurement as one JSON line, nothing else")
    args = parser.parse_args()
    if args.products != "float32" and args.algo != "ppdac":
        parser.error(f"--products {args.products}; allowed with --algo {args.algo}: float32 (only PPDAC's estimators take it)")
    result, by_chunk = measure(args.algo, args.runs, args.repeats, args.updates, args.products, args.compiled)
    if args.json:
        print(json.dumps(asdict(result)))
        return
    total, floor = result.loop_ms, result.products_ms
    steps = result.env_steps
    print(f"{args.runs} stacked {args.algo.upper()} coin2 runs, one thread, medians of {args.repeats} rounds of "
          f"{args.updates} updates")
    print(f"one update ({steps} env steps): {total:.2f} ms = {result.steps_per_second(total):,.0f} env steps/s, "
          f"{result.update_gflop:.3f} GFLOP = {result.update_gflop / total * 1e3:.0f} GFLOP/s")
    for phase, ms in result.phases.items():
        print(f"  {phase:13s} {ms:7.2f} ms  {ms / total:5.1%}")
    print(f"bare bmm (6, 640, 64) @ (6, 64, 64): {result.bare_bmm_gflops:.0f} GFLOP/s")
    what = f"the estimators' {args.products} products" if args.algo == "ppdac" else "the actor's and critic's products"
    print(f"{what} alone ({result.products_gflop:.3f} GFLOP), by members per call:")
    for size, t in by_chunk.items():
        print(f"  {size:3d}: {t:6.2f} ms  {result.products_gflop / t * 1e3:4.0f} GFLOP/s")
    if "estimators" in result.phases:
        step = result.phases["estimators"]
        rest = total - step
        print(f"the estimators' step takes {step / floor:.2f}x its products' best")
        print(f"with the step at that time, the loop would do {result.steps_per_second(rest + floor):,.0f} env steps/s "
              f"({total / (rest + floor):.2f}x)")
    print(f"floor: {what} ({floor:.2f} ms), the rest's {result.update_gflop - result.products_gflop:.3f} GFLOP at their "
          f"rate ({result.rest_ms:.2f} ms) and the bare env's {result.rollout_steps} steps of "
          f"{result.copies} copies ({result.env_ms:.2f} ms), nothing else: {result.floor_ms:.2f} ms, "
          f"{result.steps_per_second(result.floor_ms):,.0f} env steps/s; the loop is at "
          f"{result.floor_ms / total:.0%} of it")
    paired = sorted(result.paired)
    print(f"round by round, the floor timed in the same seconds as the loop: the loop at {statistics.median(paired):.0%} "
          f"of it ({paired[0]:.0%}-{paired[-1]:.0%})")
    budget = steps / (args.target / args.processes) * 1e3
    print(f"target {args.target:,.0f} over {args.processes} processes: {budget:.2f} ms per update, so the whole loop "
          f"at {result.update_gflop / budget * 1e3:.0f} GFLOP/s ({result.update_gflop / budget * 1e3 / result.bare_bmm_gflops:.0%} "
          f"of the bare bmm), against {result.products_gflop / floor * 1e3:.0f} for {what} alone")


if __name__ == "__main__":
    main()
