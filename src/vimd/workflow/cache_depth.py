"""``vimd-prepare cache-depth``: run a depth backbone once over a dataset and cache its output.

Usage::

    vimd-prepare cache-depth backbone=dpt_hybrid data=void data.root=/data/void_release
    vimd-prepare cache-depth backbone=dpt_hybrid data=void --cache-root /scratch/priors
    vimd-prepare cache-depth backbone=dpt_hybrid model.backbone.input_hw=[224,384] data=synthetic

The arguments are Hydra overrides of ``conf/train.yaml`` (``backbone=X`` is short for
``model/backbone=X``), composed with the compose API exactly as ``train.py`` would, plus a few
flags. For every frame the data module indexes (``index_split`` of each split), the backbone's
relative inverse depth at the image's native resolution is written as float32 ``(H, W)``
``.npy`` to the path the data module will read it from — ``relative_depth/<ts>.npy`` beside
``image/``, or, with ``--cache-root`` (= ``data.relative_depth_root``), under that folder
mirroring the dataset's relative paths. Finished files are skipped (writes are atomic, so an
interrupted run leaves no half file); ``--overwrite`` recomputes them. Training then uses
``model/backbone=precomputed`` and never runs the frozen network again.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vimd.data.io import read_rgb
from vimd.workflow.runtime import compose_config, ensure_hydra_config

log = logging.getLogger(__name__)

DEFAULT_SPLITS = ("train", "test")


def translate_overrides(overrides: Sequence[str]) -> list[str]:
    """``backbone=X`` -> ``model/backbone=X``; ``backbone.k=v`` -> ``model.backbone.k=v``."""
    out = []
    for o in overrides:
        if o.startswith("backbone="):
            o = "model/" + o
        elif o.startswith("backbone."):
            o = "model." + o
        out.append(o)
    return out


def compose_cache_config(overrides: Sequence[str], config_name: str = "train") -> Any:
    """Compose ``conf/<config_name>.yaml`` with ``overrides`` as Hydra would and install it; this
    tool writes no run dir, so the working directory fills ``${hydra:runtime.*}``."""
    cwd = os.getcwd()
    cfg = compose_config(config_name, overrides, job_name="cache_depth", run_dir=cwd, cwd=cwd)
    ensure_hydra_config(cfg)
    return cfg


def _parse(argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(
        prog="vimd-prepare cache-depth",
        description="Run a depth backbone once over a dataset and cache relative_depth/*.npy.",
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        help="Hydra overrides of conf/train.yaml, e.g. backbone=dpt_hybrid data=void "
        "data.root=/data/void_release",
    )
    parser.add_argument(
        "--cache-root",
        default=None,
        help="write under this folder mirroring the dataset's relative paths "
        "(= data.relative_depth_root) instead of beside image/",
    )
    parser.add_argument(
        "--splits",
        default=",".join(DEFAULT_SPLITS),
        help="comma-separated splits to cache (default: train,test)",
    )
    parser.add_argument("--overwrite", action="store_true", help="recompute existing files")
    parser.add_argument(
        "--device", default="auto", help="torch device (default: cuda when available, else cpu)"
    )
    parser.add_argument("--limit", type=int, default=None, help="at most this many new files")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(list(argv))
    overrides = translate_overrides(args.overrides)
    if args.cache_root is not None:
        overrides.append(f"data.relative_depth_root={Path(args.cache_root).expanduser()}")
    return args, overrides


def _save_npy_atomic(path: Path, array: np.ndarray) -> None:
    """Write ``array`` to ``path`` via a temporary file, so a crash never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, array, allow_pickle=False)
    os.replace(tmp, path)


def collect_targets(datamodule: Any, splits: Sequence[str]) -> list[tuple[str, str]]:
    """``[(image_path, relative_depth_path), ...]`` of every indexed frame, each once."""
    if not hasattr(datamodule, "index_split"):
        raise TypeError(
            f"{type(datamodule).__name__} has no index_split(split); cache-depth needs a "
            "vimd.data.datamodule.VimdDataModule"
        )
    seen: dict[str, str] = {}
    for split in splits:
        for seq, frames in datamodule.index_split(split).items():
            for f in frames:
                if f.rel_depth_path is None:
                    raise ValueError(
                        f"{f.image_path} (sequence {seq}, split {split}): the data module gives "
                        "no relative-depth path for this frame"
                    )
                seen.setdefault(str(f.rel_depth_path), str(f.image_path))
    return [(img, rel) for rel, img in seen.items()]


def run_cache(
    backbone: torch.nn.Module,
    targets: Sequence[tuple[str, str]],
    device: torch.device,
    overwrite: bool = False,
    limit: int | None = None,
    progress: bool = True,
) -> dict[str, int]:
    """Compute and write the prior of each ``(image, out)`` pair; returns counts.

    The image is read as ``(H, W, 3)`` RGB in [0, 1] (:func:`vimd.data.io.read_rgb`), the
    backbone maps ``(1, 3, H, W)`` to ``(1, 1, H, W)``, and ``(H, W)`` float32 is saved.
    """
    from tqdm.auto import tqdm

    todo = [(i, o) for i, o in targets if overwrite or not Path(o).is_file()]
    skipped = len(targets) - len(todo)
    if limit is not None:
        todo = todo[: max(0, int(limit))]
    backbone.to(device).eval()
    written = 0
    with torch.inference_mode():
        for image_path, out_path in tqdm(
            todo, desc="cache-depth", unit="img", disable=not progress or None
        ):
            rgb = read_rgb(image_path)
            x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))[None].to(device)
            rel = backbone.predict({"image": x})
            if rel.shape != (1, 1, *rgb.shape[:2]):
                raise RuntimeError(
                    f"{image_path}: backbone returned {tuple(rel.shape)}, expected "
                    f"(1, 1, {rgb.shape[0]}, {rgb.shape[1]})"
                )
            arr = rel[0, 0].float().cpu().numpy()
            if not np.isfinite(arr).all():
                raise FloatingPointError(f"{image_path}: the backbone produced NaN/inf")
            _save_npy_atomic(Path(out_path), arr.astype(np.float32))
            written += 1
    return {"total": len(targets), "written": written, "skipped": skipped}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vimd-prepare cache-depth [overrides] [flags]``; returns an exit code."""
    from hydra.utils import instantiate

    args, overrides = _parse(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = compose_cache_config(overrides)
    if "backbone" not in cfg.model:
        raise KeyError("the composed config has no model.backbone; pass backbone=<name>")
    if str(cfg.model.backbone.get("_target_", "")).endswith("PrecomputedBackbone"):
        raise ValueError(
            "cache-depth needs a backbone that runs a network (backbone=dpt_hybrid or "
            "backbone=timm_dpt); model/backbone=precomputed only reads the cache"
        )
    if cfg.get("seed") is not None:
        # Makes randomly initialised backbones (tests, from-scratch runs) reproducible.
        torch.manual_seed(int(cfg.seed))
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    device = torch.device(
        ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    )
    backbone = instantiate(cfg.model.backbone)
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    targets = collect_targets(datamodule, splits)
    counts = run_cache(
        backbone,
        targets,
        device,
        overwrite=args.overwrite,
        limit=args.limit,
        progress=not args.no_progress,
    )
    log.info(
        "cache-depth: %d frames, %d written, %d already cached (backbone %s, splits %s)",
        counts["total"],
        counts["written"],
        counts["skipped"],
        cfg.model.backbone._target_,
        ",".join(splits),
    )
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
