"""Where do a checkpoint's iterations help or hurt? iMAE at 0 and K iterations, broken down.

For one checkpoint and one world's test split, every valid ground-truth pixel's inverse-depth
error (1/km) at 0 and at K refinement iterations, grouped three ways:

* per sequence (the sequence folder of each test frame);
* per ground-truth depth bin (m): near surfaces dominate iMAE, far ones are where a 0.10 m
  baseline leaves the multi-view cost no parallax;
* per 3x3 patch norm of the target image (the texture the patch cost matches on);
* per number of references that see the pixel (its true depth moved with the exact poses
  lands inside the reference image): where none does, the cost carries no evidence and the
  update moves the pixel on context alone. Needs the ground-truth poses (synthetic worlds);
* the last two crossed: nearer or farther than 1 m, by references seeing the pixel;
* per scene family and per monocular-prior error family of the sequence, crossed with coarse
  depth bins (the generator's draws, read from the ``world.json`` that ``vimd-synth
  --randomize`` writes next to each sequence; absent elsewhere, and then these rows are empty).
  A sequence with several prior families counts in each of them.

``--start ga`` compares the K-iteration prediction with the GA baseline instead of the model's
0 iterations: the "0 it" columns are then GA's own error and bias, e.g. where the global fit
leaves near surfaces too far (its regression to the mean) in one world and not in another.

Each row prints the fraction of pixels, the pixel-mean iMAE at 0 and K iterations,
``delta``: the bin's share of the change of the overall pixel-mean iMAE (the deltas of one
grouping sum to the total change), so the rows that make the iterations hurt stand out, and
``bias``: the mean signed inverse-depth error (prediction - truth, 1/km; positive = too near)
at 0 and K iterations, which tells a push in one direction from noise. The
model is rebuilt from the checkpoint's own config (:func:`vimd.workflow.runs.load_model`).

    python benchmarks/bench_error_breakdown.py --data synthetic_ood_noise

``--ckpt`` defaults to the VIMD run of ``benchmarks/bench_accuracy.py``'s default ``--out``
(which ``make bench`` runs first).

Measured in docs/notes/accuracy_benchmark_2026-12-22.md.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from functools import cache
from pathlib import Path

import torch
from hydra.utils import instantiate

from vimd.models.cost_volume import patch_descriptors
from vimd.ops.geometry import warp
from vimd.workflow.runs import load_model
from vimd.workflow.runtime import compose_config, ensure_hydra_config

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CKPT = REPO / "logs" / "bench_accuracy" / "runs" / "vimd" / "checkpoints" / "last.ckpt"
DEPTH_BINS_M = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, float("inf"))
PATCH_NORM_BINS = (0.0, 0.01, 0.02, 0.04, 0.08, 0.16, float("inf"))
COARSE_DEPTH_BINS_M = (0.0, 1.0, 2.0, 4.0, float("inf"))


def _bin_label(edges: tuple[float, ...], i: int) -> str:
    return f"[{edges[i]:g}, {edges[i + 1]:g})"


def _sequence(path: str) -> str:
    """``.../data/<sequence>/image/<frame>.png`` -> ``<sequence>``."""
    parts = Path(path).parts
    return parts[-3] if len(parts) >= 3 else path


def binned(
    values: torch.Tensor, valid: torch.Tensor, edges: tuple[float, ...]
) -> list[tuple[str, torch.Tensor]]:
    """``(label, mask)`` per bin ``[edges[b], edges[b + 1])`` of ``values``, within ``valid``."""
    return [
        (_bin_label(edges, b), valid & (values >= edges[b]) & (values < edges[b + 1]))
        for b in range(len(edges) - 1)
    ]


@cache
def sequence_world(image_path: str) -> tuple[str, tuple[str, ...]] | None:
    """``.../<sequence>/image/<frame>.png`` -> the sequence's scene family and prior-error
    families from ``<sequence>/world.json`` (``None`` where the file is absent)."""
    path = Path(image_path).parents[1] / "world.json"
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
        return str(info["family"]), tuple(str(f) for f in info["prior_families"])
    except (ValueError, KeyError, TypeError) as err:
        raise SystemExit(
            f"bench_error_breakdown.py: {path}: not a vimd-synth world.json ({err})"
        ) from err


class Breakdown:
    """Per group label: sums of the 0- and K-iteration errors, absolute and signed, and the
    pixel count."""

    def __init__(self) -> None:
        self.sums: dict[str, list[float]] = defaultdict(lambda: [0.0] * 5)

    def add(self, label: str, e0: torch.Tensor, ek: torch.Tensor) -> None:
        """``e0``, ``ek``: the group's signed errors (prediction - truth) at 0 and K it."""
        s = self.sums[label]
        s[0] += float(e0.abs().sum())
        s[1] += float(ek.abs().sum())
        s[2] += float(e0.sum())
        s[3] += float(ek.sum())
        s[4] += float(e0.numel())

    def rows(self, iters: int, start: str = "0 it") -> list[str]:
        """Markdown rows; ``start`` names what the K iterations are compared with."""
        total = sum(s[4] for s in self.sums.values())
        out = [
            f"| group | pixels | iMAE {start} | iMAE {iters} it | delta | bias {start} | "
            f"bias {iters} it |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        labelled = [(label, s) for label, s in self.sums.items() if s[4]]
        all_sums = [sum(s[i] for s in self.sums.values()) for i in range(5)]
        for label, (a0, ak, b0, bk, n) in [*labelled, ("all", all_sums)]:
            out.append(
                f"| {label} | {n / total:.3f} | {a0 / n:.2f} | {ak / n:.2f} | "
                f"{(ak - a0) / total:+.2f} | {b0 / n:+.2f} | {bk / n:+.2f} |"
            )
        return out


def references_seeing(inv_depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """How many references see each target pixel: ``(B, 1, H, W)`` inverse depth, ``(B, 3, 3)``
    intrinsics and ``(B, R, 4, 4)`` target-to-reference poses -> ``(B, 1, H, W)`` counts."""
    count = torch.zeros_like(inv_depth)
    for r in range(T.shape[1]):
        count += warp(inv_depth, inv_depth, K, T[:, r])[1]
    return count


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--ckpt", type=Path, default=DEFAULT_CKPT, help=f"a training run's .ckpt ({DEFAULT_CKPT})"
    )
    p.add_argument("--data", default="synthetic_ood_noise", help="data config (a test split)")
    p.add_argument("--iters", type=int, default=3, help="iterations compared with 0")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--start",
        choices=("model", "ga"),
        default="model",
        help="what K iterations are compared with: the model's 0 iterations or GA",
    )
    p.add_argument(
        "overrides",
        nargs="*",
        help="more eval.py overrides (data.* and model.* keys, e.g. model.use_gt_poses=true)",
    )
    args = p.parse_args(argv)
    if not args.ckpt.is_file():
        raise SystemExit(
            f"bench_error_breakdown.py: --ckpt {args.ckpt}: no such file (train one with "
            "benchmarks/bench_accuracy.py or python train.py experiment=synthetic_benchmark)"
        )
    torch.set_num_threads(args.threads)
    cfg = compose_config("eval", [f"data={args.data}", "logger=none", *args.overrides])
    ensure_hydra_config(cfg)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    model, _ = load_model(
        args.ckpt, composed=cfg, overrides=args.overrides, who="bench_error_breakdown.py"
    )
    model.eval()
    groups = {
        "sequence": Breakdown(),
        "depth (m)": Breakdown(),
        "patch norm": Breakdown(),
        "references seeing the pixel": Breakdown(),
        "depth x references seeing the pixel": Breakdown(),
        "scene family x depth (m)": Breakdown(),
        "prior family x depth (m)": Breakdown(),
    }
    with torch.no_grad():
        for batch in dm.test_dataloader():
            out0 = model.forward_batch(batch, iters=0)
            pred0 = out0.ga_inv if args.start == "ga" else out0.prediction.final_inv_depth
            predk = model.forward_batch(batch, iters=args.iters).prediction.final_inv_depth
            gt, valid = batch["gt_depth"], batch["gt_valid"].bool()
            inv_gt = 1.0 / gt.clamp_min(1e-6)
            e0 = (pred0 - inv_gt) * 1000.0
            ek = (predk - inv_gt) * 1000.0
            norm = patch_descriptors(batch["image"]).norm(dim=1, keepdim=True)
            paths = list((batch.get("meta") or {}).get("image_path") or [])
            for i in range(gt.shape[0]):
                v = valid[i]
                label = _sequence(str(paths[i])) if i < len(paths) else "?"
                groups["sequence"].add(label, e0[i][v], ek[i][v])
                world = sequence_world(str(paths[i])) if i < len(paths) else None
                if world is None:
                    continue
                for depth, m in binned(gt[i], v, COARSE_DEPTH_BINS_M):
                    groups["scene family x depth (m)"].add(
                        f"{world[0]}, {depth}", e0[i][m], ek[i][m]
                    )
                    for family in world[1]:
                        groups["prior family x depth (m)"].add(
                            f"{family}, {depth}", e0[i][m], ek[i][m]
                        )
            for key, values, edges in (
                ("depth (m)", gt, DEPTH_BINS_M),
                ("patch norm", norm, PATCH_NORM_BINS),
            ):
                for label, m in binned(values, valid, edges):
                    groups[key].add(label, e0[m], ek[m])
            if "T_ref_tgt_gt" in batch:
                seen = references_seeing(inv_gt, batch["K"], batch["T_ref_tgt_gt"])
                for n in range(batch["T_ref_tgt_gt"].shape[1] + 1):
                    m = valid & (seen == n)
                    groups["references seeing the pixel"].add(f"{n}", e0[m], ek[m])
                    for name, side in (("< 1 m", gt < 1.0), (">= 1 m", gt >= 1.0)):
                        cross = groups["depth x references seeing the pixel"]
                        cross.add(f"{name}, {n}", e0[m & side], ek[m & side])
    start = "GA" if args.start == "ga" else "0 it"
    print(f"{args.ckpt} on {args.data} (test split), {start} vs {args.iters} it, 1/km")
    for name, breakdown in groups.items():
        print(f"\n{name}\n")
        print("\n".join(breakdown.rows(args.iters, start)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
