"""posekit's error types.

Every error a user can cause (a bad file, a bad value, an unknown plugin) is a
:class:`PosekitError`; the CLI prints its message without a traceback.
"""
from __future__ import annotations


class PosekitError(Exception):
    """Base of all errors caused by input: the message says what and where."""


class PluginError(PosekitError):
    """A plugin cannot be found, loaded or configured."""


class RegistryError(PosekitError):
    """registry.toml is malformed: the message names the file, key and line."""


class DatasetError(PosekitError):
    """A dataset file is missing or malformed: the message names the file."""


class ResultsError(PosekitError):
    """A results CSV is malformed: the message names the file and line."""


class TrainingError(PosekitError):
    """A detector cannot be trained as asked (bad setting, no training data): the message says why."""
