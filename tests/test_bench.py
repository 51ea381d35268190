"""The benchmark tooling: gpu_check.sh fails clearly without CUDA, bench_models' runtime rows
(eager, onnxruntime fp32/int8, OpenVINO) work on a tiny refiner, and bench_error_breakdown's
rows add up."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_models  # noqa: E402


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA path")
def test_gpu_check_fails_clearly_without_cuda(tmp_path: Path) -> None:
    """Exit status 2 and one line naming the cause, within seconds (no hang, no benchmark)."""
    env = {**os.environ, "PY": sys.executable, "OUT": str(tmp_path / "out")}
    env["CUDA_VISIBLE_DEVICES"] = ""
    proc = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh")],
        env=env,
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "no CUDA device" in proc.stderr
    assert "model benchmark" not in proc.stdout


def test_bench_runtimes_on_a_tiny_refiner(capsys: pytest.CaptureFixture[str]) -> None:
    """Every CPU runtime row of a small refiner either has a time and an output close to eager
    fp32, or names why it is missing; the table prints the ratio columns."""
    from vimd.models.refiner import VIMDRefiner

    torch.manual_seed(0)
    net = bench_models.perturbed(VIMDRefiner(working_hw=(32, 48), iterations=2).eval())
    models = {"tiny (BN folded)": net.fused_for_inference()}
    runtimes = ["torch", "onnxruntime", "onnxruntime-int8", "openvino"]
    args = argparse.Namespace(threads=1, runs=2, warmup=1)
    rows = bench_models.bench_runtimes(models, runtimes, args, torch.device("cpu"))
    by = {r.runtime: r for r in rows}
    assert by["torch"].ms is not None and by["torch"].delta == 0.0
    assert by["onnxruntime"].ms is not None and by["onnxruntime"].delta < 1e-2  # percent
    assert by["onnxruntime-int8"].ms is not None, by["onnxruntime-int8"].note
    assert by["onnxruntime-int8"].delta < 5.0  # percent
    ov = by["openvino"]
    assert ov.ms is not None or ov.note.startswith("not installed"), ov.note
    bench_models.print_table(rows, by["torch"].ms, "tiny")
    out = capsys.readouterr().out
    assert "| tiny (BN folded) | onnxruntime-int8 |" in out and "vs sml" in out


def test_error_breakdown_rows_sum_to_the_total_change() -> None:
    # Two bins with known signed errors: 3 pixels +10 -> -4 and 1 pixel 20 -> 30. Pixel-mean
    # iMAE 12.5 -> 10.5; the bins' deltas (-18/4 and +10/4) sum to the total change (-2); the
    # bias is the signed mean (near +10 -> -4, all (30 + 20) / 4 = 12.5 -> (-12 + 30) / 4 = 4.5).
    import bench_error_breakdown as breakdown

    b = breakdown.Breakdown()
    b.add("near", torch.full((3,), 10.0), torch.full((3,), -4.0))
    b.add("far", torch.tensor([20.0]), torch.tensor([30.0]))
    rows = b.rows(3)
    assert rows[0].endswith("| bias 0 it | bias 3 it |")
    assert rows[2] == "| near | 0.750 | 10.00 | 4.00 | -4.50 | +10.00 | -4.00 |"
    assert rows[3] == "| far | 0.250 | 20.00 | 30.00 | +2.50 | +20.00 | +30.00 |"
    assert rows[-1] == "| all | 1.000 | 12.50 | 10.50 | -2.00 | +12.50 | +4.50 |"
    # references seeing a pixel: for a fronto-parallel plane 2 m away (f = 50 px, 64 px wide),
    # a reference at the target's pose sees every pixel and one whose points are 1 m further
    # left (u' = u - f b / Z = u - 25) only the columns u >= 25
    K = torch.tensor([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])[None]
    inv = torch.full((1, 1, 48, 64), 0.5)
    T = torch.eye(4).repeat(1, 2, 1, 1)
    T[0, 1, 0, 3] = -1.0  # target-to-reference: points move 1 m left, i.e. 25 px
    seen = breakdown.references_seeing(inv, K, T)[0, 0]
    assert torch.equal(seen[:, 25:], torch.full_like(seen[:, 25:], 2.0))
    assert torch.equal(seen[:, :25], torch.full_like(seen[:, :25], 1.0))
    assert breakdown._sequence("/x/void_500/data/synth_test_007/image/000012.png") == (
        "synth_test_007"
    )


def test_error_breakdown_reads_the_generator_draws_of_a_sequence(tmp_path: Path) -> None:
    """The scene and prior families come from the world.json vimd-synth writes next to a
    sequence (written here by the real writer for one randomised sequence); none elsewhere; a
    malformed file names itself; the GA start renames the columns."""
    import bench_error_breakdown as breakdown

    from vimd.synthetic.writers.void import write_void

    root = tmp_path / "void_release"
    write_void(
        root,
        n_train_sequences=1,
        n_test_sequences=0,
        n_frames=3,
        height=48,
        width=64,
        workers=1,
        randomize={},
    )
    (seq,) = sorted(p for p in (root / "void_150" / "data").iterdir() if p.is_dir())
    info = json.loads((seq / "world.json").read_text())
    image = str(seq / "image" / "000000.png")
    family, priors = breakdown.sequence_world(image)
    assert family == info["family"] and list(priors) == info["prior_families"] and priors
    assert breakdown.sequence_world(str(tmp_path / "plain" / "image" / "0.png")) is None
    bad = tmp_path / "bad"
    (bad / "image").mkdir(parents=True)
    (bad / "world.json").write_text('{"family": "room"}')
    with pytest.raises(SystemExit, match="world.json"):
        breakdown.sequence_world(str(bad / "image" / "0.png"))
    # coarse bins: half-open, the last one open-ended, invalid pixels in none
    depth = torch.tensor([0.5, 1.0, 1.5, 7.0, 0.2])
    valid = torch.tensor([True, True, True, True, False])
    bins = breakdown.binned(depth, valid, breakdown.COARSE_DEPTH_BINS_M)
    assert [label for label, _ in bins] == ["[0, 1)", "[1, 2)", "[2, 4)", "[4, inf)"]
    assert [m.nonzero().flatten().tolist() for _, m in bins] == [[0], [1, 2], [], [3]]
    b = breakdown.Breakdown()
    b.add("near", torch.full((2,), -5.0), torch.full((2,), 1.0))
    assert b.rows(3, "GA")[0].startswith("| group | pixels | iMAE GA | iMAE 3 it |")


def test_interleaved_ratios_are_per_round_and_streaming_runs_a_stream(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The round-robin timer's ratio is the median of the per-round ratios: a call that always
    takes twice the reference's time reads 2.0 while the machine slows every round (separate
    medians would read otherwise), on a fake clock; the streaming call runs one frame of a
    stream per call."""
    from types import SimpleNamespace

    from vimd.models.refiner import VIMDRefiner

    clock = [0.0]
    monkeypatch.setattr(bench_models, "time", SimpleNamespace(perf_counter=lambda: clock[0]))
    rounds = iter(range(100))
    speed = [1.0]

    def reference() -> None:
        speed[0] = 1.0 + next(rounds)  # ms per unit of work this round
        clock[0] += speed[0] / 1000.0

    def twice() -> None:
        clock[0] += 2 * speed[0] / 1000.0

    def thrice_first_rounds() -> None:  # 3x in the first two measured rounds, then 1x
        clock[0] += (3 if speed[0] <= 3 else 1) * speed[0] / 1000.0

    out = bench_models.interleaved(
        {"ref": reference, "twice": twice, "other": thrice_first_rounds},
        "ref",
        rounds=5,
        warmup=1,
    )
    assert out["ref"] == pytest.approx((4.0, 1.0))  # rounds 2..6 take 2..6 ms
    assert out["twice"] == pytest.approx((8.0, 2.0))
    assert out["other"][1] == pytest.approx(1.0)  # median of 3, 3, 1, 1, 1
    monkeypatch.undo()
    cost = {"features": None, "patches": {}}
    net = VIMDRefiner(working_hw=(32, 48), iterations=1, cost=cost)
    call = bench_models.streaming_call(net.eval())
    with torch.inference_mode():
        for _ in range(3):
            pred = call()
    assert pred.final_inv_depth.shape == (1, 1, *bench_models.NATIVE_HW)
