"""The same sweep on a Ray cluster of 1, 2 and 3 worker nodes on this machine, and what the paper would take on N.

    python benchmarks/cluster_scaling.py                 # 1, 2, 3 nodes; 6 runs of 50,000 steps
    python benchmarks/cluster_scaling.py --nodes 1,2 --steps 100000

Each worker node is a Ray node given one CPU and pinned to one core
(node k to core k mod the number of cores), so a node has its share of the
machine and no more: on a 2-core machine a third node shares a core. The sweep
(`ppdac sweep rho`, 3 values x 2 seeds, unstacked: one job per run) goes into a
fresh SQLite file; the wall time is the driver's, start-up included.

The projection prices every run of the paper's Figure 3 (all panels, at their
budgets, under the settings that match the figures) and Figure 4 (at coin2's
10^7 steps, 3 seeds) with the planner's own cost model (`run_cost`: seconds on
the 2-core machine), and spreads them over N machines of this kind at the
efficiency measured here (speed-up over nodes) for the largest cluster that had a core per node.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ppdac_core.config import load_experiments
from ppdac_core.running.reproduce import FIGURES, budget_steps, figure_configs
from ppdac_core.running.sweep import run_cost

BIN = Path(sys.executable).parent
os.environ["RAY_AUTH_MODE"] = "disabled"  # a cluster of this machine's own processes, for this script alone
ENV = dict(os.environ)


def measure(nodes: int, steps: int) -> float:
    """Wall seconds of the sweep on a fresh cluster of `nodes` one-CPU worker nodes, node k pinned to core k mod the
    number of cores (a node's processes inherit the affinity this process has while it starts them)."""
    from ray.cluster_utils import Cluster

    everywhere = os.sched_getaffinity(0)
    cluster = Cluster(initialize_head=True, enable_token_auth=False,
                      head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        for k in range(nodes):
            os.sched_setaffinity(0, {sorted(everywhere)[k % len(everywhere)]})
            cluster.add_node(num_cpus=1, include_dashboard=False)
        os.sched_setaffinity(0, everywhere)
        cluster.wait_for_nodes()
        with tempfile.TemporaryDirectory() as folder:
            command = [str(BIN / "ppdac"), "sweep", "rho", "--values", "0,0.5,1", "--seeds", "2", "--steps", str(steps),
                       "--no-stack", "--workers", str(nodes), "--backend", "ray", "--address", cluster.address,
                       "--db", f"sqlite:///{folder}/ppdac.db"]
            start = time.perf_counter()
            done = subprocess.run(command, env=ENV, capture_output=True, text=True)
            wall = time.perf_counter() - start
            if done.returncode:
                sys.exit(f"the sweep failed on {nodes} nodes:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
        return wall
    finally:
        os.sched_setaffinity(0, everywhere)
        cluster.shutdown()


def paper_hours() -> float:
    """Hours the paper's Figure 3 and Figure 4 take on one 2-core machine, by the planner's cost model."""
    experiments = load_experiments()
    seconds = 0.0
    for fig in FIGURES.values():
        if fig.name.endswith("-penalty") or fig.name == "privacy-utility":
            continue
        steps = budget_steps(experiments, fig, "paper") if fig.sweep is None else 10_000_000
        configs = figure_configs(experiments, fig, steps, fig.default_seeds(fig.settings), fig.settings)
        seconds += sum(run_cost(c) for c in configs)
    return seconds / 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", default="1,2,3", help="cluster sizes to measure, comma-separated")
    parser.add_argument("--steps", type=int, default=50_000, help="steps per run (6 runs)")
    args = parser.parse_args()
    sizes = [int(n) for n in args.nodes.split(",")]
    cores = os.cpu_count() or 1
    print(f"sweep rho, 6 unstacked runs of {args.steps:,} steps, one CPU per node, {cores} cores here")
    print("| nodes | wall s | env steps/s | per node | speed-up |")
    print("|---|---|---|---|---|")
    walls = {}
    for n in sizes:
        walls[n] = measure(n, args.steps)
        rate = 6 * args.steps / walls[n]
        print(f"| {n} | {walls[n]:.1f} | {rate:,.0f} | {rate / n:,.0f} | {walls[sizes[0]] / walls[n] * sizes[0]:.2f}x |",
              flush=True)
    fitting = [n for n in sizes if n <= cores and n > sizes[0]]
    efficiency = (walls[sizes[0]] * sizes[0] / walls[fitting[-1]]) / fitting[-1] if fitting else 1.0
    hours = paper_hours()
    print(f"\nThe paper's Figures 3 and 4: {hours:,.0f} h on one 2-core machine (the planner's cost model); "
          f"at the {efficiency:.0%} per-node efficiency measured above:")
    print("| machines | hours |")
    print("|---|---|")
    for machines in (1, 2, 4, 8, 16, 32):
        print(f"| {machines} | {hours / max(1.0, machines * efficiency):,.1f} |")


if __name__ == "__main__":
    main()
