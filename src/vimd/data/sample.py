"""The one sample schema every vimd dataset returns, and its batch collation.

A sample is a plain ``dict`` (so Lightning and the default collate understand it) whose keys
and shapes are fixed by :class:`Sample`; :func:`collate_samples` stacks samples into a
:class:`Batch` (the same keys, a leading ``B`` on every tensor, ``meta`` a dict of lists).
Shapes below are per sample.

=================  ==================  ======================================================
key                shape / type        meaning
=================  ==================  ======================================================
image              (3, H, W) float32   target RGB in [0, 1]
rel_depth          (1, H, W) float32   monocular prior (relative inverse depth), only when a
                                       precomputed prior exists (``relative_depth/``)
sparse_depth       (1, H, W) float32   sparse metric depth in metres, 0 where no point
sparse_valid       (1, H, W) bool      where ``sparse_depth`` holds a usable point
gt_depth           (1, H, W) float32   ground-truth metric depth in metres, 0 where invalid;
                                       only for frames with ground truth
gt_valid           (1, H, W) bool      where ``gt_depth`` is valid (present with gt_depth)
K                  (3, 3) float32      intrinsics at the sample's (H, W)
ref_images         (R, 3, H, W)        reference RGB images in [0, 1]
T_ref_tgt          (R, 4, 4) float32   target-to-reference poses from the VIO poses
T_ref_tgt_gt       (R, 4, 4) float32   the same from ground-truth poses (when known)
meta               dict                dataset, sequence, timestamp, image_path (strings)
=================  ==================  ======================================================
"""

from __future__ import annotations

from typing import TypedDict, cast

import torch
from torch.utils.data import default_collate

try:  # Python >= 3.11
    from typing import NotRequired
except ImportError:  # pragma: no cover - Python 3.10
    from typing_extensions import NotRequired


class SampleMeta(TypedDict):
    dataset: str
    sequence: str
    timestamp: str
    image_path: str


class Sample(TypedDict):
    """One sample (shapes in the module docstring)."""

    image: torch.Tensor
    rel_depth: NotRequired[torch.Tensor]
    sparse_depth: torch.Tensor
    sparse_valid: torch.Tensor
    gt_depth: NotRequired[torch.Tensor]
    gt_valid: NotRequired[torch.Tensor]
    K: torch.Tensor
    ref_images: torch.Tensor
    T_ref_tgt: torch.Tensor
    T_ref_tgt_gt: NotRequired[torch.Tensor]
    meta: SampleMeta


class BatchMeta(TypedDict):
    """``SampleMeta`` of every sample of a batch, one list per key."""

    dataset: list[str]
    sequence: list[str]
    timestamp: list[str]
    image_path: list[str]


class Batch(TypedDict):
    """Collated samples: every tensor of :class:`Sample` with a leading batch axis ``B``."""

    image: torch.Tensor
    rel_depth: NotRequired[torch.Tensor]
    sparse_depth: torch.Tensor
    sparse_valid: torch.Tensor
    gt_depth: NotRequired[torch.Tensor]
    gt_valid: NotRequired[torch.Tensor]
    K: torch.Tensor
    ref_images: torch.Tensor
    T_ref_tgt: torch.Tensor
    T_ref_tgt_gt: NotRequired[torch.Tensor]
    meta: BatchMeta


def collate_samples(samples: list[Sample]) -> Batch:
    """Stack samples into a batch; ``meta`` becomes a dict of lists.

    Optional keys must be present in all samples or none, with a clear error otherwise (a
    mixed batch means a dataset bug that default_collate would report cryptically).
    """
    if not samples:
        raise ValueError("collate_samples got an empty list of samples")
    keys = set(samples[0])
    for i, s in enumerate(samples[1:], start=1):
        if set(s) != keys:
            raise ValueError(
                f"sample {i} has keys {sorted(s)} but sample 0 has {sorted(keys)}; "
                "optional keys (rel_depth, gt_depth/gt_valid, T_ref_tgt_gt) must be present in all "
                "samples or none"
            )
    return cast(Batch, default_collate(samples))
