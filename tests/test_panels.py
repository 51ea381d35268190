"""Dashboard / preview panels as people read them: column titles and colour bars with ranges
and units, a depth-like prior (near has the depth tiles' colour), an uncertainty range that is
not saturated, validation rows from spread-out frames, and smaller files."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from vimd.workflow.callbacks import DepthImageLogger
from vimd.workflow.visualisation import (
    annotate_tile,
    annotated_row,
    colorize,
    depth_panels,
    nice_ceil,
    prior_as_depth,
    stack_rows,
    tile_legends,
    tile_row,
    uncertainty_range,
)

H, W = 240, 320


def _sample(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    gt = torch.linspace(0.3, 4.8, W).repeat(H, 1)[None]
    return {
        "image": torch.rand(3, H, W, generator=g),
        "rel_inv": 3.0 / gt + 1.0,  # an affine function of the true inverse depth
        "ga_depth": gt * 1.1,
        "scaffold": torch.rand(1, H, W, generator=g),
        "pred_depth": gt * 1.05,
        "gt_depth": gt,
        "gt_valid": torch.ones(1, H, W),
        "uncertainty": 2.0 * torch.rand(1, H, W, generator=g),  # well above the old 0.5 cap
    }


def test_tiles_carry_titles_and_colour_bars() -> None:
    tile = colorize(np.linspace(0.2, 5.0, 64)[None].repeat(48, 0), 0.2, 5.0)
    out = annotate_tile(tile, "GA depth", ("turbo", 0.2, 5.0, "m"), width=192)
    assert out.shape[1] == 192 and out.shape[0] > 192 * 48 // 64
    title = out[:16]
    assert (title < 128).any() and (title > 250).mean() > 0.7  # dark text on white
    bar = out[-22:-16]  # the colour bar strip: the colormap's ramp, left (0.2 m) to right (5 m)
    expect = colorize(np.linspace(0.2, 5.0, 192)[None].repeat(6, 0), 0.2, 5.0)
    assert np.abs(bar.astype(int) - expect.astype(int)).max() <= 1
    labels = out[-16:]
    assert (labels[:, :40] < 128).any() and (labels[:, -60:] < 128).any()  # "0.2" and "5 m"

    tiles = depth_panels(_sample())
    legends = tile_legends(tiles, uncertainty_max=2.0)
    assert [legends[k][0] for k in ("rgb", "prior", "gt", "error", "uncertainty")] == [
        "RGB",
        "prior (relative)",
        "ground truth",
        "error pred-GT",
        "uncertainty b",
    ]
    assert legends["gt"][1] == ("turbo", 0.2, 5.0, "m")
    assert legends["error"][1] == ("coolwarm", -0.5, 0.5, "m")
    assert legends["uncertainty"][1] == ("magma", 0.0, 2.0, "m")
    assert legends["rgb"][1] is None
    row = annotated_row(tiles, legends, width=192)
    assert row.shape[1] == len(tiles) * 192 + (len(tiles) - 1) * 2


def test_prior_is_shown_depth_like() -> None:
    s = _sample()
    depth_like = prior_as_depth(s["rel_inv"])
    gt = s["gt_depth"][0].numpy()
    # Monotone in depth: near stays near, far stays far (it was a reversed inverse-depth ramp).
    col = depth_like[0]
    assert (np.diff(col) >= -1e-6).all()
    assert depth_like[gt < 0.5].max() < 0.6 and depth_like[gt > 4.5].min() > 3.5
    tiles = depth_panels(s)
    # Where on the shared depth colormap each tile's near (left) and far (right) pixels sit:
    # the prior's near has the depth tiles' near colour, its far their far colour.
    lut = colorize(np.linspace(0.0, 1.0, 256)[None], 0.0, 1.0).reshape(-1, 3).astype(int)

    def position(rgb: np.ndarray) -> float:
        return float(np.argmin(((lut - rgb.astype(int)) ** 2).sum(-1)) / 255)

    for name in ("prior", "gt", "ga"):
        assert position(tiles[name][H // 2, 2]) < 0.1, name
        assert position(tiles[name][H // 2, -3]) > 0.85, name
    # Mid-range too (2.5 m), for a scene spanning the depth range: a min-max map of the inverse
    # depth (the former prior tile) put it at 0.96 of the colormap, almost "far".
    full = torch.linspace(0.2, 5.0, W).repeat(H, 1)[None]
    t = depth_panels({"rel_inv": 3.0 / full + 1.0, "gt_depth": full})
    mid = int(np.argmin(np.abs(full[0, 0].numpy() - 2.5)))
    assert abs(position(t["prior"][H // 2, mid]) - position(t["gt"][H // 2, mid])) < 0.08


def test_uncertainty_range_is_not_saturated() -> None:
    s = _sample()
    u = s["uncertainty"]
    u_max = uncertainty_range(u)
    assert u_max == 2.0 and nice_ceil(0.37) == 0.5 and nice_ceil(1.2) == 2.0
    tiles = depth_panels(s)
    top = colorize(np.array([[u_max]]), 0.0, u_max, "magma")[0, 0]
    saturated = (np.abs(tiles["uncertainty"].astype(int) - top.astype(int)).sum(-1) == 0).mean()
    assert saturated < 0.02  # the fixed 0-0.5 m range painted ~75 % of this map at its maximum


def test_validation_rows_come_from_spread_out_batches() -> None:
    cb = DepthImageLogger(val_batches=4)
    assert cb.val_plan(12, 2) == {0: [0], 4: [0], 7: [0], 11: [0]}
    assert cb.val_plan(2, 4) == {0: [0, 2], 1: [1, 3]}
    assert DepthImageLogger(val_batches=0).val_plan(12, 2) == {}


def test_panels_are_smaller_than_before() -> None:
    rows_old, rows_new = [], []
    for seed in range(4):
        tiles = depth_panels(_sample(seed))
        rows_old.append(tile_row(tiles))  # the former layout: native-size tiles, no legends
        rows_new.append(annotated_row(tiles, tile_legends(tiles, uncertainty_max=2.0)))
    size = {}
    for name, rows, level in (("old", rows_old, 1), ("new", rows_new, 9)):
        ok, png = cv2.imencode(".png", stack_rows(rows), [cv2.IMWRITE_PNG_COMPRESSION, level])
        size[name] = len(png)
    assert size["new"] < 0.6 * size["old"], size
