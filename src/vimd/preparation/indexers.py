"""Indexers of the inputs of ``vimd-infer`` / :func:`vimd.predict`: a sequence path becomes
``{sequence: [Frame, ...]}`` for :class:`vimd.data.MultiViewDataset`.

* a **VOID-like sequence folder** (:func:`index_void_sequence`): ``image/*.png``,
  ``sparse_depth/*.png`` (m x 256), ``validity_map/*.png`` (optional), ``absolute_pose/*.txt``
  (camera-to-world), ``K.txt``, ``ground_truth/*.png`` (optional), ``relative_depth/*.npy``
  (optional cached prior);
* a **TartanAir trajectory** folder (:func:`index_tartanair_trajectory`) with its
  ``vimd-prepare tartanair`` output;
* a **ROS bag** (:func:`index_bag`), extracted by the AR Table reader.

:func:`detect_input` tells the three apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vimd.data.frame import Frame
from vimd.data.io import DatasetError, read_intrinsics, read_pose, sorted_frame_paths
from vimd.data.tartanair import index_tartanair
from vimd.preparation.ar_table import ARTableDataModule


def index_void_sequence(folder: str | Path, ground_truth: bool = True) -> dict[str, list[Frame]]:
    """Index one VOID-like sequence folder into ``{sequence: [Frame, ...]}`` (in frame order:
    numbers by value, :func:`vimd.data.io.frame_order_key`).

    A frame's ground truth is ``ground_truth/<name>.png`` where it exists, else none
    (``gt_path=None``); ``ground_truth=False`` indexes none at all (vimd-infer computes no
    metric and runs no outlier filter, so it would only read it for nothing).
    """
    root = Path(folder)
    images = sorted_frame_paths((root / "image").glob("*.png"))
    if not images:
        raise DatasetError(f"{root / 'image'}: no *.png images (is {root} a VOID sequence?)")
    k_path = root / "K.txt"
    if not k_path.is_file():
        raise DatasetError(f"{k_path}: missing intrinsics of the VOID-like sequence {root}")
    K = read_intrinsics(k_path)
    frames = []
    for img in images:
        sparse = root / "sparse_depth" / img.name
        pose = root / "absolute_pose" / f"{img.stem}.txt"
        for p in (sparse, pose):
            if not p.is_file():
                raise DatasetError(f"{p}: missing file for image {img}")
        validity = root / "validity_map" / img.name
        gt = root / "ground_truth" / img.name
        frames.append(
            Frame(
                sequence=root.name,
                timestamp=img.stem,
                image_path=str(img),
                gt_path=str(gt) if ground_truth and gt.is_file() else None,
                gt_kind="png256",
                sparse_path=str(sparse),
                sparse_kind="png256",
                validity_path=str(validity) if validity.is_file() else None,
                K=K,
                pose=read_pose(pose),
                rel_depth_path=str(root / "relative_depth" / f"{img.stem}.npy"),
            )
        )
    return {root.name: frames}


def index_tartanair_trajectory(
    folder: str | Path, prepared_root: str | Path | None
) -> dict[str, list[Frame]]:
    """Index one TartanAir trajectory ``<root>/<env>/<Easy|Hard>/<P000>`` with its prepared
    sparse depth and VIO poses under ``prepared_root``."""
    traj = Path(folder).resolve()
    if len(traj.parts) < 4:
        raise DatasetError(f"{traj}: expected <root>/<env>/<Easy|Hard>/<P...> for TartanAir")
    root = traj.parents[2]
    tid = "/".join(traj.parts[-3:])
    return index_tartanair(root, prepared_root, [tid])


def index_bag(path: str | Path, cache_root: str | Path, **options: Any) -> dict[str, list[Frame]]:
    """Index an AR Table-style ROS bag: extract it (cached) with
    :class:`vimd.preparation.ar_table.ARTableDataModule` and return its frames.

    The bag's ground-truth trajectory ``<stem>_groundtruth.txt`` must sit next to it (the
    extraction simulates sparse VIO depth and poses from it); ``options`` are further
    ``ARTableDataModule`` arguments (topics, intrinsics, ``window_s``...).
    """
    bag = Path(path).resolve()
    options.setdefault("window_s", None)  # inference: the whole bag, not the paper's minute
    dm = ARTableDataModule(
        root=str(bag.parent),
        cache_root=str(cache_root),
        sequences=[bag.stem],
        bag_pattern="{sequence}" + bag.suffix,
        **options,
    )
    dm.prepare_data()
    return dm.index_split("test")


def detect_input(path: str | Path) -> str:
    """``void`` | ``tartanair`` | ``bag`` for an input path, with a clear error otherwise."""
    p = Path(path)
    if p.is_file() and p.suffix == ".bag":
        return "bag"
    if (p / "image").is_dir() and (p / "K.txt").is_file():
        return "void"
    if (p / "image_left").is_dir() and (p / "pose_left.txt").is_file():
        return "tartanair"
    raise DatasetError(
        f"{p}: not a VOID-like sequence (image/ + K.txt), a TartanAir trajectory "
        "(image_left/ + pose_left.txt) or a .bag file"
    )
