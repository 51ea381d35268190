"""VOID / synthetic DataModules on VOID trees written by `vimd.synthetic.writers.void.write_void`.

Known answers come from the synthetic world: its intrinsics, its ground-truth depth and poses,
and photometric consistency (warping a reference with GT depth and the sample's relative pose
reproduces the target).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers.data import assert_warp_consistent, make_dm, photometric_error
from hydra.utils import get_class
from omegaconf import OmegaConf

from vimd.data.dataset import MultiViewDataset
from vimd.data.io import DatasetError
from vimd.data.references import select_references
from vimd.data.void import index_void
from vimd.ops.geometry import relative_pose, scale_intrinsics
from vimd.preparation.void import SyntheticDataModule, VoidDataModule
from vimd.synthetic.writers.void import void_intrinsics, write_void
from vimd.workflow.runs import target_allowed, upgrade_moved_targets

H, W = 48, 64


@pytest.fixture(scope="module")
def void_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("void") / "void_release"
    write_void(root, seed=3, n_train_sequences=2, n_test_sequences=1, n_frames=8, height=H, width=W)
    return root


@pytest.fixture
def void_copy(void_root: Path, tmp_path: Path) -> Path:
    """A private copy of the tree for tests that break files."""
    dst = tmp_path / "void_release"
    shutil.copytree(void_root, dst)
    return dst


def test_dataset_samples(void_root: Path) -> None:
    dm = make_dm("void", void_root)
    dm.setup("test")
    sample = dm.datasets["test"][0]
    assert sample["K"].shape == (3, 3)
    np.testing.assert_allclose(sample["K"].numpy(), void_intrinsics(H, W), rtol=1e-6)
    assert sample["image"].shape == (3, H, W) and sample["image"].dtype == torch.float32
    assert float(sample["image"].min()) >= 0.0 and float(sample["image"].max()) <= 1.0
    assert sample["ref_images"].shape == (2, 3, H, W)
    assert sample["T_ref_tgt"].shape == (2, 4, 4) and sample["T_ref_tgt_gt"].shape == (2, 4, 4)
    assert sample["sparse_valid"].dtype == torch.bool and sample["gt_valid"].dtype == torch.bool
    assert sample["rel_depth"].shape == (1, H, W)
    # GT depth equals the PNG / 256 inside the evaluation range and is 0 elsewhere.
    gt_png = (
        cv2.imread(
            sample["meta"]["image_path"].replace("/image/", "/ground_truth/"), cv2.IMREAD_UNCHANGED
        )
        / 256.0
    )
    inside = (gt_png > 0.2) & (gt_png < 5.0)
    np.testing.assert_array_equal(sample["gt_valid"][0].numpy(), inside)
    np.testing.assert_allclose(sample["gt_depth"][0].numpy()[inside], gt_png[inside], rtol=1e-6)
    assert torch.all(sample["sparse_depth"][~sample["sparse_valid"]] == 0)
    sv = sample["sparse_depth"][sample["sparse_valid"]]
    assert sv.numel() > 10 and float(sv.min()) > 0.2 and float(sv.max()) < 5.0
    # T_ref_tgt_gt is inv(T_world_ref) @ T_world_tgt of the ground-truth pose files.
    tgt, refs = dm.datasets["test"].items[0]
    for r, ref in enumerate(refs):
        np.testing.assert_allclose(
            sample["T_ref_tgt_gt"][r].numpy(), relative_pose(ref.pose_gt, tgt.pose_gt), atol=1e-5
        )


@pytest.mark.parametrize("hw", [None, (24, 32)])
def test_warp_reproduces_target(void_root: Path, hw: tuple[int, int] | None) -> None:
    kw = {} if hw is None else {"height": hw[0], "width": hw[1]}
    dm = make_dm("void", void_root, batch_size=4, **kw)
    batch = next(iter(dm.test_dataloader()))
    assert_warp_consistent(batch)
    if hw is not None:
        K = scale_intrinsics(torch.from_numpy(void_intrinsics(H, W)).float(), (H, W), hw)
        torch.testing.assert_close(batch["K"][0], K)
        assert batch["gt_depth"].shape[-2:] == hw
        # Nearest resizing never invents depths: every GT value exists at full resolution.
        full = next(iter(make_dm("void", void_root, batch_size=4).test_dataloader()))
        vals = set(np.round(full["gt_depth"][0].numpy().ravel() * 256).astype(int))
        small = np.round(batch["gt_depth"][0].numpy().ravel() * 256).astype(int)
        assert set(small) <= vals
        # Sparse points are moved as points: same depth values, no new ones.
        n_full = int(full["sparse_valid"][0].sum())
        n_small = int(batch["sparse_valid"][0].sum())
        assert 0.6 * n_full <= n_small <= n_full


def test_hflip_keeps_geometry(void_root: Path) -> None:
    aug = {"brightness": 0, "contrast": 0, "saturation": 0, "gamma": 0, "hflip_prob": 1.0}
    dm = make_dm("void", void_root, augmentation=aug, val_split="none")
    dm.setup("fit")
    plain = make_dm("void", void_root, augmentation={"enabled": False}, val_split="none")
    plain.setup("fit")
    a, b = dm.datasets["train"][0], plain.datasets["train"][0]
    torch.testing.assert_close(a["image"], b["image"].flip(-1))
    torch.testing.assert_close(a["gt_depth"], b["gt_depth"].flip(-1))
    assert float(a["K"][0, 2]) == pytest.approx(W - 1 - float(b["K"][0, 2]), abs=1e-4)
    batch = {k: v.unsqueeze(0) for k, v in a.items() if k != "meta"}
    assert_warp_consistent(batch)
    # Without the mirror conjugation the flipped views would not be consistent.
    unconjugated = dict(batch)
    unconjugated["T_ref_tgt_gt"] = b["T_ref_tgt_gt"].unsqueeze(0)
    assert photometric_error(batch)[0] < 0.8 * photometric_error(unconjugated)[0]
    # Rotations of the conjugated poses remain proper (det +1).
    assert torch.allclose(torch.linalg.det(a["T_ref_tgt"][:, :3, :3]), torch.ones(2), atol=1e-5)


def test_train_augmentation_perturbs_reference_poses(void_root: Path) -> None:
    aug = {"hflip_prob": 0.0, "pose_noise": True}
    dm = make_dm("void", void_root, augmentation=aug, val_split="none")
    dm.setup("fit")
    torch.manual_seed(0)
    s = dm.datasets["train"][0]
    tgt, refs = dm.datasets["train"].items[0]
    for r, ref in enumerate(refs):
        clean = relative_pose(ref.pose, tgt.pose)
        delta = np.linalg.inv(clean) @ s["T_ref_tgt"][r].double().numpy()
        # Default size when switched on: real VIO keyframe-to-keyframe error (1 cm / 0.3 deg).
        assert 1e-6 < np.linalg.norm(delta[:3, 3]) <= 0.01 + 1e-6
        angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
        assert angle <= 0.3 + 1e-4


def test_train_augmentation_keeps_reference_poses_by_default(void_root: Path) -> None:
    """Pose noise is off unless asked for: the training poses are the VIO poses as read."""
    dm = make_dm("void", void_root, augmentation={"hflip_prob": 0.0}, val_split="none")
    dm.setup("fit")
    torch.manual_seed(0)
    s = dm.datasets["train"][0]
    tgt, refs = dm.datasets["train"].items[0]
    for r, ref in enumerate(refs):
        clean = relative_pose(ref.pose, tgt.pose)
        np.testing.assert_allclose(s["T_ref_tgt"][r].double().numpy(), clean, atol=1e-5)


def test_reduction_and_pose_noise_are_seeded(void_root: Path) -> None:
    dm = make_dm("void", void_root)
    dm.setup("test")
    ds = dm.datasets["test"]
    n0 = int(ds[0]["sparse_valid"].sum())
    dm.set_reduction(50)
    a, b = ds[0], ds[0]
    assert int(a["sparse_valid"].sum()) == n0 - round(0.5 * n0)
    torch.testing.assert_close(a["sparse_valid"], b["sparse_valid"])
    assert torch.all(a["sparse_depth"][~a["sparse_valid"]] == 0)
    loader = dm.test_dataloader(reduction=80)
    batch = next(iter(loader))
    assert int(batch["sparse_valid"][0].sum()) == n0 - round(0.8 * n0)
    dm.set_reduction(0)
    clean = ds[0]["T_ref_tgt"]
    dm.set_pose_noise(0.1, 5.0)
    n1, n2 = ds[0]["T_ref_tgt"], ds[0]["T_ref_tgt"]
    torch.testing.assert_close(n1, n2)
    dt = (torch.linalg.inv(clean.double()) @ n1.double())[:, :3, 3].norm(dim=-1)
    assert torch.all(dt > 0) and torch.all(dt <= 0.1 + 1e-5)
    with pytest.raises(ValueError, match="reduction"):
        dm.set_reduction(120)


def test_list_prefixes_and_3x4_poses(void_copy: Path) -> None:
    ref = index_void(void_copy, 150, "test")
    d = void_copy / "void_150"
    for lst in d.glob("test_*.txt"):
        lines = [ln.removeprefix("void_150/") for ln in lst.read_text().splitlines()]
        lst.write_text("\n".join(lines) + "\n")
    for p in (d / "data").glob("*/absolute_pose/*.txt"):
        np.savetxt(p, np.loadtxt(p)[:3])
    out = index_void(void_copy, 150, "test")
    assert list(out) == list(ref)
    for a, b in zip(out["synth_test_000"], ref["synth_test_000"], strict=True):
        assert Path(a.image_path).name == Path(b.image_path).name
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)


def test_relative_depth_modes(void_copy: Path, tmp_path: Path) -> None:
    dm = make_dm("void", void_copy, load_relative_depth="false")
    dm.setup("test")
    assert "rel_depth" not in dm.datasets["test"][0]
    # A cache root mirroring the release's relative paths.
    cache = tmp_path / "priors"
    for p in void_copy.glob("void_150/data/*/relative_depth/*.npy"):
        dst = cache / p.relative_to(void_copy)
        dst.parent.mkdir(parents=True, exist_ok=True)
        np.save(dst, np.load(p) * 2.0)
    shutil.rmtree(void_copy / "void_150" / "data" / "synth_test_000" / "relative_depth")
    dm = make_dm("void", void_copy, load_relative_depth="auto")
    dm.setup("test")
    assert "rel_depth" not in dm.datasets["test"][0]
    dm = make_dm("void", void_copy, load_relative_depth="true")
    dm.setup("test")
    with pytest.raises(DatasetError, match=r"relative_depth/.*\.npy: relative depth file missing"):
        dm.datasets["test"][0]
    dm = make_dm("void", void_copy, load_relative_depth="true", relative_depth_root=str(cache))
    dm.setup("test")
    s = dm.datasets["test"][0]
    expected = np.load(
        cache
        / Path(s["meta"]["image_path"]).relative_to(void_copy).parent.parent
        / "relative_depth"
        / (Path(s["meta"]["image_path"]).stem + ".npy")
    )
    np.testing.assert_allclose(s["rel_depth"][0].numpy(), expected, rtol=1e-6)


def test_unaugmented_dataset_is_the_train_split_as_evaluation_reads_it(void_root: Path) -> None:
    """The int8 calibration frames (eval.calibration.split=train): every training frame, the
    held-out validation sequence too, read without augmentation or pose noise (equal on two
    reads, equal to the same frame in the validation set) and never the test frames."""
    aug = {"hflip_prob": 1.0, "pose_noise": True}
    dm = make_dm("void", void_root, augmentation=aug, pose_noise_translation=0.05)
    dm.setup("fit")
    calib = dm.unaugmented_dataset("train")
    train_val = {
        (f.sequence, f.timestamp) for name in ("train", "val") for f, _ in dm.datasets[name].items
    }
    frames = {(f.sequence, f.timestamp) for f, _ in calib.items}
    assert train_val <= frames
    dm.setup("test")
    assert not frames & {(f.sequence, f.timestamp) for f, _ in dm.datasets["test"].items}
    val_frame = dm.datasets["val"].items[0][0]
    key = (val_frame.sequence, val_frame.timestamp)
    i = next(j for j, (f, _) in enumerate(calib.items) if (f.sequence, f.timestamp) == key)
    a, b = calib[i], calib[i]
    torch.testing.assert_close(a["image"], b["image"])
    plain = make_dm("void", void_root, augmentation={"enabled": False})
    plain.setup("fit")
    for k in ("image", "T_ref_tgt", "sparse_depth"):
        torch.testing.assert_close(a[k], plain.datasets["val"][0][k])
    noisy = dm.datasets["val"][0]["T_ref_tgt"]  # the evaluation pose noise: not applied
    assert (noisy - a["T_ref_tgt"]).abs().max() > 1e-4
    assert dm.unaugmented_dataset("test") is dm.datasets["test"]
    with pytest.raises(ValueError, match="split 'val'"):
        dm.unaugmented_dataset("val")


def test_validation_split_is_deterministic(void_root: Path) -> None:
    a, b = make_dm("void", void_root), make_dm("void", void_root)
    a.setup("fit")
    b.setup("fit")
    seq = {f.sequence for f, _ in a.datasets["val"].items}
    assert seq == {f.sequence for f, _ in b.datasets["val"].items} and len(seq) == 1
    assert not seq & {f.sequence for f, _ in a.datasets["train"].items}
    c = make_dm("void", void_root, val_split="frames", val_fraction=0.4, train_targets="all")
    c.setup("fit")
    # The last 40 % of every train sequence (3 of 8 frames) is validation, after all its
    # training frames.
    val_seqs = {f.sequence for f, _ in c.datasets["val"].items}
    assert val_seqs and val_seqs <= {"synth_train_000", "synth_train_001"}
    for seq in val_seqs:
        last_train = max(
            float(f.timestamp) for f, _ in c.datasets["train"].items if f.sequence == seq
        )
        first_val = min(float(f.timestamp) for f, _ in c.datasets["val"].items if f.sequence == seq)
        assert last_train < first_val


def test_reference_selection_known_answer() -> None:
    # Moves 0.04 m per frame: with a 0.1 m threshold every third frame is a keyframe.
    pos = np.zeros((10, 3))
    pos[:, 0] = 0.04 * np.arange(10)
    pairs, skipped = select_references(pos, [-1, 1], 0.1, "keyframes")
    assert pairs == [(3, [0, 6]), (6, [3, 9])] and skipped == 2
    pairs, skipped = select_references(pos, [-1, 1], 0.1, "all")
    assert skipped == 0 and len(pairs) == 10
    assert dict(pairs)[5] == [2, 8] and dict(pairs)[0] == [3, 6]  # fallback at the start
    pairs, skipped = select_references(pos, [-1, 1], 0.1, "all", fallback=False)
    assert len(pairs) == 4 and skipped == 6


# -- bad input ---------------------------------------------------------------------------------


def first_file(root: Path, folder: str, ext: str = "png") -> Path:
    return sorted((root / "void_150" / "data" / "synth_test_000" / folder).glob(f"*.{ext}"))[0]


def test_missing_sibling_file(void_copy: Path) -> None:
    victim = first_file(void_copy, "validity_map")
    victim.unlink()
    with pytest.raises(DatasetError, match=rf"{victim.name}: missing file"):
        index_void(void_copy, 150, "test")


def test_list_length_mismatch(void_copy: Path) -> None:
    lst = void_copy / "void_150" / "test_ground_truth.txt"
    lst.write_text("\n".join(lst.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DatasetError, match="test_ground_truth.txt: 7 lines but .* has 8"):
        index_void(void_copy, 150, "test")


def test_misaligned_lists(void_copy: Path) -> None:
    lst = void_copy / "void_150" / "test_sparse_depth.txt"
    lines = lst.read_text().splitlines()
    lst.write_text("\n".join(lines[1:] + lines[:1]) + "\n")
    with pytest.raises(DatasetError, match="misaligned"):
        index_void(void_copy, 150, "test")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "eight_bit"])
def test_corrupt_depth_png(void_copy: Path, damage: str) -> None:
    dm = make_dm("void", void_copy)
    dm.setup("test")
    tgt, _ = dm.datasets["test"].items[0]
    victim = Path(tgt.gt_path)
    if damage == "truncate":
        data = victim.read_bytes()
        victim.write_bytes(data[: len(data) // 2])
        match = "truncated or corrupt PNG"
    elif damage == "garbage":
        victim.write_bytes(b"not a png at all")
        match = "not a PNG"
    else:
        cv2.imwrite(str(victim), np.full((H, W), 3, np.uint8))
        match = "wrong bit depth .* 8-bit"
    with pytest.raises(DatasetError, match=rf"{victim.name}: .*{match}"):
        dm.datasets["test"][0]


def test_skip_mode_counts_and_replaces(void_copy: Path) -> None:
    """Training samples are replaced; evaluation samples are dropped when the split is built
    (tests/test_faults.py), and one that breaks after that check raises."""
    dm = make_dm("void", void_copy, on_invalid="skip")
    dm.setup("fit")
    dm.setup("test")
    with pytest.raises(DatasetError):
        Path(dm.datasets["test"].items[0][0].image_path).write_bytes(b"broken")
        dm.datasets["test"][0]
    ds = dm.datasets["train"]
    tgt, _ = ds.items[0]
    Path(tgt.image_path).write_bytes(b"broken")
    s = ds[0]
    # The replacement is the next sample whose target and references avoid the broken image.
    uses = [tgt.image_path in (t.image_path, *(r.image_path for r in refs)) for t, refs in ds.items]
    first_ok = uses.index(False)
    assert s["meta"]["image_path"] == ds.items[first_ok][0].image_path
    assert ds.skipped["load"] == first_ok


@pytest.mark.parametrize("kind", ["not_rigid", "nan"])
def test_bad_pose(void_copy: Path, kind: str) -> None:
    victim = first_file(void_copy, "absolute_pose", "txt")
    T = np.loadtxt(victim)
    if kind == "not_rigid":
        T[:3, :3] *= 1.5
        match = "not a rigid transform"
    else:
        T[0, 3] = np.nan
        match = "NaN"
    np.savetxt(victim, T)
    with pytest.raises(DatasetError, match=rf"{victim.name}: pose .*{match}"):
        index_void(void_copy, 150, "test")


def test_bad_intrinsics_shape(void_copy: Path) -> None:
    victim = void_copy / "void_150" / "data" / "synth_test_000" / "K.txt"
    np.savetxt(victim, np.eye(4))
    with pytest.raises(DatasetError, match=r"K.txt: intrinsics K must be 3x3, got shape \(4, 4\)"):
        index_void(void_copy, 150, "test")


def test_image_depth_size_mismatch(void_copy: Path) -> None:
    dm = make_dm("void", void_copy)
    dm.setup("test")
    tgt, _ = dm.datasets["test"].items[0]
    cv2.imwrite(tgt.sparse_path, np.zeros((H // 2, W), np.uint16))
    with pytest.raises(DatasetError, match=r"depth size \(24, 64\) does not match image"):
        dm.datasets["test"][0]


def test_zero_valid_sparse_points(void_copy: Path) -> None:
    dm = make_dm("void", void_copy)
    dm.setup("test")
    tgt, _ = dm.datasets["test"].items[0]
    cv2.imwrite(tgt.validity_path, np.zeros((H, W), np.uint16))
    with pytest.raises(
        DatasetError, match=rf"{Path(tgt.sparse_path).name}: zero valid sparse points"
    ):
        dm.datasets["test"][0]


def test_sequence_too_short(void_root: Path) -> None:
    seqs = index_void(void_root, 150, "test")
    seqs = {k: v[:1] for k, v in seqs.items()}
    with pytest.raises(DatasetError, match="too short for references"):
        MultiViewDataset(seqs, dataset="void", min_translation=0.05)
    seqs2 = index_void(void_root, 150, "train")
    seqs2["synth_train_000"] = seqs2["synth_train_000"][:1]
    ds = MultiViewDataset(seqs2, dataset="void", min_translation=0.05, targets="keyframes")
    assert ds.skipped["too_short"] >= 1 and all(
        f.sequence == "synth_train_001" for f, _ in ds.items
    )


def test_missing_root_and_density(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        VoidDataModule(root=str(tmp_path / "nope")).prepare_data()
    with pytest.raises(ValueError, match="density"):
        VoidDataModule(root=str(tmp_path), density=42)


# -- synthetic DataModule and Hydra configs ------------------------------------------------------


def test_synthetic_datamodule_generates_once(tmp_path: Path) -> None:
    gen = {
        "seed": 1,
        "n_train_sequences": 2,
        "n_test_sequences": 1,
        "n_frames": 6,
        "height": H,
        "width": W,
        "densities": [20],
        "progress": False,
    }
    dm = SyntheticDataModule(
        root=str(tmp_path), generation=gen, density=20, min_translation=0.05, val_fraction=0.5
    )
    dm.prepare_data()
    marker = dm.tree_dir / ".vimd_complete.json"
    stamp = marker.stat().st_mtime_ns
    dm.prepare_data()
    assert marker.stat().st_mtime_ns == stamp  # idempotent: not regenerated
    dm.setup("fit")
    assert len(dm.datasets["train"]) > 0 and len(dm.datasets["val"]) > 0
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape[-2:] == (H, W) and torch.isfinite(batch["image"]).all()
    changed = SyntheticDataModule(root=str(tmp_path), generation=gen | {"seed": 2}, density=20)
    assert changed.tree_dir != dm.tree_dir
    same = SyntheticDataModule(root=str(tmp_path), generation=gen | {"progress": True}, density=20)
    assert same.tree_dir == dm.tree_dir


def test_hydra_configs_instantiate(cfg_factory, void_root: Path) -> None:  # noqa: ANN001
    from hydra.utils import instantiate

    cfg = cfg_factory(
        "train",
        [
            "data=void",
            f"data.root={void_root}",
            "data.min_translation=0.05",
            "data.num_workers=0",
            "data.persistent_workers=false",
        ],
    )
    assert cfg.optim.lr == pytest.approx(1e-4)
    dm = instantiate(cfg.data)
    assert isinstance(dm, VoidDataModule) and dm.augment_config.hflip_prob == 0.5
    dm.setup("test")
    assert len(dm.datasets["test"]) == 8
    cfg = cfg_factory("train", ["data=synthetic"])
    dm = instantiate(cfg.data)
    assert isinstance(dm, SyntheticDataModule)
    assert str(dm.cache_root).startswith(cfg.paths.cache_dir)


def test_crop_shifts_principal_point(void_root: Path) -> None:
    dm = make_dm("void", void_root, crop_height=40, crop_width=48, batch_size=4)
    batch = next(iter(dm.test_dataloader()))
    K = void_intrinsics(H, W)
    assert batch["image"].shape[-2:] == (40, 48)
    np.testing.assert_allclose(batch["K"][0, 0, 2].item(), K[0, 2] - 8, rtol=1e-5)
    np.testing.assert_allclose(batch["K"][0, 1, 2].item(), K[1, 2] - 4, rtol=1e-5)
    assert_warp_consistent(batch)
    # The uncropped K (principal point not shifted) misaligns the warp.
    wrong = dict(batch)
    wrong["K"] = torch.from_numpy(K).float().expand(4, 3, 3)
    assert photometric_error(batch)[0] < 0.8 * photometric_error(wrong)[0]


@pytest.mark.slow
def test_default_synthetic_config_generates_and_loads(cfg_factory) -> None:  # noqa: ANN001
    """The demo default (`data=synthetic`): 4 + 2 sequences x 24 frames at 240x320."""
    import time

    from hydra.utils import instantiate

    cfg = cfg_factory("train", ["data.generation.progress=false"])
    dm = instantiate(cfg.data)
    t0 = time.perf_counter()
    dm.prepare_data()
    assert time.perf_counter() - t0 < 90.0
    dm.setup("fit")
    assert len(dm.datasets["train"]) >= 40 and len(dm.datasets["val"]) >= 10
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (4, 3, 240, 320) and "rel_depth" in batch
    assert torch.isfinite(batch["rel_depth"]).all()


def test_workers_give_identical_eval_batches(void_root: Path) -> None:
    """Seeded reduction and pose noise do not depend on the worker process (pickling works)."""
    batches = []
    for workers in (0, 2):
        dm = make_dm("void", void_root, num_workers=workers, batch_size=4, reduction=50.0)
        dm.set_pose_noise(0.05, 2.0)
        batches.append(list(dm.test_dataloader()))
    for a, b in zip(*batches, strict=True):
        for key in ("image", "sparse_valid", "sparse_depth", "T_ref_tgt", "gt_depth"):
            torch.testing.assert_close(a[key], b[key])


def test_no_validation_split_is_skipped_not_an_error(void_root: Path) -> None:
    dm = make_dm("void", void_root, val_fraction=0.0)
    assert dm.val_dataloader() == []
    assert len(dm.train_dataloader().dataset) > 0


def test_reduction_independent_of_dataset_location(void_root: Path, void_copy: Path) -> None:
    a, b = make_dm("void", void_root, reduction=50.0), make_dm("void", void_copy, reduction=50.0)
    a.setup("test")
    b.setup("test")
    torch.testing.assert_close(
        a.datasets["test"][3]["sparse_valid"], b.datasets["test"][3]["sparse_valid"]
    )
    c = make_dm("void", void_root, reduction=50.0, reduction_seed=1)
    c.setup("test")
    assert not torch.equal(
        a.datasets["test"][3]["sparse_valid"], c.datasets["test"][3]["sparse_valid"]
    )


def test_frames_without_ground_truth_give_samples_without_it(void_root: Path) -> None:
    """``Frame.gt_path=None``: the sample has no gt_depth/gt_valid (not the sparse map in their
    place), everything else equals the sample with GT, and such samples collate; with a sparse
    outlier test there is nothing to test against, so every sparse point is kept."""
    from dataclasses import replace

    from vimd.data.sample import collate_samples

    sequences = index_void(void_root, 150, "test")
    no_gt = {k: [replace(f, gt_path=None) for f in v] for k, v in sequences.items()}
    kw: dict[str, object] = {"dataset": "void", "min_translation": 0.05, "targets": "all"}
    with_gt = MultiViewDataset(sequences, **kw)[0]
    without = MultiViewDataset(no_gt, **kw)[0]
    assert "gt_depth" not in without and "gt_valid" not in without
    assert set(with_gt) - set(without) == {"gt_depth", "gt_valid"}
    for key in without:
        if key != "meta":
            torch.testing.assert_close(without[key], with_gt[key])
    batch = collate_samples([without, without])
    assert "gt_depth" not in batch and batch["sparse_depth"].shape == (2, 1, H, W)
    with pytest.raises(ValueError, match="gt_depth/gt_valid"):
        collate_samples([with_gt, without])
    from vimd.data.views import ViewOptions

    strict = ViewOptions(sparse_outlier_m=1e-6)
    kept = MultiViewDataset(no_gt, options=strict, **kw)[0]
    torch.testing.assert_close(kept["sparse_valid"], without["sparse_valid"])


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("vimd.data.void.VoidDataModule", "vimd.preparation.void.VoidDataModule"),
        ("vimd.data.void.SyntheticDataModule", "vimd.preparation.void.SyntheticDataModule"),
        (
            "vimd.data.tartanair.TartanAirDataModule",
            "vimd.preparation.tartanair.TartanAirDataModule",
        ),
        ("vimd.data.ar_table.ARTableDataModule", "vimd.preparation.ar_table.ARTableDataModule"),
    ],
)
def test_stored_configs_name_the_moved_datamodules(old: str, new: str) -> None:
    """A run config written before the DataModules moved to vimd.preparation still loads."""
    stored = OmegaConf.create({"data": {"_target_": old, "batch_size": 2}})
    upgraded = upgrade_moved_targets(stored, "stored run")
    assert upgraded.data._target_ == new and upgraded.data.batch_size == 2
    assert target_allowed(new) and get_class(new).__module__ == new.rpartition(".")[0]
