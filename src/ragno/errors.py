"""ragno's errors: one base class, and beneath it what went wrong.

Every message is one line that names the culprit (the option with its value, the file, the
checkpoint) and what is wrong with it; ``ragno``'s command line catches ``RagnoError``, prints
``error: <message>`` and exits with status 2, without a stack trace. Anything else that escapes is
a bug and keeps its traceback.

    RagnoError
    ├── ConfigError       a bad option, or components that do not go together
    ├── DataError         bad input data: a file that is missing, unreadable or malformed
    ├── CheckpointError   a checkpoint that cannot be read or does not fit the network
    ├── TrainingDiverged  a training step whose loss or gradients went wrong (exit status 3)
    └── Stopped           a training stopped by SIGTERM after saving its checkpoint (``stopped: ...``, 143)

Each is also a ``ValueError``, as ``DataError`` always was, so code that caught that keeps working.
"""

from __future__ import annotations


class RagnoError(ValueError):
    """The base of every error ragno raises on purpose: a one-line message naming the culprit."""

    exit_status = 2
    prefix = "error"


class ConfigError(RagnoError):
    """A bad option (its name and value in the message), or component choices that do not go together."""


class DataError(RagnoError):
    """Bad input data: the message names the file (or the split, the frame) and what is wrong."""


class CheckpointError(RagnoError):
    """A checkpoint that is missing, damaged, or holds a network that the config cannot rebuild."""


class TrainingDiverged(RagnoError):
    """A training that diverged (``ragno.runtime.guard``): the step, the loss terms, the checkpoint to resume from."""

    exit_status = 3


class Stopped(RagnoError):
    """A training stopped on request (SIGTERM, as a scheduler sends before it kills): where it saved, how to resume."""

    exit_status = 143  # 128 + SIGTERM, as a process ended by the signal reports
    prefix = "stopped"


__all__ = ["RagnoError", "ConfigError", "DataError", "CheckpointError", "TrainingDiverged", "Stopped"]
