"""SEAC's settings (docs/algorithms.md, docs/settings.md). The learner is `seac.py`."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from ppdac_core.config.schema import AlgoSettings, check, non_negative


@dataclass(frozen=True)
class SEACConfig(AlgoSettings):
    """SEAC's shared-experience weight (docs/algorithms.md)."""

    title: typing.ClassVar[str] = "SEAC"

    shared_coef: float = field(default=1.0, metadata=check(non_negative, "a number >= 0"))
    """Weight of the losses on the other agents' experience."""
    importance: Literal["ratio", "target"] = "ratio"
    """Weight of agent k's sample in agent i's losses: `ratio` π_i(a|o) / π_k(a|o) (SEAC's), or `target`
    π_i(a|o) alone (the authors' code never stored π_k's probability, so its denominator was 1)."""
    shared_bootstrap: Literal["learner", "owner"] = "learner"
    """Whose critic bootstraps agent k's n-step targets in agent i's losses: the learner i's, or the
    owner k's (the authors' code computed them in k's buffer with k's values)."""
