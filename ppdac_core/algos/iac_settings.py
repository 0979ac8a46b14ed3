"""IAC's settings: nothing beyond the shared hyperparameters (docs/algorithms.md). The learner is `iac.py`."""

from __future__ import annotations

import typing
from dataclasses import dataclass

from ppdac_core.config.schema import AlgoSettings


@dataclass(frozen=True)
class IACConfig(AlgoSettings):
    """IAC has nothing beyond the shared hyperparameters."""

    title: typing.ClassVar[str] = "IAC"
