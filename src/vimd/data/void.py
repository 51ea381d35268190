"""VOID (Wong et al., RA-L 2020) as released (and the synthetic world in its layout), indexed.

Layout read as is (``root`` is the ``void_release`` folder)::

    void_release/void_{150,500,1500}/
        data/<sequence>/{image,sparse_depth,validity_map,ground_truth}/<timestamp>.png
                        absolute_pose/<timestamp>.txt  (camera-to-world, 3x4 or 4x4)
                        K.txt                          (3x3)
                        relative_depth/<timestamp>.npy (optional precomputed prior)
        {train,test}_{image,sparse_depth,validity_map,ground_truth,absolute_pose,intrinsics}.txt

List lines may be relative to ``void_release/`` (``void_150/data/...``) or to ``void_150/``
(``data/...``), or absolute. The image list is required; each other list is used when present
(all lists of a split must have the same length and matching timestamps), otherwise the
sibling path is derived by replacing the ``image`` folder component. Every file is checked at
index time, so a missing sibling fails at once with its path.

Sparse points and poses (``vio``): ``"dataset"`` reads the tree's own ``sparse_depth/``,
``validity_map/`` and ``absolute_pose/`` (XIVO in the release, the simulated VIO error model
in the synthetic world); ``"gtsam"`` runs :mod:`vimd.vio` once per sequence in
:meth:`vimd.preparation.void.VoidDataModule.prepare_data` (it needs the sequence's
``imu.txt`` and calibration, which the release lacks) into
``<vio_root>/<options hash>/void_<density>/<sequence>/`` and reads the sparse depth, validity
and poses from there.

Splits: ``train`` and ``test`` are the release lists; validation is carved from ``train``
(``val_split="sequence"`` by default: ``ceil(val_fraction * n)`` whole sequences, seeded), or
``val_split="test"`` validates on the test list.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vimd.data.frame import Frame
from vimd.data.io import DatasetError, frame_order_key, read_intrinsics, read_pose

log = logging.getLogger(__name__)

VOID_DENSITIES = (150, 500, 1500)
SIBLINGS = {
    "sparse_depth": "sparse_depth",
    "validity_map": "validity_map",
    "ground_truth": "ground_truth",
    "absolute_pose": "absolute_pose",
}


def resolve_density_dir(root: str | Path, density: int) -> tuple[Path, Path]:
    """``(release_root, density_dir)`` for ``root`` = ``void_release`` (or ``void_<density>``)."""
    root = Path(root).expanduser()
    if (root / f"void_{density}").is_dir():
        return root, root / f"void_{density}"
    if root.name == f"void_{density}" and root.is_dir():
        return root.parent, root
    if not root.exists():
        raise DatasetError(f"{root}: VOID root does not exist (expected the void_release folder)")
    raise DatasetError(
        f"{root}: no void_{density}/ folder inside; point data.root at void_release "
        f"(found: {sorted(p.name for p in root.iterdir())[:10]})"
    )


def _read_list(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def _resolve_line(line: str, release_root: Path, density_dir: Path) -> Path:
    p = Path(line)
    if p.is_absolute():
        return p
    if p.parts and p.parts[0] == density_dir.name:
        return release_root / p
    return density_dir / p


def sibling_path(image_path: Path, folder: str, suffix: str | None = None) -> Path:
    """Replace the ``image`` folder component (the file's parent) with ``folder``.

    Only that component is replaced, never a substring elsewhere in the path (a sequence may
    well be called ``image_room``).
    """
    if image_path.parent.name != "image":
        raise DatasetError(f"{image_path}: expected the image inside an 'image/' folder")
    out = image_path.parent.parent / folder / image_path.name
    return out.with_suffix(suffix) if suffix else out


def index_void(
    root: str | Path,
    density: int,
    split: str,
    relative_depth_root: str | None = None,
) -> dict[str, list[Frame]]:
    """Index one VOID split into ``{sequence: [Frame, ...]}`` sorted by timestamp (numbers by
    value, other names in natural order: :func:`vimd.data.io.frame_order_key`).

    Raises:
        DatasetError: a missing list or file, lists of different lengths, misaligned
            timestamps, a malformed K or pose (each names the file).
    """
    release_root, density_dir = resolve_density_dir(root, density)
    image_list = density_dir / f"{split}_image.txt"
    if not image_list.is_file():
        raise DatasetError(f"{image_list}: list file missing for split {split!r}")
    images = [_resolve_line(x, release_root, density_dir) for x in _read_list(image_list)]
    if not images:
        raise DatasetError(f"{image_list}: list file is empty")
    columns: dict[str, list[Path]] = {}
    for key in (*SIBLINGS, "intrinsics"):
        list_path = density_dir / f"{split}_{key}.txt"
        if list_path.is_file():
            entries = [_resolve_line(x, release_root, density_dir) for x in _read_list(list_path)]
            if len(entries) != len(images):
                raise DatasetError(
                    f"{list_path}: {len(entries)} lines but {image_list} has {len(images)}; "
                    "the lists of a split must have the same length"
                )
            columns[key] = entries
    K_cache: dict[Path, np.ndarray] = {}
    sequences: dict[str, list[Frame]] = {}
    for n, image in enumerate(images):
        paths: dict[str, Path] = {}
        for key, folder in SIBLINGS.items():
            if key in columns:
                paths[key] = columns[key][n]
            else:
                suffix = ".txt" if key == "absolute_pose" else None
                paths[key] = sibling_path(image, folder, suffix)
            if key != "absolute_pose" and paths[key].stem != image.stem:
                raise DatasetError(
                    f"{density_dir / f'{split}_{key}.txt'} line {n + 1}: {paths[key].name} does "
                    f"not match image {image.name} (lists are misaligned)"
                )
        K_path = (
            columns["intrinsics"][n] if "intrinsics" in columns else image.parent.parent / "K.txt"
        )
        for p in (image, *paths.values(), K_path):
            if not p.is_file():
                raise DatasetError(f"{p}: missing file (listed for image {image})")
        if K_path not in K_cache:
            K_cache[K_path] = read_intrinsics(K_path)
        pose = read_pose(paths["absolute_pose"])
        # Extension (vimd.synthetic writers): ground-truth poses next to the VIO ones.
        gt_pose_path = (
            paths["absolute_pose"].parent.parent
            / "absolute_pose_gt"
            / (paths["absolute_pose"].name)
        )
        pose_gt = read_pose(gt_pose_path) if gt_pose_path.is_file() else None
        if relative_depth_root is not None:
            try:
                rel = image.relative_to(release_root)
            except ValueError:
                rel = Path(image.parent.parent.name) / image.parent.name / image.name
            rel_path = Path(relative_depth_root) / sibling_path(rel, "relative_depth", ".npy")
        else:
            rel_path = sibling_path(image, "relative_depth", ".npy")
        sequence = image.parent.parent.name
        sequences.setdefault(sequence, []).append(
            Frame(
                sequence=sequence,
                timestamp=image.stem,
                image_path=str(image),
                gt_path=str(paths["ground_truth"]),
                gt_kind="png256",
                sparse_path=str(paths["sparse_depth"]),
                sparse_kind="png256",
                validity_path=str(paths["validity_map"]),
                K=K_cache[K_path],
                pose=pose,
                # VOID's poses come from the VIO (XIVO); the release has no ground truth.
                pose_gt=pose_gt,
                rel_depth_path=str(rel_path),
            )
        )

    return {
        k: sorted(v, key=lambda f: (frame_order_key(f.timestamp), f.timestamp))
        for k, v in sequences.items()
    }
