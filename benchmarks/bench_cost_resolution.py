"""What can the refiner's multi-view cost resolve? Cost curves at the ground-truth depth.

For test frames of a synthetic world (exact depth and poses are known) every target pixel's
cost is evaluated at inverse-depth factors 0.6 ... 1.4 of its *true* inverse depth, with the
VIO poses the refiner gets (``--poses vio``) or the ground-truth ones (``--poses gt``). Printed
per cost:

* ``hit``: the fraction of valid cells whose lowest cost lies within 5 % of the truth (factor
  0.95, 1.0 or 1.05; chance is 3/13 = 0.23): how often a single cell resolves depth;
* ``seen``: the fraction of the cells (with ``--depth-range``, of those at that true depth)
  that both references see at every factor, the cells the two columns above are taken over;
* the mean cost curve over all cells (a minimum at 1.0 means the cost is unbiased; its depth
  at +-10 % tells how much signal a GRU step gets).

The costs: ``patch@native`` / ``patch@work`` / ``patch@stride4`` (:func:`vimd.models.
cost_volume.patch_descriptors` at the native size, the working size and a quarter of it) and
``features@stride4`` (the refiner's ResNet-18 feature encoder, random weights or ``--weights``,
a state dict of :class:`vimd.models.features.FeatureEncoder`). The reference baselines and
the VIO relative-pose error of the frames are printed first.

    python benchmarks/bench_cost_resolution.py --data synthetic_large --min-translation 0.10
    python benchmarks/bench_cost_resolution.py --data synthetic_large --min-translation 0.03
    python benchmarks/bench_cost_resolution.py --data synthetic_ood_noise --depth-range 0 1 \
        --poses gt

``--sweep`` adds the upper bound of what the cost can do for the refiner without learning: a
windowed plane sweep around GA x robust scaffold (the refiner's start). The patch cost at the
working size is evaluated at inverse-depth factors 0.8 ... 1.25 of the scaffold, averaged over
a ``w x w`` window, and each cell takes the factor of lowest cost (smoothed, upsampled); the
printed iMAE ratio to the scaffold says how much a perfect use of the cost would gain with
VIO poses and with exact ones.

``--pose-prior DEG M`` (repeatable) adds sweeps with the VIO poses aligned photometrically to
the start depth (the refiner's ``pose_refinement``) and prints their pose errors;
``--alignment-depths`` also aligns them with the true depth and with the sweep's own depth:

    python benchmarks/bench_cost_resolution.py --frames 32 --sweep 9 --pose-prior 0.5 0.02 \
        --pose-prior 0.25 0.005

Measured (docs/notes/accuracy_benchmark_2026-12-17.md; pose refinement in -12-22.md, section
4): at 0.03 m keyframes the VIO pose error is 11 % of the baseline and no cost resolves depth
better than chance; at 0.10 m the patch cost at the 128x160 working size finds the truth within
5 % for 52 % of the pixels with exact poses (34 % with VIO poses), the stride-4 features 27 %
(chance 23 %).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from hydra.utils import instantiate
from scipy.spatial.transform import Rotation

from vimd.models.cost_volume import PATCH_CHANNELS, patch_descriptors
from vimd.models.features import FeatureEncoder
from vimd.ops.geometry import scale_intrinsics, warp
from vimd.ops.pose_refinement import refine_relative_poses
from vimd.workflow.runtime import compose_config

FACTORS = (0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15, 1.2, 1.3, 1.4)
NEAR_TRUTH = {0.95, 1.0, 1.05}


def pose_errors(samples: list[dict], what: str = "VIO") -> str:
    """Baselines and ``T_ref_tgt``-vs-ground-truth relative-pose errors of the references."""
    base, err_t, err_r = [], [], []
    for s in samples:
        for T, G in zip(s["T_ref_tgt"].double(), s["T_ref_tgt_gt"].double(), strict=True):
            base.append(float(G[:3, 3].norm()))
            err_t.append(float((T[:3, 3] - G[:3, 3]).norm()))
            rot = (T[:3, :3] @ G[:3, :3].T).numpy()
            err_r.append(float(np.degrees(Rotation.from_matrix(rot).magnitude())))
    b, t, r = map(np.array, (base, err_t, err_r))
    cm = np.percentile(b, [10, 50, 90]) * 100
    return (
        f"reference baselines: median {cm[1]:.1f} cm (p10 {cm[0]:.1f}, p90 {cm[2]:.1f}); "
        f"{what} relative-pose error: translation median "
        f"{np.median(t) * 100:.2f} cm = {np.median(t / b):.1%} of the baseline, rotation median "
        f"{np.median(r):.3f} deg (p90 {np.percentile(r, 90):.3f})"
    )


def cost_curves(
    desc: torch.Tensor, inv: torch.Tensor, gt_valid: torch.Tensor, K: torch.Tensor, T: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-cell costs ``(F, n)`` at every factor, over the cells valid at all of them.

    Args:
        desc: ``(1 + R, C, h, w)`` target then reference descriptors.
        inv: ``(1, 1, h, w)`` true inverse depth at that size; ``gt_valid`` its validity.
        K: ``(1, 3, 3)`` intrinsics at that size; ``T``: ``(R, 4, 4)`` target-to-reference.
    """
    costs, ok = [], gt_valid.clone()
    for factor in FACTORS:
        per_ref = []
        for r in range(T.shape[0]):
            warped, valid = warp(desc[1 + r : 2 + r], inv * factor, K, T[r : r + 1])
            sim = F.cosine_similarity(desc[:1], warped, dim=1, eps=1e-6)[:, None]
            per_ref.append(1.0 - sim)
            ok &= valid > 0
        costs.append(torch.stack(per_ref).mean(0))
    cost = torch.cat(costs, dim=1)[0]  # (F, h, w)
    return cost[:, ok[0, 0]], ok


SWEEP_FACTORS = (0.8, 0.85, 0.9, 0.93, 0.96, 1.0, 1.04, 1.08, 1.12, 1.18, 1.25)


def sweep_factor_field(
    desc: torch.Tensor, inv: torch.Tensor, K: torch.Tensor, T: torch.Tensor, window: int
) -> torch.Tensor:
    """Per-cell inverse-depth factor ``(1, 1, h, w)`` of lowest window-averaged patch cost.

    Args:
        desc: ``(1 + R, C, h, w)`` target then reference descriptors; ``inv (1, 1, h, w)`` the
            inverse depth swept around; ``K (1, 3, 3)``; ``T (R, 4, 4)`` target-to-reference.
    """
    costs, counts = [], []
    for factor in SWEEP_FACTORS:
        cost_sum, valid_sum = torch.zeros_like(inv), torch.zeros_like(inv)
        for r in range(T.shape[0]):
            warped, valid = warp(desc[1 + r : 2 + r], inv * factor, K, T[r : r + 1])
            sim = F.cosine_similarity(desc[:1], warped, dim=1, eps=1e-6)[:, None]
            cost_sum += (1.0 - sim) * valid
            valid_sum += valid
        costs.append(cost_sum)
        counts.append(valid_sum)
    pad = window // 2
    num = F.avg_pool2d(torch.cat(costs, 1), window, 1, pad, count_include_pad=False)
    den = F.avg_pool2d(torch.cat(counts, 1), window, 1, pad, count_include_pad=False)
    # A cell takes a factor only where every hypothesis was seen by a reference.
    seen = (den > 0.5).all(dim=1, keepdim=True)
    best = torch.tensor(SWEEP_FACTORS)[(num / den.clamp_min(1e-6)).argmin(dim=1, keepdim=True)]
    log_factor = torch.where(seen, best, torch.ones_like(best)).log()
    return F.avg_pool2d(log_factor, 9, 1, 4, count_include_pad=False).exp()


def aligned_poses(
    grey: torch.Tensor,
    inv: torch.Tensor,
    K: torch.Tensor,
    T_vio: torch.Tensor,
    rotation_deg: float,
    translation_m: float,
) -> torch.Tensor:
    """``T_vio (R, 4, 4)`` aligned to the target (``grey (1 + R, 1, h, w)``: target first) with
    the inverse depth ``inv (1, 1, h, w)``, as the refiner's pose alignment does."""
    return refine_relative_poses(
        grey[:1],
        grey[None, 1:],
        inv,
        K,
        T_vio[None],
        iterations=5,
        prior_rotation_deg=rotation_deg,
        prior_translation_m=translation_m,
    )[0]


def sweep_report(
    samples: list[dict],
    work: tuple[int, int],
    windows: list[int],
    pose_priors: list[tuple[float, float]],
    alignment_depths: bool = False,
) -> None:
    """iMAE of GA x robust scaffold and of its windowed sweep (VIO, exact and refined poses).

    ``pose_priors``: ``(rotation deg, translation m)`` priors of
    :func:`vimd.ops.pose_refinement.refine_relative_poses`, each a row with the VIO poses
    aligned to the start depth as the refiner's ``pose_refinement`` does (5 steps on the
    descriptors' centre channel); their pose errors are printed too. ``alignment_depths``
    adds, per prior, the alignment with the true depth (how much a better depth would make
    the poses better) and with the depth of the first window's sweep (aligning again after
    the cost has moved the start).
    """
    from vimd.ops.alignment import SparseAligner
    from vimd.ops.metrics import compute_depth_metrics

    aligner = SparseAligner("ls", 0.2, 5.0, 0.1, 8.0, outlier_threshold=0.25)
    imae: dict[str, list[float]] = {}
    refined: dict[str, list[dict]] = {}
    centre = PATCH_CHANNELS // 2
    for s in samples:
        b = {k: v[None] for k, v in s.items() if torch.is_tensor(v)}
        aligned = aligner(b["rel_depth"], b["sparse_depth"], b["sparse_valid"])
        base = aligned.ga_inv * aligned.scaffold_raw
        native = tuple(base.shape[-2:])

        def score(name: str, inv_depth: torch.Tensor, b: dict = b) -> None:
            m = compute_depth_metrics(1.0 / inv_depth, b["gt_depth"], valid=b["gt_valid"])
            imae.setdefault(name, []).append(float(m["imae"][0]))

        score("GA x robust scaffold", base)
        images = torch.cat([b["image"], b["ref_images"][0]], 0)
        desc = patch_descriptors(F.interpolate(images, size=work, mode="bilinear", antialias=True))
        K = scale_intrinsics(b["K"], native, work)
        inv = F.interpolate(base, size=work, mode="area")
        poses = {"vio": s["T_ref_tgt"], "gt": s["T_ref_tgt_gt"]}
        grey = desc[:, centre : centre + 1]
        for rotation_deg, translation_m in pose_priors:
            prior = f"{rotation_deg:g} deg/{translation_m:g} m"
            args = (K, s["T_ref_tgt"], rotation_deg, translation_m)
            first = aligned_poses(grey, inv, *args)
            runs = {f"refined {prior}": first}
            if alignment_depths:
                true_inv = torch.where(
                    b["gt_valid"].bool(), 1.0 / b["gt_depth"].clamp_min(0.1), base
                )
                true_work = F.interpolate(true_inv, size=work, mode="area")
                runs[f"refined {prior}, true depth"] = aligned_poses(grey, true_work, *args)
                swept = inv * sweep_factor_field(desc, inv, K, first, windows[0])
                runs[f"refined {prior}, sweep depth"] = aligned_poses(grey, swept, *args)
            for name, T in runs.items():
                poses[name] = T
                refined.setdefault(name, []).append(
                    {"T_ref_tgt": T, "T_ref_tgt_gt": s["T_ref_tgt_gt"]}
                )
        for pose_name, T in poses.items():
            for w in windows:
                field = sweep_factor_field(desc, inv, K, T, w)
                up = F.interpolate(field, size=native, mode="bilinear", align_corners=False)
                score(f"sweep {w}x{w}, {pose_name} poses", base * up)
    ref = np.nanmean(imae["GA x robust scaffold"])
    print(
        f"\nwindowed sweep around GA x robust scaffold ({len(samples)} frames, {work[0]}x{work[1]})"
    )
    for name, values in imae.items():
        print(f"{name:42s} iMAE {np.nanmean(values):7.2f}   x{np.nanmean(values) / ref:.3f}")
    for name, pairs in refined.items():
        print(pose_errors(pairs, what=name))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="synthetic_large")
    p.add_argument("--min-translation", type=float, default=0.10)
    p.add_argument("--frames", type=int, default=24, help="test frames, spread over the split")
    p.add_argument("--working-hw", type=int, nargs=2, default=(128, 160))
    p.add_argument("--poses", choices=("vio", "gt"), default="vio")
    p.add_argument("--weights", type=Path, default=None, help="FeatureEncoder state dict")
    p.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        default=None,
        metavar=("NEAR", "FAR"),
        help="only the cells whose true depth (m) is in [NEAR, FAR), e.g. 0 1 for near surfaces",
    )
    p.add_argument(
        "--sweep", type=int, nargs="*", default=None, metavar="W", help="sweep windows (e.g. 9 17)"
    )
    p.add_argument(
        "--pose-prior",
        type=float,
        nargs=2,
        action="append",
        default=None,
        metavar=("DEG", "M"),
        help="with --sweep: also sweep with VIO poses refined under this prior (repeatable)",
    )
    p.add_argument(
        "--alignment-depths",
        action="store_true",
        help="with --pose-prior: also align with the true depth and with the sweep's depth",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = compose_config(
        "train", [f"data={args.data}", f"data.min_translation={args.min_translation}"]
    )
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    ds = dm.test_dataloader().dataset
    idx = np.linspace(0, len(ds) - 1, min(args.frames, len(ds))).astype(int)
    samples = [ds[int(i)] for i in idx]
    if "T_ref_tgt_gt" not in samples[0]:
        raise SystemExit(f"{args.data}: the samples have no ground-truth poses (T_ref_tgt_gt)")
    torch.manual_seed(0)
    fnet = FeatureEncoder(64, "resnet18", None).eval()
    if args.weights is not None:
        fnet.load_state_dict(torch.load(args.weights, map_location="cpu", weights_only=True))
    print(
        f"{args.data}, min_translation {args.min_translation} m, {len(samples)} frames, "
        f"{args.poses} poses"
    )
    print(pose_errors(samples))
    work = tuple(args.working_hw)
    sizes = {"patch@native": None, "patch@work": work, "patch@stride4": None}
    sizes["patch@stride4"] = (work[0] // 4, work[1] // 4)
    results: dict[str, dict[str, list]] = {}
    for s in samples:
        images = torch.cat([s["image"][None], s["ref_images"]], 0)
        native = tuple(images.shape[-2:])
        T = s["T_ref_tgt_gt"] if args.poses == "gt" else s["T_ref_tgt"]
        inv_native = 1.0 / s["gt_depth"][None].clamp_min(1e-3)
        valid_native = s["gt_valid"][None].float()
        for name in [*sizes, "features@stride4"]:
            if name == "features@stride4":
                x = F.interpolate(images, size=work, mode="bicubic", antialias=True).clamp(0, 1)
                with torch.no_grad():
                    desc = fnet(x)
            else:
                hw = sizes[name] or native
                x = F.interpolate(images, size=hw, mode="bilinear", antialias=True)
                desc = patch_descriptors(x)
            hw = tuple(desc.shape[-2:])
            K = scale_intrinsics(s["K"][None], native, hw)
            inv = F.interpolate(inv_native, size=hw, mode="area")
            valid = F.interpolate(valid_native, size=hw, mode="area") > 0.99
            if args.depth_range is not None:
                near, far = args.depth_range
                depth = 1.0 / inv.clamp_min(1e-6)
                valid &= (depth >= near) & (depth < far)
            cost, seen = cost_curves(desc, inv, valid, K, T)
            entry = results.setdefault(name, {"hit": [], "curve": [], "cells": [0, 0]})
            entry["cells"][0] += int(valid.sum())
            entry["cells"][1] += int(seen.sum())
            if cost.shape[1] == 0:
                continue
            best = torch.tensor(FACTORS)[cost.argmin(dim=0)]
            hit = torch.isin(best, torch.tensor(sorted(NEAR_TRUTH))).float().mean()
            entry["hit"].append(float(hit))
            entry["curve"].append(cost.mean(dim=1).numpy())
    print(
        f"{'cost':18s} {'hit':>6s} {'seen':>6s}   mean cost at factors "
        + " ".join(f"{f:.2f}" for f in FACTORS)
    )
    for name, r in results.items():
        if not r["curve"]:
            print(f"{name:18s} no cell seen by the references at every factor")
            continue
        curve = np.mean(r["curve"], axis=0)
        seen = r["cells"][1] / max(r["cells"][0], 1)
        print(
            f"{name:18s} {np.mean(r['hit']):6.3f} {seen:6.3f}   "
            + " ".join(f"{v:.3f}" for v in curve)
        )
    print(f"(hit chance {len(NEAR_TRUTH) / len(FACTORS):.2f})")
    if args.sweep is not None:
        priors = [tuple(p) for p in args.pose_prior or []]
        sweep_report(samples, work, args.sweep or [9], priors, args.alignment_depths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
