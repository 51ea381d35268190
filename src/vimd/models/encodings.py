"""How the refiner's depth planes enter its networks (``model.net.inputs``), and how its
initial scale is read from the initial head (``model.net.init.scale``).

All at the working size; see :class:`vimd.models.refiner_config.InputsConfig` for the choices.
"""

from __future__ import annotations

import torch

from vimd.models.refiner_config import InitScale, InputsConfig
from vimd.ops.resize import resize

# Typical spread of the log encodings (so that they enter the networks at unit scale): log
# inverse depth about the image's geometric mean varies by ~+-1 indoors, scaffold log ratios by
# ~+-0.25 (a 25 % local scale error of the prior).
LOG_DEPTH_SCALE = 1.0
LOG_RATIO_SCALE = 0.25
# Bounds of scaffold ratios fed to the log (a ratio of 0 or inf is no measurement).
RATIO_RANGE = (1e-2, 1e2)


def context_channels(config: InputsConfig) -> int:
    """Planes the context encoder reads: depth, scaffold and, with knots, two more."""
    return 2 + 2 * int(config.knots)


def depth_reference(config: InputsConfig, ga_inv: torch.Tensor) -> torch.Tensor | None:
    """``(B, 1, 1, 1)`` per-image reference of the ``log_mean`` encoding, the geometric mean of
    the GA inverse depth ``(B, 1, h, w)`` (``None`` for the ``fixed`` encoding)."""
    if config.depth != "log_mean":
        return None
    return torch.exp(torch.log(ga_inv).mean(dim=(2, 3), keepdim=True))


def encode_depth(
    config: InputsConfig, inv: torch.Tensor, reference: torch.Tensor | None
) -> torch.Tensor:
    """Network encoding of inverse depth ``(B, 1, h, w)`` (``reference``:
    :func:`depth_reference`)."""
    if reference is None:
        return (inv - config.ga_mean) / config.ga_std
    return torch.log(inv / reference) / LOG_DEPTH_SCALE


def encode_scaffold(
    config: InputsConfig, scaffold: torch.Tensor, raw: torch.Tensor | None
) -> torch.Tensor:
    """``(B, 1, h, w)`` min-max scaffold, or the log of its raw ratios ``raw``."""
    if config.scaffold == "minmax":
        return (scaffold.clamp(0.0, 1.0) - config.scaffold_mean) / config.scaffold_std
    assert raw is not None
    return torch.log(raw.clamp(*RATIO_RANGE)) / LOG_RATIO_SCALE


def encode_knots(knots: torch.Tensor, work_hw: tuple[int, int]) -> list[torch.Tensor]:
    """Knot density (knots per working pixel) and mean knot log ratio, ``(B, 1, h, w)``, of
    the knot ratios ``(B, 1, H, W)`` (0 where no knot)."""
    mask = (knots > 0).to(knots.dtype)
    log_r = torch.log(knots.clamp(*RATIO_RANGE)) * mask
    scale = knots.shape[-2] * knots.shape[-1] / (work_hw[0] * work_hw[1])
    # Antialiased bilinear (a triangle filter) rather than "area": same counts on average,
    # and it exports to ONNX for any size ratio.
    density = resize(mask, work_hw, "bilinear").clamp_min(0.0)
    mean_log = resize(log_r, work_hw, "bilinear") / density.clamp_min(1e-6)
    mean_log = torch.where(density > 1e-6, mean_log, torch.zeros_like(mean_log))
    return [density * scale, mean_log / LOG_RATIO_SCALE]


def initial_scale(kind: InitScale, x: torch.Tensor) -> torch.Tensor:
    """The initial head's output ``x`` as a positive scale of the base: ``ReLU(1 + x)`` or
    ``exp(2 tanh(x / 2))``; both 1 at ``x = 0``."""
    if kind == "relu":
        return torch.relu(1.0 + x)
    return torch.exp(2.0 * torch.tanh(0.5 * x))
