"""The errors of run folders and checkpoints: their messages say all a user needs."""

from __future__ import annotations


class RunConfigError(ValueError):
    """A run's config, record or checkpoint does not allow the requested job."""


class CheckpointError(RunConfigError):
    """A checkpoint file is empty, truncated, corrupted or not a vimd checkpoint; the message
    names the file and what to do (never torch's advice to unpickle it)."""


class UnsafeConfigError(RunConfigError):
    """A config read from a run folder or checkpoint names a ``_target_`` outside the
    allow-list (:func:`check_targets`)."""
