"""The VIO pipeline: front end, initialisation, back end, and the per-frame outputs.

:class:`VisualInertialOdometry` takes frames in time order (:meth:`~VisualInertialOdometry.
process`) and returns a :class:`VioResult` (:meth:`~VisualInertialOdometry.finish`):

* every frame gets ``T_world_cam``: keyframes their smoothed estimate (the last one the
  fixed-lag smoother had before marginalising them), the frames between keyframes the IMU
  prediction from the preceding keyframe, re-anchored on that keyframe's final estimate;
* every frame gets the sparse metric depth of the landmarks tracked in it: the landmark's
  estimated position seen from the frame's pose, at the frame's tracked pixel, with the depth
  std from the landmark's covariance. Landmarks that fail the checks (reprojection error in a
  keyframe above ``max_reprojection``, depth std above ``max_depth_rel_std`` of the depth, not
  in front of the camera) give no point. Tracks are written in every frame they were tracked
  in, also the frames before their triangulation (the output is written after the run).

World frame: z-up (gravity along -z), origin at the first keyframe's IMU, yaw of the first
keyframe zero; like every VIO's, it is defined up to this 4-DoF gauge.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from vimd.vio.backend import KeyframeState, SlidingWindowSmoother
from vimd.vio.config import Calibration, VioConfig
from vimd.vio.errors import InitializationError, VioInputError
from vimd.vio.frontend import FeatureTracker, rotate_pixels
from vimd.vio.imu import END_TOLERANCE_SAMPLES, ImuStream, preintegration_params
from vimd.vio.initialization import (
    align_visual_inertial,
    gravity_aligned_rotation,
    rotation_aided_sfm,
    static_initialization,
)

log = logging.getLogger(__name__)


@dataclass
class FrameOutput:
    """Per-frame result.

    Attributes:
        t: camera timestamp (s).
        T_world_cam: ``(4, 4)`` camera-to-world pose.
        is_keyframe: whether the frame is a keyframe.
        ids: ``(P,)`` landmark ids with depth in this frame.
        uv: ``(P, 2)`` their tracked pixels.
        depth: ``(P,)`` metric depth (z in the camera frame, m).
        depth_std: ``(P,)`` depth std (m) from the landmark covariance.
    """

    t: float
    T_world_cam: np.ndarray
    is_keyframe: bool
    ids: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    depth_std: np.ndarray


@dataclass
class VioResult:
    """A VIO run: the frames and counts for the summary."""

    frames: list[FrameOutput]
    n_keyframes: int
    n_tracks: int
    n_landmarks: int
    n_outliers: int
    init_mode: str
    processing_s: float
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def T_world_cam(self) -> np.ndarray:
        """``(N, 4, 4)`` camera-to-world poses."""
        return np.stack([f.T_world_cam for f in self.frames])

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([f.t for f in self.frames])


@dataclass
class _Frame:
    t: float
    ids: np.ndarray
    uv: np.ndarray
    kf: int | None  # keyframe index when a keyframe
    anchor: int  # keyframe whose pose this frame's pose is relative to
    T_anchor_imu: np.ndarray | None = None  # T_imu_kf^-1 T_imu_frame (IMU prediction)


class VisualInertialOdometry:
    """Sliding-window VIO on GTSAM (see the module docstring and :mod:`vimd.vio`).

    Args:
        calibration: intrinsics and camera-IMU extrinsic at the image size.
        imu: the IMU stream (IMU clock; ``t_imu = t_cam + calibration.time_shift``).
        config: :class:`VioConfig`.
        source: name of the input, used in every error message.
    """

    def __init__(
        self,
        calibration: Calibration,
        imu: ImuStream,
        config: VioConfig | None = None,
        source: str = "input",
    ) -> None:
        self.cfg = config or VioConfig()
        self.calib = calibration
        self.imu = imu
        self.source = source
        noise = calibration.imu_noise or self.cfg.imu_noise
        self.params = preintegration_params(noise, self.cfg.backend, self.cfg.gravity)
        self.tracker = FeatureTracker(
            calibration.K, calibration.image_hw, self.cfg.frontend, source
        )
        self.backend = SlidingWindowSmoother(
            calibration.K, calibration.T_cam_imu, self.params, self.cfg.backend
        )
        self.R_ci = calibration.T_cam_imu[:3, :3]
        self.frames: list[_Frame] = []
        self.kf_frames: list[int] = []  # frame index of each keyframe
        self.initialized = False
        self.init_mode = ""
        self.gyro_bias = np.zeros(3)
        self._init_error = ""
        self._t_proc = 0.0
        self._t_backend = 0.0

    # -- helpers ------------------------------------------------------------------------------

    def _t_imu(self, t_cam: float) -> float:
        return float(t_cam + self.calib.time_shift)

    def _R_cam(self, t0: float, t1: float) -> np.ndarray:
        """Camera rotation ``R_c1_c0`` (maps camera-0 coordinates to camera-1) from the gyro."""
        R_i0_i1 = self.imu.rotation(self._t_imu(t0), self._t_imu(t1), self.gyro_bias)
        return (self.R_ci @ R_i0_i1 @ self.R_ci.T).T

    def _bias(self) -> gtsam.imuBias.ConstantBias:
        if self.backend.keyframes:
            b = self.backend.keyframes[-1].bias
            return gtsam.imuBias.ConstantBias(b[:3], b[3:])
        return gtsam.imuBias.ConstantBias(np.zeros(3), self.gyro_bias)

    def _preintegrate(self, t0: float, t1: float) -> gtsam.PreintegratedCombinedMeasurements:
        return self.imu.preintegrate(self._t_imu(t0), self._t_imu(t1), self.params, self._bias())

    # -- main loop ----------------------------------------------------------------------------

    def process(self, t: float, image: np.ndarray) -> None:
        """Process one frame taken at camera time ``t`` (seconds, increasing).

        Raises:
            VioInputError: frames out of order or outside the IMU's time span.
            TrackingError: too few features (:class:`~vimd.vio.frontend.FeatureTracker`).
            InitializationError: no initialisation within the allowed keyframes.
        """
        start = time.perf_counter()
        t = float(t)
        if self.frames and t <= self.frames[-1].t:
            raise VioInputError(
                f"{self.source}: frame times must increase; {t:.6f} s follows "
                f"{self.frames[-1].t:.6f} s"
            )
        ti = self._t_imu(t)
        tol = END_TOLERANCE_SAMPLES / self.imu.rate
        if ti < self.imu.t[0] - tol or ti > self.imu.t[-1] + tol:
            raise VioInputError(
                f"{self.source}: frame at {t:.6f} s (IMU time {ti:.6f} s) is outside the IMU "
                f"stream [{self.imu.t[0]:.6f}, {self.imu.t[-1]:.6f}] s ({self.imu.source}); "
                "check the time shift and that the IMU and images come from the same recording"
            )
        R_cur_prev = R_cur_kf = None
        if self.frames:
            R_cur_prev = self._R_cam(self.frames[-1].t, t)
        feats = self.tracker.track(image, R_cur_prev)
        if self.kf_frames:
            R_cur_kf = self._R_cam(self.frames[self.kf_frames[-1]].t, t)
        t_kf = self.frames[self.kf_frames[-1]].t if self.kf_frames else t
        is_kf = self.tracker.keyframe_due(R_cur_kf, t - t_kf)
        fr = _Frame(t, feats.ids, feats.points, None, 0)
        idx = len(self.frames)
        self.frames.append(fr)
        if is_kf:
            fr.kf = len(self.kf_frames)
            self.kf_frames.append(idx)
            self.tracker.set_keyframe()
        fr.anchor = len(self.kf_frames) - 1
        if not self.initialized:
            if is_kf:
                self._try_initialize()
        elif is_kf:
            b0 = time.perf_counter()
            prev_t = self.frames[self.kf_frames[-2]].t
            self.backend.add_keyframe(t, self._preintegrate(prev_t, t), fr.ids, fr.uv)
            self.gyro_bias = self.backend.keyframes[-1].bias[3:]
            self._t_backend += time.perf_counter() - b0
        else:
            self._predict_relative(fr)
        self._t_proc += time.perf_counter() - start

    def _predict_relative(self, fr: _Frame) -> None:
        kf = self.backend.keyframes[fr.anchor]
        pim = self._preintegrate(kf.t, fr.t)
        b = gtsam.imuBias.ConstantBias(kf.bias[:3], kf.bias[3:])
        pred = pim.predict(gtsam.NavState(gtsam.Pose3(kf.T_world_imu), kf.velocity), b)
        fr.T_anchor_imu = np.linalg.inv(kf.T_world_imu) @ pred.pose().matrix()

    # -- initialisation -----------------------------------------------------------------------

    def _try_initialize(self) -> None:
        icfg = self.cfg.init
        kf_t = [self.frames[i].t for i in self.kf_frames]
        if len(self.kf_frames) == 1 and icfg.mode in ("auto", "static"):
            static = static_initialization(self.imu, self._t_imu(kf_t[0]), icfg)
            if static is not None:
                self._start_static(static.R_world_imu, static.gyro_bias)
                return
            if icfg.mode == "static":
                raise InitializationError(
                    f"{self.source}: init.mode=static but the IMU is not at rest during the "
                    f"first {icfg.static_window} s (gyro/accel std above the static thresholds)"
                )
            return
        n = len(self.kf_frames)
        if n < icfg.keyframes:
            return
        first = self.frames[self.kf_frames[0]]
        last = self.frames[self.kf_frames[-1]]
        # Enough rotation-compensated parallax between the first and the last keyframe?
        common, i0, i1 = np.intersect1d(first.ids, last.ids, return_indices=True)
        if len(common) >= 8:
            pred = rotate_pixels(first.uv[i0], self.calib.K, self._R_cam(first.t, last.t))
            parallax = float(np.median(np.linalg.norm(last.uv[i1] - pred, axis=1)))
        else:
            parallax = 0.0
        need = icfg.min_parallax * self.tracker.pixel_scale
        max_kf = 4 * icfg.keyframes
        try:
            if parallax < need:
                raise InitializationError(
                    f"median parallax {parallax:.1f} px < {need:.1f} px between the first and "
                    "the last keyframe"
                )
            self._start_moving()
        except InitializationError as err:
            self._init_error = str(err)
            if n >= max_kf:
                raise InitializationError(
                    f"{self.source}: VIO initialisation failed within the first {n} keyframes "
                    f"({last.t - first.t:.2f} s): {err}. The first seconds need motion with "
                    "parallax and acceleration, or a static start (init.mode)"
                ) from err
            log.debug("%s: initialisation not yet possible: %s", self.source, err)

    def _start_static(self, R_world_imu: np.ndarray, gyro_bias: np.ndarray) -> None:
        fr = self.frames[self.kf_frames[0]]
        T = np.eye(4)
        T[:3, :3] = R_world_imu
        self.gyro_bias = gyro_bias
        state = KeyframeState(fr.t, T, np.zeros(3), np.r_[np.zeros(3), gyro_bias])
        self.backend.initialize([state], [], [(fr.ids, fr.uv)], {}, velocity_sigma=0.01)
        self.initialized, self.init_mode = True, "static"

    def _start_moving(self) -> None:
        kfs = [self.frames[i] for i in self.kf_frames]
        K = self.calib.K
        times = np.array([self._t_imu(f.t) for f in kfs])
        bg = self.gyro_bias
        # Camera k's rotation into camera 0: R_ci R_i0_ik R_ci^T.
        R_c0_c = [
            self.R_ci @ self.imu.rotation(times[0], tk, bg) @ self.R_ci.T if k else np.eye(3)
            for k, tk in enumerate(times)
        ]
        T_c0_c, points = rotation_aided_sfm([(f.ids, f.uv) for f in kfs], R_c0_c, K)
        bias = gtsam.imuBias.ConstantBias(np.zeros(3), bg)
        pims = [
            self.imu.preintegrate(times[k], times[k + 1], self.params, bias)
            for k in range(len(kfs) - 1)
        ]
        al = align_visual_inertial(
            pims, T_c0_c, self.calib.T_cam_imu, self.cfg.gravity, self.cfg.init.max_gravity_error
        )
        # World: gravity along -z, origin at the first IMU position, first keyframe yaw zero.
        R_w_c0 = gravity_aligned_rotation(-al.gravity)
        T_imu_cam = np.linalg.inv(self.calib.T_cam_imu)
        p0 = al.scale * T_c0_c[0][:3, 3] + T_c0_c[0][:3, :3] @ self.calib.T_cam_imu[:3, 3]
        states = []
        for k, (f, T) in enumerate(zip(kfs, T_c0_c, strict=True)):
            Tc = T.copy()
            Tc[:3, 3] = al.scale * T[:3, 3]
            T_w_imu = Tc @ np.linalg.inv(T_imu_cam)  # IMU pose in the c0 frame
            T_w_imu[:3, 3] -= p0
            T_w = np.eye(4)
            T_w[:3, :3] = R_w_c0 @ T_w_imu[:3, :3]
            T_w[:3, 3] = R_w_c0 @ T_w_imu[:3, 3]
            states.append(
                KeyframeState(f.t, T_w, R_w_c0 @ al.velocities[k], np.r_[np.zeros(3), bg])
            )
        pts = {i: R_w_c0 @ (al.scale * x - p0) for i, x in points.items()}
        self.backend.initialize(
            states,
            pims,
            [(f.ids, f.uv) for f in kfs],
            pts,
            velocity_sigma=self.cfg.backend.velocity_prior_sigma,
        )
        self.initialized, self.init_mode = True, "moving"
        self.gyro_bias = self.backend.keyframes[-1].bias[3:]
        log.info(
            "%s: initialised (moving) on %d keyframes, scale %.3f", self.source, len(kfs), al.scale
        )
        # Frames between the initial keyframes get their IMU prediction now.
        for fr in self.frames:
            if fr.kf is None:
                self._predict_relative(fr)

    # -- results ------------------------------------------------------------------------------

    def finish(self) -> VioResult:
        """Final estimates and per-frame outputs (see the module docstring).

        Raises:
            InitializationError: the sequence ended before the VIO could initialise.
        """
        if not self.initialized:
            n = len(self.kf_frames)
            span = self.frames[-1].t - self.frames[0].t if self.frames else 0.0
            raise InitializationError(
                f"{self.source}: the sequence ended ({len(self.frames)} frames, {n} keyframes, "
                f"{span:.2f} s) before the VIO could initialise"
                + (f": {self._init_error}" if self._init_error else "")
                + "; it needs moving frames with parallax (or a static start)"
            )
        be = self.backend
        be.finish()
        cfg = self.cfg.backend
        good: dict[int, tuple[np.ndarray, float]] = {}  # id -> (position, sigma along rays)
        n_out = 0
        for i, lm in be.landmarks.items():
            if not lm.in_graph or lm.position is None:
                continue
            err = be.reprojection_errors(lm)
            if not np.all(err <= cfg.max_reprojection):
                n_out += 1
                continue
            good[i] = (lm.position, 0.0)
        T_imu_cam = be.T_imu_cam
        outputs = []
        for fr in self.frames:
            if fr.kf is not None:
                T_w_imu = be.keyframes[fr.kf].T_world_imu
            else:
                assert fr.T_anchor_imu is not None
                T_w_imu = be.keyframes[fr.anchor].T_world_imu @ fr.T_anchor_imu
            T_w_c = T_w_imu @ T_imu_cam
            T_c_w = np.linalg.inv(T_w_c)
            sel = [j for j, i in enumerate(fr.ids) if int(i) in good]
            ids = fr.ids[sel]
            uv = fr.uv[sel]
            if len(ids):
                P = np.stack([good[int(i)][0] for i in ids])
                Xc = P @ T_c_w[:3, :3].T + T_c_w[:3, 3]
                z = Xc[:, 2]
                axis = T_w_c[:3, 2]  # the camera's optical axis in the world
                std = np.array(
                    [
                        np.sqrt(max(float(axis @ be.landmarks[int(i)].covariance @ axis), 0.0))
                        if be.landmarks[int(i)].covariance is not None
                        else np.inf
                        for i in ids
                    ]
                )
                ok = (z > cfg.min_depth) & (z < cfg.max_depth) & (std <= cfg.max_depth_rel_std * z)
                ids, uv, z, std = ids[ok], uv[ok], z[ok], std[ok]
            else:
                z = std = np.zeros(0)
            outputs.append(
                FrameOutput(fr.t, T_w_c, fr.kf is not None, ids, uv.reshape(-1, 2), z, std)
            )
        return VioResult(
            frames=outputs,
            n_keyframes=len(self.kf_frames),
            n_tracks=int(self.tracker._next_id),
            n_landmarks=sum(lm.in_graph for lm in be.landmarks.values()),
            n_outliers=n_out,
            init_mode=self.init_mode,
            processing_s=self._t_proc,
            stats={"backend_s": self._t_backend, "factors": float(be.n_factors)},
        )
