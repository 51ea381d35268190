"""The synthetic world as an AR Table-like ROS1 bag and its ground-truth trajectory
(:func:`write_bag`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.calibrations import AR_TABLE_HW, AR_TABLE_K, AR_TABLE_T_CAM_IMU
from vimd.data.io import encode_depth_png
from vimd.synthetic.imu import ImuData, fit_pose_splines, simulate_imu
from vimd.synthetic.world import SequenceData, derive_seed, generate_sequence, world_options
from vimd.synthetic.writers.common import (
    check_sizes,
    checked_extrinsic,
    claim_outputs,
    progress_bar,
    refuse_randomize,
)

# Start of the recording (s since the epoch): a plausible AR Table recording date.
BAG_T0 = 1680000000.0
# The RealSense driver's frame names.
COLOR_FRAME = "d455_color_optical_frame"
IMU_FRAME = "d455_imu_optical_frame"
GROUND_TRUTH_RATE = 100.0  # Hz, the rate of the AR Table's motion-capture trajectories
_IMAGE_TYPE = "sensor_msgs/msg/Image"
_IMU_TYPE = "sensor_msgs/msg/Imu"


def ar_table_intrinsics(height: int, width: int) -> np.ndarray:
    """The AR Table colour intrinsics (848x480 Kalibr) scaled to ``(height, width)``."""
    # Lazy: ops.geometry imports torch, which the torch-free generation workers avoid.
    from vimd.ops.geometry import scale_intrinsics

    return np.asarray(scale_intrinsics(AR_TABLE_K, AR_TABLE_HW, (height, width)), dtype=np.float64)


def write_bag(
    path: Path,
    *,
    seed: int = 0,
    n_frames: int = 12,
    height: int = 480,
    width: int = 640,
    color_topic: str = "/d455/color/image_raw",
    depth_topic: str = "/d455/aligned_depth_to_color/image_raw",
    imu_topic: str = "/d455/imu",
    imu_rate: float = 400.0,
    overwrite: bool = False,
    progress: bool = False,
    T_cam_imu: np.ndarray | None = None,
    **world_kwargs: Any,
) -> tuple[Path, Path]:
    """Write an AR Table-like ROS1 bag and its ground-truth trajectory.

    Bag contents (``rosbags``, ROS1 Noetic types):

    * ``color_topic``: ``sensor_msgs/Image`` ``rgb8`` at the world's frame rate (default 30 Hz
      here, like the D455 colour stream, unless ``fps`` is passed);
    * ``depth_topic``: ``sensor_msgs/Image`` ``16UC1``, millimetres, registered to the colour
      camera (same pixels and timestamps), under the RealSense driver's aligned-depth name;
    * ``imu_topic``: ``sensor_msgs/Imu`` at ``imu_rate`` Hz in the IMU frame, orientation unset
      (``orientation_covariance[0] = -1``, as the RealSense driver does).

    Camera model: :data:`AR_TABLE_K` scaled to ``(height, width)`` (:func:`ar_table_intrinsics`,
    i.e. fx 416.852 * W/848 ...), no distortion. Camera-IMU extrinsic ``T_cam_imu``, default
    :data:`AR_TABLE_T_CAM_IMU` (identity rotation, IMU at (-0.0275, -0.0031, -0.0236) m in the
    camera frame), no camera-IMU time shift. The trajectory file
    ``<stem>_groundtruth.txt`` holds ``# timestamp(s) tx ty tz qx qy qz qw``: the IMU pose
    ``T_world_imu = T_world_cam @ T_cam_imu`` at 100 Hz in the z-up "mocap" world.

    Returns:
        ``(bag_path, trajectory_path)``.
    """
    check_sizes(n_frames=n_frames, height=height, width=width)
    if n_frames < 3:
        raise ValueError(f"write_bag needs n_frames >= 3 for the IMU spline, got {n_frames}")
    if imu_rate <= 0:
        raise ValueError(f"imu_rate must be > 0, got {imu_rate}")
    world_kwargs = (
        {"fps": 30.0, **world_kwargs} if "trajectory" not in world_kwargs else world_kwargs
    )
    opt = world_options(**world_kwargs)
    refuse_randomize(opt, "write_bag")
    T_ci = checked_extrinsic(T_cam_imu, AR_TABLE_T_CAM_IMU)
    path = Path(path)
    traj_path = path.with_name(f"{path.stem}_groundtruth.txt")
    claim_outputs([path, traj_path], overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    K = ar_table_intrinsics(height, width)
    with progress_bar(progress, n_frames, "bag") as bar:
        data = generate_sequence(
            derive_seed(seed, "bag"),
            n_frames,
            K,
            height,
            width,
            opt,
            t0=BAG_T0,
            on_frame=lambda _: bar.advance(),
        )
    T_world_imu = data.T_world_cam @ T_ci
    imu = simulate_imu(
        data.timestamps,
        T_world_imu,
        imu_rate,
        opt.imu_noise,
        opt.gravity,
        derive_seed(seed, "bag-imu"),
    )
    _write_bag_messages(path, data, imu, (color_topic, depth_topic, imu_topic))
    _write_ground_truth(traj_path, data.timestamps, T_world_imu)
    return path, traj_path


class _RosMessages:
    """Builds the serialized ROS1 messages of one stream sample (rosbags' Noetic types)."""

    def __init__(self) -> None:
        # Lazy: rosbags is needed by this writer only, not by every importer of vimd.synthetic.
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS1_NOETIC)
        types = self.typestore.types
        self._image = types[_IMAGE_TYPE]
        self._imu = types[_IMU_TYPE]
        self._header = types["std_msgs/msg/Header"]
        self._time = types["builtin_interfaces/msg/Time"]
        self._vector3 = types["geometry_msgs/msg/Vector3"]
        self._quaternion = types["geometry_msgs/msg/Quaternion"]

    def header(self, seq: int, t: float, frame: str) -> Any:
        ns = int(round(t * 1e9))
        return self._header(
            seq=seq, stamp=self._time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame
        )

    def color_image(self, seq: int, t: float, rgb: np.ndarray) -> bytes:
        """``rgb8`` image of ``rgb (H, W, 3) uint8``."""
        height, width = rgb.shape[:2]
        msg = self._image(
            header=self.header(seq, t, COLOR_FRAME),
            height=height,
            width=width,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * width,
            data=np.ascontiguousarray(rgb).reshape(-1),
        )
        return self.typestore.serialize_ros1(msg, _IMAGE_TYPE)

    def depth_image(self, seq: int, t: float, depth: np.ndarray) -> bytes:
        """``16UC1`` millimetre image of ``depth (H, W)`` metres, registered to the colour."""
        height, width = depth.shape
        depth_mm = encode_depth_png(depth, "png_mm", overflow="clip")
        msg = self._image(
            header=self.header(seq, t, COLOR_FRAME),
            height=height,
            width=width,
            encoding="16UC1",
            is_bigendian=0,
            step=2 * width,
            data=np.frombuffer(depth_mm.astype("<u2").tobytes(), dtype=np.uint8),
        )
        return self.typestore.serialize_ros1(msg, _IMAGE_TYPE)

    def imu_sample(self, seq: int, t: float, gyro: np.ndarray, accel: np.ndarray) -> bytes:
        """IMU sample of ``gyro (3,)`` rad/s and ``accel (3,)`` m/s^2, orientation unset."""
        cov = np.zeros(9)
        msg = self._imu(
            header=self.header(seq, t, IMU_FRAME),
            orientation=self._quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=self._vector3(x=gyro[0], y=gyro[1], z=gyro[2]),
            angular_velocity_covariance=cov,
            linear_acceleration=self._vector3(x=accel[0], y=accel[1], z=accel[2]),
            linear_acceleration_covariance=cov,
        )
        return self.typestore.serialize_ros1(msg, _IMU_TYPE)


def _time_ordered_events(
    frame_times: np.ndarray, imu_times: np.ndarray
) -> list[tuple[float, int, int]]:
    """``(t, kind, index)`` of every frame (kind 0) and IMU sample (kind 1), sorted by time, as
    a recorder would write them (a frame before an IMU sample of the same time)."""
    events: list[tuple[float, int, int]] = [(t, 0, i) for i, t in enumerate(frame_times)]
    events += [(t, 1, k) for k, t in enumerate(imu_times)]
    events.sort()
    return events


def _write_bag_messages(
    path: Path, data: SequenceData, imu: ImuData, topics: tuple[str, str, str]
) -> None:
    """The colour, depth and IMU streams of ``data`` and ``imu`` into the bag at ``path``."""
    from rosbags.rosbag1 import Writer

    messages = _RosMessages()
    color_topic, depth_topic, imu_topic = topics
    with Writer(path) as writer:
        ts = messages.typestore
        c_color = writer.add_connection(color_topic, _IMAGE_TYPE, typestore=ts)
        c_depth = writer.add_connection(depth_topic, _IMAGE_TYPE, typestore=ts)
        c_imu = writer.add_connection(imu_topic, _IMU_TYPE, typestore=ts)
        for t, kind, i in _time_ordered_events(data.timestamps, imu.timestamps):
            t_ns = int(round(t * 1e9))
            if kind == 0:
                writer.write(c_color, t_ns, messages.color_image(i, t, data.images[i]))
                writer.write(c_depth, t_ns, messages.depth_image(i, t, data.depths[i]))
            else:
                writer.write(c_imu, t_ns, messages.imu_sample(i, t, imu.gyro[i], imu.accel[i]))


def _write_ground_truth(path: Path, timestamps: np.ndarray, T_world_imu: np.ndarray) -> None:
    """IMU poses ``T_world_imu (N, 4, 4)`` at the frame ``timestamps (N,)`` resampled to
    :data:`GROUND_TRUTH_RATE` from the same splines the IMU was simulated from."""
    pos, rot = fit_pose_splines(timestamps, T_world_imu)
    span = timestamps[-1] - timestamps[0]
    n_gt = int(np.floor(span * GROUND_TRUTH_RATE + 1e-9)) + 1
    t_gt = timestamps[0] + np.arange(n_gt) / GROUND_TRUTH_RATE
    rows = np.column_stack([t_gt, pos(t_gt), rot(t_gt).as_quat()])
    np.savetxt(path, rows, fmt="%.9f", header="timestamp(s) tx ty tz qx qy qz qw")
