"""AR Table DataModule on ROS1 bags written by `vimd.synthetic.writers.bag.write_bag` (rosbags)."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace as Msg

import numpy as np
import pytest
import torch
from helpers.data import assert_warp_consistent, make_dm

from vimd.data.bags import bag_fingerprint, decode_image, header_stamp, imu_row, to_depth_m
from vimd.data.calibrations import AR_TABLE_T_CAM_IMU
from vimd.data.io import DatasetError, read_trajectory
from vimd.ops.geometry import invert_pose
from vimd.preparation.ar_table import ARTableDataModule
from vimd.synthetic.writers.bag import ar_table_intrinsics, write_bag
from vimd.workflow.prepare_cli import main as prepare_main

H, W = 48, 84


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ar_table")
    write_bag(root / "table1.bag", seed=0, n_frames=12, height=H, width=W)
    return root


def test_extracted_samples_match_ground_truth(bags: Path, tmp_path: Path) -> None:
    dm = make_dm(
        "ar_table", bags, cache_root=tmp_path / "cache", pose_source="gt", min_translation=0.05
    )
    dm.prepare_data()
    batch = next(iter(dm.test_dataloader()))
    K = torch.from_numpy(ar_table_intrinsics(H, W)).float()
    torch.testing.assert_close(batch["K"][0], K)
    assert_warp_consistent(batch)
    torch.testing.assert_close(batch["T_ref_tgt"], batch["T_ref_tgt_gt"])
    # Ground-truth camera poses are T_world_imu @ inv(T_cam_imu) of the trajectory file.
    ds = dm.datasets["test"]
    tgt, _ = ds.items[0]
    t_gt, T_imu = read_trajectory(bags / "table1_groundtruth.txt")
    k = int(np.argmin(np.abs(t_gt - float(tgt.timestamp))))
    assert abs(t_gt[k] - float(tgt.timestamp)) < 1e-3  # a GT sample at the frame time
    np.testing.assert_allclose(tgt.pose_gt, T_imu[k] @ invert_pose(AR_TABLE_T_CAM_IMU), atol=2e-3)
    # Depth is 16UC1 millimetres: metres with 1 mm resolution, valid in (0.2, 5).
    s = ds[0]
    d = s["gt_depth"][s["gt_valid"]]
    assert torch.allclose(d * 1000, torch.round(d * 1000), atol=1e-2)
    assert int(s["sparse_valid"].sum()) > 20


def test_extraction_cached_by_content_and_options(bags: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    dm = make_dm("ar_table", bags, cache_root=cache)
    dm.prepare_data()
    out = dm.cache_dir_for("table1")
    stamp = (out / "extract.json").stat().st_mtime_ns
    make_dm("ar_table", bags, cache_root=cache).prepare_data()
    assert (out / "extract.json").stat().st_mtime_ns == stamp  # never re-extracted
    assert make_dm("ar_table", bags, cache_root=cache, window_s=0.2).cache_dir_for("table1") != out
    # A different bag under the same name gets a new key.
    other = tmp_path / "other"
    other.mkdir()
    write_bag(other / "table1.bag", seed=1, n_frames=12, height=H, width=W)
    assert bag_fingerprint(other / "table1.bag") != bag_fingerprint(bags / "table1.bag")
    assert make_dm("ar_table", other, cache_root=cache).cache_dir_for("table1").name != out.name


def test_window_limits_frames(bags: Path, tmp_path: Path) -> None:
    dm = make_dm("ar_table", bags, cache_root=tmp_path / "cache", window_s=0.2, eval_targets="all")
    dm.prepare_data()
    dm.setup("test")
    times = sorted(float(f.timestamp) for f, _ in dm.datasets["test"].items)
    assert times[-1] - times[0] <= 0.2 + 1e-6 and len(times) == 7  # 30 Hz: frames 0..6
    late = make_dm(
        "ar_table",
        bags,
        cache_root=tmp_path / "cache",
        window_start_s=0.15,
        window_s=0.1,
        min_translation=0.001,
    )
    late.prepare_data()
    late.setup("test")
    late_times = sorted(float(f.timestamp) for f, _ in late.datasets["test"].items)
    assert len(late_times) == 3  # frames 5, 6, 7 at 1/30 s spacing lie in [0.15, 0.25] s
    assert late_times[0] - times[0] == pytest.approx(5 / 30, abs=1e-4)


def test_sparse_outlier_filter(bags: Path, tmp_path: Path) -> None:
    errs = {"outlier_fraction": 0.3, "outlier_range": [1.5, 2.0]}
    noisy = make_dm(
        "ar_table", bags, cache_root=tmp_path / "c", error_model=errs, sparse_outlier_m=None
    )
    noisy.prepare_data()
    filt = make_dm(
        "ar_table", bags, cache_root=tmp_path / "c", error_model=errs, sparse_outlier_m=0.08
    )
    noisy.setup("test")
    filt.setup("test")
    a, b = noisy.datasets["test"][0], filt.datasets["test"][0]

    def err(s: dict) -> torch.Tensor:
        m = s["sparse_valid"] & s["gt_valid"]
        return (s["sparse_depth"][m] - s["gt_depth"][m]).abs()

    assert err(a).max() > 0.3 and err(b).max() <= 0.08 + 1e-6
    assert 0 < int(b["sparse_valid"].sum()) < int(a["sparse_valid"].sum())


def test_missing_topic_names_bag_and_topics(bags: Path, tmp_path: Path) -> None:
    dm = make_dm(
        "ar_table", bags, cache_root=tmp_path / "cache", depth_topic="/cam/aligned_depth/image_raw"
    )
    with pytest.raises(DatasetError, match=r"table1.bag: no depth topic '/cam/aligned.*bag has"):
        dm.prepare_data()


def test_missing_trajectory_and_no_train_split(bags: Path, tmp_path: Path) -> None:
    root = tmp_path / "bags"
    root.mkdir()
    shutil.copy(bags / "table1.bag", root / "table1.bag")
    with pytest.raises(DatasetError, match="table1_groundtruth.txt: missing input"):
        make_dm("ar_table", root, cache_root=tmp_path / "cache").prepare_data()
    dm = make_dm("ar_table", bags, cache_root=tmp_path / "cache")
    dm.prepare_data()
    with pytest.raises(DatasetError, match="no 'train' sequences"):
        dm.setup("fit")


def test_prepare_cli_extracts(bags: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    assert (
        prepare_main(
            [
                "ar_table",
                "--root",
                str(bags),
                "--cache-root",
                str(cache),
                "--time-shift",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    assert len(list(cache.glob("table1-*/extract.json"))) == 1
    assert (
        prepare_main(
            [
                "ar_table",
                "--root",
                str(bags),
                "--cache-root",
                str(cache),
                "--imu-topic",
                "/nope",
                "--no-progress",
            ]
        )
        == 2
    )


def test_hydra_config(cfg_factory, bags: Path) -> None:  # noqa: ANN001
    from hydra.utils import instantiate

    cfg = cfg_factory(
        "eval",
        [
            "data=ar_table",
            f"data.root={bags}",
            "data.time_shift=0.0",
            "data.num_workers=0",
            "data.min_translation=0.02",
        ],
    )
    dm = instantiate(cfg.data)
    assert isinstance(dm, ARTableDataModule) and dm.options.sparse_outlier_m == 0.08
    assert str(dm.cache_root).startswith(cfg.paths.cache_dir)
    dm.prepare_data()
    dm.setup("test")
    s = dm.datasets["test"][0]
    assert s["image"].shape == (3, H, W) and torch.isfinite(s["sparse_depth"]).all()


def test_openvins_sources(bags: Path, tmp_path: Path) -> None:
    """Sparse depth and poses imported from an OpenVINS run instead of simulated."""
    import cv2

    ref = make_dm("ar_table", bags, cache_root=tmp_path / "c0", pose_source="gt")
    ref.prepare_data()
    times = np.load(ref.cache_dir_for("table1") / "frames.npz")["timestamps"]
    ov = tmp_path / "openvins" / "table1"
    (ov / "loop_depth").mkdir(parents=True)
    # The GT trajectory doubles as the VIO estimate (both are IMU poses).
    shutil.copy(bags / "table1_groundtruth.txt", ov / "traj_estimate.txt")
    for i, t in enumerate(times):
        mm = np.zeros((H, W), np.uint16)
        mm[10, 10 + i] = 1500 + i
        mm[20, 30] = 2500
        cv2.imwrite(str(ov / "loop_depth" / f"{t:.6f}.png"), mm)
    dm = make_dm(
        "ar_table",
        bags,
        cache_root=tmp_path / "c1",
        sparse_source="openvins",
        pose_source="openvins",
        openvins_dir=str(tmp_path / "openvins"),
        sparse_min_depth=0.2,
    )
    dm.prepare_data()
    dm.setup("test")
    s = dm.datasets["test"][0]
    tgt, _ = dm.datasets["test"].items[0]
    i = int(np.argmin(np.abs(times - float(tgt.timestamp))))
    v, u = np.nonzero(s["sparse_valid"][0].numpy())
    assert sorted(zip(v.tolist(), u.tolist(), strict=True)) == [(10, 10 + i), (20, 30)]
    assert s["sparse_depth"][0, 10, 10 + i].item() == pytest.approx((1500 + i) / 1000, abs=1 / 512)
    torch.testing.assert_close(s["T_ref_tgt"], s["T_ref_tgt_gt"], atol=1e-5, rtol=0)


def test_bag_message_decoding() -> None:
    """data.bags on hand-made messages: header stamp (or the record time when unset), a
    big-endian 16UC1 image with row padding, the IMU row, an unknown encoding."""
    stamped = Msg(header=Msg(stamp=Msg(sec=12, nanosec=500_000_000)))
    assert header_stamp(stamped, 99_000_000_000) == pytest.approx(12.5)
    unset = Msg(header=Msg(stamp=Msg(sec=0, nanosec=0)))
    assert header_stamp(unset, 3_250_000_000) == pytest.approx(3.25)
    depth_mm = np.array([[1000, 2500], [65535, 0]], dtype=">u2")
    rows = np.zeros((2, 6), np.uint8)  # step 6 bytes: 4 of pixels + 2 of padding per row
    rows[:, :4] = depth_mm.view(np.uint8).reshape(2, 4)
    msg = Msg(encoding="16UC1", is_bigendian=1, height=2, width=2, step=6, data=rows.ravel())
    arr, enc = decode_image(msg, "test")
    assert enc == "16uc1" and arr.dtype == np.uint16
    np.testing.assert_array_equal(arr, depth_mm.astype(np.uint16))
    np.testing.assert_allclose(to_depth_m(arr, enc), [[1.0, 2.5], [65.535, 0.0]], rtol=1e-6)
    imu = Msg(
        header=Msg(stamp=Msg(sec=1, nanosec=0)),
        angular_velocity=Msg(x=0.1, y=0.2, z=0.3),
        linear_acceleration=Msg(x=1.0, y=2.0, z=9.8),
    )
    assert imu_row(imu, 0) == pytest.approx([1.0, 0.1, 0.2, 0.3, 1.0, 2.0, 9.8])
    with pytest.raises(DatasetError, match="test: unsupported image encoding 'yuv422'"):
        decode_image(Msg(encoding="yuv422"), "test")
