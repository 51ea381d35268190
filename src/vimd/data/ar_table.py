"""AR Table (Chen et al., ICRA 2023): the frames of a ROS1 bag, matched and written to a cache.

Input (``root``): ``<sequence>.bag`` (colour ``rgb8``/``bgr8``/..., depth ``16UC1`` mm or
``32FC1`` m registered to colour, IMU) and a ground-truth trajectory
``<sequence>_groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, IMU pose, mocap frame);
file name patterns and topics are options. Calibration (colour K, ``T_cam_imu``, camera-IMU
time shift) comes from the config; the defaults are the Kalibr values of
:mod:`vimd.data.calibrations` (``docs/datasets.md``).

:func:`extract_frames` writes the frames of one bag's evaluation window into its cache folder
(``image/``, ``depth/``, ``imu.txt``; layout in :mod:`vimd.preparation.ar_table`, which adds
the sparse depth and VIO poses), and :func:`index_extracted` reads a finished folder back as
:class:`~vimd.data.frame.Frame` records. Bag messages are decoded by :mod:`vimd.data.bags`.

Time matching (documented tolerances): each colour frame takes the nearest depth frame within
``depth_tolerance`` (20 ms: half a 30 Hz period plus jitter; unmatched frames are dropped,
counted and logged); its ground-truth pose is interpolated (linear translation, Slerp rotation)
at ``t + time_shift`` inside the trajectory (up to ``gt_tolerance`` = 5 ms beyond its ends
take the end pose; frames farther outside are dropped, counted, logged).
Camera pose ``T_world_cam = T_world_imu @ inv(T_cam_imu)``.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.bags import (
    decode_image,
    header_stamp,
    imu_row,
    open_reader,
    read_messages,
    to_depth_m,
    to_rgb8,
)
from vimd.data.frame import Frame
from vimd.data.io import (
    DatasetError,
    check_intrinsics,
    read_rgb,
    read_trajectory,
    write_depth_png,
    write_rgb,
)
from vimd.data.openvins import interpolate_poses, match_nearest
from vimd.ops.geometry import invert_pose, scale_intrinsics

log = logging.getLogger(__name__)

# Depth topics of a RealSense bag, in order of preference for ``depth_topic: auto``: the
# driver's depth aligned to the colour camera (same pixels), else the depth camera's own image,
# which needs registration (:func:`register_depth`) before it can be ground truth.
ALIGNED_DEPTH_TOPICS = ("/d455/aligned_depth_to_color/image_raw",)
RAW_DEPTH_TOPICS = ("/d455/depth/image_rect_raw",)


def register_depth(
    depth_m: np.ndarray,
    K_depth: np.ndarray,
    T_color_depth: np.ndarray,
    K_color: np.ndarray,
    color_hw: tuple[int, int],
) -> np.ndarray:
    """Reproject a depth camera's image into the colour camera (pinhole, no distortion).

    Every valid depth pixel is back-projected with ``K_depth``, moved by ``T_color_depth``
    (depth frame -> colour frame) and projected with ``K_color``; where several land on one
    colour pixel the nearest wins (z-buffer). Colour pixels nothing lands on stay 0 (invalid):
    holes are never filled, so the ground truth holds only measured depths.

    Returns:
        ``(H, W)`` float32 metres at ``color_hw``.
    """
    h, w = depth_m.shape
    v, u = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
    z = depth_m[v, u].astype(np.float64)
    x = (u - K_depth[0, 2]) / K_depth[0, 0] * z
    y = (v - K_depth[1, 2]) / K_depth[1, 1] * z
    pts = T_color_depth[:3, :3] @ np.stack([x, y, z]) + T_color_depth[:3, 3:4]
    zc = pts[2]
    front = zc > 1e-6
    pts, zc = pts[:, front], zc[front]
    uc = np.round(K_color[0, 0] * pts[0] / zc + K_color[0, 2]).astype(np.int64)
    vc = np.round(K_color[1, 1] * pts[1] / zc + K_color[1, 2]).astype(np.int64)
    inside = (uc >= 0) & (uc < color_hw[1]) & (vc >= 0) & (vc < color_hw[0])
    uc, vc, zc = uc[inside], vc[inside], zc[inside]
    out = np.zeros(color_hw, dtype=np.float32)
    order = np.argsort(-zc)  # far first: the nearest point is written last and wins
    out[vc[order], uc[order]] = zc[order]
    return out


def _pinhole(fxfycxcy: Any, calibration_hw: Any, hw: tuple[int, ...]) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in fxfycxcy)
    K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    cal = (int(calibration_hw[0]), int(calibration_hw[1]))
    return np.asarray(scale_intrinsics(K0, cal, (int(hw[0]), int(hw[1]))))


def resolve_depth_topic(
    bag: Path,
    topics: Any,
    depth_topic: str,
    depth_registered: bool | None,
    registration: dict[str, Any] | None,
) -> tuple[str, bool]:
    """``(topic, registered)`` of the ground-truth depth, or a :class:`DatasetError`.

    ``depth_topic="auto"`` takes the aligned-to-colour topic when the bag has one, else the raw
    depth topic. A topic counts as registered when ``depth_registered`` says so, or (``None``)
    when its name says ``aligned``. Unregistered depth without a ``registration`` calibration is
    refused: at the colour image's size it would pass every check and misalign every metric.
    """
    names = sorted(topics)
    if depth_topic == "auto":
        aligned = [t for t in ALIGNED_DEPTH_TOPICS if t in topics]
        raw = [t for t in RAW_DEPTH_TOPICS if t in topics]
        if aligned:
            return aligned[0], True if depth_registered is None else bool(depth_registered)
        if not raw:
            raise DatasetError(
                f"{bag}: no depth topic ({[*ALIGNED_DEPTH_TOPICS, *RAW_DEPTH_TOPICS]}); the bag "
                f"has {names}; set data.depth_topic"
            )
        depth_topic = raw[0]
    registered = ("aligned" in depth_topic) if depth_registered is None else depth_registered
    if not registered and registration is None:
        raise DatasetError(
            f"{bag}: depth topic {depth_topic!r} is the depth camera's own image, not registered "
            "to the colour camera, so it cannot be ground truth as is (the bag has "
            f"{names}). Use a bag with {ALIGNED_DEPTH_TOPICS[0]}, or set data.depth_intrinsics "
            "(+ data.depth_calibration_hw) and data.depth_to_color_translation / "
            "depth_to_color_rotation_xyzw to register it, or data.depth_registered=true if this "
            "topic is registered already"
        )
    return depth_topic, bool(registered)


@dataclass
class ExtractedFrames:
    """The colour frames :func:`extract_frames` kept (each with depth and a ground-truth pose).

    Attributes:
        times: ``(N,)`` colour stamps in seconds (the frame names, ``"%.6f"``).
        depth_times: ``(N,)`` stamps of the matched depth frames.
        T_world_cam_gt: ``(N, 4, 4)`` ground-truth camera poses.
        counts: ``no_depth`` and ``no_pose``: colour frames dropped.
    """

    times: np.ndarray
    depth_times: np.ndarray
    T_world_cam_gt: np.ndarray
    counts: dict[str, int]

    @property
    def names(self) -> list[str]:
        """The colour file names (``image/<name>``)."""
        return [f"{t:.6f}.png" for t in self.times]

    @property
    def depth_names(self) -> list[str]:
        """The matched depth file names (``depth/<name>``)."""
        return [f"{t:.6f}.png" for t in self.depth_times]


def extract_frames(
    bag: Path,
    trajectory: Path,
    out_dir: Path,
    *,
    color_topic: str,
    depth_topic: str,
    imu_topic: str,
    T_cam_imu: np.ndarray,
    time_shift: float,
    depth_tolerance: float,
    gt_tolerance: float,
    window_start_s: float,
    window_s: float | None,
    depth_registered: bool | None = None,
    depth_registration: dict[str, Any] | None = None,
) -> ExtractedFrames:
    """Write the window's colour and depth frames and ``imu.txt`` of ``bag`` into ``out_dir``.

    Ground-truth depth: ``depth_topic="auto"`` prefers the aligned-to-colour topic; an
    unregistered depth topic is registered with :func:`register_depth` when
    ``depth_registration`` = ``{"depth_intrinsics": [fx, fy, cx, cy] at
    "depth_calibration_hw": [H, W], "T_color_depth": 4x4, "color_intrinsics": ..., at
    "color_calibration_hw"}`` is given (each scaled to its image size), and refused otherwise
    (:func:`resolve_depth_topic`). Colour frames without depth or ground truth are deleted
    again (see the module docstring).

    Raises:
        DatasetError: a missing bag/trajectory, a missing topic (lists the bag's topics), an
            image/depth size mismatch, no frame left in the window.
    """
    if not bag.is_file():
        raise DatasetError(f"{bag}: bag file not found")
    t_gt, T_world_imu = read_trajectory(trajectory)
    for sub in ("image", "depth"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    reader = open_reader(bag)
    with contextlib.closing(reader):
        topics = {c.topic: c for c in reader.connections}
        registered = True
        if color_topic in topics:
            depth_topic, registered = resolve_depth_topic(
                bag, topics, depth_topic, depth_registered, depth_registration
            )
        for topic, role in ((color_topic, "colour"), (depth_topic, "depth"), (imu_topic, "imu")):
            if topic not in topics:
                raise DatasetError(
                    f"{bag}: no {role} topic {topic!r}; the bag has {sorted(topics)}"
                )
        color_t, depth_t, imu_rows = _read_window(
            reader,
            bag,
            out_dir,
            (color_topic, depth_topic, imu_topic),
            None if registered else depth_registration,
            depth_tolerance,
            window_start_s,
            window_s,
        )
    np.savetxt(
        out_dir / "imu.txt",
        np.array(imu_rows).reshape(-1, 7),
        fmt="%.9f",
        header="timestamp wx wy wz ax ay az (IMU frame, from the bag)",
    )
    tc, td, counts = _match_frames(
        bag,
        out_dir,
        np.array(color_t),
        np.array(depth_t),
        t_gt,
        time_shift,
        depth_tolerance,
        gt_tolerance,
    )
    if len(tc) < 3:
        raise DatasetError(
            f"{bag}: only {len(tc)} colour frames with depth and ground truth in the window "
            f"[{window_start_s}, {window_s}] s; need at least 3"
        )
    T_world_imu_q = interpolate_poses(
        t_gt, T_world_imu, tc + time_shift, str(trajectory), tolerance=gt_tolerance
    )
    return ExtractedFrames(tc, td, T_world_imu_q @ invert_pose(T_cam_imu), counts)


def _read_window(
    reader: Any,
    bag: Path,
    out_dir: Path,
    topics: tuple[str, str, str],
    registration: dict[str, Any] | None,
    depth_tolerance: float,
    window_start_s: float,
    window_s: float | None,
) -> tuple[list[float], list[float], list[list[float]]]:
    """Colour and depth frames of the window written to ``image/`` and ``depth/``; returns
    their stamps and the IMU rows. ``registration``: register the depth (unregistered topic)."""
    color_topic, depth_topic, imu_topic = topics
    by_topic = {c.topic: c for c in reader.connections}
    conns = [by_topic[t] for t in topics]
    # The window starts at the first colour frame's stamp (+ window_start_s).
    first = next(read_messages(reader, bag, [by_topic[color_topic]]), None)
    if first is None:
        raise DatasetError(f"{bag}: colour topic {color_topic!r} has no messages")
    first_msg = first[2]
    t_first = header_stamp(first_msg, first[1])
    color_hw = (int(first_msg.height), int(first_msg.width))
    # Read only the window (plus 2 s margins, in bag record time) so a one-minute window
    # of a 16 GB bag does not decompress the whole file; exact limits use header stamps.
    start = first[1] + int((window_start_s - 2.0) * 1e9)
    stop = None if window_s is None else start + int((window_s + 4.0) * 1e9)
    lo = t_first + window_start_s
    hi = np.inf if window_s is None else lo + window_s
    color_t: list[float] = []
    depth_t: list[float] = []
    imu_rows: list[list[float]] = []
    hw: tuple[int, int] | None = None
    for conn, t_ns, msg in read_messages(reader, bag, conns, start=start, stop=stop):
        t = header_stamp(msg, t_ns)
        if conn.topic == imu_topic:
            imu_rows.append(imu_row(msg, t_ns))
            continue
        if not (lo - depth_tolerance <= t <= hi + depth_tolerance):
            continue
        arr, enc = decode_image(msg, f"{bag}:{conn.topic}")
        name = f"{t:.6f}.png"
        if conn.topic == color_topic:
            if not (lo <= t <= hi):
                continue
            write_rgb(out_dir / "image" / name, to_rgb8(arr, enc))
            color_t.append(t)
            hw = arr.shape[:2]
            continue
        depth_m = to_depth_m(arr, enc)
        if registration is not None:
            depth_m = _registered(depth_m, registration, color_hw)
        write_depth_png(out_dir / "depth" / name, depth_m, "png_mm")
        if hw is not None and depth_m.shape[:2] != hw:
            raise DatasetError(
                f"{bag}:{depth_topic}: depth size {depth_m.shape[:2]} differs from colour "
                f"size {hw}; vimd needs depth registered to the colour camera"
            )
        depth_t.append(t)
    return color_t, depth_t, imu_rows


def _registered(
    depth_m: np.ndarray, registration: dict[str, Any], color_hw: tuple[int, int]
) -> np.ndarray:
    """A depth camera's image moved into the colour camera (:func:`register_depth`)."""
    reg = registration
    return register_depth(
        depth_m,
        _pinhole(reg["depth_intrinsics"], reg["depth_calibration_hw"], depth_m.shape),
        np.asarray(reg["T_color_depth"], float),
        _pinhole(reg["color_intrinsics"], reg["color_calibration_hw"], color_hw),
        color_hw,
    )


def _match_frames(
    bag: Path,
    out_dir: Path,
    tc: np.ndarray,
    td: np.ndarray,
    t_gt: np.ndarray,
    time_shift: float,
    depth_tolerance: float,
    gt_tolerance: float,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """The colour stamps with a depth frame and a ground-truth pose, their depth stamps and
    the drop counts; the dropped colour frames are deleted from ``image/``."""
    idx, ok = match_nearest(tc, td, depth_tolerance)
    t_imu = tc + time_shift
    in_gt = (t_imu >= t_gt[0] - gt_tolerance) & (t_imu <= t_gt[-1] + gt_tolerance)
    counts = {"no_depth": int((~ok).sum()), "no_pose": int((ok & ~in_gt).sum())}
    keep = ok & in_gt
    for t in tc[~keep]:
        (out_dir / "image" / f"{t:.6f}.png").unlink()
    if counts["no_depth"] or counts["no_pose"]:
        log.warning(
            "%s: dropped %d frames without depth within %.3f s and %d outside the GT trajectory",
            bag,
            counts["no_depth"],
            depth_tolerance,
            counts["no_pose"],
        )
    return tc[keep], td[idx[keep]] if len(td) else td, counts


def index_extracted(
    folder: Path,
    sequence: str,
    intrinsics: tuple[float, float, float, float],
    calibration_hw: tuple[int, int],
    relative_depth_root: str | Path | None = None,
) -> list[Frame]:
    """The frames of a finished extraction folder (``frames.npz`` and the images).

    ``intrinsics`` ``[fx, fy, cx, cy]`` at ``calibration_hw`` are scaled to the image size.
    Priors are read next to the extracted frames, or from
    ``<relative_depth_root>/<sequence>/relative_depth``.
    """
    d = folder
    meta = np.load(d / "frames.npz")
    names = [f"{t:.6f}.png" for t in meta["timestamps"]]
    depth_names = [f"{t:.6f}.png" for t in meta["depth_timestamps"]]
    hw = read_rgb(d / "image" / names[0]).shape[:2]
    fx, fy, cx, cy = intrinsics
    K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    K = np.asarray(scale_intrinsics(K0, calibration_hw, hw))
    check_intrinsics(K, f"{d} (configured AR Table intrinsics)")
    rel_dir = (
        d / "relative_depth"
        if relative_depth_root is None
        else Path(relative_depth_root) / sequence / "relative_depth"
    )
    return [
        Frame(
            sequence=sequence,
            timestamp=n[:-4],
            image_path=str(d / "image" / n),
            gt_path=str(d / "depth" / dn),
            gt_kind="png_mm",
            sparse_path=str(d / "sparse_depth" / n),
            sparse_kind="png256",
            K=K,
            pose=meta["T_world_cam"][i],
            pose_gt=meta["T_world_cam_gt"][i],
            rel_depth_path=str(rel_dir / f"{n[:-4]}.npy"),
        )
        for i, (n, dn) in enumerate(zip(names, depth_names, strict=True))
    ]
