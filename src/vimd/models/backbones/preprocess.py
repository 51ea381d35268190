"""Input preprocessing of the depth backbones: MiDaS resize rules, mean/std, and the way back.

The resize rules are those of MiDaS' ``Resize`` transform (docs/dpt_hybrid.md §5,
docs/sml.md §5), in words: with target ``(th, tw)`` the per-axis scales are ``th/h`` and
``tw/w``; with ``keep_aspect`` one scale is used for both axes —

* ``minimal``: the scale closer to 1 (the smallest change), no bound on the result;
* ``upper_bound``: the smaller scale, the result fits inside the target;
* ``lower_bound``: the larger scale, the result covers the target (short side = target);

then each side is rounded to a multiple of ``multiple_of`` (nearest; down when an upper bound
would be exceeded, up when a lower bound would be undercut). Interpolation is bicubic with
``align_corners=False``, the torch equivalent of OpenCV's ``INTER_CUBIC``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

ResizeMethod = Literal["minimal", "upper_bound", "lower_bound"]
RESIZE_METHODS: tuple[str, ...] = ("minimal", "upper_bound", "lower_bound")


def constrain_to_multiple(
    x: float, multiple_of: int, min_val: int = 0, max_val: int | None = None
) -> int:
    """Round ``x`` to the nearest multiple of ``multiple_of`` within ``[min_val, max_val]``."""
    y = round(x / multiple_of) * multiple_of
    if max_val is not None and y > max_val:
        y = math.floor(x / multiple_of) * multiple_of
    if y < min_val:
        y = math.ceil(x / multiple_of) * multiple_of
    return int(y)


def compute_resize(
    height: int,
    width: int,
    target: int | Sequence[int] = 384,
    method: ResizeMethod = "minimal",
    keep_aspect: bool = True,
    multiple_of: int = 32,
) -> tuple[int, int]:
    """``(new_h, new_w)`` that MiDaS' resize gives an image of ``height x width``.

    Examples: 480x640 -> (384, 512) for ``minimal`` and ``lower_bound``, (288, 384) for
    ``upper_bound`` (the SML working size).
    """
    if method not in RESIZE_METHODS:
        raise ValueError(f"resize method '{method}' is not one of {RESIZE_METHODS}")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    th, tw = (target, target) if isinstance(target, int) else (int(target[0]), int(target[1]))
    sh, sw = th / height, tw / width
    if keep_aspect:
        if method == "lower_bound":
            sh = sw = max(sh, sw)
        elif method == "upper_bound":
            sh = sw = min(sh, sw)
        else:
            sh = sw = sw if abs(1 - sw) < abs(1 - sh) else sh
    if method == "lower_bound":
        return (
            constrain_to_multiple(sh * height, multiple_of, min_val=th),
            constrain_to_multiple(sw * width, multiple_of, min_val=tw),
        )
    if method == "upper_bound":
        return (
            constrain_to_multiple(sh * height, multiple_of, max_val=th),
            constrain_to_multiple(sw * width, multiple_of, max_val=tw),
        )
    return (
        constrain_to_multiple(sh * height, multiple_of),
        constrain_to_multiple(sw * width, multiple_of),
    )


def resize_bicubic(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, C, h, w) -> (B, C, *size)`` bicubic, align_corners=False (OpenCV INTER_CUBIC)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bicubic", align_corners=False)


class ImagePreprocessor(nn.Module):
    """Resize + normalise an RGB batch for a depth network, and resize its output back.

    Args:
        target: resize target (``int`` or ``(h, w)``), 384 for the DPT models.
        method: ``minimal`` | ``upper_bound`` | ``lower_bound`` (see the module docstring).
        keep_aspect: use one scale for both axes.
        multiple_of: side lengths are multiples of this (32 for DPT).
        mean, std: per-channel normalisation ``(x - mean) / std`` (0.5/0.5 maps [0,1] to [-1,1]).
        input_hw: a fixed network input size ``(h, w)`` that overrides the rule (the paper's
            224x384); each side must be a multiple of ``multiple_of``.
    """

    def __init__(
        self,
        target: int | Sequence[int] = 384,
        method: ResizeMethod = "minimal",
        keep_aspect: bool = True,
        multiple_of: int = 32,
        mean: Sequence[float] = (0.5, 0.5, 0.5),
        std: Sequence[float] = (0.5, 0.5, 0.5),
        input_hw: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if method not in RESIZE_METHODS:
            raise ValueError(f"resize_method '{method}' is not one of {RESIZE_METHODS}")
        if len(mean) != 3 or len(std) != 3 or any(s <= 0 for s in std):
            raise ValueError(f"mean/std must be 3 values with std > 0, got {mean} / {std}")
        self.target = target if isinstance(target, int) else (int(target[0]), int(target[1]))
        self.method: ResizeMethod = method
        self.keep_aspect = keep_aspect
        self.multiple_of = multiple_of
        self.input_hw: tuple[int, int] | None = None
        if input_hw is not None:
            if len(input_hw) != 2 or any(int(s) % multiple_of or int(s) <= 0 for s in input_hw):
                raise ValueError(
                    f"input_hw {tuple(input_hw)} must be two positive multiples of {multiple_of}"
                )
            self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        # Buffers (not persistent: they are config, not weights) so .to(device) moves them.
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """The network input ``(h, w)`` for an image of ``height x width``."""
        if self.input_hw is not None:
            return self.input_hw
        return compute_resize(
            height, width, self.target, self.method, self.keep_aspect, self.multiple_of
        )

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, 3, h, w)`` normalised network input."""
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"expected an image batch (B, 3, H, W), got {tuple(image.shape)}")
        size = self.network_size(int(image.shape[-2]), int(image.shape[-1]))
        x = resize_bicubic(image.float(), size)
        return (x - self.mean) / self.std

    @staticmethod
    def restore(pred: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """``(B, 1, h, w)`` network output -> ``(B, 1, *size)`` bicubic, like MiDaS' run.py."""
        return resize_bicubic(pred, size)
