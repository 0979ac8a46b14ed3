"""Randomized response and ε, against hand values and OpenDP's privacy map."""

import math

import pytest
import torch

from ppdac_core.maths.privacy import composed_epsilon, epsilon, randomized_response, truthful_probability


def frequencies(zeta: float, truth: float, n: int = 60_000) -> dict[float, float]:
    answers = randomized_response(torch.full((n,), truth), zeta, torch.Generator().manual_seed(0))
    return {v: (answers == v).float().mean().item() for v in (0.0, 0.5, 1.0)}


@pytest.mark.parametrize("truth", [0.0, 0.5, 1.0])
def test_zeta_04_answer_frequencies(truth: float) -> None:
    # Truthful with 1 - 2ζ/3 = 0.7333, each other answer with ζ/3 = 0.1333.
    # n = 60,000: the standard error is at most 0.0019; the tolerance is 0.008 (> 4 standard errors).
    freq = frequencies(0.4, truth)
    for value, observed in freq.items():
        expected = truthful_probability(0.4) if value == truth else 0.4 / 3
        assert observed == pytest.approx(expected, abs=0.008)


def test_zeta_0_never_lies_and_zeta_1_is_uniform() -> None:
    assert frequencies(0.0, 0.5)[0.5] == 1.0
    for observed in frequencies(1.0, 0.0).values():
        assert observed == pytest.approx(1 / 3, abs=0.008)


def test_zeta_0_draws_nothing_and_a_small_zeta_still_draws() -> None:
    generator = torch.Generator().manual_seed(0)
    before = generator.get_state()
    assert randomized_response(torch.full((8,), 0.5), 0.0, generator).tolist() == [0.5] * 8
    assert torch.equal(generator.get_state(), before)
    randomized_response(torch.full((8,), 0.5), 1e-300, generator)
    assert not torch.equal(generator.get_state(), before)


def test_epsilon_values() -> None:
    assert epsilon(0.4) == pytest.approx(math.log(5.5))
    assert epsilon(0.4) == pytest.approx(1.7047, abs=1e-4)
    assert epsilon(0.0) == math.inf
    assert epsilon(1.0) == 0.0
    assert composed_epsilon(0.4, 3) == pytest.approx(3 * math.log(5.5))
    with pytest.raises(ValueError, match="zeta = 1.5"):
        epsilon(1.5)


@pytest.mark.parametrize("zeta", [0.05, 0.2, 0.4, 0.8, 1.0])
def test_epsilon_matches_opendp_randomized_response(zeta: float) -> None:
    dp = pytest.importorskip("opendp.prelude")
    dp.enable_features("contrib")
    measurement = dp.m.make_randomized_response(categories=[0, 1, 2], prob=truthful_probability(zeta))
    assert epsilon(zeta) == pytest.approx(measurement.map(1), abs=1e-9)
