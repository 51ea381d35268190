"""The published camera calibrations of the datasets: the one home of their numbers.

The loaders (:mod:`vimd.data.void`, :mod:`vimd.data.tartanair`, :mod:`vimd.data.ar_table`), the
synthetic writers that imitate each dataset and the VIO defaults all read them from here (the
``conf/data`` presets restate the AR Table and TartanAir values as visible, overridable
options). Sources and conventions: ``docs/datasets.md``. numpy only, so that the synthetic
generation workers can import it without torch.
"""

from __future__ import annotations

import numpy as np


def pinhole(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The ``(3, 3)`` float64 pinhole matrix of ``fx, fy, cx, cy`` (no skew)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# VOID release, calibration.json of the RealSense D435i at 640x480. Its radtan distortion is
# ignored, as public VOID loaders do (the synthetic camera is an ideal pinhole).
VOID_HW = (480, 640)
VOID_K = pinhole(514.638, 518.858, 315.267, 247.358)

# TartanAir v1: a fixed 90-degree pinhole, fx fy cx cy at 480x640.
TARTANAIR_HW = (480, 640)
TARTANAIR_K = (320.0, 320.0, 320.0, 240.0)

# AR Table, RealSense D455 colour camera (Kalibr, 848x480): fx fy cx cy; its radtan distortion
# is not modelled. Camera-IMU extrinsic: identity rotation, the IMU origin at this translation
# (m) in the colour camera frame; Kalibr's time shift t_imu = t_cam + AR_TABLE_TIME_SHIFT (s).
AR_TABLE_HW = (480, 848)
AR_TABLE_INTRINSICS = (416.852, 414.921, 421.025, 237.762)
AR_TABLE_K = pinhole(*AR_TABLE_INTRINSICS)
AR_TABLE_CAM_IMU_TRANSLATION = (-0.0275, -0.0031, -0.0236)
AR_TABLE_T_CAM_IMU = np.eye(4)
AR_TABLE_T_CAM_IMU[:3, 3] = AR_TABLE_CAM_IMU_TRANSLATION
AR_TABLE_TIME_SHIFT = 0.002524
