"""The arithmetic behind the performance table: what it says about a window must follow from what was measured."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import perf_table  # noqa: E402
import sweep_time  # noqa: E402


def test_a_sweep_line_is_start_up_plus_a_cost_per_step_through_both_budgets() -> None:
    line = sweep_time.Line.through((50_000, 30.0), (500_000, 210.0))
    assert line.per_step == pytest.approx(180 / 450_000)
    assert line.fixed == pytest.approx(10.0)
    assert line.at(10_000_000) == pytest.approx(10 + 4000)


def test_a_ratio_is_the_median_of_each_rounds_own_with_their_range() -> None:
    rounds = [{"floor": 100.0, "fast": 30.0}, {"floor": 50.0, "fast": 40.0}, {"floor": 200.0, "fast": 100.0}]
    assert perf_table.median_ratio(rounds, "fast", "floor") == "50% (30%-80%)"
    assert perf_table.median_ratio(rounds[:2], "fast", "floor") == "55% (30%-80%)"
    assert perf_table.median_ratio(rounds[:1], "fast", "floor") == "30%"


def test_pairs_ratios_are_this_code_over_the_reference_measured_beside_it() -> None:
    def measured(minutes: float) -> sweep_time.Measurement:
        return sweep_time.Measurement(minutes, None, None)

    pairs = [(measured(80), measured(60)), (measured(100), measured(40)), (measured(90), measured(81))]
    lines = sweep_time.summary(pairs)
    assert lines[:3] == ["pair 1: 60 against 80 min, ratio 0.75", "pair 2: 40 against 100 min, ratio 0.40",
                         "pair 3: 81 against 90 min, ratio 0.90"]
    assert lines[3] == "median ratio 0.75 (range 0.40-0.90); medians 60 against 90 min, ratio 0.67"


def test_seeded_runs_agree_or_say_where_they_part_and_by_how_much() -> None:
    ours = [(10_000, 0.25), (20_000, 0.33), (30_000, 0.45)]
    assert perf_table.agreement(ours, list(ours)) == "identical (3 evaluations)"
    theirs = [(10_000, 0.25), (20_000, 0.32), (30_000, 0.48)]
    assert perf_table.agreement(ours, theirs) == (
        "first 1 of 3 identical; from step 20,000 they differ by up to 0.03 (e.g. 0.33 against 0.32)")
    assert perf_table.agreement(ours, [(10_000, 0.25), (25_000, 0.33), (30_000, 0.45)]).startswith(
        "evaluated at other steps: [10000, 20000, 30000] against [10000, 25000, 30000]")


def test_the_readme_block_is_replaced_between_its_marks_and_nothing_else(tmp_path: Path) -> None:
    start, end = perf_table.README_MARKS
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{start}\nold table\n{end}\n\nafter\n")
    perf_table.write_readme(["| new | table |"], readme)
    text = readme.read_text()
    assert text.startswith(f"# title\n\nbefore\n\n{start}\nMeasured ")
    assert text.endswith(f"\n\n| new | table |\n{end}\n\nafter\n")
    assert "old table" not in text
    assert (Path(__file__).resolve().parents[1] / "README.md").read_text().count(start) == 1


@pytest.mark.parametrize(("flags", "message"), [
    (["--repeats", "0"], "--repeats 0; allowed: 1 or more"),
    (["--steps", "-5"], "--steps -5; allowed: 1 or more"),
    (["--sweep-pairs", "0"], "--sweep-pairs 0; allowed: 1 or more"),
    (["--sweep-against", "/nowhere"], "--sweep-against /nowhere: no ppdac checkout there; allowed: a folder "
                                      "holding ppdac_cli/ and ppdac_core/"),
])
def test_bad_flags_are_one_line_errors_before_anything_is_measured(
    flags: list[str], message: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(sys, "argv", ["perf_table.py", "--floors-only", *flags])
    with pytest.raises(SystemExit) as stopped:
        perf_table.main()
    assert stopped.value.code == message
    assert capsys.readouterr().out == ""


def test_a_readme_without_the_block_is_refused_before_anything_is_measured(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "README.md").write_text(f"# title\n{perf_table.README_MARKS[0]}\nno end mark\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["perf_table.py", "--floors-only", "--readme"])
    with pytest.raises(SystemExit) as stopped:
        perf_table.main()
    assert stopped.value.code == (
        f"--readme: {tmp_path / 'README.md'} has no line {perf_table.README_MARKS[1]!r}; allowed: a README holding "
        "both marks of the performance block (run from the repository's root)")
    assert capsys.readouterr().out == ""


def test_a_sweep_timed_from_outside_a_checkout_is_refused_before_anything_is_measured(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["perf_table.py", "--floors-only", "--sweep-against", str(BENCHMARKS.parent)])
    with pytest.raises(SystemExit) as stopped:
        perf_table.main()
    assert stopped.value.code == (f"--sweep-against times the code in the current folder, and {tmp_path}: no ppdac "
                                  "checkout there; allowed: a folder holding ppdac_cli/ and ppdac_core/")


def test_one_process_is_judged_by_its_pairs_and_two_by_their_benches() -> None:
    rounds = [{"floor": 100.0, "compiled": 30.0, "bfloat16": 40.0}, {"floor": 50.0, "compiled": 30.0, "bfloat16": 20.0}]
    found = [(rounds[0], {"compiled": [0.40, 0.48], "bfloat16": [0.55]}), (rounds[1], {"compiled": [0.52], "bfloat16": [0.51, 0.2]})]
    pairs = perf_table.pooled(found)
    assert pairs == {"compiled": [0.40, 0.48, 0.52], "bfloat16": [0.55, 0.51, 0.2]}
    assert perf_table.verdict_ratio(rounds, pairs) == pytest.approx(0.51)  # the better path's median of all its pairs
    assert perf_table.verdict_ratio(rounds, {}) == pytest.approx(0.45)  # benches: compiled 0.3, 0.6; bfloat16 0.4, 0.4
    assert perf_table.verdict_ratio([{"floor": 10.0, "compiled": 4.0}], {}) == pytest.approx(0.4)
    assert perf_table.spread([0.40, 0.48, 0.52]) == "48% (40%-52%)"


def test_floor_pairs_each_round_s_loop_with_the_floor_timed_after_it() -> None:
    import floor

    result, _ = floor.measure("iac", 1, repeats=3, updates=2)
    assert len(result.paired) == 3
    assert all(0 < ratio < 1 for ratio in result.paired)  # the loop does the floor's work and more
