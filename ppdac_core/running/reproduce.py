"""The experiments behind the paper's figures (docs/evaluation.md), as plans of runs.

Figure 3 compares IAC, SEAC and PPDAC (ζ ∈ {0, 0.2, 0.4, 0.8}) on one
environment; Figure 4 is one of the coin2 ablations, i.e. a sweep. A figure's
runs are resumable: a run whose fully resolved configuration already finished
in the database is not run again.

fig3a and fig3b run coin2 and coin3, whose bombs block as in the authors' code
that drew the paper's figures; fig3a-penalty and fig3b-penalty run the same
comparisons on coin2_penalty and coin3_penalty, the paper text's −0.5 rule.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass


from ppdac_core.config import PAPER, ConfigError, Experiments, RunConfig, SweepConfig
from ppdac_core.records.storage import Database
from ppdac_core.running.sweep import SPEED_CORES, Plan, job_cost, plan_runs, plan_sweep, run_cost, sweep_configs

ZETAS = (0.0, 0.2, 0.4, 0.8)
"""PPDAC's privacy levels in Figure 3."""
WAREHOUSE_ZETAS = (0.0, 0.4)
"""PPDAC's privacy levels on the warehouse: none, and the level the paper's coin results favour."""
BUDGETS = ("paper", "quick")


@dataclass(frozen=True)
class Figure:
    name: str
    env: str
    quick_steps: int
    """The documented smaller budget of `--budget quick`."""
    settings: str = PAPER
    """The named settings `reproduce` uses unless told: those whose runs match the paper's curve."""
    sweep: str | None = None
    """For Figure 4: the swept parameter; otherwise the figure compares `comparison(settings)`."""
    seeds: Mapping[str, int] = dataclasses.field(default_factory=dict)
    """Seeds per curve under named settings where the authors ran other than 3."""
    zetas: Mapping[str, tuple[float, ...]] = dataclasses.field(default_factory=dict)
    """PPDAC's ζ values under named settings where the authors ran other than ZETAS."""
    algos: tuple[str, ...] | None = None
    """Only these algorithms' curves (`--algos`); None: all of the panel's."""

    def default_seeds(self, settings: str) -> int:
        return self.seeds.get(settings, 3)

    def comparison(self, settings: str) -> tuple[tuple[str, Mapping[str, float]], ...]:
        """The curves of a Figure-3 panel: IAC, SEAC and PPDAC at each ζ (those of `algos` only, if it is set)."""
        curves = (("iac", {}), ("seac", {}), *(("ppdac", {"zeta": z}) for z in self.zetas.get(settings, ZETAS)))
        return tuple(c for c in curves if self.algos is None or c[0] in self.algos)

    def only(self, algos: str | None) -> Figure:
        """This panel restricted to the comma-separated `algos`; a ConfigError for a name it has no curve of."""
        if algos is None:
            return self
        if self.sweep is not None:
            raise ConfigError(f"--algos with {self.name}: it is a PPDAC sweep; allowed: --algos with a Figure 3 panel")
        names = tuple(dict.fromkeys(a.strip() for a in algos.split(",")))
        bad = [a for a in names if a not in ("iac", "seac", "ppdac")]
        if bad or not names:
            raise ConfigError(f"--algos {algos!r}; allowed: a comma-separated list of iac, seac, ppdac")
        return dataclasses.replace(self, algos=names)


AUTHORS = "authors"
"""The settings of the authors' code, which drew the paper's figures (docs/settings.md)."""

FIGURES = {
    f.name: f
    for f in (
        Figure("fig3a", "coin2", 1_000_000, AUTHORS, seeds={AUTHORS: 5}, zetas={AUTHORS: (*ZETAS, 1.0)}),
        Figure("fig3b", "coin3", 1_000_000, AUTHORS),
        Figure("fig3a-penalty", "coin2_penalty", 1_000_000),
        Figure("fig3b-penalty", "coin3_penalty", 1_000_000),
        Figure("fig3c", "lbf2", 1_000_000, AUTHORS),
        Figure("fig3d", "lbf3", 2_000_000, AUTHORS),
        Figure("fig3e", "lbf3_4", 2_000_000, AUTHORS),
        Figure("fig3f", "lbf2_coop", 2_000_000, AUTHORS),
        Figure("fig4-lambda", "coin2", 200_000, AUTHORS, sweep="lambda"),
        Figure("fig4-trajectory", "coin2", 200_000, AUTHORS, sweep="trajectory-length"),
        Figure("fig4-rho", "coin2", 200_000, AUTHORS, sweep="rho"),
        Figure("privacy-utility", "coin2", 200_000, AUTHORS, sweep="zeta"),
        Figure("warehouse", "rware_tiny2", 500_000, zetas={PAPER: WAREHOUSE_ZETAS, AUTHORS: WAREHOUSE_ZETAS}),
    )
}
"""The paper's figures. Each runs by default under the settings of the code that drew it: the authors'
(on coin2 their settings learn at their code's pace, REPRODUCTION.md); the penalty twins play the text's
game under the text's settings. `warehouse` is no figure of the paper but the same comparison on the SEAC
paper's tiny warehouse (the `rware` extra), under Table 1's settings since the authors never ran it."""

def figure(name: str) -> Figure:
    if name not in FIGURES:
        raise ConfigError(f"unknown figure {name!r}; allowed: {', '.join(FIGURES)}")
    return FIGURES[name]


def budget_steps(experiments: Experiments, fig: Figure, budget: str) -> int:
    """Steps per run: the paper's (the preset's budget, or the sweep's) or the quick one."""
    if budget not in BUDGETS:
        raise ConfigError(f"--budget {budget!r}; allowed: {', '.join(BUDGETS)}")
    if budget == "quick":
        return fig.quick_steps
    return experiments.sweeps[fig.sweep].steps if fig.sweep else experiments.envs[fig.env].budget


def figure_runs(experiments: Experiments, fig: Figure, steps: int, seeds: int, settings: str = PAPER) -> list[RunConfig]:
    """Every run of a Figure-3 comparison at `steps` steps per run, under the named settings."""
    return [
        experiments.resolve(algo, fig.env, {"seed": seed, "steps": steps, **overrides}, settings)
        for algo, overrides in fig.comparison(settings)
        for seed in range(1, seeds + 1)
    ]


def estimate_hours(configs: list[RunConfig]) -> float:
    """Rough wall time of these runs from scratch on the 2-core machine, from the sweep module's SPEED."""
    return sum(run_cost(c) for c in configs) / 3600


def hours_left(plan: Plan, workers: int, cores: int = SPEED_CORES) -> float:
    """Rough wall time of a plan's jobs on `workers` processes of a machine of `cores` cores (the 2-core one that
    SPEED was measured on, or a cluster's), resumed jobs only for the steps they have left. Each job is one
    process at one core's share of SPEED, and the jobs are handed out costliest first, as the pool does: one
    worker takes twice as long as two, and a lone job uses one core."""
    busy = [0.0] * max(1, min(workers, cores))
    for cost in sorted((job_cost(job) for job in plan.jobs), reverse=True):
        busy[busy.index(min(busy))] += cost * SPEED_CORES
    return max(busy) / 3600


def plan_figure(
    experiments: Experiments, db: Database, fig: Figure, steps: int, seeds: int, workers: int, settings: str = PAPER
) -> tuple[Plan, list[RunConfig]]:
    """The jobs still to run for `fig` (resuming its checkpointed runs), and all of its runs' configurations."""
    if fig.sweep is not None:
        sweep = figure_sweep(experiments, fig, steps, seeds, settings)
        return plan_sweep(experiments, db, sweep, workers), figure_configs(experiments, fig, steps, seeds, settings)
    configs = figure_runs(experiments, fig, steps, seeds, settings)
    return plan_runs(db, [(0.0, c) for c in configs], None, workers), configs


def figure_sweep(experiments: Experiments, fig: Figure, steps: int, seeds: int, settings: str = PAPER) -> SweepConfig:
    """The ablation behind a Figure-4 panel at `steps` steps and `seeds` seeds."""
    assert fig.sweep is not None, f"{fig.name} is a comparison, not a sweep"
    return dataclasses.replace(experiments.sweeps[fig.sweep], steps=steps, seeds=seeds, settings=settings)


def figure_configs(experiments: Experiments, fig: Figure, steps: int, seeds: int, settings: str = PAPER) -> list[RunConfig]:
    """Every run of `fig`, resolved (and so checked) before anything is written; seeds vary fastest."""
    if fig.sweep is None:
        return figure_runs(experiments, fig, steps, seeds, settings)
    sweep = figure_sweep(experiments, fig, steps, seeds, settings)
    return [config for _, config in sweep_configs(experiments, sweep)]
