"""$PPDAC_COMPILE, read without torch: whether runs take their gradients through torch.compile (docs/usage.md)."""

from __future__ import annotations

import os

from ppdac_core.config.schema import ConfigError

COMPILE_MODES = ("auto", "on", "off")


def compile_mode() -> str:
    """auto (the default: long runs on the CPU, ppdac_core/running/trainer.py `compiles`), on, or off."""
    mode = os.environ.get("PPDAC_COMPILE", "") or "auto"
    if mode not in COMPILE_MODES:
        raise ConfigError(f"PPDAC_COMPILE={mode!r}; allowed: {', '.join(COMPILE_MODES)}")
    return mode
