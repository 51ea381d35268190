"""`vimd.predict(...)` and the ``vimd-infer`` CLI: dense metric depth for a sequence.

Input (detected from the path, :mod:`vimd.preparation.indexers`):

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
import math
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from omegaconf import DictConfig
from rich.progress import track
from torch.utils.data import DataLoader

from vimd.data import Frame
from vimd.data.dataset import MultiViewDataset
from vimd.data.io import DatasetError
from vimd.data.sample import collate_samples
from vimd.data.views import ViewOptions
from vimd.files import atomic_write_bytes
from vimd.models.depth_module import BatchOutput, DepthModule
from vimd.preparation.indexers import (
    detect_input,
    index_bag,
    index_tartanair_trajectory,
    index_void_sequence,
)
from vimd.workflow.arguments import real_number, whole_number
from vimd.workflow.export.int8 import CALIBRATION_METHODS, calibration_inputs
from vimd.workflow.export.runtimes import INT8_RUNTIMES, RUNTIMES, use_runtime
from vimd.workflow.runs.model_loader import PARAMETER_FREE, load_model
from vimd.workflow.runtime import to_device
from vimd.workflow.streaming import stream_sequences
from vimd.workflow.visualisation import (
    annotated_row,
    colorize,
    image_to_uint8,
    tile_legends,
    uncertainty_range,
)

log = logging.getLogger(__name__)

PNG_SCALE = 256.0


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
    streaming: bool = False,
    stream_cache: int = 4,
    min_baseline: float = 0.10,
    calibration_frames: int = 16,
    calibration_method: str = "minmax",
) -> list[PredictedFrame]:
    """Predict dense metric depth (and uncertainty) for every frame of a sequence.

    Args:
        input_path: VOID-like sequence folder, TartanAir trajectory or ``.bag``.
        checkpoint: Lightning checkpoint of a vimd/sml run (``None`` with ``model="ga"``).
        out_dir: output folder (``depth/``, ``depth_npy/``, ``uncertainty/``, ``preview/``).
        config, overrides, model: see :func:`vimd.workflow.runs.model_loader.load_model`.
        prepared_root: TartanAir preparation output (sparse depth, VIO poses).
        height, width: resize inputs (``None``: native); outputs are at this size.
        iters: refinement iterations (``None``: the model's).
        depth_range: colour range of the previews (m).
        runtime: ``torch``; ``torch-bf16`` (the refiner under bf16 autocast); or
            ``onnxruntime`` / ``openvino`` / ``openvino-bf16``: the refiner (``model.net``)
            exported to ONNX on the fly (:class:`vimd.workflow.export.runtimes.OnnxRefiner`)
            and run by that runtime on the CPU (OpenVINO was the fastest CPU runtime in
            benchmarks/bench_models.py); ``onnxruntime-int8`` / ``openvino-int8``: that graph
            statically quantized to int8 (:func:`vimd.workflow.export.int8.quantize_int8`),
            calibrated on ``calibration_frames`` frames spread over the input (unlabelled: the
            data the model is deployed on). The backbone, GA and scaffold stay in torch fp32.
        onnx_cache: folder of the exported graphs (``None``: ``<out_dir>/.onnx_cache``);
            a graph is reused while the weights, options and input size are the same.
        streaming: run frame by frame through :func:`vimd.workflow.streaming.stream_sequences`: each
            frame is encoded once and its references are the most recent past frames at least
            ``min_baseline`` m away among the ``stream_cache`` cached ones (as on a robot;
            the batched default uses the dataset's past and future references). Needs a vimd
            refiner and ``runtime="torch"``; ``batch_size`` is then 1.
        calibration_frames, calibration_method: the int8 runtimes' calibration
            (:data:`vimd.workflow.export.int8.CALIBRATION_METHODS`).

    Returns:
        one :class:`PredictedFrame` per target frame, in input order.
    """
    kind, sequences = _index_input(input_path, prepared_root, Path(out_dir))
    _check_runtime(runtime, streaming)
    dataset = MultiViewDataset(
        sequences,
        dataset=f"infer:{kind}",
        references=() if streaming else (-1, 1),
        min_translation=0.0,
        targets="all",
        reference_fallback=True,
        options=ViewOptions(height=height, width=width, load_relative_depth="auto"),
    )
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    module, _ = load_model(
        checkpoint, config=config, overrides=overrides, model=model, who="vimd-infer"
    )
    module = module.to(dev)
    cache = Path(onnx_cache) if onnx_cache is not None else Path(out_dir) / ".onnx_cache"
    _use_runtime(module, runtime, cache, dataset, dev, calibration_frames, calibration_method)
    outputs: Iterable[tuple[dict, BatchOutput]]
    if streaming:
        outputs = stream_sequences(
            module,
            dataset,
            iters=iters,
            cache_size=stream_cache,
            min_baseline=min_baseline,
            device=dev,
        )
    else:
        outputs = _batched_predictions(module, dataset, batch_size, iters, dev)
    return _write_all(
        outputs,
        module,
        Path(out_dir),
        total=len(dataset) if streaming else math.ceil(len(dataset) / batch_size),
        description=f"vimd-infer {Path(input_path).name}",
        progress=progress,
        previews=previews,
        depth_range=depth_range,
    )


def _check_runtime(runtime: str, streaming: bool) -> None:
    """Refuse an unknown runtime, and streaming in any but eager torch."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if streaming and runtime != "torch":
        raise ValueError(f"streaming runs the refiner in torch; got runtime {runtime!r}")


def _index_input(
    input_path: str | Path, prepared_root: str | Path | None, out_dir: Path
) -> tuple[str, dict[str, list[Frame]]]:
    """``(kind, sequences)`` of the input (:func:`vimd.preparation.indexers.detect_input`): a bag is
    extracted into ``<out_dir>/.bag_cache``."""
    kind = detect_input(input_path)
    if kind == "void":
        return kind, index_void_sequence(input_path, ground_truth=False)
    if kind == "tartanair":
        return kind, index_tartanair_trajectory(input_path, prepared_root)
    return kind, index_bag(input_path, out_dir / ".bag_cache")


def _use_runtime(
    module: DepthModule,
    runtime: str,
    cache: Path,
    dataset: MultiViewDataset,
    device: torch.device,
    calibration_frames: int,
    calibration_method: str,
) -> None:
    """Run the module's refiner in ``runtime`` (:func:`vimd.workflow.export.runtimes.
    use_runtime`); the int8 runtimes calibrate on ``calibration_frames`` frames of the input."""
    calibration = None
    if runtime in INT8_RUNTIMES:
        calibration = calibration_inputs(module, dataset, calibration_frames, device)
    use_runtime(
        module,
        runtime,
        cache,
        "--runtime",
        calibration=calibration,
        calibration_method=calibration_method,
    )


def _batched_predictions(
    module: DepthModule,
    dataset: MultiViewDataset,
    batch_size: int,
    iters: int | None,
    device: torch.device,
) -> Iterator[tuple[dict, BatchOutput]]:
    """``(batch, output)`` of every batch of ``dataset`` in order, references from the past
    and the future as the dataset chose them."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_samples)
    for batch in loader:
        batch = to_device(batch, device)
        yield batch, module.forward_batch(batch, iters=iters)


def _write_all(
    outputs: Iterable[tuple[dict, BatchOutput]],
    module: DepthModule,
    out: Path,
    *,
    total: int,
    description: str,
    progress: bool,
    previews: bool,
    depth_range: tuple[float, float],
) -> list[PredictedFrame]:
    """Write the files of every batch of ``outputs`` (a progress bar of ``total`` steps)."""
    results: list[PredictedFrame] = []
    for batch, res in track(outputs, total=total, description=description, disable=not progress):
        results += _write_outputs(batch, res, module, out, previews, depth_range)
    return results


def _write_outputs(
    batch: dict,
    res: BatchOutput,
    module: DepthModule,
    out: Path,
    previews: bool,
    depth_range: tuple[float, float],
) -> list[PredictedFrame]:
    """Write the depth, uncertainty and preview files of every frame of one batch."""
    depth = (1.0 / res.prediction.final_inv_depth).float().cpu().numpy()[:, 0]
    log_var = res.prediction.final_log_var
    unc = None
    if log_var is not None:
        unc = module.loss.error_scale(log_var.float()).cpu().numpy()[:, 0]
    if not np.isfinite(depth).all():
        raise FloatingPointError(f"non-finite depth predicted for {batch['meta']['image_path']}")
    frames: list[PredictedFrame] = []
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
        frames.append(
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
    return frames


def _parser() -> argparse.ArgumentParser:
    """The arguments of ``vimd-infer``; numeric flags are checked against their range."""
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
    p.add_argument("--height", type=whole_number(1), default=None)
    p.add_argument("--width", type=whole_number(1), default=None)
    p.add_argument("--iters", type=whole_number(0), default=None, help="refinement iterations")
    p.add_argument("--batch-size", type=whole_number(1), default=1)
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda if available)")
    p.add_argument("--no-preview", action="store_true")
    p.add_argument(
        "--runtime",
        choices=list(RUNTIMES),
        default="torch",
        help="run the refiner in torch (fp32 / bf16 autocast) or, exported to ONNX on the "
        "fly, in onnxruntime or OpenVINO (fp32 / bf16 / int8; CPU)",
    )
    p.add_argument(
        "--calibration-frames",
        type=whole_number(1),
        default=16,
        help="frames of the input the int8 runtimes measure activation ranges on",
    )
    p.add_argument(
        "--calibration-method",
        choices=list(CALIBRATION_METHODS),
        default="minmax",
        help="the int8 runtimes' activation-range estimator",
    )
    p.add_argument(
        "--onnx-cache",
        type=Path,
        default=None,
        help="folder of the exported ONNX graphs (default: OUT/.onnx_cache)",
    )
    p.add_argument(
        "--streaming",
        action="store_true",
        help="frame by frame, each frame encoded once, references from the past frames only",
    )
    p.add_argument(
        "--stream-cache",
        type=whole_number(1),
        default=4,
        help="past frames kept with --streaming",
    )
    p.add_argument(
        "--min-baseline",
        type=real_number(0.0),
        default=0.10,
        help="preferred reference distance (m) with --streaming",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``vimd-infer``."""
    p = _parser()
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
            streaming=args.streaming,
            stream_cache=args.stream_cache,
            min_baseline=args.min_baseline,
            calibration_frames=args.calibration_frames,
            calibration_method=args.calibration_method,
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
