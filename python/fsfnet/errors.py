"""The exception types of fsfnet.

Every error a user can cause by passing bad input is an :class:`InputError`, which is
also a :class:`ValueError`, so ``except ValueError`` catches it as expected.
"""

from __future__ import annotations


class FsfnetError(Exception):
    """Base class of every error raised by fsfnet."""


class InputError(FsfnetError, ValueError):
    """An argument has the wrong shape, dtype, range or value."""


class DataError(FsfnetError, ValueError):
    """A dataset file is missing or malformed; the message names the file."""


class CheckpointError(FsfnetError, ValueError):
    """A checkpoint cannot be read or does not match the model it is loaded into."""


class TrainingError(FsfnetError, FloatingPointError):
    """Training diverged (a loss that is NaN or inf); the message says what to change."""
