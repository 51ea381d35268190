"""AR Table (Chen et al., ICRA 2023): ROS1 bags read with ``rosbags`` (no ROS install).

Input (``root``): ``<sequence>.bag`` (colour ``rgb8``/``bgr8``/..., depth ``16UC1`` mm or
``32FC1`` m registered to colour, IMU) and a ground-truth trajectory
``<sequence>_groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, IMU pose, mocap frame);
file name patterns and topics are options. Calibration (colour K, ``T_cam_imu``, camera-IMU
time shift) comes from the config; the defaults are the Kalibr values of
:mod:`vimd.data.calibrations` (``docs/datasets.md``).

Extraction (:func:`extract_sequence`, run once by :meth:`ARTableDataModule.prepare_data`) writes
``<cache_root>/<sequence>-<key>/`` where ``key`` hashes the bag's content fingerprint
(:func:`bag_fingerprint`), the trajectory file and every extraction option, so an unchanged bag
is never re-extracted and a changed option or bag gets a new folder::

    image/<t>.png                 colour frames inside the evaluation window (t: "%.6f" s)
    depth/<t>.png                 16-bit PNG, millimetres (the matched depth frame)
    sparse_depth/<t>.png          16-bit PNG, metres = value / 256
    frames.npz                    timestamps, depth times, T_world_cam_gt, T_world_cam (VIO)
    imu.txt                       timestamp wx wy wz ax ay az from the IMU topic
    extract.json                  the options and counts; written last (marks completion)

Time matching (documented tolerances): each colour frame takes the nearest depth frame within
``depth_tolerance`` (20 ms: half a 30 Hz period plus jitter; unmatched frames are dropped,
counted and logged); its ground-truth pose is interpolated (linear translation, Slerp rotation)
at ``t + time_shift`` inside the trajectory (up to ``gt_tolerance`` = 5 ms beyond its ends
take the end pose; frames farther outside are dropped, counted, logged).
Camera pose ``T_world_cam = T_world_imu @ inv(T_cam_imu)``.

Sparse depth: ``sparse_source="simulated"`` tracks corners (:func:`vimd.synthetic.vio.
track_sparse_points`) with the configured VIO error model on the GT depth, or
``"openvins"`` imports ``loop_depth`` images from ``openvins_dir/<sequence>/`` (16UC1 mm).
``sparse_outlier_m`` (paper: 0.08 m) drops points off GT by more than that at load time.
Poses for ``T_ref_tgt``: ``pose_source`` ``gt``, ``simulated`` (GT + drift model) or
``openvins`` (``openvins_dir/<sequence>/traj_estimate.txt``). ``"gtsam"`` for either source
runs :mod:`vimd.vio` on the extracted colour frames and IMU with the configured calibration
(its full output in ``vio/``); ``vio=gtsam`` on the DataModule sets both.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vimd.data.calibrations import (
    AR_TABLE_CAM_IMU_TRANSLATION,
    AR_TABLE_HW,
    AR_TABLE_INTRINSICS,
    AR_TABLE_TIME_SHIFT,
)
from vimd.data.datamodule import VimdDataModule
from vimd.data.frame import Frame
from vimd.data.io import (
    DatasetError,
    check_intrinsics,
    read_depth,
    read_rgb,
    read_trajectory,
    write_depth_png,
    write_rgb,
)
from vimd.data.openvins import camera_poses_at, interpolate_poses, match_nearest
from vimd.ops.geometry import invert_pose, pose_from_quat, scale_intrinsics

log = logging.getLogger(__name__)

_FP_BLOCK = 1 << 16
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


def bag_fingerprint(path: Path) -> str:
    """Content fingerprint of a (multi-GB) bag without reading all of it.

    SHA-256 over the size, the first and last MiB and 16 evenly spaced 64 KiB blocks. A ROS1
    bag's index records sit at its end and its header at the start, so re-recorded or edited
    bags change the hash; hashing all 16 GB would take minutes on every run.
    """
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as fh:
        h.update(fh.read(1 << 20))
        for k in range(16):
            fh.seek(int(size * (k + 0.5) / 16))
            h.update(fh.read(_FP_BLOCK))
        fh.seek(max(size - (1 << 20), 0))
        h.update(fh.read(1 << 20))
    return h.hexdigest()


_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8uc3": ("u1", 3),
    "16uc1": ("u2", 1),
    "mono16": ("u2", 1),
    "32fc1": ("f4", 1),
}


def decode_image(msg: Any, source: str) -> tuple[np.ndarray, str]:
    """A ``sensor_msgs/Image`` as ``(H, W[, C])`` array and its lower-case encoding."""
    enc = str(msg.encoding).lower()
    if enc not in _ENCODINGS:
        raise DatasetError(f"{source}: unsupported image encoding {msg.encoding!r}")
    kind, ch = _ENCODINGS[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = w * ch * dtype.itemsize
    if step < row_bytes or buf.size < h * step:
        raise DatasetError(
            f"{source}: image buffer of {buf.size} bytes too small for {h}x{w} {enc} (step {step})"
        )
    rows = buf[: h * step].reshape(h, step)[:, :row_bytes]
    arr = np.ascontiguousarray(rows).view(dtype).reshape((h, w, ch) if ch > 1 else (h, w))
    return arr.astype(dtype.newbyteorder("=")), enc


def to_rgb8(arr: np.ndarray, enc: str) -> np.ndarray:
    """Colour message array -> ``(H, W, 3)`` uint8 RGB."""
    if enc in ("bgr8", "8uc3"):
        return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return np.ascontiguousarray(arr[:, :, :3])
    if enc == "bgra8":
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    if enc == "mono8":
        return np.repeat(arr[:, :, None], 3, axis=2)
    if enc == "rgb8":
        return arr
    raise DatasetError(f"colour topic has a non-colour encoding {enc!r}")


def to_depth_m(arr: np.ndarray, enc: str) -> np.ndarray:
    """Depth message array -> ``(H, W)`` float32 metres (16UC1/mono16 are millimetres)."""
    if enc in ("16uc1", "mono16"):
        return arr.astype(np.float32) / 1000.0
    if enc == "32fc1":
        return arr.astype(np.float32)
    raise DatasetError(f"depth topic has a non-depth encoding {enc!r}")


def _stamp(msg: Any, t_ns: int) -> float:
    """Header stamp in seconds (the sensor time); the bag record time if the stamp is unset."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is not None and (stamp.sec or stamp.nanosec):
        return float(stamp.sec) + 1e-9 * float(stamp.nanosec)
    return t_ns * 1e-9


def extract_sequence(
    bag: Path,
    trajectory: Path,
    out_dir: Path,
    *,
    color_topic: str = "/d455/color/image_raw",
    depth_topic: str = "/d455/depth/image_rect_raw",
    imu_topic: str = "/d455/imu",
    T_cam_imu: np.ndarray | None = None,
    time_shift: float = AR_TABLE_TIME_SHIFT,
    depth_tolerance: float = 0.02,
    gt_tolerance: float = 0.005,
    window_start_s: float = 0.0,
    window_s: float | None = 60.0,
    sparse_source: str = "simulated",
    pose_source: str = "simulated",
    openvins_dir: Path | None = None,
    n_points: int = 150,
    error_model: dict[str, Any] | None = None,
    drift_model: dict[str, float] | None = None,
    seed: int = 0,
    chunk: int = 256,
    vio: dict[str, Any] | None = None,
    depth_registered: bool | None = None,
    depth_registration: dict[str, Any] | None = None,
) -> dict[str, int]:
    """Extract one bag into ``out_dir`` (layout in the module docstring).

    Ground-truth depth: ``depth_topic="auto"`` prefers the aligned-to-colour topic; an
    unregistered depth topic is registered with :func:`register_depth` when
    ``depth_registration`` = ``{"depth_intrinsics": [fx, fy, cx, cy] at
    "depth_calibration_hw": [H, W], "T_color_depth": 4x4, "color_intrinsics": ..., at
    "color_calibration_hw"}`` is given (each scaled to its image size), and refused otherwise
    (:func:`resolve_depth_topic`).

    ``vio`` (used when a source is ``"gtsam"``): ``{"intrinsics": [fx, fy, cx, cy] at
    "calibration_hw": [H, W], "options": {vimd.vio.config options}}`` (AR Table defaults).

    Returns:
        Counts: ``frames`` written, ``no_depth`` and ``no_pose`` colour frames dropped.

    Raises:
        DatasetError: a missing bag/trajectory, a missing topic (lists the bag's topics), an
            image/depth size mismatch, no frame left in the window.
    """
    from rosbags.highlevel import AnyReader

    if sparse_source not in ("simulated", "openvins", "gtsam"):
        raise ValueError(
            f"sparse_source must be 'simulated', 'openvins' or 'gtsam', got {sparse_source!r}"
        )
    if pose_source not in ("gt", "simulated", "openvins", "gtsam"):
        raise ValueError(f"pose_source must be gt|simulated|openvins|gtsam, got {pose_source!r}")
    if not bag.is_file():
        raise DatasetError(f"{bag}: bag file not found")
    t_gt, T_world_imu = read_trajectory(trajectory)
    T_C_I = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
    out_dir.mkdir(parents=True, exist_ok=True)
    for sub in ("image", "depth", "sparse_depth"):
        (out_dir / sub).mkdir(exist_ok=True)
    color_t: list[float] = []
    depth_t: list[float] = []
    imu_rows: list[list[float]] = []
    hw: tuple[int, int] | None = None
    registered = True
    reader = AnyReader([bag])
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags' errors name no file
        raise DatasetError(
            f"{bag}: cannot read the bag ({type(err).__name__}: {err}); it is truncated or "
            "damaged (an interrupted copy?): copy it again, or repair it with `rosbag reindex`"
        ) from None
    with contextlib.closing(reader):
        topics = {c.topic: c for c in reader.connections}
        if color_topic in topics:
            depth_topic, registered = resolve_depth_topic(
                bag, topics, depth_topic, depth_registered, depth_registration
            )
        for topic, role in ((color_topic, "colour"), (depth_topic, "depth"), (imu_topic, "imu")):
            if topic not in topics:
                raise DatasetError(
                    f"{bag}: no {role} topic {topic!r}; the bag has {sorted(topics)}"
                )
        conns = [topics[color_topic], topics[depth_topic], topics[imu_topic]]
        # The window starts at the first colour frame's stamp (+ window_start_s).
        first = next(iter(reader.messages(connections=[topics[color_topic]])), None)
        if first is None:
            raise DatasetError(f"{bag}: colour topic {color_topic!r} has no messages")
        first_msg = reader.deserialize(first[2], first[0].msgtype)
        t_first = _stamp(first_msg, first[1])
        color_hw = (int(first_msg.height), int(first_msg.width))
        # Read only the window (plus 2 s margins, in bag record time) so a one-minute window
        # of a 16 GB bag does not decompress the whole file; exact limits use header stamps.
        start = first[1] + int((window_start_s - 2.0) * 1e9)
        stop = None if window_s is None else start + int((window_s + 4.0) * 1e9)
        lo = t_first + window_start_s
        hi = np.inf if window_s is None else lo + window_s
        for conn, t_ns, raw in reader.messages(connections=conns, start=start, stop=stop):
            msg = reader.deserialize(raw, conn.msgtype)
            t = _stamp(msg, t_ns)
            if conn.topic == imu_topic:
                w, a = msg.angular_velocity, msg.linear_acceleration
                imu_rows.append([t, w.x, w.y, w.z, a.x, a.y, a.z])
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
            else:
                depth_m = to_depth_m(arr, enc)
                if not registered:
                    assert depth_registration is not None  # resolve_depth_topic checked it
                    reg = depth_registration
                    depth_m = register_depth(
                        depth_m,
                        _pinhole(reg["depth_intrinsics"], reg["depth_calibration_hw"], arr.shape),
                        np.asarray(reg["T_color_depth"], float),
                        _pinhole(reg["color_intrinsics"], reg["color_calibration_hw"], color_hw),
                        color_hw,
                    )
                    arr = depth_m
                write_depth_png(out_dir / "depth" / name, depth_m, "png_mm")
                if hw is not None and arr.shape[:2] != hw:
                    raise DatasetError(
                        f"{bag}:{depth_topic}: depth size {arr.shape[:2]} differs from colour "
                        f"size {hw}; vimd needs depth registered to the colour camera"
                    )
                depth_t.append(t)
    np.savetxt(
        out_dir / "imu.txt",
        np.array(imu_rows).reshape(-1, 7),
        fmt="%.9f",
        header="timestamp wx wy wz ax ay az (IMU frame, from the bag)",
    )
    tc, td = np.array(color_t), np.array(depth_t)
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
    tc, td_match = tc[keep], td[idx[keep]] if len(td) else td
    if len(tc) < 3:
        raise DatasetError(
            f"{bag}: only {len(tc)} colour frames with depth and ground truth in the window "
            f"[{window_start_s}, {window_s}] s; need at least 3"
        )
    T_world_imu_q = interpolate_poses(
        t_gt, T_world_imu, tc + time_shift, str(trajectory), tolerance=gt_tolerance
    )
    T_gt = T_world_imu_q @ invert_pose(T_C_I)
    names = [f"{t:.6f}.png" for t in tc]
    depth_names = [f"{t:.6f}.png" for t in td_match]
    seq_ov = None if openvins_dir is None else Path(openvins_dir)
    vio_result = None
    if "gtsam" in (sparse_source, pose_source):
        vio_result = _run_gtsam_vio(out_dir, names, tc, T_C_I, time_shift, vio or {})
    if sparse_source == "gtsam":
        from vimd.vio.io import sparse_maps

        assert vio_result is not None
        hw_img = read_rgb(out_dir / "image" / names[0]).shape[:2]
        for n, fr in zip(names, vio_result.frames, strict=True):
            depth, _ = sparse_maps(fr.uv, fr.depth, hw_img)
            write_depth_png(out_dir / "sparse_depth" / n, depth, "png256")
    elif sparse_source == "simulated":
        from vimd.synthetic.vio import VioErrorModel, track_sparse_points

        model = VioErrorModel(**(error_model or {}))
        for start in range(0, len(tc), chunk):
            sl = range(start, min(start + chunk, len(tc)))
            rgb = np.stack(
                [
                    np.round(read_rgb(out_dir / "image" / names[i]) * 255).astype(np.uint8)
                    for i in sl
                ]
            )
            gt = np.stack([read_depth(out_dir / "depth" / depth_names[i], "png_mm") for i in sl])
            sparse, valid = track_sparse_points(
                rgb, gt, n_points, error_model=model, seed=seed + start
            )
            for k, i in enumerate(sl):
                write_depth_png(
                    out_dir / "sparse_depth" / names[i],
                    np.where(valid[k], sparse[k], 0.0),
                    "png256",
                )
    else:
        from vimd.data.openvins import import_openvins

        if seq_ov is None or not (seq_ov / "loop_depth").is_dir():
            raise DatasetError(f"{seq_ov}: sparse_source=openvins needs <openvins_dir>/loop_depth/")
        import_openvins(
            [out_dir / "image" / n for n in names],
            out_dir,
            depth_dir=seq_ov / "loop_depth",
            tolerance=depth_tolerance,
            overwrite=True,
        )
    if pose_source == "gtsam":
        assert vio_result is not None
        T_vio = vio_result.T_world_cam
    elif pose_source == "gt":
        T_vio = T_gt
    elif pose_source == "simulated":
        from vimd.synthetic.vio import VioDriftModel, vio_poses

        # The mocap world is z-up, as vio_poses' yaw drift (about world z) assumes.
        T_vio = vio_poses(T_gt, VioDriftModel(**(drift_model or {})), seed=seed)
    else:
        if seq_ov is None or not (seq_ov / "traj_estimate.txt").is_file():
            raise DatasetError(f"{seq_ov}: pose_source=openvins needs traj_estimate.txt")
        T_vio = camera_poses_at(seq_ov / "traj_estimate.txt", tc, T_C_I, time_shift)
    np.savez(
        out_dir / "frames.npz",
        timestamps=tc,
        depth_timestamps=td_match,
        T_world_cam_gt=T_gt,
        T_world_cam=T_vio,
    )
    counts["frames"] = len(tc)
    return counts


def _run_gtsam_vio(
    out_dir: Path,
    names: list[str],
    times: np.ndarray,
    T_cam_imu: np.ndarray,
    time_shift: float,
    vio: dict[str, Any],
) -> Any:
    """:mod:`vimd.vio` on the extracted frames and ``imu.txt``; full output in ``vio/``."""
    from vimd.vio.config import Calibration, vio_config
    from vimd.vio.io import VioInput, read_imu_file, write_output
    from vimd.vio.run import run_vio

    hw = read_rgb(out_dir / "image" / names[0]).shape[:2]
    fx, fy, cx, cy = vio.get("intrinsics", AR_TABLE_INTRINSICS)
    K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    cal_hw = tuple(vio.get("calibration_hw", AR_TABLE_HW))
    cal = Calibration(K0, cal_hw, T_cam_imu, time_shift, source="AR Table calibration (config)")
    cfg = vio_config(**vio.get("options", {}))
    inp = VioInput(
        name=str(out_dir),
        kind="bag",
        frame_names=[n[:-4] for n in names],
        times=times,
        calibration=cal.for_image(hw),
        imu=read_imu_file(out_dir / "imu.txt", cfg.max_imu_gap_periods),
        load=lambda i: np.round(read_rgb(out_dir / "image" / names[i]) * 255).astype(np.uint8),
    )
    result, summary = run_vio(inp, cfg)
    write_output(out_dir / "vio", result, inp.frame_names, inp.calibration, summary)
    return result


class ARTableDataModule(VimdDataModule):
    """AR Table DataModule (``conf/data/ar_table.yaml``); evaluation-only by default.

    Args:
        root: folder with the bags and ground-truth trajectories.
        cache_root: extraction cache (``${paths.cache_dir}/ar_table``).
        sequences: test sequences (``None``: every ``*.bag`` in ``root``).
        train_sequences: sequences for fit (default none: the paper evaluates zero-shot).
        bag_pattern, gt_pattern: file names, ``{sequence}`` replaced.
        gt_root: folder of the trajectories (``None``: ``root``).
        color_topic, depth_topic, imu_topic: bag topics; ``depth_topic="auto"`` takes the
            aligned-to-colour depth when the bag has it, else the raw depth topic.
        depth_registered: whether the depth topic is registered to colour (``None``: when its
            name says ``aligned``). Unregistered depth is refused unless
        depth_intrinsics, depth_calibration_hw, depth_to_color_translation,
            depth_to_color_rotation_xyzw: the depth camera (``[fx, fy, cx, cy]`` at ``[H, W]``,
            default ``calibration_hw``) and ``T_color_depth`` are given: it is then registered
            (:func:`register_depth`, z-buffered, holes invalid).
        intrinsics: ``[fx, fy, cx, cy]`` at ``calibration_hw`` (scaled to the image size).
        calibration_hw: ``[H, W]`` of the calibration (480x848).
        cam_imu_translation, cam_imu_rotation_xyzw: ``T_cam_imu`` (IMU frame in the camera).
        time_shift: ``t_imu = t_cam + time_shift`` (s).
        depth_tolerance: max colour/depth time difference (s).
        gt_tolerance: frames this close beyond the trajectory's ends take its end pose (s).
        window_start_s, window_s: evaluation window after the first colour frame (paper: one
            minute); ``window_s=None`` keeps everything.
        sparse_source, pose_source, openvins_dir, n_points, error_model, drift_model,
        extract_seed: see :func:`extract_sequence`.
        vio: ``None`` or ``"gtsam"`` (both sources from :mod:`vimd.vio`); ``vio_options``:
            its :func:`vimd.vio.config.vio_config` options.
        **kwargs: :class:`vimd.data.datamodule.VimdDataModule` options (``sparse_outlier_m``: 0.08).
    """

    name = "ar_table"

    def __init__(
        self,
        root: str,
        cache_root: str,
        sequences: list[str] | None = None,
        train_sequences: list[str] | None = None,
        bag_pattern: str = "{sequence}.bag",
        gt_pattern: str = "{sequence}_groundtruth.txt",
        gt_root: str | None = None,
        color_topic: str = "/d455/color/image_raw",
        depth_topic: str = "auto",
        imu_topic: str = "/d455/imu",
        depth_registered: bool | None = None,
        depth_intrinsics: list[float] | tuple[float, ...] | None = None,
        depth_calibration_hw: list[int] | tuple[int, int] | None = None,
        depth_to_color_translation: list[float] | tuple[float, ...] | None = None,
        depth_to_color_rotation_xyzw: list[float] | tuple[float, ...] = (0.0, 0.0, 0.0, 1.0),
        intrinsics: list[float] | tuple[float, ...] = AR_TABLE_INTRINSICS,
        calibration_hw: list[int] | tuple[int, int] = AR_TABLE_HW,
        cam_imu_translation: list[float] | tuple[float, ...] = AR_TABLE_CAM_IMU_TRANSLATION,
        cam_imu_rotation_xyzw: list[float] | tuple[float, ...] = (0.0, 0.0, 0.0, 1.0),
        time_shift: float = AR_TABLE_TIME_SHIFT,
        depth_tolerance: float = 0.02,
        gt_tolerance: float = 0.005,
        window_start_s: float = 0.0,
        window_s: float | None = 60.0,
        sparse_source: str = "simulated",
        pose_source: str = "simulated",
        openvins_dir: str | None = None,
        n_points: int = 150,
        error_model: dict[str, Any] | None = None,
        drift_model: dict[str, float] | None = None,
        extract_seed: int = 0,
        vio: str | None = None,
        vio_options: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if vio not in (None, "gtsam"):
            raise ValueError(f"vio must be null or 'gtsam', got {vio!r}")
        if vio == "gtsam":
            sparse_source = pose_source = "gtsam"
        kwargs.setdefault("val_split", "test")
        super().__init__(**kwargs)
        self.root = Path(root).expanduser()
        self.cache_root = Path(cache_root).expanduser()
        self.sequences = list(sequences) if sequences else None
        self.train_sequences = list(train_sequences or [])
        self.bag_pattern, self.gt_pattern = bag_pattern, gt_pattern
        self.gt_root = Path(gt_root) if gt_root else self.root
        self.intrinsics = tuple(float(v) for v in intrinsics)
        self.calibration_hw = (int(calibration_hw[0]), int(calibration_hw[1]))
        self.T_cam_imu = pose_from_quat(
            np.asarray(cam_imu_translation, float), np.asarray(cam_imu_rotation_xyzw, float)
        )
        self.extract_options: dict[str, Any] = {
            "color_topic": color_topic,
            "depth_topic": depth_topic,
            "imu_topic": imu_topic,
            "T_cam_imu": self.T_cam_imu.tolist(),
            "time_shift": float(time_shift),
            "depth_tolerance": float(depth_tolerance),
            "gt_tolerance": float(gt_tolerance),
            "window_start_s": float(window_start_s),
            "window_s": None if window_s is None else float(window_s),
            "sparse_source": sparse_source,
            "pose_source": pose_source,
            "openvins_dir": openvins_dir,
            "n_points": int(n_points),
            "error_model": dict(error_model or {}),
            "drift_model": dict(drift_model or {}),
            "seed": int(extract_seed),
        }
        if depth_registered is not None:
            self.extract_options["depth_registered"] = bool(depth_registered)
        if (depth_intrinsics is None) != (depth_to_color_translation is None):
            raise ValueError(
                "ARTableDataModule: registering the depth camera needs both depth_intrinsics "
                "and depth_to_color_translation (and depth_to_color_rotation_xyzw)"
            )
        if depth_intrinsics is not None and depth_to_color_translation is not None:
            T_color_depth = pose_from_quat(
                np.asarray(depth_to_color_translation, float),
                np.asarray(depth_to_color_rotation_xyzw, float),
            )
            self.extract_options["depth_registration"] = {
                "depth_intrinsics": [float(v) for v in depth_intrinsics],
                "depth_calibration_hw": [
                    int(v) for v in (depth_calibration_hw or self.calibration_hw)
                ],
                "T_color_depth": T_color_depth.tolist(),
                "color_intrinsics": list(self.intrinsics),
                "color_calibration_hw": list(self.calibration_hw),
            }
        if "gtsam" in (sparse_source, pose_source):
            # Only then: the cache keys of the other sources stay as they were.
            self.extract_options["vio"] = {
                "intrinsics": list(self.intrinsics),
                "calibration_hw": list(self.calibration_hw),
                "options": dict(vio_options or {}),
            }

    def all_sequences(self) -> list[str]:
        if self.sequences is not None:
            return self.sequences
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: AR Table root does not exist")
        found = sorted(p.stem for p in self.root.glob("*.bag"))
        if not found:
            raise DatasetError(f"{self.root}: no *.bag files")
        return found

    def _inputs(self, seq: str) -> tuple[Path, Path]:
        bag = self.root / self.bag_pattern.format(sequence=seq)
        gt = self.gt_root / self.gt_pattern.format(sequence=seq)
        for p in (bag, gt):
            if not p.is_file():
                raise DatasetError(f"{p}: missing input for AR Table sequence {seq!r}")
        return bag, gt

    def cache_dir_for(self, seq: str) -> Path:
        """``<cache_root>/<seq>-<key>``: key = bag fingerprint + trajectory hash + options."""
        bag, gt = self._inputs(seq)
        h = hashlib.sha256(bag_fingerprint(bag).encode())
        h.update(hashlib.sha256(gt.read_bytes()).digest())
        h.update(json.dumps(self.extract_options, sort_keys=True, default=str).encode())
        return self.cache_root / f"{seq}-{h.hexdigest()[:16]}"

    def prepare_data(self) -> None:
        """Extract every sequence once (skipped when its cache folder is complete)."""
        for seq in sorted({*self.all_sequences(), *self.train_sequences}):
            out = self.cache_dir_for(seq)
            if (out / "extract.json").is_file():
                continue
            bag, gt = self._inputs(seq)
            log.info("extracting %s into %s", bag, out)
            opts = dict(self.extract_options)
            opts["T_cam_imu"] = np.array(opts["T_cam_imu"])
            ov = opts.pop("openvins_dir")
            counts = extract_sequence(
                bag, gt, out, openvins_dir=None if ov is None else Path(ov) / seq, **opts
            )
            (out / "extract.json").write_text(
                json.dumps(
                    {"bag": str(bag), "options": self.extract_options, "counts": counts},
                    indent=1,
                    default=str,
                )
            )

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        seqs = self.train_sequences if split == "train" else self.all_sequences()
        if not seqs:
            raise DatasetError(
                f"{self.root}: AR Table has no {split!r} sequences configured (the paper "
                "evaluates zero-shot; set data.train_sequences to fit on it)"
            )
        out: dict[str, list[Frame]] = {}
        for seq in seqs:
            d = self.cache_dir_for(seq)
            if not (d / "extract.json").is_file():
                raise DatasetError(f"{d}: not extracted; call prepare_data() first")
            meta = np.load(d / "frames.npz")
            names = [f"{t:.6f}.png" for t in meta["timestamps"]]
            depth_names = [f"{t:.6f}.png" for t in meta["depth_timestamps"]]
            hw = read_rgb(d / "image" / names[0]).shape[:2]
            fx, fy, cx, cy = self.intrinsics
            K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
            K = np.asarray(scale_intrinsics(K0, self.calibration_hw, hw))
            check_intrinsics(K, f"{d} (configured AR Table intrinsics)")
            # Priors next to the extracted frames, or <relative_depth_root>/<seq>/relative_depth.
            rel_dir = (
                d / "relative_depth"
                if self.relative_depth_root is None
                else Path(self.relative_depth_root) / seq / "relative_depth"
            )
            out[seq] = [
                Frame(
                    sequence=seq,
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
        return out
