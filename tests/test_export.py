"""vimd-export: the refiner with fixed iterations to ONNX, equal to PyTorch under onnxruntime."""

from __future__ import annotations

import gc
import os
import re
import subprocess
import sys
from pathlib import Path

import onnx
import pytest
import torch
from helpers.views import rendered_views

from vimd.ops.inverse import inverse_3x3, invert_intrinsics
from vimd.ops.pose_refinement import refine_relative_poses, twist_to_pose
from vimd.ops.resize import antialias_matrix, resize
from vimd.workflow.export.cli import main
from vimd.workflow.export.onnx_graph import (
    INPUT_NAMES,
    RefinerExport,
    check_onnx,
    example_inputs,
    export_onnx,
    input_names,
)
from vimd.workflow.export.runtimes import OnnxRefiner
from vimd.workflow.runs.model_loader import load_model


def test_inverse_3x3_matches_linalg(monkeypatch: pytest.MonkeyPatch) -> None:
    """The closed form equals LAPACK's inverse; eagerly the intrinsics are inverted by LAPACK
    (bit for bit as before), while exporting by the closed form."""
    A = torch.randn(4, 2, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(inverse_3x3(A), torch.linalg.inv(A))
    assert torch.equal(invert_intrinsics(A), torch.linalg.inv(A))
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    assert torch.equal(invert_intrinsics(A), inverse_3x3(A))


@pytest.mark.slow
def test_export_matches_pytorch(tmp_path: Path, trained_run: Path) -> None:
    pytest.importorskip("onnxruntime")
    run = trained_run
    net = _perturbed(load_model(run / "checkpoints" / "last.ckpt")[0].net.eval())
    names = input_names(net)  # the default refiner also reads scaffold_raw and knots
    x = example_inputs(1, 48, 64, 2, seed=3, names=names)
    with torch.no_grad():
        inv, log_var = RefinerExport(net, 2)(*x)
    assert (inv - x[1]).abs().max() > 1e-3, "the refiner must change the GA input"
    path = export_onnx(net, tmp_path / "refiner.onnx", iters=2, height=48, width=64)
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    graph_inputs = [i.name for i in model.graph.input]
    # The exporter drops inputs the graph never reads (the min-max scaffold of the log encoding).
    assert graph_inputs == [n for n in names if n in graph_inputs]
    assert {"image", "ga_inv", "K", "ref_images", "T_ref_tgt"} <= set(graph_inputs)
    assert any(n.op_type == "GridSample" for n in model.graph.node)
    errors = check_onnx(net, path, iters=2, height=48, width=64)
    # float32 through 2 GRU iterations and bicubic upsampling: ~1e-5 of values around 1 / m.
    assert errors["inv_depth"] < 1e-4 * float(inv.abs().max()) + 1e-5, errors
    assert errors["log_var"] < 1e-3 * float(log_var.abs().max()) + 1e-5, errors


def test_antialias_matrix_equals_torch_resize(monkeypatch: pytest.MonkeyPatch) -> None:
    """The export's stand-in for antialiased F.interpolate equals it (both modes, shrinking
    and a mixed shrink/grow), including the non-integer 480x640 -> 288x384 of VOID; `resize`
    takes it only while exporting."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    for mode in ("bicubic", "bilinear"):
        for hw_in, hw_out in (
            ((480, 640), (288, 384)),
            ((240, 320), (48, 64)),
            ((48, 64), (96, 32)),
        ):
            x = torch.rand(2, 3, *hw_in, generator=g)
            ref = F.interpolate(x, size=hw_out, mode=mode, align_corners=False, antialias=True)
            a_h = antialias_matrix(hw_in[0], hw_out[0], mode)
            a_w = antialias_matrix(hw_in[1], hw_out[1], mode)
            torch.testing.assert_close(a_h @ x @ a_w.T, ref, atol=2e-6, rtol=0)
    x = torch.rand(1, 1, 48, 64, generator=g)
    eager = resize(x, (24, 32))
    assert torch.equal(eager, F.interpolate(x, size=(24, 32), mode="bicubic", antialias=True))
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    exported = resize(x, (24, 32))
    assert not torch.equal(exported, eager)  # the matrix form ran
    torch.testing.assert_close(exported, eager, atol=2e-6, rtol=0)
    # Growing needs no antialiasing: the plain resize, which ONNX has.
    assert torch.equal(resize(x, (96, 128)), F.interpolate(x, size=(96, 128), mode="bicubic"))


def _perturbed(net: torch.nn.Module) -> torch.nn.Module:
    """A 2-step run barely moves the zero-initialised update heads; perturb every weight so the
    comparison exercises the whole graph (else the output would equal the GA input)."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    return net


class _PoseRefinement(torch.nn.Module):
    def forward(
        self,
        tgt: torch.Tensor,
        refs: torch.Tensor,
        inv: torch.Tensor,
        K: torch.Tensor,
        T: torch.Tensor,
    ) -> torch.Tensor:
        return refine_relative_poses(tgt, refs, inv, K, T, iterations=3)


def test_export_with_pose_refinement_matches_pytorch(tmp_path: Path) -> None:
    """model.net.cost.patches.pose_alignment (Gauss-Newton alignment of the poses inside the
    refiner) is part of the graph: its exp map, 6x6 solve and median export as plain operators, and
    onnxruntime gives PyTorch's refined poses and the refiner's output."""
    ort = pytest.importorskip("onnxruntime")
    from vimd.models.refiner import VIMDRefiner

    # A rendered room (consistent views, smooth depth) whose reference poses are off by
    # ~0.5 deg: on random images the alignment has no answer and float rounding decides it.
    v = rendered_views((48, 64))
    grey = v["images"].mean(dim=1, keepdim=True)
    noise = torch.tensor([[0.005, -0.004, 0.003, 0.006, -0.005, 0.004]] * 2)
    T = (twist_to_pose(noise) @ v["T"][0])[None]
    inputs = (grey[:1], grey[1:][None], 1.0 / v["depth"], v["K"], T)
    with torch.no_grad():
        refined = _PoseRefinement()(*inputs)
    assert (refined - T).abs().max() > 1e-3, "the poses must move"
    path = tmp_path / "poses.onnx"
    with torch.no_grad():
        torch.onnx.export(_PoseRefinement(), inputs, str(path), opset_version=17, dynamo=False)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {i.name: x.numpy() for i, x in zip(session.get_inputs(), inputs, strict=True)}
    onnx_poses = torch.from_numpy(session.run(None, feed)[0])
    torch.testing.assert_close(onnx_poses, refined, atol=1e-5, rtol=0)

    torch.manual_seed(0)
    cost = {"patches": {"pose_alignment": {"iterations": 3}}}
    net = _perturbed(VIMDRefiner(working_hw=(48, 64), iterations=2, cost=cost).eval())
    x = example_inputs(1, 48, 64, 2, seed=3, names=input_names(net))
    with torch.no_grad():
        inv, _ = RefinerExport(net, 2)(*x)
    path = export_onnx(net, tmp_path / "refiner.onnx", iters=2, height=48, width=64)
    errors = check_onnx(net, path, iters=2, height=48, width=64)
    assert errors["inv_depth"] < 1e-4 * float(inv.abs().max()) + 1e-5, errors


def test_readme_export_command(tmp_path: Path, trained_run: Path) -> None:
    """The README's `vimd-export ... --iters 3 --height 240 --width 320` on a run whose working
    size is smaller (48x64): the refiner shrinks its inputs with antialiasing, which had no
    ONNX export. Three lines of output, no warnings, no TorchScript graph."""
    pytest.importorskip("onnxruntime")
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    exe = Path(sys.executable).parent / "vimd-export"
    cmd = [str(exe), "--checkpoint", str(ckpt), "--out", "refiner.onnx", "--iters", "3"]
    res = subprocess.run(
        [*cmd, "--height", "240", "--width", "320"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    lines = (res.stdout + res.stderr).strip().splitlines()
    assert len(lines) == 3, lines
    assert lines[0].startswith("vimd-export: wrote refiner.onnx")
    errors = {
        m.group(1): float(m.group(2))
        for m in re.finditer(r"PyTorch, (\w+): ([0-9.e+-]+)", res.stdout)
    }
    assert set(errors) == {"inv_depth", "log_var"}
    assert errors["inv_depth"] < 1e-4 and errors["log_var"] < 1e-3, errors
    model = onnx.load(str(tmp_path / "refiner.onnx"))
    assert [i.dim_value for i in model.graph.input[0].type.tensor_type.shape.dim] == [
        1,
        3,
        240,
        320,
    ]


@pytest.mark.slow
def test_export_void_setup_matches_pytorch(tmp_path: Path, trained_run: Path) -> None:
    """VOID's setup: 480x640 frames, refiner at 288x384, 3 iterations; onnxruntime equals
    PyTorch. Measured here: max abs error 4.2e-5 on inverse depth (values up to ~2 1/m) and
    2.6e-6 on the log-variance (perturbed weights, float32 through 3 GRU iterations)."""
    pytest.importorskip("onnxruntime")
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    net = _perturbed(load_model(ckpt, overrides=["model.net.working_hw=[288,384]"])[0].net.eval())
    x = example_inputs(1, 480, 640, 2, seed=1, names=input_names(net))
    with torch.no_grad():
        inv, log_var = RefinerExport(net, 3)(*x)
    assert (inv - x[1]).abs().max() > 1e-3, "the refiner must change the GA input"
    path = export_onnx(net, tmp_path / "void.onnx", iters=3, height=480, width=640)
    errors = check_onnx(net, path, iters=3, height=480, width=640)
    print(f"VOID setup export: max abs error {errors}")
    assert errors["inv_depth"] < 1e-4 * float(inv.abs().max()) + 1e-5, errors
    assert errors["log_var"] < 1e-3 * float(log_var.abs().max()) + 1e-5, errors


def test_export_cli_errors(tmp_path: Path, capsys, trained_run: Path) -> None:  # type: ignore[no-untyped-def]
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    argv = ["--checkpoint", str(ckpt), "--out", str(tmp_path / "r.onnx"), "--iters", "1"]
    assert main([*argv, "--opset", "13"]) == 2
    assert "opset" in capsys.readouterr().err
    assert main([*argv, "--set", "data.height=3"]) == 2
    assert "not a model key" in capsys.readouterr().err
    assert main(["--checkpoint", str(tmp_path / "none.ckpt"), "--out", "x.onnx"]) == 2
    assert "none.ckpt" in capsys.readouterr().err


def test_export_with_raw_scaffold_and_knot_inputs(tmp_path: Path) -> None:
    """The residual recipe's extra inputs (scaffold_raw, knots) are graph inputs and match,
    with the patch cost (every second pixel, references counted where they see every
    hypothesis), the cost contrast and the cost's vertex in the graph."""
    pytest.importorskip("onnxruntime")
    from vimd.models.refiner import VIMDRefiner

    torch.manual_seed(0)
    net = VIMDRefiner(
        working_hw=(32, 48),
        iterations=2,
        inputs={"depth": "log_mean", "scaffold": "log", "knots": True},
        init={"base": "scaffold", "scale": "exp", "upsample": "scale"},
        cost={
            "hypotheses": (0.9, 1.0, 1.1),
            "validity": True,
            "invalid": "consistent",
            "contrast": True,
            "vertex": True,
            "patches": {"step": 2},
        },
    )
    net = _perturbed(net.eval())
    assert input_names(net) == (*INPUT_NAMES, "scaffold_raw", "knots")
    path = export_onnx(net, tmp_path / "residual.onnx", iters=2, height=48, width=64)
    model = onnx.load(str(path))
    # The min-max scaffold is not read by the log encoding, so the exporter drops it.
    expected = [n for n in (*INPUT_NAMES, "scaffold_raw", "knots") if n != "scaffold"]
    assert [i.name for i in model.graph.input] == expected
    x = example_inputs(1, 48, 64, 2, seed=1, names=input_names(net))
    with torch.no_grad():
        inv, _ = RefinerExport(net, 2)(*x)
    errors = check_onnx(net, path, iters=2, height=48, width=64)
    assert errors["inv_depth"] < 1e-4 * float(inv.abs().max()) + 1e-5, errors


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_onnx_refiner_runs_like_the_refiner(tmp_path: Path, runtime: str) -> None:
    """OnnxRefiner (vimd-infer --runtime onnxruntime|openvino): the refiner's call signature,
    a batch of 3 through the batch-1 graph, only the inputs the graph lists fed (this one drops
    the min-max scaffold and reads scaffold_raw and knots), one cached graph per input size and
    weights, and the torch result within 1e-4 relative."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip(runtime)
    from vimd.models.refiner import VIMDRefiner

    torch.manual_seed(0)
    net = VIMDRefiner(working_hw=(32, 48), iterations=2, inputs={"scaffold": "log", "knots": True})
    net = _perturbed(net.eval())
    names = input_names(net)
    x = dict(zip(names, example_inputs(3, 48, 64, 2, seed=2, names=names), strict=True))
    extra = {k: x.pop(k) for k in ("scaffold_raw", "knots")}
    runner = OnnxRefiner(net, tmp_path / "cache", threads=1, runtime=runtime)
    with torch.no_grad():
        ref = net(**x, iters=2, **extra)
        got = runner(**x, iters=2, **extra)
    assert len(got.inv_depth) == 1 and got.final_inv_depth.shape == (3, 1, 48, 64)
    torch.testing.assert_close(got.final_inv_depth, ref.final_inv_depth, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(got.final_log_var, ref.final_log_var, rtol=1e-4, atol=1e-4)
    graphs = list((tmp_path / "cache").glob("*.onnx"))
    assert [g.name for g in graphs] == [runner.graph_path(48, 64, 2, 2).name]
    # Other weights: another digest, so a stale graph is never reused.
    other = _perturbed(
        VIMDRefiner(
            working_hw=(32, 48), iterations=2, inputs={"scaffold": "log", "knots": True}
        ).eval()
    )
    assert OnnxRefiner(other, tmp_path / "cache").digest != runner.digest
    with pytest.raises(ValueError, match="knots"):
        runner(**x, iters=2, scaffold_raw=extra["scaffold_raw"])
    with pytest.raises(ValueError, match="runtime 'tensorrt'"):
        OnnxRefiner(net, tmp_path / "cache", runtime="tensorrt")


@pytest.mark.parametrize("runtime", ["onnxruntime-int8", "openvino-int8"])
def test_int8_refiner_quantizes_the_graph_it_calibrates(tmp_path: Path, runtime: str) -> None:
    """The int8 runtimes (vimd-infer / eval.py): the cached fp32 graph quantized in QDQ form
    (every Conv's input and weight quantized; nothing else), calibrated on the frames given,
    cached under a name that changes with them; the result near torch's (int8 rounding: under
    3 % mean relative) but not equal, so it did run quantized. Without frames, with frames of
    another size or an unknown estimator, it refuses naming the problem.

    OpenVINO runs in a child process: after its int8 CPU kernels had run in the pytest process,
    a later test's subprocess call crashed that process (SIGSEGV in test_faults, twice in the
    full suite; never with this case deselected)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip(runtime.split("-")[0])
    if runtime == "onnxruntime-int8":
        check_int8_refiner(tmp_path, runtime)
        return
    code = "import sys; from pathlib import Path; import test_export as t; "
    code += "t.check_int8_refiner(Path(sys.argv[1]), sys.argv[2])"
    tests_dir = str(Path(__file__).resolve().parent)
    path = os.pathsep.join([tests_dir, os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    res = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path), runtime],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]


def check_int8_refiner(tmp_path: Path, runtime: str) -> None:
    """The body of :func:`test_int8_refiner_quantizes_the_graph_it_calibrates`."""
    from vimd.models.refiner import VIMDRefiner
    from vimd.workflow.export.int8 import quantize_int8

    torch.manual_seed(0)
    net = _perturbed(VIMDRefiner(working_hw=(32, 48), iterations=2).eval())
    names = input_names(net)

    def frames(seeds: range, h: int = 48, w: int = 64) -> list[dict[str, torch.Tensor]]:
        return [
            dict(zip(names, example_inputs(1, h, w, 2, seed=s, names=names), strict=True))
            for s in seeds
        ]

    cache = tmp_path / "cache"
    runner = OnnxRefiner(net, cache, threads=1, runtime=runtime, calibration=frames(range(4)))
    x = frames(range(10, 11))[0]
    with torch.no_grad():
        ref = net(**x, iters=2).final_inv_depth
        got = runner(**x, iters=2).final_inv_depth
    rel = ((got - ref).abs() / ref.abs()).mean().item()
    assert 0 < rel < 0.03, rel
    fp32 = runner.graph_path(48, 64, 2, 2)
    int8 = sorted(p for p in cache.glob("*.onnx") if p != fp32)
    assert fp32.is_file() and len(int8) == 1 and ".int8-" in int8[0].name
    ops = [n.op_type for n in onnx.load(str(int8[0])).graph.node]
    convs = ops.count("Conv")
    assert convs == [n.op_type for n in onnx.load(str(fp32)).graph.node].count("Conv") > 0
    # Each Conv reads a dequantized activation and a dequantized weight.
    assert ops.count("DequantizeLinear") >= 2 * convs and ops.count("QuantizeLinear") >= convs
    assert not list(cache.glob(".*")), "no temporary file is left behind"
    # Other frames, another graph (the ranges are part of the graph).
    other = OnnxRefiner(net, cache, threads=1, runtime=runtime, calibration=frames(range(4, 6)))
    with torch.no_grad():
        other(**x, iters=2)
    assert len([p for p in cache.glob("*.onnx") if p != fp32]) == 2
    with pytest.raises(ValueError, match="needs calibration frames"):
        OnnxRefiner(net, cache, runtime=runtime)
    with pytest.raises(ValueError, match="calibration method 'kl'"):
        OnnxRefiner(
            net, cache, runtime=runtime, calibration=frames(range(1)), calibration_method="kl"
        )
    small = OnnxRefiner(net, cache, runtime=runtime, calibration=frames(range(1), 32, 48))
    with pytest.raises(ValueError, match="calibration frame 0 is 32x48 .* runs at 48x64"):
        small(**x, iters=2)
    with pytest.raises(ValueError, match="no calibration frames"):
        quantize_int8(fp32, tmp_path / "x.onnx", [])
    # Release the engines' sessions here, not in a later test's garbage collection (the
    # pytest.raises tracebacks above hold these frames in reference cycles).
    del runner, other, small
    gc.collect()
