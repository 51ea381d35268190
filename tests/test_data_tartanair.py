"""TartanAir preparation (`vimd-prepare tartanair` / `openvins`) and the TartanAir DataModule.

Fixtures are written by `vimd.synthetic.writers.tartanair.write_tartanair` in the TartanAir layout.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers.data import assert_warp_consistent, make_dm

from vimd.data.io import DatasetError, read_trajectory, write_trajectory
from vimd.data.tartanair import (
    CV_WORLD_TO_ZUP,
    find_trajectories,
    read_tartanair_poses,
    split_trajectories,
)
from vimd.ops.geometry import NED_TO_OPENCV, invert_pose, pose_from_quat
from vimd.preparation.tartanair import TartanAirDataModule
from vimd.synthetic.imu import simulate_imu
from vimd.synthetic.writers.common import read_imu_text
from vimd.synthetic.writers.tartanair import tartanair_intrinsics, write_tartanair
from vimd.workflow.prepare_cli import main as prepare_main

H, W = 48, 64
FPS = 10.0


@pytest.fixture(scope="module")
def tartan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tartan") / "root"
    write_tartanair(
        root,
        seed=5,
        envs=["synthroom"],
        difficulties=["Easy", "Hard"],
        n_trajectories=2,
        n_frames=12,
        height=H,
        width=W,
    )
    return root


@pytest.fixture(scope="module")
def prepared(tartan: Path) -> Path:
    out = tartan.parent / "prepared"
    assert (
        prepare_main(["tartanair", "--root", str(tartan), "--output", str(out), "--no-progress"])
        == 0
    )
    return out


def test_split_is_deterministic_and_stratified() -> None:
    ids = [f"env{e}/{d}/P{k:03d}" for e in range(3) for d in ("Easy", "Hard") for k in range(5)]
    train, test = split_trajectories(ids, 0.7, seed=1)
    assert (train, test) == split_trajectories(list(reversed(ids)), 0.7, seed=1)
    assert len(train) == 22 and len(test) == 8 and not set(train) & set(test)
    assert {i.split("/")[1] for i in test} == {"Easy", "Hard"}


def test_datamodule_samples_match_ground_truth(tartan: Path, prepared: Path) -> None:
    dm = make_dm("tartanair", tartan, prepared_root=prepared)
    dm.prepare_data()
    train_ids, test_ids = dm.splits()
    assert len(train_ids) == 2 and len(test_ids) == 2
    batch = next(iter(dm.test_dataloader()))
    K = torch.from_numpy(tartanair_intrinsics(H, W)).float()
    torch.testing.assert_close(batch["K"][0], K)
    assert_warp_consistent(batch)
    # GT depth is the .npy inside (0.1, 5) m; sparse points exist and sit inside the range.
    s = dm.datasets["test"][0]
    npy = np.load(
        Path(s["meta"]["image_path"]).parents[1]
        / "depth_left"
        / (Path(s["meta"]["image_path"]).stem + "_depth.npy")
    )
    inside = (npy > 0.1) & (npy < 5.0)
    np.testing.assert_array_equal(s["gt_valid"][0].numpy(), inside)
    assert int(s["sparse_valid"].sum()) > 20
    # T_ref_tgt_gt comes from pose_left.txt converted NED -> OpenCV.
    tgt, refs = dm.datasets["test"].items[0]
    traj = find_trajectories(tartan)[tgt.sequence]
    poses = read_tartanair_poses(traj / "pose_left.txt")
    i = int(round(float(tgt.timestamp) * FPS))
    j = int(round(float(refs[0].timestamp) * FPS))
    expect = invert_pose(poses[j]) @ poses[i]
    np.testing.assert_allclose(s["T_ref_tgt_gt"][0].numpy(), expect, atol=1e-5)
    # The VIO poses drift: close to, but not equal to the GT relative pose.
    d = np.linalg.norm(s["T_ref_tgt"][0, :3, 3].numpy() - expect[:3, 3])
    assert 0 < d < 0.05


def test_simulated_imu_matches_configuration(tartan: Path, tmp_path: Path) -> None:
    tid = "synthroom/Hard/P000"
    traj = find_trajectories(tartan)[tid]
    T_zup = CV_WORLD_TO_ZUP @ read_tartanair_poses(traj / "pose_left.txt")
    times = np.arange(len(T_zup)) / FPS
    truth = simulate_imu(times, T_zup, rate=200.0, noise=None)
    # The writer's own IMU (NED body axes) agrees with our frame conventions up to its noise.
    theirs = read_imu_text(traj / "imu.txt")
    M = NED_TO_OPENCV[:3, :3]
    np.testing.assert_allclose(theirs[:, 4:] @ M.T, truth.accel_true, atol=0.15)
    np.testing.assert_allclose(theirs[:, 1:4] @ M.T, truth.gyro_true, atol=0.02)

    def run(out: Path, *flags: str) -> np.ndarray:
        assert (
            prepare_main(
                [
                    "tartanair",
                    "--root",
                    str(tartan),
                    "--output",
                    str(out),
                    "--trajectories",
                    tid,
                    "--no-progress",
                    *flags,
                ]
            )
            == 0
        )
        data = np.loadtxt(out / tid / "imu.txt")
        np.testing.assert_allclose(data[:, 0], truth.timestamps, atol=1e-9)
        return data

    # White noise: default (paper) densities -> per-sample std sigma * sqrt(rate); the first
    # difference removes the (slow) bias and doubles the variance.
    data = run(tmp_path / "a")
    gyro_err, acc_err = data[:, 1:4] - truth.gyro_true, data[:, 4:] - truth.accel_true
    for err, density in ((acc_err, 2.0e-3), (gyro_err, 1.6968e-4)):
        std = np.diff(err, axis=0).std() / np.sqrt(2)
        assert std == pytest.approx(density * np.sqrt(200.0), rel=0.1)
    # Random walk alone (configured from the CLI): increments of std sigma_b * sqrt(dt).
    data = run(
        tmp_path / "b",
        "--accel-noise-density",
        "0",
        "--accel-random-walk",
        "0.5",
        "--gyro-noise-density",
        "0",
        "--gyro-random-walk",
        "0.05",
    )
    for err, rw in ((data[:, 4:] - truth.accel_true, 0.5), (data[:, 1:4] - truth.gyro_true, 0.05)):
        assert np.diff(err, axis=0).std() == pytest.approx(rw * np.sqrt(1 / 200.0), rel=0.1)


def test_sparse_depth_error_matches_error_model(tartan: Path, tmp_path: Path) -> None:
    out = tmp_path / "prep"
    assert (
        prepare_main(
            [
                "tartanair",
                "--root",
                str(tartan),
                "--output",
                str(out),
                "--no-progress",
                "--rel-noise",
                "0.05",
                "--jitter",
                "0",
                "--outlier-fraction",
                "0",
            ]
        )
        == 0
    )
    z = []
    for tid, traj in find_trajectories(tartan).items():
        for png in sorted((out / tid / "sparse_depth").glob("*.png")):
            sparse = cv2.imread(str(png), cv2.IMREAD_UNCHANGED) / 256.0
            gt = np.load(traj / "depth_left" / f"{png.stem}_depth.npy")
            m = sparse > 0
            sigma = 0.05 * (1.0 + gt[m] / 3.0)  # VioErrorModel: rel_noise * (1 + d / 3 m)
            z.append((sparse[m] / gt[m] - 1.0) / sigma)
    z = np.concatenate(z)
    assert z.size > 500
    assert abs(z.mean()) < 0.15 and z.std() == pytest.approx(1.0, rel=0.2)
    assert np.abs(z).max() < 5.0  # no outliers were configured


def test_openvins_trajectory_round_trip(tartan: Path, tmp_path: Path) -> None:
    tid = "synthroom/Easy/P001"
    traj = find_trajectories(tartan)[tid]
    T_cam = read_tartanair_poses(traj / "pose_left.txt")
    T_cam_imu = pose_from_quat(np.array([0.03, -0.01, 0.02]), np.array([0.0, 0.0, 0.0998, 0.995]))
    # OpenVINS writes IMU poses T_G_I = T_G_C @ T_C_I, here at twice the frame rate.
    t_fine = np.arange(2 * len(T_cam) - 1) / (2 * FPS)
    from vimd.data.openvins import interpolate_poses

    T_fine = interpolate_poses(np.arange(len(T_cam)) / FPS, T_cam, t_fine) @ T_cam_imu
    ov = tmp_path / "ov" / tid / "traj_estimate.txt"
    write_trajectory(ov, t_fine, T_fine)
    t_read, T_read = read_trajectory(ov)
    np.testing.assert_allclose(T_read, T_fine, atol=1e-8)
    trans = [str(v) for v in T_cam_imu[:3, 3]]
    q = ["0.0", "0.0", str(0.0998 / np.hypot(0.0998, 0.995)), str(0.995 / np.hypot(0.0998, 0.995))]
    out = tmp_path / "imported"
    assert (
        prepare_main(
            [
                "openvins",
                "--frames",
                str(traj / "image_left"),
                "--fps",
                str(FPS),
                "--trajectory",
                str(ov),
                "--output",
                str(out),
                "--cam-imu-translation",
                *trans,
                "--cam-imu-rotation",
                *q,
            ]
        )
        == 0
    )
    _, T_back = read_trajectory(out / "pose_vio.txt")
    np.testing.assert_allclose(T_back, T_cam, atol=1e-6)
    # The same through the TartanAir preparation: VIO poses = the imported ones, and the
    # loop_depth images (16UC1 mm, named by time i / fps) become the sparse depth.
    loop = ov.parent / "loop_depth"
    loop.mkdir()
    expected = {}
    for i in range(len(T_cam)):
        mm = np.zeros((H, W), np.uint16)
        mm[5 + i, 7 : 7 + i + 1] = 1000 + 10 * i
        cv2.imwrite(str(loop / f"{i / FPS:.6f}.png"), mm)
        expected[f"{i:06d}_left"] = mm
    prep = tmp_path / "prep"
    assert (
        prepare_main(
            [
                "tartanair",
                "--root",
                str(tartan),
                "--output",
                str(prep),
                "--trajectories",
                tid,
                "--openvins-dir",
                str(tmp_path / "ov"),
                "--cam-imu-translation",
                *trans,
                "--cam-imu-rotation",
                *q,
                "--no-progress",
            ]
        )
        == 0
    )
    _, T_vio = read_trajectory(prep / tid / "pose_vio.txt")
    np.testing.assert_allclose(T_vio, T_cam, atol=1e-6)
    for stem, mm in expected.items():
        got = cv2.imread(str(prep / tid / "sparse_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(got / 256.0, mm / 1000.0, atol=1 / 512)


def test_openvins_sparse_depth_import_void_layout(tmp_path: Path) -> None:
    frames = tmp_path / "seq" / "image"
    depth_dir = tmp_path / "loop_depth"
    frames.mkdir(parents=True)
    depth_dir.mkdir()
    rng = np.random.default_rng(0)
    expected = {}
    for k in range(3):
        ts = 1552097915.0 + 0.1 * k
        cv2.imwrite(str(frames / f"{ts:.4f}.png"), np.zeros((8, 10, 3), np.uint8))
        mm = np.zeros((8, 10), np.uint16)
        mm[rng.integers(0, 8, 5), rng.integers(0, 10, 5)] = rng.integers(300, 4000, 5)
        cv2.imwrite(str(depth_dir / f"{ts + 0.002:.6f}.png"), mm)  # 2 ms later: within 5 ms
        expected[f"{ts:.4f}"] = mm
    out = tmp_path / "seq"
    assert (
        prepare_main(
            [
                "openvins",
                "--frames",
                str(frames),
                "--depth-dir",
                str(depth_dir),
                "--output",
                str(out),
                "--layout",
                "void",
            ]
        )
        == 0
    )
    for stem, mm in expected.items():
        sparse = cv2.imread(str(out / "sparse_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        valid = cv2.imread(str(out / "validity_map" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(sparse / 256.0, mm / 1000.0, atol=1 / 512)
        np.testing.assert_array_equal(valid == 256, mm > 0)


def test_preparation_is_idempotent(tartan: Path, prepared: Path) -> None:
    marker = prepared / "synthroom/Easy/P000/prepare.json"
    stamp = marker.stat().st_mtime_ns
    assert (
        prepare_main(
            ["tartanair", "--root", str(tartan), "--output", str(prepared), "--no-progress"]
        )
        == 0
    )
    assert marker.stat().st_mtime_ns == stamp


def test_cache_depth_dispatch(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    seen: list[list[str]] = []
    fake = types.ModuleType("vimd.workflow.cache_depth")
    fake.main = lambda argv: seen.append(list(argv)) or 0  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "vimd.workflow.cache_depth", fake)
    assert prepare_main(["cache-depth", "--data", "void", "--x", "1"]) == 0
    assert seen == [["--data", "void", "--x", "1"]]


# -- bad input ---------------------------------------------------------------------------------


@pytest.fixture
def tartan_copy(tartan: Path, prepared: Path, tmp_path: Path) -> tuple[Path, Path]:
    root, prep = tmp_path / "root", tmp_path / "prepared"
    shutil.copytree(tartan, root)
    shutil.copytree(prepared, prep)
    return root, prep


def test_not_prepared_names_the_command(tartan: Path, tmp_path: Path) -> None:
    dm = make_dm("tartanair", tartan, prepared_root=tmp_path / "nothing")
    with pytest.raises(DatasetError, match="not prepared; run `vimd-prepare tartanair"):
        dm.prepare_data()
    assert (
        prepare_main(
            ["tartanair", "--root", str(tmp_path / "missing"), "--output", str(tmp_path / "o")]
        )
        == 2
    )


def test_pose_count_mismatch(tartan_copy: tuple[Path, Path]) -> None:
    root, prep = tartan_copy
    poses = root / "synthroom/Easy/P000/pose_left.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-1]) + "\n")
    dm = make_dm("tartanair", root, prepared_root=prep, train_trajectories=["synthroom/Easy/P000"])
    with pytest.raises(DatasetError, match=r"pose_left.txt: 11 poses but 12 images"):
        dm.setup("fit")


def test_non_rigid_tartanair_pose(tartan_copy: tuple[Path, Path]) -> None:
    root, prep = tartan_copy
    poses = root / "synthroom/Easy/P000/pose_left.txt"
    data = np.loadtxt(poses)
    data[3, 3:] *= 2.0
    np.savetxt(poses, data)
    with pytest.raises(DatasetError, match=r"pose_left.txt: row 3 is not a rigid pose"):
        read_tartanair_poses(poses)


def test_sky_masked_and_negative_depth_rejected(tartan_copy: tuple[Path, Path]) -> None:
    root, prep = tartan_copy
    dm = make_dm("tartanair", root, prepared_root=prep, test_trajectories=["synthroom/Easy/P001"])
    dm.setup("test")
    tgt, _ = dm.datasets["test"].items[0]
    depth = np.load(tgt.gt_path)
    depth[:4] = np.inf
    depth[4:6] = np.nan
    depth[6:8] = 1e4  # sky
    np.save(tgt.gt_path, depth)
    s = dm.datasets["test"][0]
    assert not s["gt_valid"][0, :8].any() and torch.isfinite(s["gt_depth"]).all()
    depth[10, 10] = -1.0
    np.save(tgt.gt_path, depth)
    with pytest.raises(DatasetError, match=rf"{Path(tgt.gt_path).name}: 1 negative depth values"):
        dm.datasets["test"][0]


def test_missing_depth_file(tartan_copy: tuple[Path, Path]) -> None:
    root, prep = tartan_copy
    victim = root / "synthroom/Hard/P001/depth_left/000004_left_depth.npy"
    victim.unlink()
    dm = make_dm("tartanair", root, prepared_root=prep, test_trajectories=["synthroom/Hard/P001"])
    with pytest.raises(DatasetError, match="000004_left_depth.npy: missing depth file"):
        dm.setup("test")


def test_hydra_config(cfg_factory, tartan: Path, prepared: Path) -> None:  # noqa: ANN001
    from hydra.utils import instantiate

    cfg = cfg_factory(
        "train",
        [
            "data=tartanair",
            f"data.root={tartan}",
            f"data.prepared_root={prepared}",
            "data.num_workers=0",
            "data.persistent_workers=false",
            "data.min_translation=0.05",
        ],
    )
    assert cfg.optim.lr == pytest.approx(1e-5)
    dm = instantiate(cfg.data)
    assert isinstance(dm, TartanAirDataModule) and dm.max_translation == 0.8
    dm.setup("test")
    assert len(dm.datasets["test"]) > 0


def test_auto_prepare(tartan: Path, tmp_path: Path) -> None:
    dm = make_dm(
        "tartanair",
        tartan,
        prepared_root=tmp_path / "auto",
        auto_prepare=True,
        prepare={"n_points": 40},
    )
    dm.prepare_data()
    for tid in find_trajectories(tartan):
        assert (tmp_path / "auto" / tid / "prepare.json").is_file()
    dm.setup("fit")
    s = dm.datasets["train"][0]
    assert 0 < int(s["sparse_valid"].sum()) <= 40
