"""Options of the visual-inertial odometry and the sensor calibration it needs.

Every option is a plain dataclass field (Hydra/YAML passes them as mappings:
:func:`vio_config` builds the nested config from flat or nested keyword arguments and refuses
unknown keys by name). Units: pixels at the *input image size*, seconds, metres, and the IMU
noise densities of :class:`vimd.synthetic.imu.ImuNoise` (continuous-time, per sqrt(Hz)).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vimd.vio.errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass
class FrontendConfig:
    """Feature tracking (Shi-Tomasi + pyramidal KLT) and keyframe selection.

    Attributes:
        max_features: corners kept alive; new ones are detected when fewer are tracked (more
            than the wanted points per frame, since only triangulated tracks give depth).
        min_distance: minimum corner spacing in pixels (``None``: from the image area and
            ``max_features``, as :func:`vimd.synthetic.vio.track_sparse_points` does).
        quality_level: Shi-Tomasi quality relative to the strongest corner.
        block_size: Shi-Tomasi window.
        win_size: KLT window (pixels, odd).
        pyramid_levels: KLT pyramid levels above the full resolution.
        fb_threshold: forward-backward KLT error in pixels above which a track is dropped.
        ransac_threshold: essential-matrix RANSAC inlier threshold in pixels.
        ransac_min_parallax: below this median parallax (pixels, rotation compensated) the
            essential matrix is degenerate and RANSAC is skipped.
        min_features: fewer trackable corners than this in a frame is a "blank wall" error.
        border: corners closer than this to the image border are not detected.
        keyframe_parallax: a frame becomes a keyframe when the median rotation-compensated
            parallax since the last keyframe exceeds this (pixels at 640 px width; scaled).
        keyframe_track_ratio: ... or when fewer than this share of the last keyframe's tracks
            survive.
        keyframe_max_interval: ... or after this many seconds (bounds the IMU preintegration).
        keyframe_min_interval: never two keyframes closer than this (seconds).
    """

    max_features: int = 300
    min_distance: float | None = None
    quality_level: float = 1e-3
    block_size: int = 5
    win_size: int = 21
    pyramid_levels: int = 3
    fb_threshold: float = 0.5
    ransac_threshold: float = 1.0
    ransac_min_parallax: float = 2.0
    min_features: int = 20
    border: int = 4
    keyframe_parallax: float = 12.0
    keyframe_track_ratio: float = 0.7
    keyframe_max_interval: float = 0.5
    keyframe_min_interval: float = 0.0


@dataclass
class BackendConfig:
    """GTSAM sliding-window smoother.

    Attributes:
        window: keyframes kept in the ``IncrementalFixedLagSmoother`` (older states and the
            landmarks seen only by them are marginalised).
        pixel_sigma: projection noise std (pixels).
        robust: ``"huber"`` or ``"cauchy"`` kernel on every projection factor.
        robust_k: the kernel's threshold in whitened units (sigmas).
        min_parallax_deg: a track becomes a landmark once two of its keyframe rays are this far
            apart (triangulation angle).
        max_reprojection: landmarks with a larger reprojection error (pixels) in any of
            their keyframes after optimisation are flagged as outliers (no depth output).
        min_depth, max_depth: landmark depth range accepted at triangulation (metres).
        max_depth_rel_std: landmarks whose depth std / depth exceeds this get no output.
        relinearize_threshold: ISAM2 relinearisation threshold.
        extra_iterations: additional ISAM2 updates per keyframe (relinearisation steps; 0:
            bench_vio measured the same accuracy as with 1 and 1.9x the frames/s).
        imu_noise_scale: multiplies the IMU noise densities (robustness margin; 1 = as given).
        integration_sigma: preintegration integration noise (m/s^2 equivalent).
        bias_prior_sigma: prior on the initial accelerometer / gyroscope biases.
        velocity_prior_sigma: prior on the initial velocity (m/s).
        landmark_covariance: ``"local"`` (the landmark's own information block, its
            projections' ``J^T J / sigma^2`` with the window's poses held fixed: it ignores the
            pose uncertainty, which within a window is small next to the depth uncertainty) or
            ``"marginal"`` (the ISAM2 marginal of each landmark when it leaves the window:
            exact, but a marginal per landmark costs more than the whole VIO step).
    """

    window: int = 10
    pixel_sigma: float = 1.0
    robust: str = "huber"
    robust_k: float = 1.345
    min_parallax_deg: float = 1.0
    max_reprojection: float = 2.5
    min_depth: float = 0.1
    max_depth: float = 30.0
    max_depth_rel_std: float = 0.1
    relinearize_threshold: float = 0.01
    extra_iterations: int = 0
    imu_noise_scale: float = 1.0
    integration_sigma: float = 1e-4
    bias_prior_sigma: tuple[float, float] = (0.05, 0.01)
    velocity_prior_sigma: float = 0.1
    landmark_covariance: str = "local"

    def __post_init__(self) -> None:
        if self.robust not in ("huber", "cauchy"):
            raise ValueError(f"BackendConfig.robust must be 'huber' or 'cauchy', got {self.robust}")
        if self.window < 3:
            raise ValueError(f"BackendConfig.window must be >= 3 keyframes, got {self.window}")
        if self.landmark_covariance not in ("marginal", "local"):
            raise ValueError(
                "BackendConfig.landmark_covariance must be 'marginal' or 'local', got "
                f"{self.landmark_covariance}"
            )


@dataclass
class InitConfig:
    """Initialisation (gravity, gyroscope bias, velocity, metric scale).

    Attributes:
        mode: ``"auto"`` (static when the first ``static_window`` seconds are at rest, else
            moving), ``"static"`` or ``"moving"``.
        static_window: seconds of IMU used for the static test and the static estimate.
        static_gyro_std: the IMU is "at rest" below this gyro std (rad/s) ...
        static_accel_std: ... and this accelerometer std (m/s^2).
        keyframes: keyframes of the moving initialisation (visual SfM + IMU alignment).
        min_parallax: median parallax (pixels at 640 px width) the moving initialisation needs
            between its first and last keyframe.
        max_gravity_error: relative error of the estimated gravity magnitude above which the
            alignment is rejected (scale/gravity not observable: too little excitation).
    """

    mode: str = "auto"
    static_window: float = 0.3
    static_gyro_std: float = 0.02
    static_accel_std: float = 0.08
    keyframes: int = 6
    min_parallax: float = 20.0
    max_gravity_error: float = 0.1

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "static", "moving"):
            raise ValueError(f"InitConfig.mode must be auto|static|moving, got {self.mode!r}")
        if self.keyframes < 3:
            raise ValueError(f"InitConfig.keyframes must be >= 3, got {self.keyframes}")


@dataclass
class ImuNoiseConfig:
    """Continuous-time IMU noise (defaults: the VIMD paper's TartanAir values)."""

    accel_noise_density: float = 2.0e-3
    accel_random_walk: float = 3.0e-3
    gyro_noise_density: float = 1.6968e-4
    gyro_random_walk: float = 1.9393e-5


@dataclass
class VioConfig:
    """All VIO options (see the member classes)."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    init: InitConfig = field(default_factory=InitConfig)
    imu_noise: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    gravity: float = 9.81
    # IMU stream checks: a gap longer than this many median sample periods is an error.
    max_imu_gap_periods: float = 5.0

    def as_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable; written to ``vio_summary.json``)."""
        return dataclasses.asdict(self)


_NESTED: dict[str, type] = {
    "frontend": FrontendConfig,
    "backend": BackendConfig,
    "init": InitConfig,
    "imu_noise": ImuNoiseConfig,
}


def vio_config(**kwargs: Any) -> VioConfig:
    """Build :class:`VioConfig` from ``frontend={...}, backend={...}`` mappings (or instances).

    Raises:
        TypeError: an unknown key, named with the valid ones.
    """
    top = {f.name for f in dataclasses.fields(VioConfig)}
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key not in top:
            raise TypeError(f"unknown VIO option {key!r}; valid: {sorted(top)}")
        cls = _NESTED.get(key)
        if cls is not None and isinstance(value, Mapping):
            names = {f.name: f for f in dataclasses.fields(cls)}
            bad = sorted(set(value) - set(names))
            if bad:
                raise TypeError(f"unknown {cls.__name__} option(s) {bad}; valid: {sorted(names)}")
            conv = {
                k: tuple(v) if isinstance(names[k].default, tuple) else v for k, v in value.items()
            }
            out[key] = cls(**conv)
        else:
            out[key] = value
    return VioConfig(**out)


@dataclass
class Calibration:
    """Camera intrinsics and camera-IMU extrinsic of one sequence.

    Attributes:
        K: ``(3, 3)`` pinhole intrinsics at ``image_hw`` (undistorted images).
        image_hw: ``(H, W)`` the intrinsics belong to.
        T_cam_imu: ``(4, 4)`` the IMU frame expressed in the camera frame (maps IMU
            coordinates to camera coordinates), OpenCV camera axes.
        time_shift: ``t_imu = t_cam + time_shift`` (Kalibr's ``timeshift_cam_imu``).
        imu_noise: noise densities when the calibration file gives them (else ``None``).
        source: where it came from (named in errors).
    """

    K: np.ndarray
    image_hw: tuple[int, int]
    T_cam_imu: np.ndarray
    time_shift: float = 0.0
    imu_noise: ImuNoiseConfig | None = None
    source: str = "calibration"

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.T_cam_imu = np.asarray(self.T_cam_imu, dtype=np.float64)
        check_calibration(self.K, self.T_cam_imu, self.source)

    def for_image(self, hw: tuple[int, int]) -> Calibration:
        """The calibration at image size ``hw``, rows and columns scaled separately.

        Per-axis scaling is the project's convention (:func:`vimd.ops.geometry.scale_intrinsics`;
        the synthetic bag writer renders AR Table's 848x480 camera at other sizes that way). A
        changed aspect ratio is logged; one changed by more than 50 % is refused.

        Raises:
            CalibrationError: the images' aspect ratio is far from the calibration's.
        """
        h, w = int(hw[0]), int(hw[1])
        if (h, w) == tuple(self.image_hw):
            return self
        sy, sx = h / self.image_hw[0], w / self.image_hw[1]
        if max(sx, sy) / min(sx, sy) > 1.5:
            raise CalibrationError(
                f"{self.source}: images are {h}x{w} but the calibration is for "
                f"{self.image_hw[0]}x{self.image_hw[1]} (another aspect ratio); the "
                "calibration does not belong to these images"
            )
        if abs(sy - sx) > 0.02 * max(sx, sy):
            log.warning(
                "%s: calibration for %dx%d scaled to %dx%d images (aspect ratio changes)",
                self.source,
                *self.image_hw,
                h,
                w,
            )
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return dataclasses.replace(self, K=K, image_hw=(h, w))

    def to_json(self) -> dict[str, Any]:
        """The ``calibration.json`` form (see :func:`read_calibration`)."""
        out: dict[str, Any] = {
            "K": self.K.tolist(),
            "image_hw": list(self.image_hw),
            "T_cam_imu": self.T_cam_imu.tolist(),
            "time_shift": self.time_shift,
        }
        if self.imu_noise is not None:
            out["imu_noise"] = dataclasses.asdict(self.imu_noise)
        return out


def check_calibration(K: np.ndarray, T_cam_imu: np.ndarray, source: str) -> None:
    """Refuse intrinsics or an extrinsic that cannot be right (names ``source``)."""
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CalibrationError(f"{source}: K must be a finite 3x3 matrix, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-6 or np.any(K[2, :2] != 0):
        raise CalibrationError(f"{source}: K is not a pinhole matrix: {K.tolist()}")
    if T_cam_imu.shape != (4, 4) or not np.all(np.isfinite(T_cam_imu)):
        raise CalibrationError(f"{source}: T_cam_imu must be a finite 4x4 matrix")
    R = T_cam_imu[:3, :3]
    if (
        np.abs(R @ R.T - np.eye(3)).max() > 1e-4
        or abs(np.linalg.det(R) - 1) > 1e-4
        or np.abs(T_cam_imu[3] - [0, 0, 0, 1]).max() > 1e-9
    ):
        raise CalibrationError(f"{source}: T_cam_imu is not a rigid transform")
    if np.linalg.norm(T_cam_imu[:3, 3]) > 1.0:
        raise CalibrationError(
            f"{source}: camera-IMU offset of {np.linalg.norm(T_cam_imu[:3, 3]):.2f} m is "
            "implausible for one device (units must be metres)"
        )


def read_calibration(path: Path) -> Calibration:
    """Read ``calibration.json``: ``K`` (3x3), ``image_hw`` [H, W], ``T_cam_imu`` (4x4),
    optional ``time_shift`` (s) and ``imu_noise`` ({accel,gyro}_{noise_density,random_walk}).

    Raises:
        CalibrationError: a missing file or key, or values that fail the checks.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{path}: not valid JSON ({err})") from err
    missing = [k for k in ("K", "image_hw", "T_cam_imu") if k not in data]
    if missing:
        raise CalibrationError(f"{path}: calibration lacks {missing}")
    noise = data.get("imu_noise")
    try:
        noise_cfg = None if noise is None else ImuNoiseConfig(**noise)
    except TypeError as err:
        raise CalibrationError(f"{path}: bad imu_noise entry ({err})") from err
    return Calibration(
        K=np.asarray(data["K"], dtype=np.float64),
        image_hw=(int(data["image_hw"][0]), int(data["image_hw"][1])),
        T_cam_imu=np.asarray(data["T_cam_imu"], dtype=np.float64),
        time_shift=float(data.get("time_shift", 0.0)),
        imu_noise=noise_cfg,
        source=str(path),
    )
