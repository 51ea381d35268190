"""vimd-export: the refiner with fixed iterations to ONNX, equal to PyTorch under onnxruntime."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest
import torch
from test_train_utils import trained_run

from vimd.export import (
    INPUT_NAMES,
    RefinerExport,
    check_onnx,
    example_inputs,
    export_onnx,
    inverse_3x3,
    main,
)
from vimd.inference import load_model


def test_inverse_3x3_matches_linalg() -> None:
    A = torch.randn(4, 2, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(inverse_3x3(A), torch.linalg.inv(A))


@pytest.mark.slow
def test_export_matches_pytorch(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    run = trained_run(tmp_path_factory)
    net = load_model(run / "checkpoints" / "last.ckpt").net.eval()
    # A 2-step run barely moves the zero-initialised update heads; perturb every weight so the
    # comparison exercises the whole graph (else the output would equal the GA input).
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    x = example_inputs(1, 48, 64, 2, seed=3)
    with torch.no_grad():
        inv, log_var = RefinerExport(net, 2)(*x)
    assert (inv - x[1]).abs().max() > 1e-3, "the refiner must change the GA input"
    path = export_onnx(net, tmp_path / "refiner.onnx", iters=2, height=48, width=64)
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    assert any(n.op_type == "GridSample" for n in model.graph.node)
    errors = check_onnx(net, path, iters=2, height=48, width=64)
    # float32 through 2 GRU iterations and bicubic upsampling: ~1e-5 of values around 1 / m.
    assert errors["inv_depth"] < 1e-4 * float(inv.abs().max()) + 1e-5, errors
    assert errors["log_var"] < 1e-3 * float(log_var.abs().max()) + 1e-5, errors


def test_export_cli(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("onnxruntime")
    ckpt = trained_run(tmp_path_factory) / "checkpoints" / "last.ckpt"
    out = tmp_path / "r.onnx"
    argv = ["--checkpoint", str(ckpt), "--out", str(out), "--iters", "1"]
    assert main([*argv, "--height", "48", "--width", "64"]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "max abs error" in text
    assert main([*argv, "--opset", "13"]) == 2
    assert "opset" in capsys.readouterr().err
