"""Pictures of depth maps shared by the dashboard callback, inference and notebooks.

One colour convention everywhere, so panels of different runs compare at a glance:

* depth panels (GA, scaffold-scaled, predicted, ground truth) use one colormap (``turbo``) on
  one shared range (default 0.2-5 m, the evaluation range), near = blue, far = red;
* the error map ``pred - gt`` uses a diverging map (``coolwarm``) symmetric about 0
  (red = too far, blue = too near); invalid ground truth is black;
* the monocular prior (relative inverse depth, no metric scale) is shown depth-like
  (:func:`prior_as_depth`) on the depth colormap, so near has the depth tiles' colour;
* uncertainty uses ``magma`` from 0 to the 99th percentile of the shown values, rounded up
  (:func:`uncertainty_range`), so it is not saturated.

Panels (:func:`annotated_row`) carry a title above every column and a colour bar with its
range and unit below it.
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
        tiles["prior"] = colorize(prior_as_depth(sample["rel_inv"], lo, hi), lo, hi, cmap)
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
        u_max = uncertainty_max if uncertainty_max is not None else uncertainty_range(u)
        tiles["uncertainty"] = colorize(u, 0.0, u_max, "magma")
    return tiles


def prior_as_depth(
    rel_inv: torch.Tensor | np.ndarray, lo: float = 0.2, hi: float = 5.0
) -> np.ndarray:
    """A relative inverse-depth prior ``(1, H, W)`` / ``(H, W)`` shown like a depth map.

    The prior has no metric scale: its 1st-99th percentiles are mapped linearly onto the
    inverse-depth range ``[1/hi, 1/lo]`` and inverted, so near is near (the same colour as in
    the metric depth tiles) and a prior that is an affine function of the true inverse depth
    looks like the ground truth. Returns ``(H, W)`` float32 "depth" in ``[lo, hi]``.
    """
    r = to_numpy_hw(rel_inv)
    finite = r[np.isfinite(r)]
    if finite.size == 0:
        return np.full(r.shape, hi, np.float32)
    r_lo, r_hi = np.percentile(finite, [1.0, 99.0])
    t = np.clip((np.nan_to_num(r, nan=r_lo) - r_lo) / max(r_hi - r_lo, 1e-12), 0.0, 1.0)
    inv = 1.0 / hi + t * (1.0 / lo - 1.0 / hi)
    return (1.0 / inv).astype(np.float32)


def nice_ceil(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= ``x`` (``x > 0``): a readable bound."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    k = np.floor(np.log10(x))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * 10**k >= x * (1 - 1e-9):
            return float(m * 10**k)
    return float(10 ** (k + 1))


def uncertainty_range(u: torch.Tensor | np.ndarray | Sequence[np.ndarray]) -> float:
    """Upper end of the uncertainty colour range of ``u`` (any shape: ``(H, W)``,
    ``(B, 1, H, W)`` or a list of maps): the 99th percentile, rounded up to a readable value,
    so the map is not saturated by a fixed bound."""
    items = u if isinstance(u, (list, tuple)) else [u]
    flat = [
        (x.detach().to("cpu", torch.float32).numpy() if isinstance(x, torch.Tensor) else x)
        for x in items
    ]
    a = np.concatenate([np.asarray(x, np.float32).ravel() for x in flat])
    a = a[np.isfinite(a)]
    return nice_ceil(float(np.percentile(a, 99.0))) if a.size else 1.0


# Column titles and colour bars of the tiles of depth_panels(): (title, colormap, unit).
TILE_TITLES = {
    "rgb": "RGB",
    "prior": "prior (relative)",
    "ga": "GA depth",
    "scaffold": "scaffold",
    "pred": "prediction",
    "depth": "depth",
    "gt": "ground truth",
    "error": "error pred-GT",
    "uncertainty": "uncertainty b",
}


def _fit_width(img: np.ndarray, width: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    if w == width:
        return img
    interp = cv2.INTER_AREA if width < w else cv2.INTER_NEAREST
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=interp)


def _text(img: np.ndarray, text: str, x: int, y: int, scale: float, right: bool = False) -> None:
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, _), _ = cv2.getTextSize(text, font, scale, 1)
    x0 = max(0, x - tw) if right else x
    cv2.putText(img, text, (x0, y), font, scale, (0, 0, 0), 1, cv2.LINE_AA)


def annotate_tile(
    tile: np.ndarray,
    title: str,
    bar: tuple[str, float, float, str] | None = None,
    width: int = 192,
) -> np.ndarray:
    """``uint8 (H, W, 3)`` tile -> the tile resized to ``width`` with a title strip above and,
    with ``bar = (cmap, vmin, vmax, unit)``, a colour bar below labelled with its range."""
    import matplotlib

    body = _fit_width(tile, width)
    strip = 16
    scale = 0.38
    head = np.full((strip, width, 3), 255, np.uint8)
    _text(head, title, 3, strip - 4, scale)
    parts = [head, body]
    if bar is not None:
        cmap, vmin, vmax, unit = bar
        ramp = np.linspace(0.0, 1.0, width)[None, :].repeat(6, 0)
        colours = (matplotlib.colormaps[cmap](ramp)[..., :3] * 255).astype(np.uint8)
        labels = np.full((strip, width, 3), 255, np.uint8)
        _text(labels, f"{vmin:g}", 2, strip - 4, scale)
        _text(labels, f"{vmax:g} {unit}".strip(), width - 2, strip - 4, scale, right=True)
        parts += [colours, labels]
    else:
        parts += [np.full((6 + strip, width, 3), 255, np.uint8)]
    return np.concatenate(parts, axis=0)


def tile_legends(
    tiles: Mapping[str, np.ndarray],
    depth_range: Sequence[float] = (0.2, 5.0),
    error_range: float = 0.5,
    uncertainty_max: float | None = None,
    cmap: str = "turbo",
) -> dict[str, tuple[str, tuple[str, float, float, str] | None]]:
    """``name -> (title, colour bar)`` for the tiles of :func:`depth_panels`."""
    lo, hi = float(depth_range[0]), float(depth_range[1])
    bars: dict[str, tuple[str, float, float, str] | None] = {
        "rgb": None,
        "prior": (cmap, lo, hi, "m (rel.)"),
        "ga": (cmap, lo, hi, "m"),
        "pred": (cmap, lo, hi, "m"),
        "depth": (cmap, lo, hi, "m"),
        "gt": (cmap, lo, hi, "m"),
        "scaffold": ("viridis", 0.0, 1.0, ""),
        "error": ("coolwarm", -error_range, error_range, "m"),
        "uncertainty": ("magma", 0.0, uncertainty_max or 1.0, "m"),
    }
    return {k: (TILE_TITLES.get(k, k), bars.get(k)) for k in tiles}


def annotated_row(
    tiles: Mapping[str, np.ndarray],
    legends: Mapping[str, tuple[str, tuple[str, float, float, str] | None]],
    width: int = 192,
    pad: int = 2,
) -> np.ndarray:
    """One panel row: every tile with its column title and colour bar (:func:`annotate_tile`)."""
    annotated = {
        k: annotate_tile(t, legends.get(k, (k, None))[0], legends.get(k, (k, None))[1], width)
        for k, t in tiles.items()
    }
    return tile_row(annotated, pad)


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
