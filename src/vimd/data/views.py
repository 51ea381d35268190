"""The stages that turn one target frame and its references into a sample.

:meth:`vimd.data.dataset.MultiViewDataset` runs them in this order::

    read_views -> crop_and_resize -> reduce_sparse -> augment / perturb_references -> to_sample

Between the stages a sample is a :class:`Views`: numpy arrays on the target's pixel grid, the
colour still ``uint8`` (decoding, cropping and resizing are cheaper than on floats), with K
and the relative poses kept consistent with every geometric change.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import torch

from vimd.data import transforms as tf
from vimd.data.frame import Frame
from vimd.data.io import (
    DatasetError,
    read_depth,
    read_relative_depth,
    read_rgb_u8,
    read_validity,
)
from vimd.data.sample import Sample, SampleMeta
from vimd.ops.geometry import relative_pose

log = logging.getLogger(__name__)

# A reduction level must leave GA at least this many sparse points per frame (two fit scale
# and shift exactly; fewer fall back to scale-only / identity fits).
MIN_REDUCED_POINTS = 3
RelativeDepthMode = Literal["auto", "true", "false"]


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


@dataclass
class Views:
    """A target with its references on the target's pixel grid, between loading stages.

    Attributes:
        images: ``(1 + R, H, W, 3)`` uint8 RGB, the target first.
        sparse, sparse_valid: ``(H, W)`` float32 metres (0 where not valid) and bool.
        gt, gt_valid: the same for the ground truth; ``None`` for a frame without it.
        rel: ``(H, W)`` float32 monocular prior, or ``None``.
        K: ``(3, 3)`` float64 intrinsics of ``images``.
        T_rel: ``(R, 4, 4)`` target-to-reference poses from ``Frame.pose``.
        T_rel_gt: the same from ``Frame.pose_gt``, or ``None`` when a pose lacks it.
    """

    images: np.ndarray
    sparse: np.ndarray
    sparse_valid: np.ndarray
    gt: np.ndarray | None
    gt_valid: np.ndarray | None
    rel: np.ndarray | None
    K: np.ndarray
    T_rel: np.ndarray
    T_rel_gt: np.ndarray | None

    @property
    def hw(self) -> tuple[int, int]:
        return (int(self.images.shape[1]), int(self.images.shape[2]))


# -- read ------------------------------------------------------------------------------------


def relative_depth_path(frame: Frame, mode: str) -> str | None:
    """The prior file to load for ``frame`` under ``load_relative_depth=mode``, or ``None``."""
    mode = str(mode).lower()
    if mode == "false" or frame.rel_depth_path is None:
        if mode == "true":
            raise DatasetError(
                f"{frame.image_path}: load_relative_depth=true but no prior path is known"
            )
        return None
    exists = Path(frame.rel_depth_path).is_file()
    if mode == "true" and not exists:
        raise DatasetError(
            f"{frame.rel_depth_path}: relative depth file missing (load_relative_depth=true); "
            "precompute it with `vimd-prepare cache-depth` or set load_relative_depth=auto"
        )
    return frame.rel_depth_path if exists else None


def read_views(tgt: Frame, refs: list[Frame], opt: ViewOptions) -> Views:
    """Read and validate the files of a target and its references.

    Depth outside the configured ranges is masked (0 and not valid), the validity map and the
    sparse outlier test against GT (``sparse_outlier_m``) are applied, a prior cached at another
    resolution of the same aspect is resampled to the image grid.

    Raises:
        DatasetError: a missing/corrupt file, sizes that do not match, no valid sparse point.
    """
    images = [read_rgb_u8(tgt.image_path)]
    hw = images[0].shape[:2]
    for ref in refs:
        img = read_rgb_u8(ref.image_path)
        if img.shape != images[0].shape:
            raise DatasetError(
                f"{ref.image_path}: reference image size {img.shape[:2]} differs from target "
                f"{tgt.image_path} {hw}"
            )
        images.append(img)
    gt = None if tgt.gt_path is None else read_depth(tgt.gt_path, tgt.gt_kind)
    sparse = read_depth(tgt.sparse_path, tgt.sparse_kind)
    for path, arr in ((tgt.gt_path, gt), (tgt.sparse_path, sparse)):
        if arr is not None and arr.shape != hw:
            raise DatasetError(
                f"{path}: depth size {arr.shape} does not match image {tgt.image_path} size {hw}"
            )
    gt_valid = None
    with np.errstate(invalid="ignore"):
        if gt is not None:
            gt_valid = np.isfinite(gt) & (gt > opt.gt_min_depth) & (gt < opt.gt_max_depth)
        sparse_valid = (
            np.isfinite(sparse) & (sparse > opt.sparse_min_depth) & (sparse < opt.sparse_max_depth)
        )
    if tgt.validity_path is not None:
        validity = read_validity(tgt.validity_path)
        if validity.shape != hw:
            raise DatasetError(
                f"{tgt.validity_path}: validity map size {validity.shape} does not match image {hw}"
            )
        sparse_valid &= validity
    if opt.sparse_outlier_m is not None and gt is not None:
        # Points that can be checked against GT and are off by more than the threshold are
        # dropped (the paper's AR Table protocol); points without GT are kept.
        err = np.abs(sparse - np.where(gt_valid, gt, sparse))
        sparse_valid &= err <= opt.sparse_outlier_m
    if not sparse_valid.any():
        raise DatasetError(
            f"{tgt.sparse_path}: zero valid sparse points in ({opt.sparse_min_depth}, "
            f"{opt.sparse_max_depth}) m"
        )
    if gt is not None:
        gt = np.where(gt_valid, gt, 0.0).astype(np.float32)
    sparse = np.where(sparse_valid, sparse, 0.0).astype(np.float32)
    rel = None
    rel_path = relative_depth_path(tgt, opt.load_relative_depth)
    if rel_path is not None:
        rel = read_relative_depth(rel_path)
        if rel.shape != hw:
            # A prior cached at another resolution is resampled to the image grid, but only
            # at the same aspect: another aspect means another image (or a crop) and resizing
            # it would misplace every pixel silently.
            if abs(rel.shape[1] / rel.shape[0] - hw[1] / hw[0]) > 0.01 * (hw[1] / hw[0]):
                raise DatasetError(
                    f"{rel_path}: prior size {rel.shape[0]}x{rel.shape[1]} has another "
                    f"aspect than its image {tgt.image_path} ({hw[0]}x{hw[1]}); recompute it "
                    "with `vimd-prepare cache-depth --overwrite`"
                )
            rel = tf.resize_dense_prior(rel, hw)
    # (R, 4, 4), also for R = 0 (the frames of a stream carry no references).
    T_rel = np.array([relative_pose(r.pose, tgt.pose) for r in refs]).reshape(-1, 4, 4)
    have_gt_poses = tgt.pose_gt is not None and all(r.pose_gt is not None for r in refs)
    T_rel_gt = (
        np.array([relative_pose(r.pose_gt, tgt.pose_gt) for r in refs]).reshape(-1, 4, 4)
        if have_gt_poses
        else None
    )
    return Views(
        images=np.stack(images),
        sparse=sparse,
        sparse_valid=sparse_valid,
        gt=gt,
        gt_valid=gt_valid,
        rel=rel,
        K=np.array(tgt.K, dtype=np.float64),
        T_rel=T_rel,
        T_rel_gt=T_rel_gt,
    )


# -- crop / resize ---------------------------------------------------------------------------


def crop_and_resize(v: Views, opt: ViewOptions, where: str) -> Views:
    """Centred crop (``crop_height`` / ``crop_width``), then resize to ``height`` / ``width``;
    K follows both. Colour and the prior are resampled, dense GT by nearest neighbour, sparse
    points are moved as points. ``where`` names the frame in errors."""
    hw = v.hw
    if opt.crop_height is not None or opt.crop_width is not None:
        ch = opt.crop_height or hw[0]
        cw = opt.crop_width or hw[1]
        try:
            top, left = tf.center_crop_box(hw, (ch, cw))
        except ValueError as err:
            raise DatasetError(f"{where}: {err}") from err
        rows, cols = slice(top, top + ch), slice(left, left + cw)
        v = replace(
            v,
            images=v.images[:, rows, cols],
            gt=None if v.gt is None else v.gt[rows, cols],
            gt_valid=None if v.gt_valid is None else v.gt_valid[rows, cols],
            sparse=v.sparse[rows, cols],
            sparse_valid=v.sparse_valid[rows, cols],
            rel=None if v.rel is None else v.rel[rows, cols],
            K=tf.crop_intrinsics(v.K, top, left),
        )
        hw = (ch, cw)
    if opt.height is not None or opt.width is not None:
        out_hw = (int(opt.height or hw[0]), int(opt.width or hw[1]))
        if out_hw != hw:
            sparse, sparse_valid = tf.resize_sparse(v.sparse, v.sparse_valid, out_hw)
            v = replace(
                v,
                images=np.stack([tf.resize_image(img, out_hw) for img in v.images]),
                gt=None if v.gt is None else tf.resize_depth_nearest(v.gt, out_hw),
                gt_valid=None
                if v.gt_valid is None
                else tf.resize_depth_nearest(v.gt_valid, out_hw),
                sparse=sparse,
                sparse_valid=sparse_valid,
                rel=None if v.rel is None else tf.resize_dense_prior(v.rel, out_hw),
                K=tf.resized_intrinsics(v.K, hw, out_hw),
            )
    return v


# -- sparse reduction ------------------------------------------------------------------------


def reduce_sparse(v: Views, percent: float, seed: int, where: str) -> Views:
    """Drop ``percent`` % of the valid sparse points (seeded), keeping at least
    :data:`MIN_REDUCED_POINTS` of a frame that had that many (with a warning naming
    ``where``)."""
    if percent <= 0:
        return v
    n_before = int(v.sparse_valid.sum())
    reduced = tf.reduce_sparse(v.sparse_valid, percent, seed)
    n_after = int(reduced.sum())
    if n_after < MIN_REDUCED_POINTS <= n_before:
        # A frame with few VIO points (tracking loss, a low density) would be left with fewer
        # points than GA needs: keep MIN_REDUCED_POINTS of them (seeded) and say so, instead
        # of fitting GA on nothing or failing the whole evaluation.
        idx = np.flatnonzero(v.sparse_valid)
        keep = np.random.default_rng(seed).choice(idx, MIN_REDUCED_POINTS, replace=False)
        reduced = np.zeros_like(v.sparse_valid)
        reduced.flat[keep] = True
        log.warning(
            "%s: reduction %g %% would leave %d of %d sparse points; kept %d (GA needs at "
            "least %d)",
            where,
            percent,
            n_after,
            n_before,
            MIN_REDUCED_POINTS,
            MIN_REDUCED_POINTS,
        )
    sparse = np.where(reduced, v.sparse, 0.0).astype(np.float32)
    return replace(v, sparse=sparse, sparse_valid=reduced)


# -- augment ---------------------------------------------------------------------------------


def augment(v: Views, cfg: tf.AugmentConfig, rng: np.random.Generator) -> Views:
    """Training augmentations, in this order and from one ``rng``: photometric jitter (the same
    for every view), a geometry-consistent horizontal flip (``cx' = W - 1 - cx``, poses
    mirror-conjugated), reference-pose noise (``cfg.pose_noise``)."""
    v = replace(v, images=tf.photometric(v.images, cfg, rng))
    if rng.random() < cfg.hflip_prob:
        v = replace(
            v,
            images=v.images[:, :, ::-1],
            gt=None if v.gt is None else v.gt[:, ::-1],
            gt_valid=None if v.gt_valid is None else v.gt_valid[:, ::-1],
            sparse=v.sparse[:, ::-1],
            sparse_valid=v.sparse_valid[:, ::-1],
            rel=None if v.rel is None else v.rel[:, ::-1],
            K=tf.hflip_intrinsics(v.K, v.hw[1]),
            T_rel=tf.hflip_pose(v.T_rel),
            T_rel_gt=None if v.T_rel_gt is None else tf.hflip_pose(v.T_rel_gt),
        )
    if cfg.pose_noise:
        v = perturb_references(v, cfg.pose_translation, cfg.pose_rotation_deg, rng)
    return v


def perturb_references(
    v: Views, translation_m: float, rotation_deg: float, rng: np.random.Generator
) -> Views:
    """Perturb the VIO reference poses ``T_rel`` (not the ground-truth ones) by up to these
    magnitudes (:func:`vimd.data.transforms.perturb_poses`)."""
    return replace(v, T_rel=tf.perturb_poses(v.T_rel, translation_m, rotation_deg, rng))


# -- to sample -------------------------------------------------------------------------------


def to_sample(v: Views, meta: SampleMeta) -> Sample:
    """Tensors in the :mod:`vimd.data.sample` schema (optional keys only when present)."""

    def one(a: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(dtype).unsqueeze(0)

    # (1 + R, 3, H, W) float in [0, 1] in one numpy pass (several times faster here than
    # torch's uint8 -> float conversion).
    chw = np.multiply(v.images.transpose(0, 3, 1, 2), np.float32(1.0 / 255.0), dtype=np.float32)
    views_t = torch.from_numpy(chw)
    # Keys in the order samples have always had (the collated batch keeps it).
    sample: dict[str, Any] = {
        "image": views_t[0],
        "sparse_depth": one(v.sparse),
        "sparse_valid": one(v.sparse_valid, torch.bool),
    }
    if v.gt is not None and v.gt_valid is not None:
        sample["gt_depth"] = one(v.gt)
        sample["gt_valid"] = one(v.gt_valid, torch.bool)
    sample["K"] = torch.from_numpy(v.K.astype(np.float32))
    sample["ref_images"] = views_t[1:]
    sample["T_ref_tgt"] = torch.from_numpy(v.T_rel.astype(np.float32))
    sample["meta"] = meta
    if v.rel is not None:
        sample["rel_depth"] = one(v.rel)
    if v.T_rel_gt is not None:
        sample["T_ref_tgt_gt"] = torch.from_numpy(v.T_rel_gt.astype(np.float32))
    return cast(Sample, sample)
