"""Front end: Shi-Tomasi corners tracked with pyramidal KLT, checked three ways.

Per frame (:meth:`FeatureTracker.track`):

1. KLT from the previous frame, each search starting at the *gyro-predicted* position
   ``K R_cur_prev K^-1 p`` (``R_cur_prev`` from the integrated gyroscope), so the tracker only
   has to find the translational parallax;
2. forward-backward check: tracking the result back must land within ``fb_threshold`` pixels
   of the start (drops occlusions, specularities, drifting T-junctions);
3. RANSAC on the essential matrix between the last keyframe and this frame (OpenCV,
   ``ransac_threshold`` pixels), skipped when the rotation-compensated parallax is too small
   for the epipolar geometry to say anything;
4. new corners (Shi-Tomasi, sub-pixel refined) wherever fewer than ``max_features`` tracks
   survive, away from the live ones; every corner gets a new id that it keeps while tracked.

Keyframes (:meth:`FeatureTracker.keyframe_due`): the median rotation-compensated parallax
since the last keyframe, the share of its tracks still alive, and time limits.

(OpenCV's Python binding of ``calcOpticalFlowPyrLK`` takes images, not prebuilt pyramids, so
each pass builds its own; at these image sizes that is a small part of the frame time.)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vimd.vio.config import FrontendConfig
from vimd.vio.errors import TrackingError


@dataclass
class FrameFeatures:
    """Tracked features of one frame.

    Attributes:
        ids: ``(N,) int64`` track ids (unique per sequence).
        points: ``(N, 2) float64`` pixel positions ``(u, v)``.
    """

    ids: np.ndarray
    points: np.ndarray


def to_gray(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3) uint8`` RGB or ``(H, W)`` grey -> contiguous ``(H, W) uint8`` grey."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"expected uint8 images, got {image.dtype}")
    if image.ndim == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(image)


def rotate_pixels(points: np.ndarray, K: np.ndarray, R_cur_prev: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` moved by a pure camera rotation: ``K R K^-1 [u, v, 1]``."""
    H = K @ R_cur_prev @ np.linalg.inv(K)
    h = np.c_[points, np.ones(len(points))] @ H.T
    return h[:, :2] / h[:, 2:3]


class FeatureTracker:
    """Feature tracks across the frames of one sequence (see the module docstring).

    Args:
        K: ``(3, 3)`` intrinsics at the image size.
        image_hw: ``(H, W)``.
        config: :class:`FrontendConfig`.
        source: the input's name, used in error messages.
    """

    def __init__(
        self,
        K: np.ndarray,
        image_hw: tuple[int, int],
        config: FrontendConfig | None = None,
        source: str = "input",
    ) -> None:
        self.cfg = config or FrontendConfig()
        self.K = np.asarray(K, dtype=np.float64)
        self.hw = (int(image_hw[0]), int(image_hw[1]))
        self.source = source
        h, w = self.hw
        # Pixel thresholds are given at 640 px width and scale with the image.
        self.pixel_scale = w / 640.0
        self.min_distance = (
            float(self.cfg.min_distance)
            if self.cfg.min_distance is not None
            else float(np.clip(np.sqrt(0.35 * h * w / self.cfg.max_features), 3.0, 40.0))
        )
        win = int(self.cfg.win_size)
        win = max(7, int(round(win * max(self.pixel_scale, 0.5))) | 1)
        self.lk = {
            "winSize": (win, win),
            "maxLevel": int(self.cfg.pyramid_levels),
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
        }
        border = np.zeros((h, w), np.uint8)
        b = int(self.cfg.border)
        border[b : h - b, b : w - b] = 255
        self._border_mask = border
        self._next_id = 0
        self._prev: np.ndarray | None = None
        self.ids = np.zeros(0, np.int64)
        self.points = np.zeros((0, 2), np.float64)
        self.kf_ids = np.zeros(0, np.int64)
        self.kf_points = np.zeros((0, 2), np.float64)
        self.frame_index = -1

    def track(self, image: np.ndarray, R_cur_prev: np.ndarray | None = None) -> FrameFeatures:
        """Track the live features into ``image`` and top them up with new corners.

        Args:
            image: ``(H, W, 3) uint8`` RGB or ``(H, W)`` grey.
            R_cur_prev: ``(3, 3)`` rotation of the previous camera frame into this one
                (``X_cur = R X_prev`` for a pure rotation), from the gyroscope; ``None``
                tracks from the previous position.

        Raises:
            TrackingError: fewer than ``min_features`` trackable corners in the frame.
        """
        gray = to_gray(image)
        if gray.shape != self.hw:
            raise TrackingError(
                f"{self.source}: frame {self.frame_index + 1} is {gray.shape[0]}x{gray.shape[1]}"
                f", the sequence started at {self.hw[0]}x{self.hw[1]}"
            )
        self.frame_index += 1
        if self._prev is not None and len(self.ids):
            self._klt(gray, R_cur_prev)
        self._prev = gray
        self._reject_epipolar_outliers()
        self._detect(gray)
        if len(self.ids) < self.cfg.min_features:
            raise TrackingError(
                f"{self.source}: frame {self.frame_index} has only {len(self.ids)} trackable "
                f"corners (min_features={self.cfg.min_features}): a blank wall, a covered lens "
                "or a black frame; the VIO cannot estimate motion from it"
            )
        return FrameFeatures(self.ids.copy(), self.points.copy())

    def _klt(self, gray: np.ndarray, R_cur_prev: np.ndarray | None) -> None:
        p0 = self.points.astype(np.float32).reshape(-1, 1, 2)
        if R_cur_prev is not None:
            guess = rotate_pixels(self.points, self.K, R_cur_prev).astype(np.float32)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(
                self._prev,
                gray,
                p0,
                guess.reshape(-1, 1, 2),
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                **self.lk,
            )
        else:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, gray, p0, None, **self.lk)
        pb, st_b, _ = cv2.calcOpticalFlowPyrLK(
            gray, self._prev, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self.lk
        )
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        h, w = self.hw
        keep = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < self.cfg.fb_threshold)
        keep &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        self.ids, self.points = self.ids[keep], p1[keep]

    def _common_with_keyframe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(index into live tracks, kf points, live points)`` of tracks the keyframe has."""
        _, i_live, i_kf = np.intersect1d(self.ids, self.kf_ids, return_indices=True)
        return i_live, self.kf_points[i_kf], self.points[i_live]

    def parallax(self, R_cur_kf: np.ndarray | None) -> float:
        """Median rotation-compensated pixel parallax of the live tracks since the keyframe."""
        _, p_kf, p_cur = self._common_with_keyframe()
        if not len(p_kf):
            return float("inf")
        pred = p_kf if R_cur_kf is None else rotate_pixels(p_kf, self.K, R_cur_kf)
        return float(np.median(np.linalg.norm(p_cur - pred, axis=1)))

    def _reject_epipolar_outliers(self) -> None:
        i_live, p_kf, p_cur = self._common_with_keyframe()
        if len(i_live) < 8:
            return
        flow = np.median(np.linalg.norm(p_cur - p_kf, axis=1))
        if flow < self.cfg.ransac_min_parallax * self.pixel_scale:
            return
        E, mask = cv2.findEssentialMat(
            p_kf,
            p_cur,
            self.K,
            method=cv2.RANSAC,
            prob=0.999,
            threshold=self.cfg.ransac_threshold * max(self.pixel_scale, 0.5),
        )
        if E is None or mask is None:
            return
        bad = i_live[mask.ravel() == 0]
        if len(bad) and len(bad) < 0.5 * len(i_live):  # a failed fit must not wipe the tracks
            keep = np.ones(len(self.ids), bool)
            keep[bad] = False
            self.ids, self.points = self.ids[keep], self.points[keep]

    def _detect(self, gray: np.ndarray) -> None:
        want = self.cfg.max_features - len(self.ids)
        if want <= 0:
            return
        mask = self._border_mask.copy()
        r = int(np.ceil(self.min_distance))
        for x, y in np.round(self.points).astype(int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        new = cv2.goodFeaturesToTrack(
            gray,
            maxCorners=want,
            qualityLevel=self.cfg.quality_level,
            minDistance=self.min_distance,
            mask=mask,
            blockSize=self.cfg.block_size,
        )
        if new is None:
            return
        new = new.astype(np.float32)
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01)
        new = cv2.cornerSubPix(gray, new, (3, 3), (-1, -1), criteria).reshape(-1, 2)
        ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
        self._next_id += len(new)
        self.ids = np.concatenate([self.ids, ids])
        self.points = np.concatenate([self.points, new.astype(np.float64)])

    def keyframe_due(self, R_cur_kf: np.ndarray | None, dt_since_kf: float) -> bool:
        """Whether this frame should become a keyframe (see the module docstring)."""
        if not len(self.kf_ids):
            return True
        if dt_since_kf < self.cfg.keyframe_min_interval:
            return False
        if dt_since_kf >= self.cfg.keyframe_max_interval:
            return True
        i_live, _, _ = self._common_with_keyframe()
        if len(i_live) < self.cfg.keyframe_track_ratio * len(self.kf_ids):
            return True
        return self.parallax(R_cur_kf) >= self.cfg.keyframe_parallax * self.pixel_scale

    def set_keyframe(self) -> None:
        """Make the current frame the reference of parallax, RANSAC and keyframe tests."""
        self.kf_ids, self.kf_points = self.ids.copy(), self.points.copy()
