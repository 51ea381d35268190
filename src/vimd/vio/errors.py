"""Errors of the VIO. Each message names the input (file, topic, frame) that caused it.

They derive from ``ValueError`` like :class:`vimd.data.io.DatasetError` (which is not imported
here, so that ``vimd.vio`` starts without torch); the CLIs report both the same way.
"""

from __future__ import annotations


class VioError(ValueError):
    """Base class: the VIO cannot produce a trustworthy trajectory from this input."""


class VioInputError(VioError):
    """Missing or malformed input: no image/IMU topic, IMU out of order or with gaps."""


class CalibrationError(VioInputError):
    """Missing calibration, or one inconsistent with the images."""


class TrackingError(VioError):
    """Too few features to track (a blank wall, a covered lens)."""


class InitializationError(VioError):
    """Gravity, scale and velocity could not be estimated from the first segment."""
