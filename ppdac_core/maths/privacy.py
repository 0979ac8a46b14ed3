"""Randomized response and its privacy accounting (docs/privacy.md).

An agent's answer to a ranking query is one of three values {0, 0.5, 1}. With
probability ζ it is replaced by a uniform draw over the three (the 3-ary Warner
mechanism): the truthful answer survives with probability 1 − 2ζ/3 and each
other answer appears with probability ζ/3, which is ε-local differential
privacy with ε = ln((3 − 2ζ)/ζ).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

ANSWERS = (0.0, 0.5, 1.0)
"""0: the first trajectory is preferred, 1: the second, 0.5: they are alike."""


SMALLEST_ZETA = 1e-300
"""The least ζ above 0 the accountants take: below it dp-accounting's PLD of one answer is ∞ and its RDP bound 0."""


def epsilon(zeta: float) -> float:
    """Per-ranking ε of randomized response with probability ζ; ∞ for ζ = 0 (no privacy)."""
    if not 0.0 <= zeta <= 1.0:
        raise ValueError(f"zeta = {zeta}; allowed: a number in [0, 1]")
    return math.inf if zeta == 0 else math.log(3 - 2 * zeta) - math.log(zeta)  # the quotient overflows below 1e-308


def truthful_probability(zeta: float) -> float:
    """Probability that the reported answer is the truthful one."""
    return 1 - 2 * zeta / 3


def composed_epsilon(zeta: float, times: int) -> float:
    """k·ε: what data ranked `times` times cost by basic sequential composition (∞ at ζ = 0, 0 if never ranked)."""
    return 0.0 if times == 0 else times * epsilon(zeta)


def randomized_response(answers: torch.Tensor, zeta: float, generator: torch.Generator) -> torch.Tensor:
    """Replace each answer, with probability ζ, by a uniform draw from {0, 0.5, 1}.

    The draws come from the agent's CPU generator wherever the answers live, so
    a run's answers are the same on every device. At ζ = 0 no answer is
    replaced and nothing is drawn: the generator serves these draws alone.
    """
    if zeta == 0:
        return answers
    import torch  # here, not above: the accounting above serves commands that never load torch

    lie = (torch.rand(answers.shape, generator=generator) < zeta).to(answers.device)
    uniform = torch.randint(0, 3, answers.shape, generator=generator).to(answers.device, answers.dtype) / 2
    return torch.where(lie, uniform, answers)
