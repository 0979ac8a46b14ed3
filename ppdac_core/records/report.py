"""Learning curves and sweep summaries from recorded runs, as figures and CSV (docs/evaluation.md).

Settings have few seeds (three), so the paper's interval is Student-t with the
sample standard deviation: 1.96·σ/√n would be about 2.7 times too narrow at
n = 3. An Estimator (ppdac_core.maths.stats) picks another statistic over seeds
(median, IQM) or a bootstrap interval; t_interval and t_quantile live there too.
All but the `render_*` functions are pure; they read Run objects as
`Database.runs()` loads them (with their evaluations).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ppdac_core.config import ALGO_CONFIGS, PAPER, ConfigError, RunConfig, load_experiments
from ppdac_core.maths.stats import CURVE_RESAMPLES, FEWEST_BOOTSTRAP_SEEDS, Estimator, profile
from ppdac_core.maths.stats import t_interval as t_interval, t_quantile as t_quantile  # re-exported: callers import them from here
from ppdac_core.records.storage import Run

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MEAN_T = Estimator()
"""The default estimator: the mean over seeds with its Student-t interval."""

LAST_EVALUATIONS = 20
"""Appendix B scores a setting by the mean of each seed's last 20 evaluations."""

ALGO_NAMES = {name: cls.title for name, cls in sorted(ALGO_CONFIGS.items(), key=lambda item: item[0] != "ppdac")}
"""Each algorithm's name in labels, in the order curves are listed: the paper's method, then the baselines."""
SYMBOLS = {"zeta": "ζ", "lambda": "λ", "lam": "λ", "rho": "ρ", "trajectory-length": "m", "trajectory_length": "m"}
OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000", "#F0E442")
"""Colour-blind-safe palette (Okabe & Ito), yellow last: it is faint on white."""
CURVE_COLUMNS = ("group", "algo", "env", "step", "n_seeds", "mean", "ci_low", "ci_high")
SUMMARY_COLUMNS = ("group", "algo", "env", "param", "value", "n_seeds", "last_evaluations", "mean", "ci_low", "ci_high")


class ReportError(ValueError):
    """The runs asked for cannot make honest curves; the message is one line for the user."""


@dataclass(frozen=True)
class Group:
    """Runs of one full configuration that differ only by seed: they make one curve."""

    algo: str
    env: str
    param: str | None
    """The parameter that tells this group apart (the swept one, or the only one that differs); else None."""
    value: float | None
    runs: tuple[Run, ...]
    differs: tuple[tuple[str, Any], ...] = ()
    """(name, value) of every setting in which this curve differs from the others of its algorithm."""
    bounds: tuple[float, float] = (-math.inf, math.inf)
    """The least and most total return the runs' environment allows (`return_bounds`): a band stays within."""

    @property
    def label(self) -> str:
        name = ALGO_NAMES.get(self.algo, self.algo.upper())
        if self.differs:
            return f"{name} ({', '.join(f'{symbol(k)}={_show(v)}' for k, v in self.differs)})"
        if self.param is None:
            return name
        return f"{name} ({symbol(self.param)}={_show(self.value)})"


def symbol(param: str) -> str:
    """The paper's symbol for a parameter name (zeta → ζ); unknown names stay as they are."""
    return SYMBOLS.get(param, param)


def _show(value: Any) -> str:
    return f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def settings(run: Run) -> dict[str, Any]:
    """A run's whole configuration but its seed, as flat dotted keys (`params.zeta`, `env.width`).

    Read through `RunConfig.from_json`, so a key added since the run was stored
    shows the value the run had (a coin run stored before `bombs` shows
    `bombs=penalty`); a configuration that no longer parses is shown as stored.
    """
    try:
        text = _full_json(RunConfig.from_json(run.config))
    except ConfigError:
        text = run.config
    return _flat(text)


def _return_bounds(run: Run) -> tuple[float, float]:
    """What the run's environment lets an episode's total return be; unbounded for a configuration that no longer parses."""
    try:
        return RunConfig.from_json(run.config).env.return_bounds
    except ConfigError:
        return -math.inf, math.inf


def _within(bounds: tuple[float, float], low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An interval cut to what returns can be: a symmetric t band of seeds near 0 would reach below a return of 0."""
    return np.clip(low, *bounds), np.clip(high, *bounds)


def _full_json(config: RunConfig) -> str:
    """The stored form with every key, those a stored form leaves out at their old value too (ADDED_LATER)."""
    data = json.loads(config.to_json())
    for section, part in (("env", config.env), ("train", config.train), ("params", config.params)):
        data[section] = dataclasses.asdict(part) | data[section]
    return json.dumps(data, sort_keys=True)


def _flat(text: str) -> dict[str, Any]:
    flat: dict[str, Any] = {}

    def walk(value: Any, prefix: str) -> None:
        if isinstance(value, dict):
            for key, inner in value.items():
                walk(inner, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = json.dumps(value) if isinstance(value, list) else value

    walk(json.loads(text), "")
    flat.pop("train.seed", None)
    flat.setdefault("settings", PAPER)
    return flat


SECTION_ORDER = ("settings", "params", "train", "env")
ALWAYS_NAMED = {"ppdac": ("params.zeta",)}
"""Settings named in an algorithm's labels even when no other curve differs in them (PPDAC's privacy level)."""


def group_runs(runs: Iterable[Run], sweep_params: Mapping[int, str] | None = None) -> list[Group]:
    """Group runs into curves: one curve per full configuration (everything but the seed).

    Within a curve the runs are in seed order, so per-seed values line up
    across curves; a seed that appears twice in one configuration is a
    ReportError (two attempts would count as two seeds). Each curve is labelled
    by the settings in which it differs from the other curves of its
    algorithm on its environment, and by every environment setting in which
    any curves of that environment differ (the game itself: an IAC curve of
    another bomb rule than the PPDAC curves beside it says so). `sweep_params` maps sweep ids to their
    parameter, which names the value of those sweeps' curves.
    """
    sweep_params = sweep_params or {}
    members: dict[tuple[str, str, str], list[Run]] = {}
    flats: dict[tuple[str, str, str], dict[str, Any]] = {}
    for run in runs:
        flat = settings(run)
        key = (run.env, run.algo, json.dumps(flat, sort_keys=True, default=str))
        members.setdefault(key, []).append(run)
        flats[key] = flat
    for key, group in members.items():
        seeds = [r.seed for r in group]
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        if twice:
            ids = ", ".join(str(r.id) for r in group if r.seed == twice[0])
            raise ReportError(
                f"{ALGO_NAMES.get(key[1], key[1])} on {key[0]}: seed {twice[0]} appears in runs {ids} with one "
                f"configuration; a seed may count once (choose runs with --run)"
            )
    order = list(ALGO_NAMES)
    groups = []
    games = {
        env: [name for name in varying_keys([flats[k] for k in members if k[0] == env], ()) if name.startswith("env.")]
        for env in dict.fromkeys(k[0] for k in members)
    }
    for env, algo in dict.fromkeys((k[0], k[1]) for k in members):
        keys = [k for k in members if k[:2] == (env, algo)]
        varying = varying_keys([flats[k] for k in keys], ALWAYS_NAMED.get(algo, ()))
        varying += [name for name in games[env] if name not in varying]
        for k in keys:
            group = tuple(sorted(members[k], key=lambda r: r.seed))
            differs = tuple((setting_name(name, varying), flats[k].get(name, "—")) for name in varying)
            first = group[0]
            if first.sweep_id in sweep_params and first.sweep_value is not None:
                param, value = sweep_params[first.sweep_id], float(first.sweep_value)
            elif len(differs) == 1 and isinstance(differs[0][1], (int, float)):
                param, value = differs[0][0], float(differs[0][1])
            else:
                param, value = None, None
            groups.append(Group(algo, env, param, value, group, differs, _return_bounds(first)))

    def sort_key(g: Group) -> tuple[Any, ...]:
        rank = order.index(g.algo) if g.algo in order else len(order)
        return g.env, rank, g.algo, tuple((k, *_sortable(v)) for k, v in g.differs)

    return sorted(groups, key=sort_key)


def varying_keys(flats: Sequence[Mapping[str, Any]], always: Sequence[str]) -> list[str]:
    """The keys whose values are not the same in every one of `flats` (and `always`), params first, then train, env."""
    keys = {key for flat in flats for key in flat}
    varying = [key for key in keys if len({json.dumps(f.get(key), default=str) for f in flats}) > 1 or key in always]
    if "settings" in varying:  # a value a curve has from its named settings is named by them
        defaults = [_settings_default(f) for f in flats]
        varying = [key for key in varying if key == "settings" or key in always or any(
            d is None or json.dumps(d.get(key), default=str) != json.dumps(f.get(key), default=str)
            for f, d in zip(flats, defaults, strict=True))]

    def rank(key: str) -> tuple[int, str]:
        section = key.split(".", 1)[0]
        return (SECTION_ORDER.index(section) if section in SECTION_ORDER else len(SECTION_ORDER), key)

    return sorted(varying, key=rank)


@functools.lru_cache(maxsize=256)
def _resolved_flat(algo: str, env: str, name: str) -> dict[str, Any] | None:
    """The flat configuration experiments.toml gives `algo` on `env` under settings `name`; None if it cannot."""
    try:
        config = load_experiments().resolve(algo, env, {}, name)
    except ConfigError:
        return None
    return _flat(_full_json(config))


def _settings_default(flat: Mapping[str, Any]) -> dict[str, Any] | None:
    return _resolved_flat(str(flat.get("algo")), str(flat.get("env_name")), str(flat.get("settings")))


def setting_name(key: str, varying: Sequence[str]) -> str:
    """A key's last part (`zeta`), or all of it where that part alone would be ambiguous."""
    last = key.rsplit(".", 1)[-1]
    return last if sum(1 for k in varying if k.rsplit(".", 1)[-1] == last) == 1 else key


def _sortable(value: Any) -> tuple[int, float, str]:
    """Numbers in numeric order before anything else in text order."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return 0, float(value), ""
    return 1, 0.0, str(value)


@dataclass(frozen=True)
class Curve:
    """A group's statistic over seeds at every step all its seeds evaluated, with its 95% bounds."""

    group: Group
    steps: list[int]
    center: list[float]
    """The statistic over seeds (the paper's mean by default) at each step."""
    low: list[float]
    high: list[float]
    seeds: tuple[tuple[float, ...], ...] = ()
    """Each seed's return at those steps, in seed order, for `--seeds-lines`."""
    estimator: Estimator = Estimator()

    @property
    def n_seeds(self) -> int:
        return len(self.group.runs)


def curve(group: Group, estimator: Estimator = MEAN_T) -> Curve:
    """The statistic over a group's runs at the evaluation steps they all share (a running run shortens the curve)."""
    returns = [{ev.step: ev.mean_return for ev in run.evaluations} for run in group.runs]
    steps = sorted(set.intersection(*(set(r) for r in returns)))
    values = np.array([[r[step] for step in steps] for r in returns], dtype=float).reshape(len(returns), len(steps))
    center, low, high = estimator(values, CURVE_RESAMPLES) if steps else (np.zeros(0),) * 3
    low, high = _within(group.bounds, low, high)
    return Curve(group, steps, center.tolist(), low.tolist(), high.tolist(), tuple(map(tuple, values.tolist())), estimator)


METRICS = ("final", "auc")
"""final: the mean of a seed's last 20 evaluations (Appendix B); auc: its average return over training."""


def seed_scores(group: Group, metric: str = "final", last: int = LAST_EVALUATIONS) -> tuple[float, ...]:
    """One score per seed, in seed order: `final` averages its last `last` evaluations, `auc` the whole curve.

    `auc` is the area under the curve (trapezoids over steps) divided by the
    steps it spans, so it stays in return units; one evaluation is its own score.
    """
    if metric not in METRICS:
        raise ReportError(f"--metric {metric!r}; allowed: {', '.join(METRICS)}")
    scores = []
    for run in group.runs:
        evaluations = sorted(run.evaluations, key=lambda ev: ev.step)
        returns = np.array([ev.mean_return for ev in evaluations], dtype=float)
        steps = np.array([ev.step for ev in evaluations], dtype=float)
        if metric == "final":
            scores.append(float(np.mean(returns[-last:])))
        elif len(steps) == 1:
            scores.append(float(returns[0]))
        else:
            area = np.sum((returns[1:] + returns[:-1]) / 2 * np.diff(steps))
            scores.append(float(area / (steps[-1] - steps[0])))
    return tuple(scores)


@dataclass(frozen=True)
class Summary:
    """A group's final performance: over seeds, the statistic of each seed's mean of its last evaluations."""

    group: Group
    center: float
    low: float
    high: float
    last: int
    """Most evaluations averaged per seed (fewer when a run has fewer)."""
    per_seed: tuple[float, ...]
    """Each seed's own score, in seed order (the group's run order)."""
    estimator: Estimator = Estimator()


def summarize(group: Group, last: int = LAST_EVALUATIONS, estimator: Estimator = MEAN_T) -> Summary:
    """Appendix B's score: each seed's mean of its last `last` evaluations, then the statistic over seeds."""
    per_seed = seed_scores(group, "final", last)
    center, low, high = (float(v[0]) for v in estimator(np.array(per_seed)[:, None]))
    low, high = (float(v) for v in _within(group.bounds, np.array(low), np.array(high)))
    return Summary(group, center, low, high, min(last, max(len(run.evaluations) for run in group.runs)), per_seed, estimator)


def _write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[object]]) -> Path:
    """Write the table; a failed write (a full device) is an OSError that names `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with path.open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
    except OSError as err:
        raise OSError(err.errno, err.strerror, str(path)) from None
    return path


def _estimator(items: Sequence[Curve] | Sequence[Summary]) -> Estimator:
    """The one estimator of a table's rows (its column is named after the statistic)."""
    estimators = {item.estimator for item in items}
    if len(estimators) > 1:
        raise ValueError(f"rows computed with {len(estimators)} different statistics; allowed: one per table")
    return estimators.pop() if estimators else Estimator()


def _seeds(item: Curve | Summary) -> int:
    return len(item.group.runs)


def _band(items: Sequence[Curve] | Sequence[Summary]) -> str:
    """The interval's name for a figure of these rows: a seed range where the fewest seeds are too few to bootstrap."""
    return _estimator(items).band_for(min((_seeds(item) for item in items), default=FEWEST_BOOTSTRAP_SEEDS))


def write_curves_csv(curves: Sequence[Curve], path: Path) -> Path:
    """One row per curve and step: the statistic over seeds (a column named after it) and its 95% interval."""
    est = _estimator(curves)
    return _write_csv(path, (*CURVE_COLUMNS[:5], est.stat, "ci_low", "ci_high", "interval"), (
        [c.group.label, c.group.algo, c.group.env, step, c.n_seeds, center, low, high, est.interval_for(c.n_seeds)]
        for c in curves
        for step, center, low, high in zip(c.steps, c.center, c.low, c.high, strict=True)
    ))


def write_summary_csv(summaries: Sequence[Summary], path: Path) -> Path:
    """One row per curve (a swept value, or an algorithm): the last-evaluations score over seeds and its 95% interval."""
    est = _estimator(summaries)
    return _write_csv(path, (*SUMMARY_COLUMNS[:7], est.stat, "ci_low", "ci_high", "interval"), (
        [s.group.label, s.group.algo, s.group.env, s.group.param or "", "" if s.group.value is None else s.group.value,
         len(s.group.runs), s.last, s.center, s.low, s.high, est.interval_for(len(s.group.runs))]
        for s in summaries
    ))


def render_curves(
    curves: Sequence[Curve], env: str, stem: Path, formats: Iterable[str] = ("png", "svg"), seed_lines: bool | None = None,
) -> list[Path]:
    """Draw one environment's learning curves with shaded 95% bands; returns the files written."""
    fig = _figure((8.0, 4.5))
    ax = fig.add_subplot()
    _draw_curves(ax, curves, seed_lines)
    ax.set_title(f"{env}: {_estimator(curves).name} over seeds, {_band(curves)}\n{facts(curves)}", fontsize="medium")
    _legend(fig)
    return _save(fig, stem, formats)


def render_sweep(
    curves: Sequence[Curve], summaries: Sequence[Summary], param: str, title: str, stem: Path,
    formats: Iterable[str] = ("png", "svg"), seed_lines: bool | None = None,
) -> list[Path]:
    """Draw a sweep over `param`: each value's final score with its 95% interval, next to each value's curves."""
    fig = _figure((12.0, 4.5))
    score, curves_ax = fig.subplots(1, 2, width_ratios=[1, 1.7])
    colours = _colours(len(summaries))
    for x, (s, colour) in enumerate(zip(summaries, colours, strict=True)):
        score.errorbar([x], [s.center], yerr=_yerr(s), fmt="o", color=colour, capsize=5, markersize=7, elinewidth=2)
        if _show_seeds(seed_lines, summaries):
            _seed_points(score, x, s.per_seed, colour)
    score.set_xticks(range(len(summaries)), ["" if s.group.value is None else f"{s.group.value:g}" for s in summaries])
    score.set_xlim(-0.5, len(summaries) - 0.5)
    score.set_xlabel(param if symbol(param) == param else f"{symbol(param)} ({param})")
    last = max((s.last for s in summaries), default=LAST_EVALUATIONS)
    est = _estimator(summaries)
    score.set_ylabel(f"{est.name} of each seed's last {last} evaluations")
    score.set_title(f"final return, {_band(summaries)}")
    score.grid(alpha=0.3)
    _draw_curves(curves_ax, curves, seed_lines)
    curves_ax.set_title(f"learning curves, shaded {_band(curves)}")
    fig.suptitle(f"{title}\n{facts(summaries)}")
    _legend(fig)
    return _save(fig, stem, formats)


def render_grid(
    summaries: Sequence[Summary], points: Sequence[Mapping[str, Any]], key: str, title: str, stem: Path,
    formats: Iterable[str] = ("png", "svg"), seed_lines: bool | None = None,
) -> list[Path]:
    """Draw a grid's final scores against one of its parameters, `key`: one line per combination of the others.

    `points[i]` is the grid point (parameter → value) of `summaries[i]`.
    """
    values = list(dict.fromkeys(point[key] for point in points))
    series: dict[str, list[tuple[int, Summary]]] = {}
    for s, point in zip(summaries, points, strict=True):
        rest = ", ".join(f"{symbol(k)}={_show(v)}" for k, v in point.items() if k != key)
        series.setdefault(rest or ALGO_NAMES.get(s.group.algo, s.group.algo), []).append((values.index(point[key]), s))
    fig = _figure((8.0, 4.5))
    ax = fig.add_subplot()
    spread = min(0.3, 0.08 * (len(series) - 1))
    for n, ((name, items), colour) in enumerate(zip(series.items(), _colours(len(series)), strict=True)):
        offset = spread * (n / (len(series) - 1) - 0.5) if len(series) > 1 else 0.0
        xs = [x + offset for x, _ in items]
        ax.plot(xs, [s.center for _, s in items], color=colour, linewidth=1.0, alpha=0.6, label=name)
        for x, (_, s) in zip(xs, items, strict=True):
            ax.errorbar([x], [s.center], yerr=_yerr(s), fmt="o", color=colour, capsize=4, markersize=6, elinewidth=1.6)
            if _show_seeds(seed_lines, summaries):
                _seed_points(ax, x, s.per_seed, colour)
    ax.set_xticks(range(len(values)), [_show(v) for v in values])
    ax.set_xlim(-0.5, len(values) - 0.5)
    ax.set_xlabel(key if symbol(key) == key else f"{symbol(key)} ({key})")
    est = _estimator(summaries)
    last = max((s.last for s in summaries), default=LAST_EVALUATIONS)
    ax.set_ylabel(f"{est.name} of each seed's last {last} evaluations")
    ax.set_title(f"{title}: final return over {symbol(key)}, {_band(summaries)}\n{facts(summaries)}", fontsize="medium")
    ax.grid(alpha=0.3)
    _legend(fig)
    return _save(fig, stem, formats)


PROFILE_POINTS = 301
"""Thresholds a performance profile is drawn at: fine enough that its steps look like steps."""


def render_profile(
    summaries: Sequence[Summary], title: str, stem: Path, formats: Iterable[str] = ("png", "svg")
) -> list[Path]:
    """Draw each curve's performance profile: the fraction of its seeds whose final score exceeds each threshold.

    Unlike a mean it shows the whole distribution of seeds: a seed stuck at
    zero is a step at zero, not a wide band (Agarwal et al. 2021).
    """
    scores = [v for s in summaries for v in s.per_seed]
    pad = 0.05 * (max(scores) - min(scores)) or 1.0
    thresholds = np.linspace(min(scores) - pad, max(scores) + pad, PROFILE_POINTS)
    fig = _figure((8.0, 4.5))
    ax = fig.add_subplot()
    for s, colour in zip(summaries, _colours(len(summaries)), strict=True):
        fraction, low, high = profile(s.per_seed, thresholds)
        ax.plot(thresholds, fraction, color=colour, linewidth=1.8, label=f"{s.group.label}, {len(s.per_seed)} seeds")
        ax.fill_between(thresholds, low, high, color=colour, alpha=0.12, linewidth=0)
    last = max((s.last for s in summaries), default=LAST_EVALUATIONS)
    ax.set_xlabel(f"score τ (mean of a seed's last {last} evaluations)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.set_title(f"{title}: performance profile, shaded 95% percentile bootstrap")
    _legend(fig)
    return _save(fig, stem, formats)


FACTS = (("env.bombs", "bombs {}"), ("env.rules", "lbforaging {} rules"), ("settings", "{} settings"))
"""What a figure's runs were trained under that its title names: the game's rule, the named settings."""


def _steps(n: float) -> str:
    return f"{n / 1e6:g}M" if n >= 1e6 else f"{n / 1e3:g}k" if n >= 1e3 else f"{n:g}"


def facts(items: Sequence[Curve] | Sequence[Summary]) -> str:
    """The line under a figure's title: bomb rule or LBF rules, settings, budget and seeds of the curves drawn,
    each value once (a figure of several says them all), so no figure is read for another game or budget; and a
    second line counting the runs not finished, if any, whose scores are where they stand now."""
    flats = [settings(item.group.runs[0]) for item in items]
    parts = []
    for key, form in FACTS:
        values = list(dict.fromkeys(str(f[key]) for f in flats if key in f))
        if values:
            parts.append(form.format("/".join(values)))
    budgets = sorted({int(f["train.steps"]) for f in flats if "train.steps" in f})
    if budgets:
        parts.append("/".join(_steps(b) for b in budgets) + " steps per run")
    seeds = sorted({_seeds(item) for item in items})
    if seeds:
        parts.append(f"{seeds[0]}{f'–{seeds[-1]}' if len(seeds) > 1 else ''} seed{'s' if seeds[-1] > 1 else ''}")
    runs = [run for item in items for run in item.group.runs]
    training = sum(run.status != "finished" for run in runs)
    line = ", ".join(parts)
    return f"{line}\n{training} of {len(runs)} runs not finished" if training else line


SEEDS_SHOWN_UP_TO = 5
"""Each seed is drawn (faintly) under its aggregate by default when no curve of a figure has more seeds than this:
with so few, the seeds themselves say more than any band over them."""


def _show_seeds(asked: bool | None, items: Sequence[Curve] | Sequence[Summary]) -> bool:
    """`--seeds-lines`, or where it was not given, whether every curve has at most SEEDS_SHOWN_UP_TO seeds."""
    return asked if asked is not None else all(_seeds(item) <= SEEDS_SHOWN_UP_TO for item in items)


def _seed_points(ax: Axes, x: float, values: Sequence[float], colour: str, log: bool = False) -> None:
    """Each seed's score as an open circle just right of its aggregate, where the error bar does not hide it
    (on a `log` x axis, a fixed factor to its right)."""
    right = x * 1.12 if log else x + 0.1
    ax.scatter([right] * len(values), values, s=16, facecolors="none", edgecolors=colour, linewidths=1.0)


def _yerr(s: Summary) -> list[list[float]] | None:
    """Asymmetric error bars for matplotlib; none where the interval is unknown (one seed)."""
    if math.isnan(s.low):
        return None
    return [[s.center - s.low], [s.high - s.center]]


def privacy_spent(run: Run) -> float:
    """The tight ε(δ) a run's most-ranked trajectory spent: ∞ without privacy (ζ = 0), nan if none is recorded."""
    if not run.privacy:
        return math.nan
    account = run.privacy[0]
    if account.tight_epsilon is not None:
        return float(account.tight_epsilon)
    return math.inf if account.zeta == 0 else math.nan


def render_privacy_utility(
    summaries: Sequence[Summary], stem: Path, formats: Iterable[str] = ("png", "svg"), seed_lines: bool | None = None,
) -> list[Path]:
    """Final score against the ε(δ) each curve's trajectories actually spent (log axis): the trade-off as a picture.

    A point's x is the mean over seeds of the most-ranked trajectory's tight ε;
    no privacy (ζ = 0, ε = ∞) sits at the axis's right end, marked ∞, and
    answers that reveal nothing (ζ = 1, ε = 0) at its left end, marked 0.
    The title names the game, settings, budget and seeds (`facts`), and with
    few seeds each seed's score is drawn beside its mean, as in a sweep's figure.
    """
    spent = [[privacy_spent(run) for run in s.group.runs] for s in summaries]
    finite = [e for row in spent for e in row if math.isfinite(e) and e > 0]
    right, left = max(finite, default=1.0) * 3, min(finite, default=1.0) / 3
    fig = _figure((7.0, 4.5))
    ax = fig.add_subplot()
    for s, row, colour in zip(summaries, spent, _colours(len(summaries)), strict=True):
        values = [e for e in row if not math.isnan(e)]
        if not values:
            continue
        x = right if any(math.isinf(e) for e in values) else float(np.mean(values))
        x = left if x == 0 else x
        spread = None if x in (left, right) or len(values) < 2 else [[max(x - min(values), 0.0)], [max(max(values) - x, 0.0)]]
        label = f"{s.group.label}, {len(s.per_seed)} seed{'s' if len(s.per_seed) != 1 else ''}"
        ax.errorbar([x], [s.center], xerr=spread, yerr=_yerr(s), fmt="o", color=colour, capsize=4, label=label)
        if _show_seeds(seed_lines, summaries):
            _seed_points(ax, x, s.per_seed, colour, log=True)
    ax.set_xscale("log")
    ticks = [t for t in ax.get_xticks() if left * 1.5 < t < right / 1.5]
    ax.set_xticks([left, *ticks, right], ["0", *(f"{t:g}" for t in ticks), "∞"])
    ax.set_xlim(left / 1.5, right * 1.5)
    deltas = {p.delta for s in summaries for run in s.group.runs for p in run.privacy if p.delta is not None}
    ax.set_xlabel(f"ε(δ = {', '.join(f'{d:g}' for d in sorted(deltas)) or '?'}) spent by the most-ranked trajectory "
                  f"(log scale)")
    ax.set_ylabel(f"final return (mean of last {LAST_EVALUATIONS} evaluations)")
    if summaries:
        fig.suptitle(f"{summaries[0].group.env}: privacy against utility, {summaries[0].estimator.name} with "
                     f"{_band(summaries)}\n{facts(summaries)}")
    ax.grid(alpha=0.3)
    _legend(fig, "outside right lower")
    return _save(fig, stem, formats)


LEGEND_WIDTH = 40
"""Characters of a legend line before it wraps: a curve labelled by several settings it differs in (a long
name such as estimator_precision=bfloat16) made one line so wide that the axes shrank to a strip."""


def _legend(fig: Figure, loc: str = "outside right upper") -> None:
    """Every axes' labelled artists in one legend right of the plot, each label wrapped at LEGEND_WIDTH
    (`loc` "outside right lower" leaves the corner above it to a title of several lines)."""
    handles, labels = [], []
    for ax in fig.axes:
        more_handles, more_labels = ax.get_legend_handles_labels()
        handles += more_handles
        labels += [textwrap.fill(label, LEGEND_WIDTH, break_long_words=False) for label in more_labels]
    fig.legend(handles, labels, loc=loc, frameon=False)


def _figure(size: tuple[float, float]) -> Figure:
    """A figure on the Agg canvas, without pyplot's global state (imported here: the CLI starts faster)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def unfinished(c: Curve) -> str:
    """A note such as "running at 3.2M of 10M steps" for a curve some of whose runs have not finished, so that it
    is not read at the budget the title names; empty for a finished one."""
    statuses = sorted({run.status for run in c.group.runs} - {"finished"})
    if not statuses:
        return ""
    total = max(run.total_steps for run in c.group.runs)
    return f"{'/'.join(statuses)} at {_steps(c.steps[-1] if c.steps else 0)} of {_steps(total)} steps"


def _colours(n: int) -> list[str]:
    return [OKABE_ITO[i % len(OKABE_ITO)] for i in range(n)]


def _draw_curves(ax: Axes, curves: Sequence[Curve], seed_lines: bool | None = None) -> None:
    from matplotlib.ticker import EngFormatter

    seed_lines = _show_seeds(seed_lines, curves)
    for c, colour in zip(curves, _colours(len(curves)), strict=True):
        steps = np.asarray(c.steps)
        if seed_lines:
            for seed in c.seeds:
                ax.plot(steps, seed, color=colour, linewidth=0.6, alpha=0.45)
        seeds = "1 seed, no band" if c.n_seeds == 1 else f"{c.n_seeds} seeds"
        note = unfinished(c)
        ax.plot(steps, c.center, color=colour, linewidth=1.8, marker="o" if len(steps) == 1 else None,
                label=f"{c.group.label}, {seeds}" + (f"\n{note}" if note else ""))
        ax.fill_between(steps, c.low, c.high, color=colour, alpha=0.2, linewidth=0)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_xlabel("environment steps")
    ax.set_ylabel("average total return")
    ax.grid(alpha=0.3)


def _save(fig: Figure, stem: Path, formats: Iterable[str]) -> list[Path]:
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = stem.parent / f"{stem.name}.{fmt}"
        fig.savefig(path, format=fmt, dpi=150)
        paths.append(path)
    return paths
