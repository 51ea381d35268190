"""Readers and writers for the on-disk formats of VOID, TartanAir, AR Table and OpenVINS.

Every reader validates what it reads and raises :class:`DatasetError` naming the file and the
problem (a truncated PNG, an 8-bit depth map, a non-rigid pose, a K of the wrong shape, ...),
so bad data fails where it is read and never deep inside a collate function or as a NaN.
The writers (:func:`encode_depth_png`, :func:`write_depth_png`, :func:`write_validity`,
:func:`write_rgb`) are the one home of each encoding, used by the dataset preparation and the
synthetic world alike. This module imports numpy and OpenCV only (:mod:`vimd.ops.geometry`, which
imports torch, is imported where a pose is checked), so the synthetic generation workers stay
light.

Depth encodings (``kind`` strings used by the dataset records):

* ``png256``: 16-bit PNG, metres = value / 256, 0 = no value (VOID).
* ``png_mm``: 16-bit PNG, millimetres, 0 = no value (RealSense 16UC1, OpenVINS ``loop_depth``).
* ``npy``:    float32 ``.npy`` in metres (TartanAir ``depth_left``); non-finite values are
  masked by the caller, negative values are an error.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

DepthKind = Literal["png256", "png_mm", "npy"]
DEPTH_KINDS: tuple[str, ...] = ("png256", "png_mm", "npy")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


class DatasetError(ValueError):
    """A dataset file is missing, malformed or inconsistent; the message names file and problem."""


def frame_order_key(name: str) -> tuple[int, float, list[str | int]]:
    """Sort key of a frame's file stem: by number, never as a string.

    A stem that is a number (a timestamp ``1552097915.5257``, an index ``7``) sorts by its
    value; any other stem in natural order (``frame_2`` before ``frame_10``, TartanAir's
    ``000012_left`` by its index). As strings, unpadded names sort ``0, 1, 10, 11, ..., 2``, which
    would make frame 2's past reference frame 19.
    """
    try:
        value = float(name)
    except ValueError:
        value = math.nan
    if math.isfinite(value):
        return 0, value, []
    parts = re.split(r"(\d+)", name)
    return 1, 0.0, [int(p) if i % 2 else p for i, p in enumerate(parts)]


def sorted_frame_paths(paths: Iterable[Path]) -> list[Path]:
    """``paths`` in frame order (:func:`frame_order_key` of each stem, then the name)."""
    return sorted(paths, key=lambda p: (frame_order_key(p.stem), p.name))


def _check_png_container(path: Path) -> None:
    """Fail on files that are not PNGs or whose tail (IEND chunk) is missing, i.e. truncated.

    OpenCV returns ``None`` for most broken files, but a file cut just before its IEND chunk can
    still decode; the tail check catches those cheaply (two small reads).
    """
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(max(size - 8, 0))
            tail = fh.read(8)
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: file not found") from err
    if head != _PNG_SIGNATURE:
        raise DatasetError(f"{path}: not a PNG file (bad signature {head[:8]!r})")
    if tail != _PNG_IEND:
        raise DatasetError(f"{path}: truncated or corrupt PNG (no IEND chunk at the end)")


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode a PNG unchanged (bit depth and channels kept); raise on missing/corrupt files."""
    path = Path(path)
    _check_png_container(path)
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise DatasetError(f"{path}: corrupt PNG (OpenCV could not decode it)")
    return data


def read_rgb(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a colour image as ``(H, W, 3)`` float32 RGB in [0, 1].

    8- and 16-bit images are accepted (scaled by their range); grey images are replicated to
    three channels and an alpha channel is dropped.
    """
    data = read_png(path)
    if data.dtype == np.uint8:
        scale = 255.0
    elif data.dtype == np.uint16:
        scale = 65535.0
    else:
        raise DatasetError(f"{path}: unsupported image dtype {data.dtype} (expected 8 or 16 bit)")
    if data.ndim == 2:
        data = np.repeat(data[:, :, None], 3, axis=2)
    elif data.ndim == 3 and data.shape[2] == 4:
        data = cv2.cvtColor(data, cv2.COLOR_BGRA2RGB)
    elif data.ndim == 3 and data.shape[2] == 3:
        data = cv2.cvtColor(data, cv2.COLOR_BGR2RGB)
    else:
        raise DatasetError(f"{path}: unsupported image shape {data.shape}")
    return data.astype(np.float32) / scale


def read_rgb_u8(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a colour image as ``(H, W, 3)`` uint8 RGB (16-bit images keep their top 8 bits).

    Grey images are replicated to three channels and an alpha channel is dropped.
    """
    data = read_png(path)
    if data.dtype == np.uint16:
        data = (data >> 8).astype(np.uint8)
    elif data.dtype != np.uint8:
        raise DatasetError(f"{path}: unsupported image dtype {data.dtype} (expected 8 or 16 bit)")
    if data.ndim == 2:
        return np.repeat(data[:, :, None], 3, axis=2)
    if data.ndim == 3 and data.shape[2] == 4:
        return cv2.cvtColor(data, cv2.COLOR_BGRA2RGB)
    if data.ndim == 3 and data.shape[2] == 3:
        return cv2.cvtColor(data, cv2.COLOR_BGR2RGB)
    raise DatasetError(f"{path}: unsupported image shape {data.shape}")


def _load_npy(path: Path, what: str) -> np.ndarray:
    """``np.load`` without pickles; a missing or corrupt file raises a DatasetError naming it."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: {what} file not found") from err
    except ValueError as err:
        raise DatasetError(f"{path}: corrupt {what} .npy ({err})") from err


def read_depth(path: str | os.PathLike[str], kind: DepthKind) -> np.ndarray:
    """Read a depth map as ``(H, W)`` float32 metres (0 or non-finite where there is no value).

    Raises:
        DatasetError: missing/corrupt file, a PNG that is not single-channel 16-bit, an ``.npy``
            that is not 2-D or holds negative values.
    """
    path = Path(path)
    if kind in ("png256", "png_mm"):
        data = read_png(path)
        if data.dtype != np.uint16 or data.ndim != 2:
            bits = data.dtype.itemsize * 8
            channels = 1 if data.ndim == 2 else data.shape[2]
            raise DatasetError(
                f"{path}: wrong bit depth for a depth PNG: got {bits}-bit with {channels} "
                "channel(s), expected single-channel 16-bit"
            )
        return data.astype(np.float32) / (256.0 if kind == "png256" else 1000.0)
    if kind == "npy":
        data = np.squeeze(np.asarray(_load_npy(Path(path), "depth")))
        if data.ndim != 2 or not np.issubdtype(data.dtype, np.floating):
            raise DatasetError(
                f"{path}: expected a 2-D float depth array, got {data.dtype} {data.shape}"
            )
        data = data.astype(np.float32)
        with np.errstate(invalid="ignore"):
            negative = np.isfinite(data) & (data < 0)
        if negative.any():
            raise DatasetError(
                f"{path}: {int(negative.sum())} negative depth values (min {data[negative].min()})"
            )
        return data
    raise DatasetError(f"{path}: unknown depth kind {kind!r}; expected one of {DEPTH_KINDS}")


def read_validity(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a VOID validity map (16-bit PNG, {0, 256}) as a ``(H, W)`` bool array."""
    data = read_png(path)
    if data.ndim != 2 or data.dtype not in (np.uint8, np.uint16):
        raise DatasetError(
            f"{path}: validity map must be single-channel 8/16-bit, got {data.shape}"
        )
    return data > 0


def read_relative_depth(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a precomputed monocular prior ``.npy`` as ``(H, W)`` float32; it must be finite."""
    path = Path(path)
    data = np.squeeze(np.asarray(_load_npy(path, "relative depth"), dtype=np.float32))
    if data.ndim != 2:
        raise DatasetError(f"{path}: relative depth must be (H, W) or (1, H, W), got {data.shape}")
    if not np.all(np.isfinite(data)):
        raise DatasetError(
            f"{path}: relative depth holds {int((~np.isfinite(data)).sum())} NaN/inf"
        )
    # A prior with no positive value or no structure cannot be aligned: GA would fall back to
    # a constant map at the clamp (8 m everywhere) and every metric would be silently wrong.
    lo, hi = float(data.min()), float(data.max())
    if hi <= 0.0:
        raise DatasetError(
            f"{path}: relative depth is non-positive over the whole frame (max {hi:g}); the "
            "prior is broken: recompute it with `vimd-prepare cache-depth --overwrite`"
        )
    if hi - lo <= 1e-6 * max(abs(hi), 1e-12):
        raise DatasetError(
            f"{path}: relative depth is constant ({hi:g}) over the frame; the prior is broken: "
            "recompute it with `vimd-prepare cache-depth --overwrite`"
        )
    return data


def read_matrix_txt(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a whitespace-separated numpy text matrix (float64)."""
    path = Path(path)
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: file not found") from err
    except ValueError as err:
        raise DatasetError(f"{path}: not a numeric text matrix ({err})") from err


def read_intrinsics(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a 3x3 intrinsics text file; checks shape, finiteness and positive focal lengths."""
    K = read_matrix_txt(path)
    check_intrinsics(K, str(path))
    return K


def check_intrinsics(K: np.ndarray, source: str) -> None:
    """Raise :class:`DatasetError` naming ``source`` unless ``K`` is a plausible pinhole matrix."""
    if K.shape != (3, 3):
        raise DatasetError(f"{source}: intrinsics K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise DatasetError(f"{source}: intrinsics K holds NaN/inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DatasetError(f"{source}: intrinsics K is not a pinhole matrix: {K.tolist()}")


def read_pose(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a camera-to-world pose text file (3x4 or 4x4) as a 4x4 rigid transform."""
    T = read_matrix_txt(path)
    return check_pose(T, str(path))


def check_pose(T: np.ndarray, source: str) -> np.ndarray:
    """Validate a 3x4/4x4 pose and return it as 4x4; the error names ``source``."""
    from vimd.ops.geometry import is_rigid

    T = np.asarray(T, dtype=np.float64)
    if T.shape not in ((3, 4), (4, 4)):
        raise DatasetError(f"{source}: a pose must be 3x4 or 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DatasetError(f"{source}: pose holds NaN/inf values")
    if not is_rigid(T, atol=1e-3):
        raise DatasetError(
            f"{source}: pose is not a rigid transform (R not orthonormal or det != 1)"
        )
    out = np.eye(4)
    out[:3] = T[:3]
    return out


def read_trajectory(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read an OpenVINS/TUM-style trajectory ``timestamp tx ty tz qx qy qz qw`` (``#`` comments).

    Returns:
        ``timestamps (N,)`` float64 seconds and poses ``(N, 4, 4)``.
    """
    from vimd.ops.geometry import pose_from_quat

    path = Path(path)
    try:
        data = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: trajectory file not found") from err
    except ValueError as err:
        raise DatasetError(f"{path}: not a numeric trajectory ({err})") from err
    if data.shape[0] == 0 or data.shape[1] != 8:
        raise DatasetError(
            f"{path}: a trajectory needs 8 columns 'timestamp tx ty tz qx qy qz qw', "
            f"got shape {data.shape}"
        )
    if not np.all(np.isfinite(data)):
        rows = np.unique(np.nonzero(~np.isfinite(data))[0])
        raise DatasetError(f"{path}: NaN/inf in trajectory rows {rows[:10].tolist()}")
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        bad = int(np.argmax(np.abs(norms - 1.0)))
        raise DatasetError(f"{path}: quaternion of row {bad} is not unit length ({norms[bad]:.4f})")
    if np.any(np.diff(data[:, 0]) <= 0):
        raise DatasetError(f"{path}: trajectory timestamps are not strictly increasing")
    return data[:, 0], pose_from_quat(data[:, 1:4], data[:, 4:8] / norms[:, None])


def write_trajectory(
    path: str | os.PathLike[str], timestamps: np.ndarray, poses: np.ndarray, header: bool = True
) -> Path:
    """Write ``timestamps (N,)`` and poses ``(N, 4, 4)`` as ``timestamp tx ty tz qx qy qz qw``."""
    from vimd.ops.geometry import pose_to_quat

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t, q = pose_to_quat(np.asarray(poses))
    rows = np.concatenate([np.asarray(timestamps, dtype=np.float64)[:, None], t, q], axis=1)
    np.savetxt(
        path,
        rows,
        fmt="%.9f",
        header="timestamp(s) tx ty tz qx qy qz qw" if header else "",
    )
    return path


DepthOverflow = Literal["raise", "clip"]
_PNG_DEPTH_SCALE = {"png256": 256.0, "png_mm": 1000.0}


def encode_depth_png(
    depth_m: np.ndarray,
    kind: DepthKind = "png256",
    overflow: DepthOverflow = "raise",
    source: str | os.PathLike[str] = "depth",
) -> np.ndarray:
    """Metres ``(H, W)`` -> the ``uint16`` values of a ``png256`` (VOID) or ``png_mm`` PNG.

    Non-finite values become 0 (= no value). The value is ``round(depth * scale)``, computed in
    the input's float type. Values outside ``[0, 65535]`` after scaling (negative depth, or
    beyond 256 m / 65.5 m) are handled by ``overflow``:

    * ``"raise"``: :class:`DatasetError` naming ``source`` (data a loader will read back: a
      wrapped-around or saturated value would be a wrong depth);
    * ``"clip"``: negative values become 0 (no value), larger ones saturate at 65535.
    """
    scale = _PNG_DEPTH_SCALE.get(kind)
    if scale is None:
        raise DatasetError(f"{source}: cannot write depth kind {kind!r} as PNG")
    if overflow not in ("raise", "clip"):
        raise ValueError(f"overflow must be 'raise' or 'clip', got {overflow!r}")
    depth = np.where(np.isfinite(depth_m), depth_m, 0.0)
    scaled = np.round(depth * scale)
    if overflow == "clip":
        scaled = np.clip(scaled, 0, 65535)
    elif scaled.min() < 0 or scaled.max() > 65535:
        raise DatasetError(
            f"{source}: depth out of the 16-bit range of {kind} ({depth.max():.2f} m)"
        )
    return scaled.astype(np.uint16)


def write_png16(path: str | os.PathLike[str], values: np.ndarray) -> Path:
    """Write a ``uint16 (H, W)`` array as a 16-bit PNG (creating the folder)."""
    path = Path(path)
    if values.dtype != np.uint16 or values.ndim != 2:
        raise DatasetError(
            f"{path}: expected a (H, W) uint16 array, got {values.dtype} {values.shape}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), values):
        raise DatasetError(f"{path}: OpenCV failed to write the PNG")
    return path


def write_depth_png(
    path: str | os.PathLike[str],
    depth_m: np.ndarray,
    kind: DepthKind,
    overflow: DepthOverflow = "raise",
) -> Path:
    """Write metres ``(H, W)`` as a 16-bit PNG (:func:`encode_depth_png`; by default values
    beyond the 16-bit range raise instead of wrapping around)."""
    return write_png16(path, encode_depth_png(depth_m, kind, overflow, source=path))


def write_validity(path: str | os.PathLike[str], valid: np.ndarray) -> Path:
    """Write a ``(H, W)`` bool map as a VOID validity map (16-bit PNG, {0, 256})."""
    return write_png16(path, np.asarray(valid).astype(np.uint16) * 256)


def write_rgb(path: str | os.PathLike[str], rgb: np.ndarray) -> Path:
    """Write ``(H, W, 3)`` RGB (uint8, or float in [0, 1]) as an 8-bit PNG."""
    path = Path(path)
    if rgb.dtype != np.uint8:
        rgb = np.clip(np.round(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise DatasetError(f"{path}: OpenCV failed to write the PNG")
    return path
