"""Pictures and tables shared by the dashboard callback, evaluation, inference and notebooks.

One colour convention everywhere, so panels of different runs compare at a glance:

* depth panels (GA, scaffold-scaled, predicted, ground truth) use one colormap (``turbo``) on
  one shared range (default 0.2-5 m, the evaluation range), near = blue, far = red;
* the error map ``pred - gt`` uses a diverging map (``coolwarm``) symmetric about 0
  (red = too far, blue = too near); invalid ground truth is black;
* uncertainty uses ``magma`` from 0 to a fixed scale.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

INVALID_RGB = (0, 0, 0)


def to_numpy_hw(x: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(1, H, W)``, ``(H, W)`` tensor/array -> float32 ``(H, W)`` numpy."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float32).numpy()
    x = np.asarray(x, dtype=np.float32)
    if x.ndim == 3 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 2:
        raise ValueError(f"expected a (1, H, W) or (H, W) map, got shape {x.shape}")
    return x


def colorize(
    x: torch.Tensor | np.ndarray,
    vmin: float,
    vmax: float,
    cmap: str = "turbo",
    valid: torch.Tensor | np.ndarray | None = None,
) -> np.ndarray:
    """Map ``x`` ``(1, H, W)`` / ``(H, W)`` to RGB ``uint8 (H, W, 3)`` on a fixed range.

    Values are clipped to ``[vmin, vmax]``; non-finite values and pixels where ``valid`` is
    false are black.
    """
    import matplotlib

    if vmax <= vmin:
        raise ValueError(f"colorize: vmax ({vmax}) must exceed vmin ({vmin})")
    a = to_numpy_hw(x)
    mask = np.isfinite(a)
    if valid is not None:
        mask &= to_numpy_hw(valid) > 0.5
    t = np.clip((np.nan_to_num(a, nan=vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    rgb = (matplotlib.colormaps[cmap](t)[..., :3] * 255.0).astype(np.uint8)
    rgb[~mask] = INVALID_RGB
    return rgb


def image_to_uint8(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(3, H, W)`` RGB in [0, 1] -> ``uint8 (H, W, 3)``."""
    if isinstance(image, torch.Tensor):
        image = image.detach().to("cpu", torch.float32).numpy()
    a = np.asarray(image, dtype=np.float32)
    if a.ndim != 3 or a.shape[0] != 3:
        raise ValueError(f"expected an RGB image (3, H, W), got shape {a.shape}")
    return (np.clip(a.transpose(1, 2, 0), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def inverse_to_depth(inv: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Inverse depth (1/m) -> depth (m), 0 where the inverse depth is not positive. Same shape."""
    return torch.where(inv > eps, 1.0 / inv.clamp_min(eps), torch.zeros_like(inv))


def depth_panels(
    sample: Mapping[str, Any],
    depth_range: Sequence[float] = (0.2, 5.0),
    error_range: float = 0.5,
    uncertainty_max: float | None = None,
    cmap: str = "turbo",
) -> dict[str, np.ndarray]:
    """Colour the maps of one sample into ``uint8 (H, W, 3)`` tiles, in a fixed order.

    ``sample`` holds per-sample tensors (no batch dim), any subset of: ``image (3,H,W)``,
    ``rel_inv (1,H,W)`` (monocular prior, relative: shown min-max normalised), ``ga_depth``,
    ``scaffold (1,H,W)`` in [0, 1], ``pred_depth``, ``gt_depth`` (m, ``(1,H,W)``),
    ``gt_valid (1,H,W)`` and ``uncertainty (1,H,W)`` (the Laplace scale, m).
    """
    lo, hi = float(depth_range[0]), float(depth_range[1])
    tiles: dict[str, np.ndarray] = {}
    gt_valid = sample.get("gt_valid")
    if "image" in sample:
        tiles["rgb"] = image_to_uint8(sample["image"])
    if sample.get("rel_inv") is not None:
        r = to_numpy_hw(sample["rel_inv"])
        finite = r[np.isfinite(r)]
        r_lo, r_hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        # Inverse depth: large = near, so the map is reversed to keep near = blue.
        tiles["prior"] = colorize(-r, -max(r_hi, r_lo + 1e-6), -r_lo, cmap)
    if sample.get("ga_depth") is not None:
        tiles["ga"] = colorize(sample["ga_depth"], lo, hi, cmap)
    if sample.get("scaffold") is not None:
        tiles["scaffold"] = colorize(sample["scaffold"], 0.0, 1.0, "viridis")
    if sample.get("pred_depth") is not None:
        tiles["pred"] = colorize(sample["pred_depth"], lo, hi, cmap)
    if sample.get("gt_depth") is not None:
        tiles["gt"] = colorize(sample["gt_depth"], lo, hi, cmap, gt_valid)
        if sample.get("pred_depth") is not None:
            err = to_numpy_hw(sample["pred_depth"]) - to_numpy_hw(sample["gt_depth"])
            tiles["error"] = colorize(err, -error_range, error_range, "coolwarm", gt_valid)
    if sample.get("uncertainty") is not None:
        u = to_numpy_hw(sample["uncertainty"])
        u_max = uncertainty_max if uncertainty_max is not None else max(error_range, 1e-6)
        tiles["uncertainty"] = colorize(u, 0.0, u_max, "magma")
    return tiles


def tile_row(tiles: Mapping[str, np.ndarray], pad: int = 2) -> np.ndarray:
    """Concatenate tiles ``(H, W, 3)`` left to right with ``pad`` white pixels between."""
    if not tiles:
        raise ValueError("tile_row: no tiles")
    arrays = list(tiles.values())
    h = arrays[0].shape[0]
    sep = np.full((h, pad, 3), 255, np.uint8)
    parts: list[np.ndarray] = []
    for a in arrays:
        if a.shape[0] != h:
            raise ValueError(f"tile_row: tile heights differ ({a.shape[0]} vs {h})")
        parts += [a, sep]
    return np.concatenate(parts[:-1], axis=1)


def stack_rows(rows: Sequence[np.ndarray], pad: int = 2) -> np.ndarray:
    """Stack rows ``(H, W_i, 3)`` top to bottom, right-padding narrower rows with white."""
    width = max(r.shape[1] for r in rows)
    out: list[np.ndarray] = []
    for r in rows:
        if r.shape[1] < width:
            r = np.concatenate([r, np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)], 1)
        out += [r, np.full((pad, width, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=0)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Loggers and console noise
# ---------------------------------------------------------------------------------------------


class _DropMessages:
    """A logging filter dropping records whose message starts with one of ``prefixes``."""

    def __init__(self, prefixes: Sequence[str]) -> None:
        self.prefixes = tuple(prefixes)

    def filter(self, record: Any) -> bool:
        return not str(record.getMessage()).lstrip().startswith(self.prefixes)


_QUIET = {"done": False}


def quiet_third_party() -> None:
    """Silence what every run printed and no user acts on: Lightning's litlogger/litmodels
    tips, the ``LeafSpec`` deprecation warning of Lightning's pytree helper, ONNX tracer
    warnings. Our own messages and real warnings stay. Idempotent."""
    import logging
    import warnings

    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    if _QUIET["done"]:
        return
    _QUIET["done"] = True
    tips = _DropMessages(["💡 Tip:"])
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(tips)
