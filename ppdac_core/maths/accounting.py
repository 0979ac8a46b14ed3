"""Composition of PPDAC's randomized response through Google's dp-accounting (docs/privacy.md).

One ranking answer is 3-ary randomized response with noise parameter ζ
(dp-accounting's `RandomizedResponseDpEvent(ζ, 3)`), ε = ln((3 − 2ζ)/ζ). A
trajectory ranked k times has answered k such queries about the same private
data; basic composition charges k·ε, the privacy-loss-distribution (PLD)
accountant the tight ε(δ), and the Rényi (RDP) accountant a bound between.

The neighbouring relation is REPLACE_ONE: two private datasets of one agent are
neighbours when its data on one trajectory (observations, actions, rewards of
those m steps) is changed. Composition is over the rankings of that trajectory
only, since distinct trajectories are distinct steps.

dp-accounting 0.6.0's `compose(event, count=k)` returned the single-answer ε;
everything here composes by the PLD's own self-composition (checked against a
loop of k compositions in the tests).
"""

from __future__ import annotations

import functools
import logging
import math

from ppdac_core.maths.privacy import composed_epsilon

NEIGHBOURING = "replace one: an agent's data on one trajectory changed"
DEFAULT_DELTA = 1e-6
ACCOUNTANTS = ("pld", "rdp", "basic")
"""How a budget is charged: the tight privacy-loss distribution, Rényi DP, or basic composition."""
BUCKETS = 3
"""The answers 0, 0.5 and 1."""
MOST_ANSWERS = 4096
"""The most answers about one trajectory the accountants compose: the PLD's self-composition takes 8 s at
this count and grows with it (85 s at 30,000). A run ranks its most-ranked trajectory a few dozen times."""


def _trivial(zeta: float, times: int, delta: float) -> float | None:
    """The ε of the cases no accountant is needed for (no answer, pure noise, no noise); None otherwise."""
    if not 0.0 <= zeta <= 1.0:
        raise ValueError(f"zeta = {zeta}; allowed: a number in [0, 1]")
    if not 0 <= times <= MOST_ANSWERS:
        raise ValueError(f"times = {times}; allowed: an integer from 0 to {MOST_ANSWERS:,}")
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta = {delta}; allowed: a number in (0, 1)")
    if times == 0 or zeta == 1.0:
        return 0.0
    return math.inf if zeta == 0.0 else None


def pld_epsilon(zeta: float, times: int, delta: float = DEFAULT_DELTA) -> float:
    """The tight ε(δ) of `times` answers, from the privacy-loss distribution of randomized response.

    The smaller of it and basic composition's k·ε: both bound the true ε, and where one answer's ε is tiny the
    PLD's discretisation (1e-4 per answer) lies above k·ε.
    """
    return min(pld_bound(zeta, times, delta), composed_epsilon(zeta, times))


@functools.lru_cache(maxsize=4096)
def pld_bound(zeta: float, times: int, delta: float = DEFAULT_DELTA) -> float:
    """The PLD accountant's own ε(δ); basic composition's where ζ is too small for it to represent."""
    trivial = _trivial(zeta, times, delta)
    if trivial is not None:
        return trivial
    from dp_accounting.pld import privacy_loss_distribution

    try:
        pld = privacy_loss_distribution.from_randomized_response(zeta, BUCKETS)
        return float(pld.self_compose(times).get_epsilon_for_delta(delta)) if times > 1 else float(
            pld.get_epsilon_for_delta(delta)
        )
    except (ValueError, OverflowError):  # log(ζ / 3) underflows: the loss is beyond any float discretisation
        return composed_epsilon(zeta, times)


@functools.lru_cache(maxsize=4096)
def rdp_epsilon(zeta: float, times: int, delta: float = DEFAULT_DELTA) -> float:
    """ε(δ) of `times` answers by the Rényi accountant (a looser bound, for comparison), at most k·ε."""
    trivial = _trivial(zeta, times, delta)
    if trivial is not None:
        return trivial
    import dp_accounting
    from dp_accounting import rdp

    logging.getLogger("absl").setLevel(logging.ERROR)  # at extreme ζ it warns once per Rényi order, hundreds of lines
    accountant = rdp.RdpAccountant(neighboring_relation=dp_accounting.NeighboringRelation.REPLACE_ONE)
    try:
        accountant.compose(dp_accounting.SelfComposedDpEvent(
            dp_accounting.RandomizedResponseDpEvent(noise_parameter=zeta, num_buckets=BUCKETS), times
        ))
        bound = float(accountant.get_epsilon(delta))
    except (ValueError, OverflowError):
        bound = math.inf
    return min(bound, composed_epsilon(zeta, times))


def spent(accountant: str, zeta: float, times: int, delta: float = DEFAULT_DELTA) -> float:
    """ε that `times` answers cost under `accountant`: "pld" (tight), "rdp" or "basic" (k·ε, no δ)."""
    if accountant == "basic":
        return composed_epsilon(zeta, times)
    return (pld_epsilon if accountant == "pld" else rdp_epsilon)(zeta, times, delta)


def most_answers_within(
    zeta: float, budget: float, delta: float = DEFAULT_DELTA, accountant: str = "pld"
) -> int | float:
    """The most answers about one trajectory whose ε under `accountant` stays within `budget` (∞ where all do).

    ∞ also where MOST_ANSWERS answers stay within it: no run ranks one trajectory that often. Basic
    composition bounds every accountant's ε from above (randomized response is pure ε-DP), so a budget it
    already covers is settled without the PLD's slow self-compositions.
    """
    if accountant not in ACCOUNTANTS:
        raise ValueError(f"accountant = {accountant!r}; allowed: {', '.join(ACCOUNTANTS)}")
    if zeta == 1.0 or budget == math.inf:
        return math.inf
    if zeta == 0.0:
        return 0
    if composed_epsilon(zeta, MOST_ANSWERS) <= budget:
        return math.inf
    low, high = 0, 1
    while spent(accountant, zeta, high, delta) <= budget:
        low, high = high, high * 2
        if high > MOST_ANSWERS:
            if spent(accountant, zeta, MOST_ANSWERS, delta) <= budget:
                return math.inf
            high = MOST_ANSWERS
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (middle, high) if spent(accountant, zeta, middle, delta) <= budget else (low, middle)
    return low
