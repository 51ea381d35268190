"""Every writer's output read back with plain cv2 / numpy / rosbags: same arrays, units, poses."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vimd.data.calibrations import AR_TABLE_T_CAM_IMU
from vimd.ops.geometry import NED_TO_OPENCV, is_rigid, ned_to_opencv, pose_from_quat
from vimd.synthetic.cli import main as synth_main
from vimd.synthetic.world import derive_seed, generate_sequence, world_options
from vimd.synthetic.writers.bag import ar_table_intrinsics, write_bag
from vimd.synthetic.writers.common import read_imu_text
from vimd.synthetic.writers.tartanair import ZUP_TO_NED, tartanair_intrinsics, write_tartanair
from vimd.synthetic.writers.void import demo_dataset_options, void_intrinsics, write_void

H, W = 48, 64
N = 5
LIST_KEYS = ("image", "sparse_depth", "validity_map", "ground_truth", "absolute_pose", "intrinsics")


def _png16(path: Path) -> np.ndarray:
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert arr is not None and arr.dtype == np.uint16, path
    return arr


@pytest.fixture(scope="module")
def void_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("void") / "void_release"
    out = write_void(
        root,
        seed=3,
        n_train_sequences=1,
        n_test_sequences=1,
        n_frames=N,
        height=H,
        width=W,
        densities=(20, 60),
    )
    assert out == root
    return root


def test_void_lists_and_layout(void_root: Path) -> None:
    for d in (20, 60):
        for split in ("train", "test"):
            lists = {
                k: (void_root / f"void_{d}" / f"{split}_{k}.txt").read_text().split()
                for k in LIST_KEYS
            }
            assert {len(v) for v in lists.values()} == {N}
            for key, lines in lists.items():
                for line in lines:
                    assert line.startswith(f"void_{d}/data/synth_{split}_000/")
                    assert (void_root / line).is_file(), line
                    if key not in ("absolute_pose", "intrinsics"):
                        assert f"/{key}/" in line and line.endswith(".png")
            # Siblings by replacing the folder component, as the loaders do.
            for img, gt in zip(lists["image"], lists["ground_truth"], strict=True):
                assert img.replace("/image/", "/ground_truth/") == gt
            ts = Path(lists["image"][0]).stem
            assert len(ts.split(".")[1]) == 4 and float(ts) > 1.5e9  # like 1552097915.5257
            seq = void_root / Path(lists["image"][0]).parent.parent
            assert (seq / "relative_depth" / f"{ts}.npy").is_file()
            assert (seq / "absolute_pose_gt" / f"{ts}.txt").is_file()


def test_void_arrays_units_and_poses_round_trip(void_root: Path) -> None:
    K = void_intrinsics(H, W)
    data = generate_sequence(
        derive_seed(3, "void", "train", 0), N, K, H, W, world_options(), t0=1552097915.0
    )
    seq = void_root / "void_20" / "data" / "synth_train_000"
    np.testing.assert_allclose(np.loadtxt(seq / "K.txt"), K, atol=1e-12)
    for i, t in enumerate(data.timestamps):
        ts = f"{t:.4f}"
        rgb = cv2.cvtColor(cv2.imread(str(seq / "image" / f"{ts}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(rgb, data.images[i])
        gt = _png16(seq / "ground_truth" / f"{ts}.png") / 256.0  # metres = value / 256
        np.testing.assert_allclose(gt, data.depths[i], atol=0.5 / 256 + 1e-6)
        np.testing.assert_allclose(
            np.loadtxt(seq / "absolute_pose_gt" / f"{ts}.txt"), data.T_world_cam[i], atol=1e-12
        )
        vio = np.loadtxt(seq / "absolute_pose" / f"{ts}.txt")
        assert vio.shape == (4, 4) and is_rigid(vio)
        np.testing.assert_allclose(vio, data.T_world_cam_vio[i], atol=1e-12)
        np.testing.assert_array_equal(np.load(seq / "relative_depth" / f"{ts}.npy"), data.priors[i])
        valid = _png16(seq / "validity_map" / f"{ts}.png")
        assert set(np.unique(valid)) <= {0, 256}
        sparse = _png16(seq / "sparse_depth" / f"{ts}.png") / 256.0
        m = valid == 256
        assert np.array_equal(m, sparse > 0)
        assert 5 <= m.sum() <= 20
        rel = np.abs(sparse[m] - gt[m]) / gt[m]
        assert np.median(rel) < 0.1  # VIO-like noise, not garbage
    # Only the sparse points differ between densities.
    other = void_root / "void_60" / "data" / "synth_train_000"
    ts = f"{data.timestamps[2]:.4f}"
    for folder in ("image", "ground_truth"):
        np.testing.assert_array_equal(
            cv2.imread(str(seq / folder / f"{ts}.png"), -1),
            cv2.imread(str(other / folder / f"{ts}.png"), -1),
        )
    n20 = (_png16(seq / "validity_map" / f"{ts}.png") > 0).sum()
    n60 = (_png16(other / "validity_map" / f"{ts}.png") > 0).sum()
    assert n60 > n20
    # The side IMU file covers the frames at 200 Hz.
    imu = read_imu_text(seq / "imu.txt")
    assert imu[0, 0] == pytest.approx(data.timestamps[0]) and imu[-1, 0] == pytest.approx(
        data.timestamps[-1]
    )
    assert np.median(np.diff(imu[:, 0])) == pytest.approx(1 / 200.0, rel=1e-4)


def test_void_refuses_overwrite_and_rejects_bad_options(void_root: Path, tmp_path: Path) -> None:
    with pytest.raises(FileExistsError, match="void_20"):
        write_void(void_root, n_frames=3, height=H, width=W, densities=(20,))
    with pytest.raises(TypeError, match="colour"):
        write_void(tmp_path / "x", n_frames=3, height=H, width=W, colour=1)
    with pytest.raises(ValueError, match="n_frames"):
        write_void(tmp_path / "y", n_frames=0)
    small = write_void(
        tmp_path / "z", n_train_sequences=1, n_test_sequences=0, n_frames=3, height=H, width=W
    )
    before = (small / "void_150" / "train_image.txt").read_text()
    write_void(
        small,
        seed=1,
        n_train_sequences=1,
        n_test_sequences=0,
        n_frames=4,
        height=H,
        width=W,
        overwrite=True,
    )
    assert (small / "void_150" / "train_image.txt").read_text() != before
    assert (small / "void_150" / "test_image.txt").read_text() == ""


def test_tartanair_round_trip_with_ned_poses_and_imu(tmp_path: Path) -> None:
    root = write_tartanair(
        tmp_path / "tartanair",
        seed=1,
        difficulties=("Easy", "Hard"),
        n_frames=N,
        height=H,
        width=W,
        imu_noise=None,
    )
    K = tartanair_intrinsics(H, W)
    assert (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == (W / 2, W / 2, W / 2, H / 2)
    assert tuple(tartanair_intrinsics(480, 640)[[0, 1, 0, 1], [0, 1, 2, 2]]) == (320, 320, 320, 240)
    opts = world_options(imu_noise=None)
    data = generate_sequence(derive_seed(1, "tartanair", "synthroom", "Easy", 0), N, K, H, W, opts)
    traj = root / "synthroom" / "Easy" / "P000"
    for i in range(N):
        rgb = cv2.cvtColor(
            cv2.imread(str(traj / "image_left" / f"{i:06d}_left.png")), cv2.COLOR_BGR2RGB
        )
        np.testing.assert_array_equal(rgb, data.images[i])
        depth = np.load(traj / "depth_left" / f"{i:06d}_left_depth.npy")
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        np.testing.assert_array_equal(depth, data.depths[i])
        np.testing.assert_array_equal(
            np.load(traj / "relative_depth" / f"{i:06d}_left.npy"), data.priors[i]
        )
    rows = np.loadtxt(traj / "pose_left.txt")
    assert rows.shape == (N, 7)
    P = pose_from_quat(rows[:, :3], rows[:, 3:])  # NED camera-to-world, xyzw
    np.testing.assert_allclose(P[:, :3, 3], (ZUP_TO_NED @ data.T_world_cam)[:, :3, 3], atol=1e-8)
    T_cv = ned_to_opencv(P)  # the conversion of docs/datasets.md §2
    np.testing.assert_allclose(T_cv, NED_TO_OPENCV @ ZUP_TO_NED @ data.T_world_cam, atol=1e-8)
    # Relative poses (what multi-view uses) survive the conversion unchanged.
    rel_cv = np.linalg.inv(T_cv[0]) @ T_cv[3]
    np.testing.assert_allclose(
        rel_cv, np.linalg.inv(data.T_world_cam[0]) @ data.T_world_cam[3], atol=1e-8
    )
    # NED: the camera's forward axis (NED body x) points along the world's horizontal plane
    # mostly, and world +z is down: a level camera has its body z (down) close to world +z.
    body_down_world = P[:, :3, 2]
    assert np.all(body_down_world[:, 2] > 0.5)
    # IMU side file: noise-free specific force = R_ned^T (a - g_ned), g_ned = (0, 0, +9.81).
    imu = read_imu_text(traj / "imu.txt")
    header = (traj / "imu.txt").read_text().splitlines()[:6]
    assert any("NED" in line for line in header) and header[-1].startswith("# timestamp(s) wx")
    idx = [int(round(t * 200)) for t in data.timestamps]
    up_body = -np.einsum("nji,j->ni", P[:, :3, :3], [0.0, 0.0, 9.81])
    f = imu[idx, 4:7]
    cos = np.sum(f * up_body, axis=1) / np.linalg.norm(f, axis=1) / 9.81
    assert np.all(cos > np.cos(np.deg2rad(10)))  # gravity dominates, on the right axis
    assert (root / "synthroom" / "Hard" / "P000" / "pose_left.txt").is_file()
    hard = np.loadtxt(root / "synthroom" / "Hard" / "P000" / "pose_left.txt")
    assert hard.shape == (N, 7) and not np.allclose(hard, rows)  # its own trajectory
    with pytest.raises(ValueError, match="difficulty"):
        write_tartanair(tmp_path / "t2", difficulties=("Medium",), n_frames=3, height=H, width=W)


def test_bag_round_trip_with_rosbags(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    n = 6
    bag, traj = write_bag(
        tmp_path / "table.bag", seed=2, n_frames=n, height=H, width=W, imu_noise=None
    )
    assert bag.is_file() and traj.is_file()
    K = ar_table_intrinsics(H, W)
    np.testing.assert_allclose(K[0, 0], 416.852 * W / 848)
    data = generate_sequence(
        derive_seed(2, "bag"), n, K, H, W, world_options(fps=30.0, imu_noise=None), t0=1680000000.0
    )
    images, depths, imu_t, gyro = [], [], [], []
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {
            "/d455/color/image_raw": "sensor_msgs/msg/Image",
            "/d455/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
            "/d455/imu": "sensor_msgs/msg/Imu",
        }
        for conn, t_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert abs(stamp - t_ns * 1e-9) < 1e-6
            if conn.topic == "/d455/color/image_raw":
                assert msg.encoding == "rgb8" and msg.step == 3 * W
                images.append(np.asarray(msg.data, np.uint8).reshape(msg.height, msg.width, 3))
            elif conn.topic == "/d455/aligned_depth_to_color/image_raw":
                assert msg.encoding == "16UC1" and msg.is_bigendian == 0
                depths.append(np.frombuffer(bytes(msg.data), "<u2").reshape(msg.height, msg.width))
            else:
                assert msg.orientation_covariance[0] == -1
                imu_t.append(stamp)
                gyro.append(
                    [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z]
                )
    assert len(images) == len(depths) == n
    np.testing.assert_array_equal(np.stack(images), data.images)
    np.testing.assert_allclose(np.stack(depths) / 1000.0, data.depths, atol=0.5e-3 + 1e-6)  # mm
    duration = data.timestamps[-1] - data.timestamps[0]
    assert len(imu_t) == int(np.floor(duration * 400 + 1e-9)) + 1
    assert np.median(np.diff(imu_t)) == pytest.approx(1 / 400.0, rel=1e-3)
    # Ground truth: IMU poses at 100 Hz; at the frame times they equal T_world_cam @ T_cam_imu.
    lines = traj.read_text().splitlines()
    assert lines[0] == "# timestamp(s) tx ty tz qx qy qz qw"
    gt = np.loadtxt(traj)
    assert gt.shape[1] == 8 and np.median(np.diff(gt[:, 0])) == pytest.approx(0.01, rel=1e-6)
    T_imu = pose_from_quat(gt[:, 1:4], gt[:, 4:8])
    T_expected = data.T_world_cam[0] @ AR_TABLE_T_CAM_IMU
    np.testing.assert_allclose(T_imu[0], T_expected, atol=1e-7)
    # Gyro integrated over the bag reproduces the rotation between the first and last frame.
    g = np.asarray(gyro)
    t = np.asarray(imu_t)
    R = np.eye(3)
    for k in range(len(t) - 1):
        R = R @ Rotation.from_rotvec(0.5 * (g[k] + g[k + 1]) * (t[k + 1] - t[k])).as_matrix()
    R_true = data.T_world_cam[0, :3, :3].T @ data.T_world_cam[-1, :3, :3]
    assert np.rad2deg(Rotation.from_matrix(R.T @ R_true).magnitude()) < 0.05
    with pytest.raises(FileExistsError, match="table.bag"):
        write_bag(bag, n_frames=3, height=H, width=W)


def test_cli_writes_refuses_and_overwrites(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = [
        "--format",
        "void",
        "--out",
        str(tmp_path / "v"),
        "--seed",
        "4",
        "--sequences",
        "1",
        "--test-sequences",
        "1",
        "--frames",
        "3",
        "--height",
        str(H),
        "--width",
        str(W),
        "--density",
        "10",
        "30",
        "--no-progress",
    ]
    assert synth_main(args) == 0
    assert len((tmp_path / "v" / "void_30" / "test_image.txt").read_text().split()) == 3
    assert synth_main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert synth_main([*args, "--overwrite"]) == 0
    bag_args = [
        "--format",
        "bag",
        "--out",
        str(tmp_path / "b"),
        "--frames",
        "3",
        "--height",
        str(H),
        "--width",
        str(W),
        "--no-progress",
    ]
    assert synth_main(bag_args) == 0
    assert (tmp_path / "b" / "table_synth.bag").is_file()
    ta_args = [
        "--format",
        "tartanair",
        "--out",
        str(tmp_path / "t"),
        "--frames",
        "3",
        "--height",
        str(H),
        "--width",
        str(W),
        "--difficulties",
        "Hard",
        "--no-progress",
    ]
    assert synth_main(ta_args) == 0
    assert (tmp_path / "t" / "synthroom" / "Hard" / "P000" / "imu.txt").is_file()


def test_demo_options_are_the_documented_defaults() -> None:
    opts = demo_dataset_options()
    assert opts == {
        "seed": 0,
        "n_train_sequences": 4,
        "n_test_sequences": 2,
        "n_frames": 24,
        "height": 240,
        "width": 320,
        "densities": (150,),
    }


def test_camera_imu_extrinsic_is_configurable(tmp_path: Path) -> None:
    T_ci = np.eye(4)
    T_ci[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T_ci[:3, 3] = [0.05, 0.0, -0.02]
    _, traj = write_bag(tmp_path / "x.bag", seed=5, n_frames=3, height=H, width=W, T_cam_imu=T_ci)
    data = generate_sequence(
        derive_seed(5, "bag"),
        3,
        ar_table_intrinsics(H, W),
        H,
        W,
        world_options(fps=30.0),
        t0=1680000000.0,
    )
    gt = np.loadtxt(traj)
    np.testing.assert_allclose(
        pose_from_quat(gt[0, 1:4], gt[0, 4:8]), data.T_world_cam[0] @ T_ci, atol=1e-7
    )
    root = write_void(
        tmp_path / "v",
        n_train_sequences=1,
        n_test_sequences=0,
        n_frames=3,
        height=H,
        width=W,
        T_cam_imu=T_ci,
    )
    header = (root / "void_150" / "data" / "synth_train_000" / "imu.txt").read_text()
    assert "T_cam_imu (row-major 4x4): " + " ".join(f"{v:.6g}" for v in T_ci.ravel()) in header
    with pytest.raises(ValueError, match="T_cam_imu"):
        write_bag(tmp_path / "y.bag", n_frames=3, height=H, width=W, T_cam_imu=np.ones((4, 4)))
