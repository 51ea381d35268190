"""`vimd.predict(...)` and the ``vimd-infer`` CLI: dense metric depth for a sequence.

Input (detected from the path):

* a **VOID-like sequence folder**: ``image/*.png``, ``sparse_depth/*.png`` (m x 256),
  ``validity_map/*.png`` (optional), ``absolute_pose/*.txt`` (camera-to-world), ``K.txt``,
  ``ground_truth/*.png`` (optional), ``relative_depth/*.npy`` (optional cached prior);
* a **TartanAir trajectory** folder (``image_left/``, ``pose_left.txt``) with its
  ``vimd-prepare tartanair`` output (``--prepared-root``);
* a **ROS bag** (``*.bag``), read by ``vimd.data``'s AR Table reader when available.

Model: a Lightning checkpoint of a vimd run; the model config is read from the run dir
(``config_resolved.yaml`` written by ``train.py``, or ``--config``). ``--model ga`` needs no
checkpoint.

Output per target frame ``<name>`` (the image file stem):
``depth/<name>.png`` (16-bit, metres x 256, 0 = none, as VOID), ``depth_npy/<name>.npy``
(float32 metres), ``uncertainty/<name>.npy`` (float32 Laplace scale in metres, models with an
uncertainty head) and ``preview/<name>.jpg`` (RGB | depth | uncertainty with column titles and
colour bars: depth on the fixed ``depth_range``, uncertainty up to its 99th percentile).
"""

from __future__ import annotations

import argparse
import io
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from vimd.data.base import Frame, MultiViewDataset, ViewOptions
from vimd.data.io import DatasetError, read_intrinsics, read_pose
from vimd.data.sample import collate_samples
from vimd.files import atomic_write_bytes
from vimd.logging_utils import (
    annotated_row,
    colorize,
    image_to_uint8,
    tile_legends,
    uncertainty_range,
)

log = logging.getLogger(__name__)

PNG_SCALE = 256.0
CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
# Models without weights: built from their config, no checkpoint needed.
PARAMETER_FREE = ("ga", "scaffold")
# Runtimes of the refiner in vimd-infer (see predict's ``runtime``).
RUNTIMES = ("torch", "onnxruntime")


@dataclass
class PredictedFrame:
    """One target frame: the files written for it and its metadata.

    ``print(frame)`` shows every field: ``name``, ``depth_png`` (16-bit, m x 256),
    ``depth_npy`` (float32 m), ``uncertainty_npy`` (Laplace scale, m; ``None`` without an
    uncertainty head), ``preview`` (JPEG; ``None`` with ``previews=False``), then the input's
    ``sequence``, ``timestamp``, ``image`` path and the output size ``height`` x ``width``.
    """

    name: str
    depth_png: Path
    depth_npy: Path
    uncertainty_npy: Path | None
    preview: Path | None
    sequence: str = ""
    timestamp: str = ""
    image: Path | None = None
    height: int = 0
    width: int = 0


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def index_void_sequence(folder: str | Path) -> dict[str, list[Frame]]:
    """Index one VOID-like sequence folder into ``{sequence: [Frame, ...]}`` (sorted by name).

    Frames without ``ground_truth/`` are given their sparse map in the ground-truth slot: the
    loader needs a depth there and inference never reads it (no metrics, no outlier filter).
    """
    root = Path(folder)
    images = sorted((root / "image").glob("*.png"))
    if not images:
        raise DatasetError(f"{root / 'image'}: no *.png images (is {root} a VOID sequence?)")
    k_path = root / "K.txt"
    if not k_path.is_file():
        raise DatasetError(f"{k_path}: missing intrinsics of the VOID-like sequence {root}")
    K = read_intrinsics(k_path)
    frames = []
    for img in images:
        sparse = root / "sparse_depth" / img.name
        pose = root / "absolute_pose" / f"{img.stem}.txt"
        for p in (sparse, pose):
            if not p.is_file():
                raise DatasetError(f"{p}: missing file for image {img}")
        validity = root / "validity_map" / img.name
        gt = root / "ground_truth" / img.name
        frames.append(
            Frame(
                sequence=root.name,
                timestamp=img.stem,
                image=str(img),
                gt=str(gt if gt.is_file() else sparse),
                gt_kind="png256",
                sparse=str(sparse),
                sparse_kind="png256",
                validity=str(validity) if validity.is_file() else None,
                K=K,
                pose=read_pose(pose),
                rel_depth=str(root / "relative_depth" / f"{img.stem}.npy"),
            )
        )
    return {root.name: frames}


def index_tartanair_trajectory(
    folder: str | Path, prepared_root: str | Path | None
) -> dict[str, list[Frame]]:
    """Index one TartanAir trajectory ``<root>/<env>/<Easy|Hard>/<P000>`` with its prepared
    sparse depth and VIO poses under ``prepared_root``."""
    from vimd.data.tartanair import index_tartanair

    traj = Path(folder).resolve()
    if len(traj.parts) < 4:
        raise DatasetError(f"{traj}: expected <root>/<env>/<Easy|Hard>/<P...> for TartanAir")
    root = traj.parents[2]
    tid = "/".join(traj.parts[-3:])
    return index_tartanair(root, prepared_root, [tid])


def index_bag(path: str | Path, cache_root: str | Path, **options: Any) -> dict[str, list[Frame]]:
    """Index an AR Table-style ROS bag: extract it (cached) with
    :class:`vimd.data.ar_table.ARTableDataModule` and return its frames.

    The bag's ground-truth trajectory ``<stem>_groundtruth.txt`` must sit next to it (the
    extraction simulates sparse VIO depth and poses from it); ``options`` are further
    ``ARTableDataModule`` arguments (topics, intrinsics, ``window_s``...).
    """
    from vimd.data.ar_table import ARTableDataModule

    bag = Path(path).resolve()
    options.setdefault("window_s", None)  # inference: the whole bag, not the paper's minute
    dm = ARTableDataModule(
        root=str(bag.parent),
        cache_root=str(cache_root),
        sequences=[bag.stem],
        bag_pattern="{sequence}" + bag.suffix,
        **options,
    )
    dm.prepare_data()
    return dm.index_split("test")


def detect_input(path: str | Path) -> str:
    """``void`` | ``tartanair`` | ``bag`` for an input path, with a clear error otherwise."""
    p = Path(path)
    if p.is_file() and p.suffix == ".bag":
        return "bag"
    if (p / "image").is_dir() and (p / "K.txt").is_file():
        return "void"
    if (p / "image_left").is_dir() and (p / "pose_left.txt").is_file():
        return "tartanair"
    raise DatasetError(
        f"{p}: not a VOID-like sequence (image/ + K.txt), a TartanAir trajectory "
        "(image_left/ + pose_left.txt) or a .bag file"
    )


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def load_model(
    checkpoint: str | Path | None,
    config: str | Path | DictConfig | None = None,
    overrides: Sequence[str] = (),
    model: str | None = None,
) -> torch.nn.Module:
    """Instantiate ``DepthModule`` for a checkpoint and load its weights: the one loader of
    ``eval.py``, ``vimd-infer``, :func:`vimd.predict` and ``vimd-export``
    (:func:`vimd.runs.load_model`).

    Args:
        checkpoint: Lightning ``.ckpt`` (``None`` only with a parameter-free ``model``).
        config: a run config (file or DictConfig) with a ``model`` node to use instead of the
            checkpoint's own (a warning lists where they differ).
        overrides: ``model.KEY=VALUE`` dotlist applied to the checkpoint's model config
            (``model.iterations=0``).
        model: a parameter-free model, ``"ga"`` or ``"scaffold"`` (GA x scaffold), built from
            ``conf/model/<model>.yaml``.
    """
    from vimd.runs import load_model as _load_model

    if model in PARAMETER_FREE:
        cfg = OmegaConf.create({"model": OmegaConf.load(CONF_DIR / "model" / f"{model}.yaml")})
        backbone = OmegaConf.load(CONF_DIR / "model" / "backbone" / "precomputed.yaml")
        cfg.model.pop("defaults", None)
        cfg.model.backbone = backbone
        cfg.optim = {"lr": 0.0}
        if overrides:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        from vimd.runs import MODEL_MODULES, check_targets

        check_targets(cfg.model, "vimd-infer --set", MODEL_MODULES, prefix="model.")
        module = instantiate(cfg.model)
        if checkpoint is not None:
            from vimd.runs import load_weights

            load_weights(module, checkpoint)
        return module.eval()
    if checkpoint is None:
        raise ValueError("load_model: give a checkpoint (or model='ga' / 'scaffold')")
    module, _ = _load_model(checkpoint, config=config, overrides=overrides, who="vimd-infer")
    return module


# --------------------------------------------------------------------------------------------
# Prediction
# --------------------------------------------------------------------------------------------


def write_depth_png(path: Path, depth_m: np.ndarray) -> None:
    """16-bit PNG with value = round(metres x 256) (VOID's encoding; 0 = no depth)."""
    v = np.round(np.nan_to_num(depth_m, nan=0.0) * PNG_SCALE)
    ok, png = cv2.imencode(".png", np.clip(v, 0, 65535).astype(np.uint16))
    if not ok:
        raise OSError(f"cannot encode {path}")
    atomic_write_bytes(path, png.tobytes())


def write_npy(path: Path, array: np.ndarray) -> None:
    """``np.save`` through a temporary file and a rename."""
    buf = io.BytesIO()
    np.save(buf, array)
    atomic_write_bytes(path, buf.getvalue())


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


@torch.no_grad()
def predict(
    input_path: str | Path,
    checkpoint: str | Path | None,
    out_dir: str | Path,
    *,
    config: str | Path | DictConfig | None = None,
    overrides: Sequence[str] = (),
    model: str | None = None,
    prepared_root: str | Path | None = None,
    height: int | None = None,
    width: int | None = None,
    iters: int | None = None,
    batch_size: int = 1,
    device: str | torch.device | None = None,
    depth_range: tuple[float, float] = (0.2, 5.0),
    previews: bool = True,
    progress: bool = True,
    runtime: str = "torch",
    onnx_cache: str | Path | None = None,
) -> list[PredictedFrame]:
    """Predict dense metric depth (and uncertainty) for every frame of a sequence.

    Args:
        input_path: VOID-like sequence folder, TartanAir trajectory or ``.bag``.
        checkpoint: Lightning checkpoint of a vimd/sml run (``None`` with ``model="ga"``).
        out_dir: output folder (``depth/``, ``depth_npy/``, ``uncertainty/``, ``preview/``).
        config, overrides, model: see :func:`load_model`.
        prepared_root: TartanAir preparation output (sparse depth, VIO poses).
        height, width: resize inputs (``None``: native); outputs are at this size.
        iters: refinement iterations (``None``: the model's).
        depth_range: colour range of the previews (m).
        runtime: ``torch`` or ``onnxruntime``: the refiner (``model.net``) exported to ONNX on
            the fly (:class:`vimd.export.OnnxRefiner`) and run by onnxruntime on the CPU; the
            backbone, GA and scaffold stay in torch.
        onnx_cache: folder of the exported graphs (``None``: ``<out_dir>/.onnx_cache``);
            a graph is reused while the weights, options and input size are the same.

    Returns:
        one :class:`PredictedFrame` per target frame, in input order.
    """
    kind = detect_input(input_path)
    if kind == "void":
        sequences = index_void_sequence(input_path)
    elif kind == "tartanair":
        sequences = index_tartanair_trajectory(input_path, prepared_root)
    else:
        sequences = index_bag(input_path, Path(out_dir) / ".bag_cache")
    dataset = MultiViewDataset(
        sequences,
        dataset=f"infer:{kind}",
        min_translation=0.0,
        targets="all",
        reference_fallback=True,
        options=ViewOptions(height=height, width=width, load_relative_depth="auto"),
    )
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_samples)
    dev = (
        torch.device(device)
        if device
        else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    )
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    module = load_model(checkpoint, config, overrides, model).to(dev)
    if runtime == "onnxruntime":
        from vimd.export import OnnxRefiner

        net = getattr(module, "net", None)
        if not isinstance(net, torch.nn.Module) or not any(True for _ in net.parameters()):
            raise ValueError(
                f"--runtime onnxruntime runs the model's network; {module.method_name!r} has "
                "none to export (use --runtime torch)"
            )
        cache = Path(onnx_cache) if onnx_cache is not None else Path(out_dir) / ".onnx_cache"
        module.net = OnnxRefiner(net, cache)
    eps = float(getattr(getattr(module, "loss", None), "eps", 1e-3))
    out = Path(out_dir)
    results: list[PredictedFrame] = []

    from rich.progress import track

    batches = track(loader, description=f"vimd-infer {Path(input_path).name}", disable=not progress)
    for batch in batches:
        batch = _to_device(batch, dev)
        res = module.forward_batch(batch, iters=iters)
        depth = (1.0 / res.prediction.final_inv_depth).float().cpu().numpy()[:, 0]
        log_var = res.prediction.final_log_var
        unc = None
        if log_var is not None:
            unc = (torch.exp(log_var.float()) + eps).cpu().numpy()[:, 0]
        if not np.isfinite(depth).all():
            raise FloatingPointError(
                f"non-finite depth predicted for {batch['meta']['image_path']}"
            )
        for b, img_path in enumerate(batch["meta"]["image_path"]):
            name = Path(img_path).stem
            png = out / "depth" / f"{name}.png"
            npy = out / "depth_npy" / f"{name}.npy"
            write_depth_png(png, depth[b])
            write_npy(npy, depth[b].astype(np.float32))
            unc_path = None
            if unc is not None:
                unc_path = out / "uncertainty" / f"{name}.npy"
                write_npy(unc_path, unc[b].astype(np.float32))
            prev = None
            if previews:
                tiles = {
                    "rgb": image_to_uint8(batch["image"][b]),
                    "depth": colorize(depth[b], depth_range[0], depth_range[1], "turbo"),
                }
                u_max = None
                if unc is not None:
                    u_max = uncertainty_range(unc[b])
                    tiles["uncertainty"] = colorize(unc[b], 0.0, u_max, "magma")
                legends = tile_legends(tiles, depth_range, uncertainty_max=u_max)
                prev = out / "preview" / f"{name}.jpg"
                row = annotated_row(tiles, legends, width=min(320, depth.shape[-1] * 2))
                ok, jpg = cv2.imencode(".jpg", row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
                if not ok:
                    raise OSError(f"cannot encode the preview {prev}")
                atomic_write_bytes(prev, jpg.tobytes())
            results.append(
                PredictedFrame(
                    name,
                    png,
                    npy,
                    unc_path,
                    prev,
                    sequence=str(batch["meta"]["sequence"][b]),
                    timestamp=str(batch["meta"]["timestamp"][b]),
                    image=Path(img_path),
                    height=int(depth.shape[-2]),
                    width=int(depth.shape[-1]),
                )
            )
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``vimd-infer``."""
    p = argparse.ArgumentParser(
        prog="vimd-infer",
        description="Dense metric depth for a VOID-like folder, a TartanAir trajectory or a bag.",
    )
    p.add_argument("--input", required=True, type=Path, help="sequence folder or .bag")
    p.add_argument("--checkpoint", type=Path, default=None, help="Lightning .ckpt of a vimd run")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="run config (default: from the run)")
    p.add_argument(
        "--model",
        choices=list(PARAMETER_FREE),
        default=None,
        help="ga | scaffold (GA x scaffold): no checkpoint needed",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--prepared-root", type=Path, default=None, help="TartanAir preparation dir")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--iters", type=int, default=None, help="refinement iterations")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda if available)")
    p.add_argument("--no-preview", action="store_true")
    p.add_argument(
        "--runtime",
        choices=list(RUNTIMES),
        default="torch",
        help="run the refiner in torch or, exported to ONNX on the fly, in onnxruntime (CPU)",
    )
    p.add_argument(
        "--onnx-cache",
        type=Path,
        default=None,
        help="folder of the exported ONNX graphs (default: OUT/.onnx_cache)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.checkpoint is None and args.model not in PARAMETER_FREE:
        p.error("--checkpoint is required (or --model ga / --model scaffold)")
    try:
        frames = predict(
            args.input,
            args.checkpoint,
            args.out,
            config=args.config,
            overrides=args.overrides,
            model=args.model,
            prepared_root=args.prepared_root,
            height=args.height,
            width=args.width,
            iters=args.iters,
            batch_size=args.batch_size,
            device=args.device,
            previews=not args.no_preview,
            progress=not args.quiet,
            runtime=args.runtime,
            onnx_cache=args.onnx_cache,
        )
    except (DatasetError, FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        print(f"vimd-infer: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        # WriteError names the file (a full disk, a read-only folder); nothing half-written
        # is left behind: every output goes through a temporary file and a rename.
        print(f"vimd-infer: error: {e}", file=sys.stderr)
        return 1
    print(f"vimd-infer: wrote {len(frames)} frames to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
