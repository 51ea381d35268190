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


class CheckpointMismatchError(RunConfigError, RuntimeError):
    """A checkpoint's weights do not fit the configured model (another shape or other keys);
    a ``RuntimeError`` as torch's own ``load_state_dict`` error."""
