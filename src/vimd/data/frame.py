"""The index record of one frame: what a dataset format produces and the shared dataset reads.

A dataset format (VOID, TartanAir, AR Table, the inference inputs) only has to index itself into
:class:`Frame` records grouped by sequence (``{sequence: [Frame, ...]}`` in time order);
:class:`vimd.data.dataset.MultiViewDataset` does everything else the same way for all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vimd.data.io import DepthKind


@dataclass
class Frame:
    """One indexed frame of a sequence: file paths, encodings, intrinsics and poses.

    Every ``*_path`` field is a file path (a string), never loaded data. ``gt_path`` is
    ``None`` for a frame without ground truth (its samples then carry no ``gt_depth`` /
    ``gt_valid``). ``pose`` is the camera-to-world pose used for ``T_ref_tgt`` (VIO, or ground
    truth where a dataset has no VIO); ``pose_gt`` the ground truth when known.
    ``rel_depth_path`` is where a precomputed prior would be (it need not exist; see
    ``ViewOptions.load_relative_depth``).
    """

    sequence: str
    timestamp: str
    image_path: str
    gt_path: str | None
    gt_kind: DepthKind
    sparse_path: str
    sparse_kind: DepthKind
    K: np.ndarray
    pose: np.ndarray
    validity_path: str | None = None
    pose_gt: np.ndarray | None = None
    rel_depth_path: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
