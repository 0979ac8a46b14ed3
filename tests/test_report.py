"""Curves and sweep summaries on hand-made runs: t intervals, group labels, last-20 scores and CSV."""

import csv
import itertools
import json
import math
from pathlib import Path

import pytest

from ppdac_core.records.report import (
    Group,
    ReportError,
    Summary,
    curve,
    group_runs,
    summarize,
    t_interval,
    write_curves_csv,
    write_summary_csv,
)
from ppdac_core.config import Experiments
from ppdac_core.records.storage import Evaluation, Run


SEEDS = itertools.count(1)


def make_run(
    algo: str, returns: dict[int, float], env: str = "coin2", zeta: float = 0.0,
    sweep_id: int | None = None, sweep_value: float | None = None, seed: int | None = None,
    train: dict | None = None,
) -> Run:
    params = {"zeta": zeta, "lam": 0.5 if sweep_value is None else sweep_value} if algo == "ppdac" else {}
    seed = next(SEEDS) if seed is None else seed
    config = {"algo": algo, "env_name": env, "params": params, "train": {"seed": seed, "lr": 1e-4, **(train or {})}}
    return Run(
        id=seed, algo=algo, env=env, seed=seed, config=json.dumps(config), status="finished",
        sweep_id=sweep_id, sweep_value=sweep_value,
        evaluations=[Evaluation(step=step, mean_return=value) for step, value in returns.items()],
    )


def test_n3_interval_uses_t_4303_and_the_sample_std() -> None:
    # mean 3; sample variance ((1-3)² + (2-3)² + (6-3)²) / 2 = 7; half = 4.303 · √7 / √3 = 6.573.
    mean, half = t_interval([1, 2, 6])
    assert mean == 3
    assert half == pytest.approx(4.303 * math.sqrt(7) / math.sqrt(3), rel=1e-4)
    assert half == pytest.approx(6.573, abs=1e-3)


def test_one_value_has_no_interval_and_none_is_an_error() -> None:
    mean, half = t_interval([2.5])
    assert mean == 2.5 and math.isnan(half)
    with pytest.raises(ValueError):
        t_interval([])


def test_a_curve_is_one_full_configuration_labelled_by_what_differs() -> None:
    runs = [
        make_run("iac", {1: 0.0}), make_run("iac", {1: 1.0}), make_run("seac", {1: 0.0}),
        make_run("ppdac", {1: 0.0}, zeta=0.4), make_run("ppdac", {1: 0.0}, zeta=0.2),
        make_run("ppdac", {1: 0.0}, zeta=0.2), make_run("ppdac", {1: 0.0}, sweep_id=7, sweep_value=0.7),
        make_run("iac", {1: 0.0}, env="coin3"),
    ]
    groups = group_runs(runs, {7: "lambda"})
    labels = [(g.env, g.label, len(g.runs)) for g in groups]
    assert labels == [
        ("coin2", "PPDAC (λ=0.5, ζ=0.2)", 2), ("coin2", "PPDAC (λ=0.5, ζ=0.4)", 1), ("coin2", "PPDAC (λ=0.7, ζ=0)", 1),
        ("coin2", "IAC", 2), ("coin2", "SEAC", 1), ("coin3", "IAC", 1),
    ]
    assert [(g.param, g.value) for g in groups[:3]] == [(None, None), (None, None), ("lambda", 0.7)]
    assert [g.label for g in group_runs(runs[6:7])] == ["PPDAC (ζ=0)"]  # alone, it still names its privacy level


def test_runs_of_other_settings_never_share_a_curve() -> None:
    runs = [make_run("iac", {1: 0.0}, seed=1), make_run("iac", {1: 1.0}, seed=1, train={"lr": 3e-3}),
            make_run("iac", {1: 2.0}, seed=2, train={"hidden": [8]})]
    groups = group_runs(runs)
    assert [(g.label, len(g.runs)) for g in groups] == [
        ("IAC (hidden=[8], lr=0.0001)", 1), ("IAC (hidden=—, lr=0.0001)", 1), ("IAC (hidden=—, lr=0.003)", 1),
    ]
    lam = [make_run("ppdac", {1: 0.0}, seed=1, sweep_value=0.0), make_run("ppdac", {1: 0.0}, seed=1, sweep_value=2.0)]
    assert [(g.label, g.param) for g in group_runs(lam)] == [("PPDAC (λ=0, ζ=0)", None), ("PPDAC (λ=2, ζ=0)", None)]


def test_a_seed_counted_twice_in_one_configuration_is_an_error() -> None:
    runs = [make_run("iac", {1: 0.0}, seed=4), make_run("iac", {1: 1.0}, seed=4)]
    runs[1].id = 9
    with pytest.raises(ReportError, match="IAC on coin2: seed 4 appears in runs 4, 9 with one configuration"):
        group_runs(runs)


def test_curve_keeps_the_steps_every_seed_evaluated() -> None:
    group = Group("iac", "coin2", None, None, (
        make_run("iac", {100: 1.0, 200: 2.0, 300: 3.0}),
        make_run("iac", {100: 2.0, 200: 4.0, 300: 5.0}),
        make_run("iac", {100: 6.0, 200: 6.0}),
    ))
    c = curve(group)
    assert c.steps == [100, 200] and c.n_seeds == 3
    assert c.center == [3.0, 4.0]
    assert c.high[0] - c.center[0] == pytest.approx(4.3027 * math.sqrt(7) / math.sqrt(3))
    assert c.center[1] - c.low[1] == pytest.approx(4.3027 * 2 / math.sqrt(3))  # values 2, 4, 6: sample std 2
    assert c.seeds == ((1.0, 2.0), (2.0, 4.0), (6.0, 6.0))


def test_summary_is_mean_of_each_seeds_last_20_evaluations() -> None:
    rising = make_run("ppdac", {step: float(step) for step in range(25)})  # last 20: 5..24, mean 14.5
    flat = make_run("ppdac", {step: 10.0 for step in range(25)})  # mean 10
    short = make_run("ppdac", {step: 3.0 for step in range(8)})  # fewer than 20: all of them, mean 3
    summary = summarize(Group("ppdac", "coin2", "lambda", 0.7, (rising, flat, short)))
    per_seed = [14.5, 10.0, 3.0]
    mean = sum(per_seed) / 3
    std = math.sqrt(sum((v - mean) ** 2 for v in per_seed) / 2)
    assert summary.center == pytest.approx(mean)
    assert summary.high - summary.center == pytest.approx(4.3027 * std / math.sqrt(3))
    assert summary.last == 20


def test_per_seed_scores_are_in_seed_order_whatever_order_the_runs_came_in() -> None:
    runs = []
    for seed, value in ((3, 0.0), (1, 17.0), (2, 15.0)):
        run = make_run("ppdac", {step: value for step in range(25)})
        run.seed = seed
        runs.append(run)
    (group,) = group_runs(runs)
    assert [r.seed for r in group.runs] == [1, 2, 3]
    assert summarize(group).per_seed == (17.0, 15.0, 0.0)


def test_summary_uses_the_last_evaluations_by_step_not_by_insertion_order() -> None:
    run = make_run("iac", {step: 0.0 if step < 5 else 1.0 for step in reversed(range(25))})
    assert summarize(Group("iac", "coin2", None, None, (run,)), last=20).center == 1.0


def test_csv_rows_hold_label_step_seeds_and_interval(tmp_path: Path) -> None:
    group = Group("ppdac", "coin2", "zeta", 0.2, (make_run("ppdac", {10: 1.0, 20: 2.0}), make_run("ppdac", {10: 3.0, 20: 2.0})))
    path = write_curves_csv([curve(group)], tmp_path / "out" / "curves.csv")
    with path.open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["group", "algo", "env", "step", "n_seeds", "mean", "ci_low", "ci_high", "interval"]
    assert [(r["group"], r["algo"], r["env"], r["step"], r["n_seeds"]) for r in rows] == [
        ("PPDAC (ζ=0.2)", "ppdac", "coin2", "10", "2"), ("PPDAC (ζ=0.2)", "ppdac", "coin2", "20", "2"),
    ]
    # Step 10: values 1 and 3, sample std √2, t(1) = 12.706: half = 12.706 · √2 / √2.
    assert float(rows[0]["mean"]) == 2.0
    assert float(rows[0]["ci_low"]) == pytest.approx(2.0 - 12.7062) and float(rows[0]["ci_high"]) == pytest.approx(2.0 + 12.7062)
    assert float(rows[1]["ci_low"]) == float(rows[1]["ci_high"]) == 2.0

    summary_path = write_summary_csv([summarize(group)], tmp_path / "summary.csv")
    with summary_path.open(encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    assert (row["group"], row["param"], float(row["value"]), row["n_seeds"], row["last_evaluations"]) == (
        "PPDAC (ζ=0.2)", "zeta", 0.2, "2", "2"
    )
    assert float(row["mean"]) == pytest.approx(2.0)  # seed means 1.5 and 2.5


def test_curves_of_two_games_of_one_env_say_which_game_each_is(experiments: Experiments) -> None:
    """A penalty IAC run stored before the `bombs` key beside block PPDAC runs: every label names its rule."""
    old = json.loads(experiments.resolve("iac", "coin2", {"seed": 1}).to_json())
    del old["env"]["bombs"]
    new = experiments.resolve("ppdac", "coin2", {"seed": 1}).to_json()
    runs = [
        Run(id=1, algo="iac", env="coin2", seed=1, config=json.dumps(old), status="finished",
            evaluations=[Evaluation(step=1, mean_return=0.0)]),
        Run(id=2, algo="ppdac", env="coin2", seed=1, config=new, status="finished",
            evaluations=[Evaluation(step=1, mean_return=0.0)]),
    ]
    assert [g.label for g in group_runs(runs)] == ["PPDAC (ζ=0, bombs=block)", "IAC (bombs=penalty)"]
    assert [g.label for g in group_runs(runs[1:])] == ["PPDAC (ζ=0)"]


@pytest.mark.parametrize(("env", "finals", "bounds"), [
    ("lbf2", (0.95, 1.0, 0.6), (0.0, 1.0)),  # a share of the foods: at most 1
    ("coin2", (0.0, 0.2, 0.0), (0.0, math.inf)),  # block: nothing pays less than 0
    ("coin2_penalty", (0.0, 0.2, 0.0), (-math.inf, math.inf)),  # a bomb entered pays -0.5
])
def test_bands_stay_within_what_returns_can_be(
    experiments: Experiments, env: str, finals: tuple[float, ...], bounds: tuple[float, float]
) -> None:
    runs = [Run(id=seed, algo="iac", env=env, seed=seed, status="finished",
                config=experiments.resolve("iac", env, {"seed": seed}).to_json(),
                evaluations=[Evaluation(step=step, mean_return=final) for step in (10, 20)])
            for seed, final in enumerate(finals, 1)]
    [group] = group_runs(runs)
    assert group.bounds == bounds
    mean, half = t_interval(finals)
    expected = (max(mean - half, bounds[0]), min(mean + half, bounds[1]))
    assert expected != (mean - half, mean + half) or bounds == (-math.inf, math.inf)
    s, c = summarize(group), curve(group)
    assert (s.low, s.high) == pytest.approx(expected) and (c.low[-1], c.high[-1]) == pytest.approx(expected)
    assert s.center == c.center[-1] == pytest.approx(mean)


@pytest.mark.parametrize(("seeds", "asked", "lines"), [(3, None, 2 * (1 + 3)), (6, None, 2), (6, True, 2 * (1 + 6)),
                                                       (3, False, 2)])
def test_each_seed_is_drawn_under_its_curve_by_default_up_to_five_seeds(seeds: int, asked: bool | None, lines: int) -> None:
    from matplotlib.figure import Figure

    from ppdac_core.records.report import _draw_curves

    curves = [curve(Group(algo, "coin2", None, None, tuple(make_run(algo, {10: s, 20: s + 1.0}) for s in range(seeds))))
              for algo in ("iac", "seac")]
    ax = Figure().add_subplot()
    _draw_curves(ax, curves, asked)
    assert len(ax.get_lines()) == lines


def test_a_figure_names_the_game_settings_budget_and_seeds_of_its_curves(experiments: Experiments) -> None:
    from ppdac_core.records.report import facts

    def group(algo: str, env: str, seeds: int, settings: str = "paper", steps: int = 10**7) -> Group:
        runs = tuple(Run(id=seed, algo=algo, env=env, seed=seed, status="finished",
                         config=experiments.resolve(algo, env, {"seed": seed, "steps": steps}, settings).to_json(),
                         evaluations=[Evaluation(step=10, mean_return=0.5)]) for seed in range(1, seeds + 1))
        return Group(algo, env, None, None, runs)

    coin = [curve(group("iac", "coin2", 5, "authors")), curve(group("seac", "coin2", 3, "authors"))]
    assert facts(coin) == "bombs block, authors settings, 10M steps per run, 3–5 seeds"
    lbf = [summarize(group("iac", "lbf2", 3, "authors", 250_000)), summarize(group("iac", "lbf2", 3))]
    assert facts(lbf) == "lbforaging 1.1.1/2.0.0 rules, authors/paper settings, 250k/10M steps per run, 3 seeds"
    assert facts([curve(group("iac", "coin2_penalty", 1, steps=500))]) == "bombs penalty, paper settings, 500 steps per run, 1 seed"


def test_a_curve_whose_runs_have_not_finished_says_how_far_it_got() -> None:
    """A figure's title names the runs' budget; a curve still training is labelled with the steps it reached."""
    from ppdac_core.records.report import facts, unfinished

    done = make_run("iac", {1_000_000: 1.0, 3_200_000: 2.0})
    training = make_run("iac", {1_000_000: 1.5, 3_200_000: 2.5, 3_300_000: 2.6})
    for run in (done, training):
        run.total_steps = 10**7
    training.status = "running"
    assert unfinished(curve(Group("iac", "coin2", None, None, (done, training)))) == "running at 3.2M of 10M steps"
    assert unfinished(curve(Group("iac", "coin2", None, None, (done,)))) == ""
    done.status = "interrupted"
    assert unfinished(curve(Group("iac", "coin2", None, None, (done, training)))) == "interrupted/running at 3.2M of 10M steps"
    assert facts([summarize(Group("iac", "coin2", None, None, (done, training)))]) == "paper settings, 2 seeds\n2 of 2 runs not finished"


def test_a_long_label_wraps_in_the_legend_instead_of_squeezing_the_axes() -> None:
    """A curve labelled by a long setting (estimator_precision=bfloat16) once took a legend line so wide that the
    axes shrank to a third of the figure and its title ran off the left edge."""
    from ppdac_core.records.report import LEGEND_WIDTH, _figure, _legend

    fig = _figure((8.0, 4.5))
    ax = fig.add_subplot()
    long = "PPDAC (estimator_precision=bfloat16, ζ=0), 1 seed, no band"
    ax.plot([0, 1], [0, 1], label=long)
    ax.plot([0, 1], [1, 0], label="IAC, 5 seeds")
    _legend(fig)
    fig.canvas.draw()
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["PPDAC (estimator_precision=bfloat16,\nζ=0), 1 seed, no band", "IAC, 5 seeds"]
    assert all(len(line) <= LEGEND_WIDTH for text in texts for line in text.splitlines())
    assert ax.get_position().width > 0.5


def test_the_privacy_utility_figure_names_what_it_shows_and_draws_each_seed(experiments: Experiments, tmp_path: Path) -> None:
    """Its title says the game, settings, budget and seeds, its legend counts each point's seeds, and each of a few
    seeds' scores is drawn beside its mean."""
    from ppdac_core.records.report import render_privacy_utility
    from ppdac_core.records.storage import PrivacyAccount

    def point(zeta: float, tight: float | None) -> Summary:
        runs = []
        for seed in (1, 2, 3):
            config = experiments.resolve("ppdac", "coin2", {"seed": seed, "zeta": zeta, "steps": 10**7}, "authors")
            runs.append(Run(id=seed, algo="ppdac", env="coin2", seed=seed, status="finished", config=config.to_json(),
                            evaluations=[Evaluation(step=10, mean_return=seed + zeta)],
                            privacy=[PrivacyAccount(agent=0, zeta=zeta, rankings=5, most_ranked=5, tight_epsilon=tight)]))
        return summarize(Group("ppdac", "coin2", None, None, tuple(runs)))

    [svg] = render_privacy_utility([point(0.0, None), point(0.4, 12.5)], tmp_path / "pu", formats=("svg",))
    text = svg.read_text(encoding="utf-8")
    assert "bombs block, authors settings, 10M steps per run, 3 seeds" in text
    assert text.count("3 seeds") == 3  # the title's facts and both legend labels
    assert text.count('id="PathCollection_') == 2  # one set of open circles, a seed each, per point
