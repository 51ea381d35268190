"""Visual-inertial odometry on GTSAM: raw images + IMU -> poses and sparse metric depth.

One module per box of the pipeline:

* :mod:`vimd.vio.frontend`: Shi-Tomasi + pyramidal KLT (gyro-predicted, forward-backward
  checked), essential-matrix RANSAC, track ids, keyframe selection;
* :mod:`vimd.vio.imu`: the checked IMU stream and GTSAM preintegration;
* :mod:`vimd.vio.initialization`: static or moving (SfM + visual-inertial alignment) start;
* :mod:`vimd.vio.backend`: ``IncrementalFixedLagSmoother`` over ``CombinedImuFactor`` and
  robust projection factors to explicit landmarks, with marginalisation;
* :mod:`vimd.vio.pipeline`: the loop and the per-frame outputs;
* :mod:`vimd.vio.io` / :mod:`vimd.vio.run` / :mod:`vimd.vio.cli`: inputs (bag, TartanAir,
  VOID-like), the VOID-layout output, ``vimd-vio``;
* :mod:`vimd.vio.evaluation`: ATE/RPE with ``evo`` and the sparse-depth error.
"""

from vimd.vio.config import Calibration, VioConfig, read_calibration, vio_config
from vimd.vio.errors import (
    CalibrationError,
    InitializationError,
    TrackingError,
    VioError,
    VioInputError,
)
from vimd.vio.pipeline import FrameOutput, VioResult, VisualInertialOdometry

__all__ = [
    "Calibration",
    "CalibrationError",
    "FrameOutput",
    "InitializationError",
    "TrackingError",
    "VioConfig",
    "VioError",
    "VioInputError",
    "VioResult",
    "VisualInertialOdometry",
    "read_calibration",
    "vio_config",
]
