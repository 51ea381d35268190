"""vimd.vio: tracking, preintegration, the VIO on synthetic sequences, outputs, bad inputs.

Known answers come from the synthetic world: rendered frames with ground-truth depth and poses,
and IMU streams simulated from the same spline trajectories.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import gtsam
import numpy as np
import pytest
from helpers.data import assert_warp_consistent
from scipy.spatial.transform import Rotation

from vimd.synthetic.imu import ImuNoise, fit_pose_splines, simulate_imu
from vimd.synthetic.scene import random_scene
from vimd.synthetic.trajectory import random_trajectory
from vimd.synthetic.world import generate_sequence
from vimd.synthetic.writers.bag import write_bag
from vimd.synthetic.writers.tartanair import write_tartanair
from vimd.synthetic.writers.void import void_intrinsics, write_void
from vimd.vio import (
    Calibration,
    CalibrationError,
    InitializationError,
    TrackingError,
    VioConfig,
    VioInputError,
    VisualInertialOdometry,
)
from vimd.vio.cli import main as vio_main
from vimd.vio.config import BackendConfig, FrontendConfig, InitConfig
from vimd.vio.frontend import FeatureTracker
from vimd.vio.imu import ImuStream, preintegration_params
from vimd.vio.initialization import static_initialization
from vimd.vio.io import open_bag, open_input, open_void_sequence
from vimd.vio.run import run_vio

H, W = 240, 320


@pytest.fixture(scope="module")
def void_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One synthetic VOID sequence, 240x320, 30 frames at 10 Hz (3 s, about 2 m of motion)."""
    root = tmp_path_factory.mktemp("vio") / "void_release"
    write_void(
        root, seed=1, n_train_sequences=1, n_test_sequences=1, n_frames=30, height=H, width=W
    )
    return root


def _seq(root: Path, split: str = "test") -> Path:
    return root / "void_150" / "data" / f"synth_{split}_000"


def test_tracking_on_a_rendered_pair_with_known_motion() -> None:
    K = void_intrinsics(H, W)
    data = generate_sequence(5, 2, K, H, W)
    T01 = np.linalg.inv(data.T_world_cam[1]) @ data.T_world_cam[0]  # camera 0 -> camera 1
    tracker = FeatureTracker(K, (H, W), FrontendConfig())
    f0 = tracker.track(data.images[0])
    f1 = tracker.track(data.images[1], R_cur_prev=T01[:3, :3])
    _, i0, i1 = np.intersect1d(f0.ids, f1.ids, return_indices=True)
    assert len(i0) > 0.6 * len(f0.ids) and len(i0) > 100
    # Where GT depth and GT motion put the corners of frame 0 in frame 1.
    uv0 = f0.points[i0]
    z = data.depths[0][np.round(uv0[:, 1]).astype(int), np.round(uv0[:, 0]).astype(int)]
    X0 = (np.c_[uv0, np.ones(len(uv0))] @ np.linalg.inv(K).T) * z[:, None]
    X1 = X0 @ T01[:3, :3].T + T01[:3, 3]
    pred = (X1 @ K.T)[:, :2] / X1[:, 2:3]
    err = np.linalg.norm(pred - f1.points[i1], axis=1)
    assert np.median(err) < 0.5, np.median(err)
    assert np.mean(err > 3.0) < 0.05  # depth edges: a rounded pixel may sample the background


def test_preintegration_matches_the_analytic_spline_motion() -> None:
    scene = random_scene(2)
    t, T = random_trajectory(scene, 20, 3)
    imu = simulate_imu(t, T, rate=200.0, noise=None)
    stream = ImuStream(imu.timestamps, imu.gyro, imu.accel, "spline")
    params = preintegration_params(VioConfig().imu_noise, BackendConfig(), 9.81)
    zero = gtsam.imuBias.ConstantBias()
    for a, b in ((0.13, 0.61), (0.7, 1.55)):  # ends between IMU samples
        ia, ib = (np.argmin(np.abs(imu.timestamps - x)) for x in (a, b))
        ta, tb = imu.timestamps[ia] + 0.002, imu.timestamps[ib] + 0.002
        # The spline's own state at ta and tb (true pose and velocity, analytic derivatives).
        pos, rot = fit_pose_splines(t, T)
        Ta = np.eye(4)
        Ta[:3, :3], Ta[:3, 3] = rot(ta).as_matrix(), pos(ta)
        pim = stream.preintegrate(ta, tb, params, zero)
        pred = pim.predict(gtsam.NavState(gtsam.Pose3(Ta), pos(ta, 1)), zero)
        # Discretisation at 200 Hz: a few mm over up to 0.85 s and 0.9 m (measured 0.6-2 mm).
        assert np.linalg.norm(pred.pose().translation() - pos(tb)) < 4e-3
        assert np.linalg.norm(pred.velocity() - pos(tb, 1)) < 8e-3
        dR = pred.pose().rotation().matrix().T @ rot(tb).as_matrix()
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec())) < 0.01


def test_static_initialization_finds_gravity_and_gyro_bias() -> None:
    t = np.arange(0, 2.0, 0.1)
    R = Rotation.from_euler("xyz", [20, -10, 30], degrees=True).as_matrix()
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R
    noise = ImuNoise(initial_gyro_bias=(0.01, -0.02, 0.005))
    imu = simulate_imu(t, T, noise=noise, seed=1)
    init = static_initialization(
        ImuStream(imu.timestamps, imu.gyro, imu.accel), 0.0, InitConfig(static_window=0.5)
    )
    assert init is not None
    up = init.R_world_imu @ (R.T @ [0, 0, 1.0])  # the true up axis, through the estimate
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.2
    np.testing.assert_allclose(init.gyro_bias, [0.01, -0.02, 0.005], atol=2e-3)
    moving = simulate_imu(*random_trajectory(random_scene(1), 10, 1), noise=None)
    s = ImuStream(moving.timestamps, moving.gyro, moving.accel)
    assert static_initialization(s, moving.timestamps[0], InitConfig()) is None


def test_vio_recovers_the_trajectory_and_landmark_depths(void_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert vio_main([str(_seq(void_seq)), "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "vio_summary.json").read_text())
    assert summary["frames"] == 30 and summary["init"] == "moving"
    tr, sd = summary["trajectory"], summary["sparse_depth"]
    # Measured: ATE 0.66 % of the 1.6 m path, scale off by 2 % (3 s of slow motion leave the
    # scale weakly observable), depth median 2.7 %, 1.1 % outliers.
    assert tr["ate_percent_se3"] < 1.5, tr
    assert abs(tr["sim3_scale"] - 1) < 0.05
    assert sd["depth_median_rel"] < 0.04 and sd["depth_outliers_25"] < 0.05, sd
    assert summary["points_per_frame_mean"] > 100
    # The VOID layout: 4x4 poses, uint16 depth x 256 with a matching validity map, K.
    name = sorted((_seq(void_seq) / "image").glob("*.png"))[5].stem
    T = np.loadtxt(out / "absolute_pose" / f"{name}.txt")
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    depth = cv2.imread(str(out / "sparse_depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    valid = cv2.imread(str(out / "validity_map" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (H, W)
    assert set(np.unique(valid)) <= {0, 256} and np.array_equal(valid > 0, depth > 0)
    lm = np.loadtxt(out / "landmarks" / f"{name}.txt", ndmin=2)
    assert lm.shape[1] == 5 and len(lm) == int((depth > 0).sum())
    assert np.all(lm[:, 4] > 0) and np.all(lm[:, 4] < 0.1 * lm[:, 3])  # depth std, metres
    np.testing.assert_allclose(np.loadtxt(out / "K.txt"), void_intrinsics(H, W))


def test_data_vio_gtsam_samples_warp_onto_the_target(void_seq: Path, tmp_path: Path) -> None:
    from vimd.preparation.void import VoidDataModule

    dm = VoidDataModule(
        root=str(void_seq),
        density=150,
        vio="gtsam",
        vio_root=str(tmp_path / "vio"),
        batch_size=4,
        min_translation=0.05,
        val_split="none",
    )
    dm.prepare_data()
    batch = next(iter(dm.test_dataloader()))
    assert_warp_consistent(batch, "T_ref_tgt")  # the VIO's relative poses
    # Sparse points come from the VIO output, not from the tree's simulated points.
    frames = dm.index_split("test")["synth_test_000"]
    assert "/vio/" in frames[0].sparse_path and Path(frames[0].sparse_path).is_file()
    sv = batch["sparse_depth"][batch["sparse_valid"]]
    assert sv.numel() > 100
    assert torch_rel_err(batch) < 0.05


def torch_rel_err(batch: dict) -> float:
    """Median relative error of the batch's sparse points against its GT depth."""
    m = batch["sparse_valid"] & batch["gt_valid"]
    rel = (batch["sparse_depth"][m] - batch["gt_depth"][m]).abs() / batch["gt_depth"][m]
    return float(rel.median())


def test_tartanair_trajectory_through_the_cli(tmp_path: Path) -> None:
    root = write_tartanair(tmp_path / "ta", seed=2, n_frames=30, height=H, width=W)
    traj = root / "synthroom" / "Easy" / "P000"
    assert (traj / "calibration.json").is_file()
    out = tmp_path / "out"
    assert vio_main([str(traj), "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "vio_summary.json").read_text())
    assert summary["trajectory"]["ate_percent_se3"] < 2.0, summary["trajectory"]
    assert summary["sparse_depth"]["depth_median_rel"] < 0.05


# ---------------------------------------------------------------------------------------------
# Bad inputs: each a clear error naming the input.
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def seq_copy(void_seq: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(_seq(void_seq, "train"), dst)
    return dst


def _imu_rows(seq: Path) -> tuple[list[str], np.ndarray]:
    lines = (seq / "imu.txt").read_text().splitlines()
    header = [x for x in lines if x.startswith("#")]
    return header, np.loadtxt(seq / "imu.txt", comments="#")


def _write_imu(seq: Path, header: list[str], rows: np.ndarray) -> None:
    body = "\n".join(" ".join(f"{v:.9f}" for v in r) for r in rows)
    (seq / "imu.txt").write_text("\n".join(header) + "\n" + body + "\n")


def test_imu_out_of_order_is_refused(seq_copy: Path) -> None:
    header, rows = _imu_rows(seq_copy)
    rows[[100, 101]] = rows[[101, 100]]
    _write_imu(seq_copy, header, rows)
    with pytest.raises(VioInputError, match=r"imu.txt: IMU timestamps out of order at sample"):
        open_void_sequence(seq_copy)


def test_imu_gap_is_refused(seq_copy: Path) -> None:
    header, rows = _imu_rows(seq_copy)
    _write_imu(seq_copy, header, np.delete(rows, np.s_[200:260], axis=0))
    with pytest.raises(VioInputError, match=r"imu.txt: IMU gap of 0\.30"):
        open_void_sequence(seq_copy)
    assert vio_main([str(seq_copy), "--out", str(seq_copy / "o"), "--no-progress"]) == 2


def test_missing_imu_and_calibration(seq_copy: Path) -> None:
    (seq_copy / "calibration.json").unlink()
    header, rows = _imu_rows(seq_copy)
    _write_imu(seq_copy, [h for h in header if "T_cam_imu" not in h], rows)
    with pytest.raises(CalibrationError, match="no calibration for the VIO"):
        open_void_sequence(seq_copy)
    (seq_copy / "imu.txt").unlink()
    with pytest.raises((VioInputError, CalibrationError), match=str(seq_copy)):
        open_void_sequence(seq_copy)


def test_calibration_inconsistent_with_the_images(seq_copy: Path) -> None:
    cal = json.loads((seq_copy / "calibration.json").read_text())
    cal["image_hw"] = [120, 640]  # another camera altogether
    (seq_copy / "calibration.json").write_text(json.dumps(cal))
    with pytest.raises(CalibrationError, match="another aspect ratio"):
        open_void_sequence(seq_copy)
    cal["image_hw"] = [H, W]
    cal["T_cam_imu"][0][3] = 5.0  # 5 m camera-IMU offset: not metres of one device
    (seq_copy / "calibration.json").write_text(json.dumps(cal))
    with pytest.raises(CalibrationError, match="implausible"):
        open_void_sequence(seq_copy)


def test_blank_wall_is_a_tracking_error() -> None:
    imu = simulate_imu(np.arange(5) * 0.1, np.tile(np.eye(4), (5, 1, 1)), noise=None)
    cal = Calibration(void_intrinsics(H, W), (H, W), np.eye(4), source="wall")
    vio = VisualInertialOdometry(cal, ImuStream(imu.timestamps, imu.gyro, imu.accel), None, "wall")
    with pytest.raises(TrackingError, match=r"wall: frame 0 has only 0 trackable corners"):
        vio.process(0.0, np.full((H, W, 3), 128, np.uint8))


def test_failed_initialization_names_the_input(void_seq: Path) -> None:
    inp = open_void_sequence(_seq(void_seq))
    vio = VisualInertialOdometry(inp.calibration, inp.imu, VioConfig(), inp.name)
    for i in range(3):  # too short to initialise
        vio.process(inp.times[i], inp.load(i))
    with pytest.raises(InitializationError, match=r"synth_test_000: the sequence ended"):
        vio.finish()
    # A static start requested on a moving camera.
    cfg = VioConfig(init=InitConfig(mode="static"))
    vio = VisualInertialOdometry(inp.calibration, inp.imu, cfg, inp.name)
    with pytest.raises(InitializationError, match="not at rest"):
        vio.process(inp.times[0], inp.load(0))


def test_frames_outside_the_imu_stream(void_seq: Path) -> None:
    inp = open_void_sequence(_seq(void_seq))
    vio = VisualInertialOdometry(inp.calibration, inp.imu, VioConfig(), inp.name)
    with pytest.raises(VioInputError, match="outside the IMU stream"):
        vio.process(inp.times[0] - 5.0, inp.load(0))


def test_bag_without_imu_or_image_topic(tmp_path: Path) -> None:
    bag, _ = write_bag(tmp_path / "seq.bag", n_frames=4, height=48, width=64)
    with pytest.raises(VioInputError, match=r"seq.bag: no IMU topic '/imu0'"):
        open_bag(bag, imu_topic="/imu0")
    with pytest.raises(VioInputError, match=r"no image topic '/cam0'.*\/d455\/imu"):
        open_bag(bag, color_topic="/cam0")
    inp = open_input(bag)  # the default topics are there
    assert inp.kind == "bag" and len(inp.times) == 4 and inp.gt_T_world_cam is not None


def test_run_vio_on_a_bag(tmp_path: Path) -> None:
    bag, _ = write_bag(tmp_path / "seq.bag", n_frames=45, height=H, width=W, fps=15.0)
    result, summary = run_vio(open_input(bag))
    assert summary["frames"] == 45 and summary["trajectory"]["ate_percent_se3"] < 2.0


def test_prepare_tartanair_with_gtsam(tmp_path: Path) -> None:
    """`vimd-prepare tartanair --vio gtsam` -> data.vio=gtsam samples that warp consistently."""
    from vimd.data.io import DatasetError
    from vimd.preparation.tartanair import TartanAirDataModule
    from vimd.workflow.prepare_cli import main as prepare_main

    root = write_tartanair(tmp_path / "ta", seed=2, n_frames=30, height=H, width=W)
    out = tmp_path / "prep"
    args = ["tartanair", "--root", str(root), "--output", str(out), "--no-progress"]
    assert prepare_main([*args, "--vio", "gtsam"]) == 0
    prep = out / "synthroom" / "Easy" / "P000"
    assert (prep / "vio" / "vio_summary.json").is_file() and (prep / "pose_vio.txt").is_file()
    kw = {
        "root": str(root),
        "prepared_root": str(out),
        "train_trajectories": ["synthroom/Easy/P000"],
        "test_trajectories": ["synthroom/Easy/P000"],
        "batch_size": 4,
        "min_translation": 0.05,
        "max_translation": None,
        "max_rotation_deg": None,
        "val_split": "none",
    }
    with pytest.raises(DatasetError, match="prepared with vio=gtsam but data.vio=simulated"):
        TartanAirDataModule(**kw).prepare_data()
    dm = TartanAirDataModule(vio="gtsam", **kw)
    dm.prepare_data()
    batch = next(iter(dm.test_dataloader()))
    assert_warp_consistent(batch, "T_ref_tgt")
    assert torch_rel_err(batch) < 0.05


def test_one_missing_end_sample_is_held_not_refused() -> None:
    """Recorders (and our VOID writer) stop the IMU one sample before the last frame: that
    frame is integrated with the last sample held; a frame further out is still refused."""
    t = np.arange(0.0, 1.0, 0.005)  # 200 Hz, last sample at 0.995 s
    gyro = np.tile([0.0, 0.0, 0.3], (t.size, 1))
    accel = np.tile([0.0, 0.0, 9.81], (t.size, 1))
    imu = ImuStream(t, gyro, accel, "imu.txt")
    R = imu.rotation(0.9, t[-1] + 0.005)  # the frame one period after the last sample
    angle = Rotation.from_matrix(R).magnitude()
    assert angle == pytest.approx(0.3 * 0.1, rel=1e-6)  # 0.9 s -> 1.0 s, rate held to the end
    with pytest.raises(VioInputError, match="IMU covers"):
        imu.rotation(0.9, t[-1] + 0.02)
