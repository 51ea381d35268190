"""The synthetic world as an AR Table-like ROS1 bag and its ground-truth trajectory
(:func:`write_bag`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.calibrations import AR_TABLE_HW, AR_TABLE_K, AR_TABLE_T_CAM_IMU
from vimd.data.io import encode_depth_png
from vimd.synthetic.imu import fit_pose_splines, simulate_imu
from vimd.synthetic.world import derive_seed, generate_sequence, world_options
from vimd.synthetic.writers.common import (
    check_sizes,
    checked_extrinsic,
    claim_outputs,
    progress_bar,
    refuse_randomize,
)


def ar_table_intrinsics(height: int, width: int) -> np.ndarray:
    """The AR Table colour intrinsics (848x480 Kalibr) scaled to ``(height, width)``."""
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
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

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
    t0 = 1680000000.0
    with progress_bar(progress, n_frames, "bag") as bar:
        data = generate_sequence(
            derive_seed(seed, "bag"),
            n_frames,
            K,
            height,
            width,
            opt,
            t0=t0,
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
    ts = get_typestore(Stores.ROS1_NOETIC)
    Image = ts.types["sensor_msgs/msg/Image"]
    Imu = ts.types["sensor_msgs/msg/Imu"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]

    def header(seq: int, t: float, frame: str) -> Any:
        ns = int(round(t * 1e9))
        return Header(seq=seq, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    with Writer(path) as writer:
        c_color = writer.add_connection(color_topic, "sensor_msgs/msg/Image", typestore=ts)
        c_depth = writer.add_connection(depth_topic, "sensor_msgs/msg/Image", typestore=ts)
        c_imu = writer.add_connection(imu_topic, "sensor_msgs/msg/Imu", typestore=ts)
        # Messages in time order, as a recorder would write them.
        events: list[tuple[float, int, int]] = [(t, 0, i) for i, t in enumerate(data.timestamps)]
        events += [(t, 1, k) for k, t in enumerate(imu.timestamps)]
        events.sort()
        cov = np.zeros(9)
        no_orientation = np.r_[-1.0, np.zeros(8)]
        for t, kind, i in events:
            t_ns = int(round(t * 1e9))
            if kind == 0:
                rgb = np.ascontiguousarray(data.images[i])
                msg = Image(
                    header=header(i, t, "d455_color_optical_frame"),
                    height=height,
                    width=width,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=3 * width,
                    data=rgb.reshape(-1),
                )
                writer.write(c_color, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
                depth_mm = encode_depth_png(data.depths[i], "png_mm", overflow="clip")
                msg = Image(
                    header=header(i, t, "d455_color_optical_frame"),
                    height=height,
                    width=width,
                    encoding="16UC1",
                    is_bigendian=0,
                    step=2 * width,
                    data=np.frombuffer(depth_mm.astype("<u2").tobytes(), dtype=np.uint8),
                )
                writer.write(c_depth, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
            else:
                msg = Imu(
                    header=header(i, t, "d455_imu_optical_frame"),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=no_orientation,
                    angular_velocity=Vector3(x=imu.gyro[i, 0], y=imu.gyro[i, 1], z=imu.gyro[i, 2]),
                    angular_velocity_covariance=cov,
                    linear_acceleration=Vector3(
                        x=imu.accel[i, 0], y=imu.accel[i, 1], z=imu.accel[i, 2]
                    ),
                    linear_acceleration_covariance=cov,
                )
                writer.write(c_imu, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Imu"))
    # Ground truth at 100 Hz from the same splines the IMU was simulated from.
    pos, rot = fit_pose_splines(data.timestamps, T_world_imu)
    n_gt = int(np.floor((data.timestamps[-1] - data.timestamps[0]) * 100.0 + 1e-9)) + 1
    t_gt = data.timestamps[0] + np.arange(n_gt) / 100.0
    rows = np.column_stack([t_gt, pos(t_gt), rot(t_gt).as_quat()])
    np.savetxt(traj_path, rows, fmt="%.9f", header="timestamp(s) tx ty tz qx qy qz qw")
    return path, traj_path
