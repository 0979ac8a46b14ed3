"""The algorithms, each one place: `NAME.py` its learner (losses and updates, on torch) and `NAME_settings.py`
its own settings and the runs they refuse (configuration, free of torch). `learners` is the registry of
learners; `ppdac_core.config.algorithms` is the one list of names and settings (docs/development.md).

Importing this package imports nothing else, so configuration can read the settings without torch.
"""
