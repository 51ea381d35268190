"""``vimd-export``: a run's refiner to an ONNX file, checked against PyTorch with onnxruntime."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vimd.workflow.arguments import whole_number
from vimd.workflow.export.onnx_graph import check_onnx, export_onnx
from vimd.workflow.runs.model_loader import load_model


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``vimd-export``."""
    p = argparse.ArgumentParser(
        prog="vimd-export",
        description="Export a vimd run's refiner to ONNX with fixed iterations and check it "
        "against PyTorch with onnxruntime.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="Lightning .ckpt of a run")
    p.add_argument("--config", type=Path, default=None, help="run config (default: from the run)")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.add_argument(
        "--iters", type=whole_number(0), default=3, help="refinement iterations baked in"
    )
    p.add_argument("--height", type=whole_number(1), default=240)
    p.add_argument("--width", type=whole_number(1), default=320)
    p.add_argument("--batch", type=whole_number(1), default=1)
    p.add_argument("--refs", type=whole_number(1), default=2, help="number of reference images")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")
    args = p.parse_args(argv)
    try:
        module, _ = load_model(
            args.checkpoint, config=args.config, overrides=args.overrides, who="vimd-export"
        )
        net = module.net.eval()
        path = export_onnx(
            net, args.out, args.iters, args.height, args.width, args.batch, args.refs, args.opset
        )
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        print(f"vimd-export: {e}", file=sys.stderr)
        return 2
    print(f"vimd-export: wrote {path} ({path.stat().st_size / 1e6:.1f} MB, opset {args.opset})")
    if not args.no_check:
        try:
            errors = check_onnx(
                net, path, args.iters, args.height, args.width, args.batch, args.refs
            )
        except ImportError:
            print("vimd-export: onnxruntime is not installed; skipped the check")
            return 0
        for name, err in errors.items():
            print(f"vimd-export: max abs error onnxruntime vs PyTorch, {name}: {err:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
