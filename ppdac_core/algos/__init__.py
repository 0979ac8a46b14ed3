"""The algorithm registry: a plain dict from name to class."""

from __future__ import annotations

from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.iac import IAC

ALGORITHMS: dict[str, type[ActorCritic]] = {cls.name: cls for cls in (IAC,)}
