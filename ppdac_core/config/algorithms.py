"""The one list of algorithms: each name with its own settings, which live beside its learner in `ppdac_core/algos/`.

`ppdac_core.algos.learners.ALGORITHMS` holds a learner under each name; `ppdac_core.algos.learners.register`
adds an algorithm to both. Only the settings are imported here, so configuration stays free of torch.
"""

from __future__ import annotations

from ppdac_core.algos.iac_settings import IACConfig
from ppdac_core.algos.ppdac_settings import PPDACConfig
from ppdac_core.algos.seac_settings import SEACConfig
from ppdac_core.config.schema import AlgoSettings

AlgoConfig = IACConfig | SEACConfig | PPDACConfig
ALGO_CONFIGS: dict[str, type[AlgoSettings]] = {"iac": IACConfig, "seac": SEACConfig, "ppdac": PPDACConfig}
"""Every algorithm's name and its own values (whose `title` is the name plots give it)."""
