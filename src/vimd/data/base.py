"""The multi-view dataset every vimd DataModule uses, and the shared LightningDataModule.

A dataset format (VOID, TartanAir, AR Table) only has to *index* itself into
:class:`Frame` records grouped by sequence; :class:`MultiViewDataset` does the rest the same way
for all of them: reference selection, loading and validation, cropping/resizing with consistent
intrinsics, sparse reduction, augmentations and test-time pose noise, and it returns samples in
the :mod:`vimd.data.sample` schema.

Reference selection (``references`` offsets, default ``[-1, 1]``):

* ``targets="keyframes"`` (training default, the VIMD research code): per sequence, a filtered
  index keeps a frame when the camera moved more than ``min_translation`` (0.10 m) since the
  last kept frame; each kept frame is a target with references at the given offsets of that
  filtered index. Targets whose references fall outside the sequence are skipped (counted in
  :attr:`MultiViewDataset.skipped` and logged).
* ``targets="all"`` (evaluation default, so the VI-Depth protocol sees every listed test
  frame): every frame is a target; the reference at offset ``-k`` is the ``k``-th frame of the
  same filtered chain grown backwards from the target (``+k`` forwards). Near a sequence end the
  missing direction falls back to further frames of the other direction
  (``reference_fallback``); a sequence with too few moving frames is skipped, counted, logged.
* ``max_translation`` / ``max_rotation_deg`` (TartanAir: 0.8 m / 12 deg) skip targets whose
  references are farther away than that (counted, logged).

Bad frames found while loading (corrupt PNG, size mismatch, no valid sparse point, ...) raise
:class:`vimd.data.io.DatasetError` naming the file with ``on_invalid="error"`` (default). With
``on_invalid="skip"`` a training sample is replaced by the next good one, counted in
``skipped["load"]`` (per worker process) and logged as a warning; validation and test sets are
checked once when built (:meth:`MultiViewDataset.drop_invalid`) and bad samples are *dropped*,
never duplicated, so ``n_images`` counts each evaluated frame once.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from vimd.data import transforms as tf
from vimd.data.io import (
    DatasetError,
    DepthKind,
    read_depth,
    read_relative_depth,
    read_rgb_u8,
    read_validity,
)
from vimd.data.sample import collate_samples
from vimd.geometry import relative_pose, rotation_angle_deg

log = logging.getLogger(__name__)

Targets = Literal["keyframes", "all"]
# A reduction level must leave GA at least this many sparse points per frame (two fit scale
# and shift exactly; fewer fall back to scale-only / identity fits).
MIN_REDUCED_POINTS = 3
RelativeDepthMode = Literal["auto", "true", "false"]


@dataclass
class Frame:
    """One indexed frame of a sequence: file paths, encodings, intrinsics and poses.

    ``pose`` is the camera-to-world pose used for ``T_ref_tgt`` (VIO, or ground truth where a
    dataset has no VIO); ``pose_gt`` the ground truth when known. ``rel_depth`` is the path a
    precomputed prior would have (it need not exist; see ``load_relative_depth``).
    """

    sequence: str
    timestamp: str
    image: str
    gt: str
    gt_kind: DepthKind
    sparse: str
    sparse_kind: DepthKind
    K: np.ndarray
    pose: np.ndarray
    validity: str | None = None
    pose_gt: np.ndarray | None = None
    rel_depth: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def keyframe_chain(positions: np.ndarray, min_translation: float) -> list[int]:
    """Indices kept by the filter "moved more than ``min_translation`` since the last kept one".

    Args:
        positions: ``(N, 3)`` camera centres in order.
    """
    kept = [0]
    for i in range(1, len(positions)):
        if np.linalg.norm(positions[i] - positions[kept[-1]]) > min_translation:
            kept.append(i)
    return kept


def _directional_chain(
    positions: np.ndarray, start: int, step: int, count: int, min_translation: float
) -> list[int]:
    """Up to ``count`` frames from ``start`` in direction ``step``, each moved > threshold."""
    out: list[int] = []
    anchor = start
    i = start + step
    while 0 <= i < len(positions) and len(out) < count:
        if np.linalg.norm(positions[i] - positions[anchor]) > min_translation:
            out.append(i)
            anchor = i
        i += step
    return out


def select_references(
    positions: np.ndarray,
    offsets: list[int],
    min_translation: float,
    targets: Targets,
    fallback: bool = True,
) -> tuple[list[tuple[int, list[int]]], int]:
    """Pair targets with references inside one sequence.

    Args:
        positions: ``(N, 3)`` camera centres of the sequence, in time order.
        offsets: non-zero reference offsets in the filtered index, e.g. ``[-1, 1]``.
        min_translation: the filter threshold in metres.
        targets: ``"keyframes"`` or ``"all"`` (see the module docstring).
        fallback: for ``"all"``, take missing references from the other direction.

    Returns:
        ``[(target, [ref per offset]), ...]`` and the number of targets skipped.
    """
    if any(o == 0 for o in offsets):
        raise ValueError(f"reference offsets must be non-zero, got {offsets}")
    n = len(positions)
    pairs: list[tuple[int, list[int]]] = []
    skipped = 0
    if targets == "keyframes":
        kept = keyframe_chain(positions, min_translation)
        for k, i in enumerate(kept):
            idx = [k + o for o in offsets]
            if all(0 <= j < len(kept) for j in idx):
                pairs.append((i, [kept[j] for j in idx]))
            else:
                skipped += 1
        return pairs, skipped
    if targets != "all":
        raise ValueError(f"targets must be 'keyframes' or 'all', got {targets!r}")
    need = max(abs(o) for o in offsets) + len(offsets)
    for i in range(n):
        chains = {
            -1: _directional_chain(positions, i, -1, need, min_translation),
            1: _directional_chain(positions, i, 1, need, min_translation),
        }
        used: set[tuple[int, int]] = set()
        refs: list[int] = []
        ok = True
        for o in offsets:
            d, k = (1 if o > 0 else -1), abs(o)
            if len(chains[d]) >= k and (d, k) not in used:
                used.add((d, k))
                refs.append(chains[d][k - 1])
                continue
            # Fallback: further frames in the same direction, then the other direction.
            candidates = [(d, j) for j in range(k + 1, len(chains[d]) + 1)]
            candidates += [(-d, j) for j in range(1, len(chains[-d]) + 1)]
            alternatives = [c for c in candidates if c not in used] if fallback else []
            if not alternatives:
                ok = False
                break
            used.add(alternatives[0])
            alt_d, alt_k = alternatives[0]
            refs.append(chains[alt_d][alt_k - 1])
        if ok:
            pairs.append((i, refs))
        else:
            skipped += 1
    return pairs, skipped


@dataclass
class ViewOptions:
    """Per-sample processing options shared by train/val/test datasets."""

    height: int | None = None
    width: int | None = None
    crop_height: int | None = None
    crop_width: int | None = None
    sparse_min_depth: float = 0.2
    sparse_max_depth: float = 5.0
    gt_min_depth: float = 0.2
    gt_max_depth: float = 5.0
    sparse_outlier_m: float | None = None
    load_relative_depth: RelativeDepthMode = "auto"
    on_invalid: Literal["error", "skip"] = "error"


class MultiViewDataset(Dataset):
    """Targets with references from indexed sequences, returning :class:`vimd.data.sample.Sample`.

    Args:
        sequences: ``{sequence: [Frame, ...]}`` in time order.
        dataset: name written to ``meta["dataset"]``.
        references: reference offsets in the filtered index.
        min_translation: keyframe filter threshold (m).
        targets: ``"keyframes"`` or ``"all"``.
        reference_fallback: see :func:`select_references`.
        max_translation: skip targets with a reference farther than this (m); ``None``: off.
        max_rotation_deg: ... or rotated more than this (deg); ``None``: off.
        options: :class:`ViewOptions`.
        augment: training augmentations, or ``None`` (evaluation).
        reduction: percent of valid sparse points dropped (seeded per sample).
        reduction_seed: base seed of the reduction.
        pose_noise: ``(translation_m, rotation_deg)`` test-time reference-pose noise.
        noise_seed: base seed of the pose noise (seeded per sample, reproducible).
    """

    def __init__(
        self,
        sequences: dict[str, list[Frame]],
        *,
        dataset: str,
        references: list[int] | tuple[int, ...] = (-1, 1),
        min_translation: float = 0.10,
        targets: Targets = "keyframes",
        reference_fallback: bool = True,
        max_translation: float | None = None,
        max_rotation_deg: float | None = None,
        options: ViewOptions | None = None,
        augment: tf.AugmentConfig | None = None,
        reduction: float = 0.0,
        reduction_seed: int = 0,
        pose_noise: tuple[float, float] = (0.0, 0.0),
        noise_seed: int = 0,
    ) -> None:
        self.dataset = dataset
        self.options = options or ViewOptions()
        self.augment = augment
        self.reduction = float(reduction)
        self.reduction_seed = int(reduction_seed)
        self.pose_noise = (float(pose_noise[0]), float(pose_noise[1]))
        self.noise_seed = int(noise_seed)
        self.skipped: Counter[str] = Counter()
        self.items: list[tuple[Frame, list[Frame]]] = []
        offsets = [int(o) for o in references]
        for name, frames in sequences.items():
            if not frames:
                continue
            positions = np.stack([f.pose[:3, 3] for f in frames])
            pairs, n_skip = select_references(
                positions, offsets, min_translation, targets, reference_fallback
            )
            if n_skip:
                self.skipped["too_short"] += n_skip
                log.info(
                    "%s/%s: %d of %d frames skipped as targets (not enough frames moving > "
                    "%.3f m for references %s)",
                    dataset,
                    name,
                    n_skip,
                    len(frames),
                    min_translation,
                    offsets,
                )
            for i, refs in pairs:
                tgt, ref_frames = frames[i], [frames[j] for j in refs]
                if not self._within_motion_limits(
                    tgt, ref_frames, max_translation, max_rotation_deg
                ):
                    self.skipped["too_far"] += 1
                    continue
                self.items.append((tgt, ref_frames))
        if self.skipped:
            log.warning(
                "%s: skipped targets %s; %d samples remain",
                dataset,
                dict(self.skipped),
                len(self.items),
            )
        # Every indexed sample; `items` may drop failing ones (drop_invalid, evaluation).
        self.all_items = list(self.items)
        self.evaluation = False
        if not self.items:
            raise DatasetError(
                f"{dataset}: no usable samples in {len(sequences)} sequence(s) "
                f"{sorted(sequences)[:5]}: every sequence is too short for references {offsets} "
                f"with min_translation {min_translation} m (skipped: {dict(self.skipped)})"
            )

    @staticmethod
    def _within_motion_limits(
        tgt: Frame, refs: list[Frame], max_t: float | None, max_r: float | None
    ) -> bool:
        for ref in refs:
            T = relative_pose(ref.pose, tgt.pose)
            if max_t is not None and np.linalg.norm(T[:3, 3]) > max_t:
                return False
            if max_r is not None and rotation_angle_deg(T) > max_r:
                return False
        return True

    def __len__(self) -> int:
        return len(self.items)

    def drop_invalid(self) -> int:
        """Load every sample once and remove those that fail (evaluation with
        ``on_invalid="skip"``): a metric over a duplicated neighbour would count one frame
        twice. Returns how many were dropped (also in ``skipped["load"]``, logged)."""
        self.evaluation = True  # from now on a failing sample raises instead of being replaced
        self.items = self.all_items
        keep: list[tuple[Frame, list[Frame]]] = []
        for i, item in enumerate(self.items):
            try:
                self._load(i)
            except DatasetError as err:
                self.skipped["load"] += 1
                log.warning("%s: dropping sample %s (%s)", self.dataset, item[0].image, err)
                continue
            keep.append(item)
        dropped = len(self.items) - len(keep)
        if not keep:
            raise DatasetError(f"{self.dataset}: every one of {dropped} samples failed to load")
        if dropped:
            log.warning(
                "%s: dropped %d of %d samples that failed to load; %d remain",
                self.dataset,
                dropped,
                len(self.items),
                len(keep),
            )
        self.items = keep
        return dropped

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Return sample ``index`` (see :mod:`vimd.data.sample` for keys and shapes)."""
        if self.options.on_invalid == "error" or self.evaluation:
            return self._load(index)
        for attempt in range(min(len(self), 16)):
            i = (index + attempt) % len(self)
            try:
                return self._load(i)
            except DatasetError as err:
                self.skipped["load"] += 1
                log.warning(
                    "skipping sample %d (%s); skipped so far: %d", i, err, self.skipped["load"]
                )
        raise DatasetError(f"{self.dataset}: 16 consecutive samples from {index} failed to load")

    # -- loading ---------------------------------------------------------------------------

    def _relative_depth_path(self, frame: Frame) -> str | None:
        mode = str(self.options.load_relative_depth).lower()
        if mode == "false" or frame.rel_depth is None:
            if mode == "true":
                raise DatasetError(
                    f"{frame.image}: load_relative_depth=true but no prior path is known"
                )
            return None
        exists = Path(frame.rel_depth).is_file()
        if mode == "true" and not exists:
            raise DatasetError(
                f"{frame.rel_depth}: relative depth file missing (load_relative_depth=true); "
                "precompute it with `vimd-prepare cache-depth` or set load_relative_depth=auto"
            )
        return frame.rel_depth if exists else None

    def _load(self, index: int) -> dict[str, Any]:
        opt = self.options
        tgt, refs = self.items[index]
        # Colour stays uint8 until the end: decoding, cropping and resizing are 4x cheaper.
        image = read_rgb_u8(tgt.image)
        hw = image.shape[:2]
        ref_images = []
        for ref in refs:
            img = read_rgb_u8(ref.image)
            if img.shape != image.shape:
                raise DatasetError(
                    f"{ref.image}: reference image size {img.shape[:2]} differs from target "
                    f"{tgt.image} {hw}"
                )
            ref_images.append(img)
        gt = read_depth(tgt.gt, tgt.gt_kind)
        sparse = read_depth(tgt.sparse, tgt.sparse_kind)
        for path, arr in ((tgt.gt, gt), (tgt.sparse, sparse)):
            if arr.shape != hw:
                raise DatasetError(
                    f"{path}: depth size {arr.shape} does not match image {tgt.image} size {hw}"
                )
        with np.errstate(invalid="ignore"):
            gt_valid = np.isfinite(gt) & (gt > opt.gt_min_depth) & (gt < opt.gt_max_depth)
            sparse_valid = (
                np.isfinite(sparse)
                & (sparse > opt.sparse_min_depth)
                & (sparse < opt.sparse_max_depth)
            )
        if tgt.validity is not None:
            validity = read_validity(tgt.validity)
            if validity.shape != hw:
                raise DatasetError(
                    f"{tgt.validity}: validity map size {validity.shape} does not match image {hw}"
                )
            sparse_valid &= validity
        if opt.sparse_outlier_m is not None:
            # Points that can be checked against GT and are off by more than the threshold are
            # dropped (the paper's AR Table protocol); points without GT are kept.
            err = np.abs(sparse - np.where(gt_valid, gt, sparse))
            sparse_valid &= err <= opt.sparse_outlier_m
        if not sparse_valid.any():
            raise DatasetError(
                f"{tgt.sparse}: zero valid sparse points in ({opt.sparse_min_depth}, "
                f"{opt.sparse_max_depth}) m"
            )
        gt = np.where(gt_valid, gt, 0.0).astype(np.float32)
        sparse = np.where(sparse_valid, sparse, 0.0).astype(np.float32)
        rel_path = self._relative_depth_path(tgt)
        rel = None
        if rel_path is not None:
            rel = read_relative_depth(rel_path)
            if rel.shape != hw:
                # A prior cached at another resolution is resampled to the image grid, but
                # only at the same aspect: another aspect means another image (or a crop) and
                # resizing it would misplace every pixel silently.
                if abs(rel.shape[1] / rel.shape[0] - hw[1] / hw[0]) > 0.01 * (hw[1] / hw[0]):
                    raise DatasetError(
                        f"{rel_path}: prior size {rel.shape[0]}x{rel.shape[1]} has another "
                        f"aspect than its image {tgt.image} ({hw[0]}x{hw[1]}); recompute it "
                        "with `vimd-prepare cache-depth --overwrite`"
                    )
                rel = tf.resize_dense_prior(rel, hw)
        K = np.array(tgt.K, dtype=np.float64)

        # Crop, then resize; K follows both.
        if opt.crop_height is not None or opt.crop_width is not None:
            ch = opt.crop_height or hw[0]
            cw = opt.crop_width or hw[1]
            try:
                top, left = tf.center_crop_box(hw, (ch, cw))
            except ValueError as err:
                raise DatasetError(f"{tgt.image}: {err}") from err
            sl = (slice(top, top + ch), slice(left, left + cw))
            image, gt, gt_valid = image[sl], gt[sl], gt_valid[sl]
            sparse, sparse_valid = sparse[sl], sparse_valid[sl]
            ref_images = [r[sl] for r in ref_images]
            rel = None if rel is None else rel[sl]
            K = tf.crop_intrinsics(K, top, left)
            hw = (ch, cw)
        if opt.height is not None or opt.width is not None:
            out_hw = (int(opt.height or hw[0]), int(opt.width or hw[1]))
            if out_hw != hw:
                image = tf.resize_image(image, out_hw)
                ref_images = [tf.resize_image(r, out_hw) for r in ref_images]
                gt = tf.resize_depth_nearest(gt, out_hw)
                gt_valid = tf.resize_depth_nearest(gt_valid, out_hw)
                sparse, sparse_valid = tf.resize_sparse(sparse, sparse_valid, out_hw)
                rel = None if rel is None else tf.resize_dense_prior(rel, out_hw)
                K = tf.resized_intrinsics(K, hw, out_hw)
                hw = out_hw

        if self.reduction > 0:
            # Seeded by sequence and timestamp, not the path: the same points are dropped
            # wherever the dataset is stored.
            seed = tf.stable_seed(self.reduction_seed, self.reduction, tgt.sequence, tgt.timestamp)
            n_before = int(sparse_valid.sum())
            reduced = tf.reduce_sparse(sparse_valid, self.reduction, seed)
            n_after = int(reduced.sum())
            if n_after < MIN_REDUCED_POINTS <= n_before:
                # A frame with few VIO points (tracking loss, a low density) would be left with
                # fewer points than GA needs: keep MIN_REDUCED_POINTS of them (seeded) and say
                # so, instead of fitting GA on nothing or failing the whole evaluation.
                idx = np.flatnonzero(sparse_valid)
                keep = np.random.default_rng(seed).choice(idx, MIN_REDUCED_POINTS, replace=False)
                reduced = np.zeros_like(sparse_valid)
                reduced.flat[keep] = True
                log.warning(
                    "%s: reduction %g %% would leave %d of %d sparse points; kept %d (GA needs "
                    "at least %d)",
                    tgt.sparse,
                    self.reduction,
                    n_after,
                    n_before,
                    MIN_REDUCED_POINTS,
                    MIN_REDUCED_POINTS,
                )
            sparse_valid = reduced
            sparse = np.where(sparse_valid, sparse, 0.0).astype(np.float32)

        T_rel = np.stack([relative_pose(r.pose, tgt.pose) for r in refs])
        have_gt_poses = tgt.pose_gt is not None and all(r.pose_gt is not None for r in refs)
        T_rel_gt = (
            np.stack([relative_pose(r.pose_gt, tgt.pose_gt) for r in refs])
            if have_gt_poses
            else None
        )
        views = np.stack([image, *ref_images])  # (1 + R, H, W, 3) uint8, target first

        if self.augment is not None:
            rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, ()).item()))
            views = tf.photometric(views, self.augment, rng)
            if rng.random() < self.augment.hflip_prob:
                views = views[:, :, ::-1]
                gt, gt_valid = gt[:, ::-1], gt_valid[:, ::-1]
                sparse, sparse_valid = sparse[:, ::-1], sparse_valid[:, ::-1]
                rel = None if rel is None else rel[:, ::-1]
                K = tf.hflip_intrinsics(K, hw[1])
                T_rel = tf.hflip_pose(T_rel)
                T_rel_gt = None if T_rel_gt is None else tf.hflip_pose(T_rel_gt)
            if self.augment.pose_noise:
                T_rel = tf.perturb_poses(
                    T_rel, self.augment.pose_translation, self.augment.pose_rotation_deg, rng
                )
        if self.pose_noise[0] > 0 or self.pose_noise[1] > 0:
            rng = np.random.default_rng(
                tf.stable_seed(self.noise_seed, *self.pose_noise, tgt.sequence, tgt.timestamp)
            )
            T_rel = tf.perturb_poses(T_rel, self.pose_noise[0], self.pose_noise[1], rng)

        def one(a: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(dtype).unsqueeze(0)

        # (1 + R, 3, H, W) float in [0, 1] in one numpy pass (several times faster here than
        # torch's uint8 -> float conversion).
        chw = np.multiply(views.transpose(0, 3, 1, 2), np.float32(1.0 / 255.0), dtype=np.float32)
        views_t = torch.from_numpy(chw)
        sample: dict[str, Any] = {
            "image": views_t[0],
            "sparse_depth": one(sparse),
            "sparse_valid": one(sparse_valid, torch.bool),
            "gt_depth": one(gt),
            "gt_valid": one(gt_valid, torch.bool),
            "K": torch.from_numpy(K.astype(np.float32)),
            "ref_images": views_t[1:],
            "T_ref_tgt": torch.from_numpy(T_rel.astype(np.float32)),
            "meta": {
                "dataset": self.dataset,
                "sequence": tgt.sequence,
                "timestamp": tgt.timestamp,
                "image_path": tgt.image,
            },
        }
        if rel is not None:
            sample["rel_depth"] = one(rel)
        if T_rel_gt is not None:
            sample["T_ref_tgt_gt"] = torch.from_numpy(T_rel_gt.astype(np.float32))
        return sample


def _int_option(name: str, value: Any, minimum: int, key: str = "data") -> int | None:
    """``value`` as an int >= ``minimum`` (``None`` stays ``None``), else a ValueError naming
    ``<key>.<name>``: ``data.height=0`` must not silently mean "native size"."""
    if value is None:
        return None
    try:
        if isinstance(value, bool) or float(value) != int(float(value)):
            raise ValueError
        number = int(float(value))
    except (TypeError, ValueError, OverflowError):
        raise ValueError(
            f"{key}.{name}={value!r} is not an integer; give a whole number >= {minimum}"
        ) from None
    if number < minimum:
        raise ValueError(
            f"{key}.{name}={number} must be >= {minimum}"
            + ("; use null for the native size" if name in ("height", "width") else "")
        )
    return number


def split_validation(
    sequences: dict[str, list[Frame]], mode: str, fraction: float, seed: int
) -> tuple[dict[str, list[Frame]], dict[str, list[Frame]]]:
    """Carve a deterministic validation subset from the training sequences.

    * ``"sequence"``: hold out ``ceil(fraction * n)`` whole sequences (at least one when
      ``fraction > 0`` and there are two or more), chosen by a seeded permutation of the sorted
      names; no frame of a validation sequence is seen in training.
    * ``"frames"``: the last ``fraction`` of every sequence's frames (a contiguous block, so the
      two splits only touch at one boundary).

    Returns:
        ``(train, val)``.
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {fraction}")
    if mode == "sequence":
        names = sorted(sequences)
        n_val = min(len(names) - 1, math.ceil(fraction * len(names))) if fraction > 0 else 0
        order = np.random.default_rng(seed).permutation(len(names))
        val_names = {names[i] for i in order[:n_val]}
        return (
            {k: v for k, v in sequences.items() if k not in val_names},
            {k: v for k, v in sequences.items() if k in val_names},
        )
    if mode == "frames":
        train, val = {}, {}
        for name, frames in sequences.items():
            n_val = int(round(fraction * len(frames)))
            train[name] = frames[: len(frames) - n_val]
            if n_val:
                val[name] = frames[len(frames) - n_val :]
        return train, val
    raise ValueError(f"val_split must be 'sequence', 'frames', 'test' or 'none', got {mode!r}")


class VimdDataModule(L.LightningDataModule):
    """Shared LightningDataModule: options, splits, dataloaders, eval-time switches.

    Subclasses implement :meth:`index_split` (``"train"`` / ``"test"`` -> sequences of frames)
    and may override :meth:`prepare_data`.

    Args:
        height, width: input resolution (``None``: native); K is rescaled to match.
        crop_height, crop_width: centred crop applied before resizing (``None``: none).
        batch_size, num_workers, persistent_workers, pin_memory: DataLoader options.
        references: reference offsets (default ``[-1, 1]``).
        min_translation: keyframe filter threshold in metres (0.10).
        max_translation, max_rotation_deg: skip targets whose references are farther.
        train_targets, eval_targets: ``"keyframes"`` or ``"all"`` (see :mod:`vimd.data.base`).
        reference_fallback: for ``"all"``, take missing references from the other direction.
        reduction: percent of valid sparse points dropped (seeded per sample; all splits).
        reduction_seed: seed of the reduction.
        pose_noise_translation, pose_noise_rotation_deg: test-time reference-pose noise.
        augmentation: dict of :class:`vimd.data.transforms.AugmentConfig` fields plus
            ``enabled`` (train split only).
        sparse_min_depth, sparse_max_depth: valid sparse range (0.2, 5.0) m.
        gt_min_depth, gt_max_depth: valid ground-truth range (0.2, 5.0) m.
        sparse_outlier_m: drop sparse points off GT by more than this (``None``: off).
        load_relative_depth: ``auto`` (when the file exists), ``true`` (required), ``false``.
        relative_depth_root: folder mirroring the dataset's relative paths with
            ``relative_depth/<name>.npy`` priors (``None``: next to the images).
        on_invalid: ``error`` or ``skip`` for frames that fail to load.
        val_split: ``sequence``, ``frames``, ``test`` (validate on the test split) or ``none``.
        val_fraction: the fraction for ``sequence``/``frames``.
        seed: seed of the validation carve and of per-sample test noise.
    """

    name = "base"

    def __init__(
        self,
        *,
        height: int | None = None,
        width: int | None = None,
        crop_height: int | None = None,
        crop_width: int | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        persistent_workers: bool = False,
        pin_memory: bool = False,
        references: list[int] | tuple[int, ...] = (-1, 1),
        min_translation: float = 0.10,
        max_translation: float | None = None,
        max_rotation_deg: float | None = None,
        train_targets: Targets = "keyframes",
        eval_targets: Targets = "all",
        reference_fallback: bool = True,
        reduction: float = 0.0,
        reduction_seed: int = 0,
        pose_noise_translation: float = 0.0,
        pose_noise_rotation_deg: float = 0.0,
        augmentation: dict[str, Any] | None = None,
        sparse_min_depth: float = 0.2,
        sparse_max_depth: float = 5.0,
        gt_min_depth: float = 0.2,
        gt_max_depth: float = 5.0,
        sparse_outlier_m: float | None = None,
        load_relative_depth: RelativeDepthMode | bool = "auto",
        relative_depth_root: str | None = None,
        on_invalid: Literal["error", "skip"] = "error",
        val_split: str = "sequence",
        val_fraction: float = 0.1,
        seed: int = 0,
    ) -> None:
        super().__init__()
        # Options arrive as typed on the command line (`data.batch_size=abc` is a string):
        # each is checked here so the error names the key instead of `int()`'s message.
        height, width = _int_option("height", height, 1), _int_option("width", width, 1)
        crop_height = _int_option("crop_height", crop_height, 1)
        crop_width = _int_option("crop_width", crop_width, 1)
        batch_size = _int_option("batch_size", batch_size, 1)
        num_workers = _int_option("num_workers", num_workers, 0)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.persistent_workers = bool(persistent_workers) and self.num_workers > 0
        self.pin_memory = bool(pin_memory)
        self.references = [int(o) for o in references]
        self.min_translation = float(min_translation)
        self.max_translation = max_translation
        self.max_rotation_deg = max_rotation_deg
        self.train_targets: Targets = train_targets
        self.eval_targets: Targets = eval_targets
        self.reference_fallback = bool(reference_fallback)
        self.reduction = float(reduction)
        self.reduction_seed = int(reduction_seed)
        self.pose_noise = (float(pose_noise_translation), float(pose_noise_rotation_deg))
        aug = dict(augmentation or {})
        self.augment_enabled = bool(aug.pop("enabled", True))
        self.augment_config = tf.AugmentConfig(**aug)
        mode = load_relative_depth
        if isinstance(mode, bool):
            mode = "true" if mode else "false"
        if str(mode).lower() not in ("auto", "true", "false"):
            raise ValueError(
                f"load_relative_depth must be auto|true|false, got {load_relative_depth!r}"
            )
        self.relative_depth_root = relative_depth_root
        if on_invalid not in ("error", "skip"):
            raise ValueError(f"on_invalid must be 'error' or 'skip', got {on_invalid!r}")
        self.options = ViewOptions(
            height=height,
            width=width,
            crop_height=crop_height,
            crop_width=crop_width,
            sparse_min_depth=float(sparse_min_depth),
            sparse_max_depth=float(sparse_max_depth),
            gt_min_depth=float(gt_min_depth),
            gt_max_depth=float(gt_max_depth),
            sparse_outlier_m=sparse_outlier_m,
            load_relative_depth=str(mode).lower(),  # type: ignore[arg-type]
            on_invalid=on_invalid,
        )
        if val_split not in ("sequence", "frames", "test", "none"):
            raise ValueError(f"val_split must be sequence|frames|test|none, got {val_split!r}")
        self.val_split = val_split
        self.val_fraction = float(val_fraction)
        self.seed = int(seed)
        self.datasets: dict[str, MultiViewDataset] = {}

    # -- to implement ------------------------------------------------------------------------

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        """``{sequence: [Frame, ...]}`` of the ``"train"`` or ``"test"`` split."""
        raise NotImplementedError

    # -- datasets ------------------------------------------------------------------------------

    def _make(self, sequences: dict[str, list[Frame]], train: bool) -> MultiViewDataset:
        ds = self._new_dataset(sequences, train)
        if not train and self.options.on_invalid == "skip":
            ds.drop_invalid()
        return ds

    def _new_dataset(self, sequences: dict[str, list[Frame]], train: bool) -> MultiViewDataset:
        return MultiViewDataset(
            sequences,
            dataset=self.name,
            references=self.references,
            min_translation=self.min_translation,
            targets=self.train_targets if train else self.eval_targets,
            reference_fallback=self.reference_fallback,
            max_translation=self.max_translation,
            max_rotation_deg=self.max_rotation_deg,
            options=self.options,
            augment=self.augment_config if (train and self.augment_enabled) else None,
            reduction=self.reduction,
            reduction_seed=self.reduction_seed,
            pose_noise=(0.0, 0.0) if train else self.pose_noise,
            noise_seed=self.seed,
        )

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets a stage needs (``fit``, ``validate``, ``test``, ``predict``)."""
        need_fit = stage in (None, "fit", "validate")
        if need_fit and "train" not in self.datasets:
            train = self.index_split("train")
            if self.val_split in ("sequence", "frames"):
                train, val = split_validation(train, self.val_split, self.val_fraction, self.seed)
                if val:
                    self.datasets["val"] = self._make(val, train=False)
            self.datasets["train"] = self._make(train, train=True)
        if (
            stage in (None, "test", "predict") or self.val_split == "test"
        ) and "test" not in self.datasets:
            self.datasets["test"] = self._make(self.index_split("test"), train=False)
        if self.val_split == "test" and "test" in self.datasets:
            self.datasets["val"] = self.datasets["test"]

    def set_reduction(self, percent: float) -> None:
        """Drop ``percent`` % of valid sparse points in every split from now on (seeded)."""
        if not 0.0 <= percent <= 100.0:
            raise ValueError(f"reduction must be in [0, 100], got {percent}")
        self.reduction = float(percent)
        for ds in {id(d): d for d in self.datasets.values()}.values():
            ds.reduction = self.reduction
            if ds.evaluation:  # another level may fail other frames: check again
                ds.drop_invalid()

    def set_pose_noise(self, translation_m: float, rotation_deg: float) -> None:
        """Perturb evaluation reference poses by up to these magnitudes (seeded per sample)."""
        if translation_m < 0 or rotation_deg < 0:
            raise ValueError(f"pose noise must be >= 0, got {translation_m}, {rotation_deg}")
        self.pose_noise = (float(translation_m), float(rotation_deg))
        for split, ds in self.datasets.items():
            if split != "train":
                ds.pose_noise = self.pose_noise

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate"}.get(split, "test"))
        if split not in self.datasets:
            raise RuntimeError(
                f"{self.name}: no {split!r} split (val_split={self.val_split!r}, "
                f"val_fraction={self.val_fraction})"
            )
        return DataLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.persistent_workers,
            pin_memory=self.pin_memory,
            collate_fn=collate_samples,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_split == "none":
            return []
        if "val" not in self.datasets:
            self.setup("validate")
        if "val" not in self.datasets:
            # e.g. a single training sequence with val_split=sequence: nothing to hold out.
            log.warning(
                "%s: no validation split (val_split=%s, val_fraction=%s); validation is skipped",
                self.name,
                self.val_split,
                self.val_fraction,
            )
            return []
        return self._loader("val", shuffle=False)

    def test_dataloader(self, reduction: float | None = None) -> DataLoader:
        """Test loader; ``reduction`` (percent) overrides the sparse reduction for it."""
        if reduction is not None:
            self.set_reduction(reduction)
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
