"""ROS1 bags: opening one with ``rosbags`` (no ROS install) and decoding its messages.

The one home of bag reading for every reader (:mod:`vimd.data.ar_table`'s extraction,
:mod:`vimd.vio.io`'s bag input): a damaged bag fails with a :class:`DatasetError` naming the
file, ``sensor_msgs/Image`` buffers become arrays (:func:`decode_image`, :func:`to_rgb8`,
:func:`to_depth_m`), and every message's time is its header stamp (:func:`header_stamp`).
It imports nothing of vimd but :class:`~vimd.data.io.DatasetError`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vimd.data.io import DatasetError

_FP_BLOCK = 1 << 16

# ``sensor_msgs/Image`` encodings (lower case) -> (numpy kind, channels).
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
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


def open_reader(bag: Path) -> Any:
    """An opened ``rosbags.highlevel.AnyReader`` of ``bag`` (close it, e.g. with
    ``contextlib.closing``), or a :class:`DatasetError` naming the file."""
    # rosbags loads only when a bag is read: most runs never touch one.
    from rosbags.highlevel import AnyReader

    if not Path(bag).is_file():
        raise DatasetError(f"{bag}: bag file not found")
    reader = AnyReader([Path(bag)])
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags' errors name no file
        raise damaged_bag(bag, err) from None
    return reader


def damaged_bag(bag: Path, err: BaseException) -> DatasetError:
    """The one message of a bag that rosbags cannot read, naming the file."""
    return DatasetError(
        f"{bag}: cannot read the bag ({type(err).__name__}: {err}); it is truncated or "
        "damaged (an interrupted copy?): copy it again, or repair it with `rosbag reindex`"
    )


def read_messages(
    reader: Any, bag: Path, connections: Sequence[Any], **window: Any
) -> Iterator[tuple[Any, int, Any]]:
    """``(connection, t_ns, message)`` of ``connections`` in time order, deserialized.

    An index that reads fine can still point into a damaged chunk (bytes overwritten, a bad
    sector): rosbags then fails mid-stream naming no file, which becomes :func:`damaged_bag`.
    ``window`` is passed to ``reader.messages`` (``start``, ``stop`` in ns).
    """
    stream = reader.messages(connections=list(connections), **window)
    while True:
        try:
            conn, t_ns, raw = next(stream)
            msg = reader.deserialize(raw, conn.msgtype)
        except StopIteration:
            return
        except Exception as err:  # noqa: BLE001 - rosbags' errors name no file
            raise damaged_bag(bag, err) from None
        yield conn, t_ns, msg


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


def header_stamp(msg: Any, t_ns: int) -> float:
    """Header stamp in seconds (the sensor time); the bag record time if the stamp is unset."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is not None and (stamp.sec or stamp.nanosec):
        return float(stamp.sec) + 1e-9 * float(stamp.nanosec)
    return t_ns * 1e-9


def imu_row(msg: Any, t_ns: int) -> list[float]:
    """A ``sensor_msgs/Imu`` as ``[t, wx, wy, wz, ax, ay, az]`` (the ``imu.txt`` row)."""
    w, a = msg.angular_velocity, msg.linear_acceleration
    return [header_stamp(msg, t_ns), w.x, w.y, w.z, a.x, a.y, a.z]


def decode_image(msg: Any, source: str) -> tuple[np.ndarray, str]:
    """A ``sensor_msgs/Image`` as ``(H, W[, C])`` array and its lower-case encoding."""
    enc = str(msg.encoding).lower()
    if enc not in IMAGE_ENCODINGS:
        raise DatasetError(f"{source}: unsupported image encoding {msg.encoding!r}")
    kind, ch = IMAGE_ENCODINGS[enc]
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
