"""Shared builders and checks of the data tests: one ``make_dm`` for every dataset format and
the photometric warp check that VOID, TartanAir, AR Table and the VIO tests all assert."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch

from vimd.ops.geometry import warp
from vimd.preparation.ar_table import ARTableDataModule
from vimd.preparation.tartanair import TartanAirDataModule
from vimd.preparation.void import VoidDataModule

# Per format: the DataModule and the small-world options every test of it starts from.
DATAMODULES: dict[str, tuple[type[L.LightningDataModule], dict[str, Any]]] = {
    "void": (
        VoidDataModule,
        {"density": 150, "batch_size": 2, "min_translation": 0.05, "val_fraction": 0.5},
    ),
    "tartanair": (
        TartanAirDataModule,
        {
            "batch_size": 4,
            "min_translation": 0.05,
            "val_split": "none",
            "gt_min_depth": 0.1,
            "sparse_min_depth": 0.1,
        },
    ),
    # The synthetic bag has no camera-IMU time shift (the real calibration: 2.5 ms).
    "ar_table": (ARTableDataModule, {"time_shift": 0.0, "min_translation": 0.02, "batch_size": 4}),
}


def make_dm(kind: str, root: Path, **kw: Any) -> L.LightningDataModule:
    """The ``kind`` DataModule over ``root`` with the tests' defaults, overridden by ``kw``
    (TartanAir also needs ``prepared_root``, AR Table ``cache_root``)."""
    cls, defaults = DATAMODULES[kind]
    paths = {k: str(v) for k, v in kw.items() if isinstance(v, Path)}  # configs pass strings
    return cls(root=str(root), **(defaults | kw | paths))


def photometric_error(batch: dict, key: str = "T_ref_tgt_gt") -> tuple[float, float]:
    """Mean |warped ref - target| over valid pixels, and the same without warping."""
    gt, valid = batch["gt_depth"], batch["gt_valid"]
    inv = torch.where(valid, 1.0 / gt.clamp_min(1e-3), torch.zeros_like(gt))
    errs, base = [], []
    for r in range(batch["ref_images"].shape[1]):
        ref = batch["ref_images"][:, r]
        warped, ok = warp(ref, inv, batch["K"], batch[key][:, r])
        m = ok.bool() & valid
        errs.append((warped - batch["image"]).abs().mean(1, keepdim=True)[m].mean())
        base.append((ref - batch["image"]).abs().mean(1, keepdim=True)[m].mean())
    return float(torch.stack(errs).mean()), float(torch.stack(base).mean())


def assert_warp_consistent(batch: dict, key: str = "T_ref_tgt_gt") -> None:
    """Warping with GT depth + ``key`` poses beats no warp and a pose off by 5 cm.

    Relative thresholds: the synthetic textures (and so the interpolation error floor at these
    tiny sizes) may change, the geometry must not.
    """
    err, base = photometric_error(batch, key)
    wrong = dict(batch)
    wrong[key] = batch[key].clone()
    wrong[key][..., 0, 3] += 0.05
    assert err < 0.85 * base, (err, base)
    assert err < 0.8 * photometric_error(wrong, key)[0]
