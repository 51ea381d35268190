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


# --------------------------------------------------------------------------------------------
# docs/results.md: each benchmark writes its section from its own output.
# --------------------------------------------------------------------------------------------

STAMP = {"commit": "abc1234", "date": "2026-12-25", "machine": "Test CPU (2 cores), torch 9"}


def _accuracy_rows() -> list[dict]:
    """A small benchmark result: three worlds, 0 and 50 % reduction, four methods and the
    perturbed-pose pass (0 % only), with the report's ratio columns."""
    import bench_accuracy

    imae = {"ga": 50.25, "sml": 45.5, "vimd[0 it]": 40.75, "vimd[3 it]": 30.125}
    rows = []
    for w, world in enumerate(("synthetic_large", "synthetic_ood_prior", "synthetic_ood_noise")):
        for red in (0, 50):
            values = {m: v * (1 + w) + red / 10 for m, v in imae.items()}
            if red == 0:
                values["vimd[3 it, poses +0.05m/1deg]"] = 33.0 + w
            for method, v in values.items():
                row = {"world": world, "reduction": red, "method": method, "n_images": 4}
                row |= {k: v + i for i, k in enumerate(bench_accuracy.METRICS)}
                row["imae"] = v
                row["vs_ga"] = v / values["ga"]
                row["vs_scaffold"] = v / values["ga"]
                row["vs_best_baseline"] = v / values["ga"]
                row["vs_sml"] = v / values["sml"]
                rows.append(row)
    return rows


def test_accuracy_results_page_round_trip(tmp_path: Path) -> None:
    """`bench_accuracy.py --write-results <out>` turns a run's report.csv/report.md/stamp.json
    into the page's accuracy section: every iMAE and ratio in the table is the report's, the
    targets and the measurement's stamp come along, and a speed section already on the page
    stays as it was, also when the section is written again."""
    import bench_accuracy
    import results_page

    out = tmp_path / "bench"
    out.mkdir()
    rows = _accuracy_rows()
    checks = bench_accuracy.targets(rows, 3)
    bench_accuracy.write_report(out, rows, checks, "fake run")
    results_page.Stamp(**STAMP, command="python benchmarks/bench_accuracy.py").save(
        out / "stamp.json"
    )
    page = tmp_path / "results.md"
    speed = "## Speed\n\nunchanged | text"
    page.write_text(results_page.replace_section(results_page.HEADER, "speed", speed))
    for _ in range(2):
        assert bench_accuracy.main(["--write-results", str(out), "--results-page", str(page)]) == 0
    text = page.read_text()
    assert text.count("<!-- results:accuracy begin -->") == 1
    assert text.index("results:accuracy begin") < text.index("results:speed begin")
    assert results_page.read_section(text, "speed") == speed
    section = results_page.read_section(text, "accuracy")
    assert "Measured at commit `abc1234` on 2026-12-25 (UTC), Test CPU (2 cores)" in section
    assert "with `python benchmarks/bench_accuracy.py`." in section
    table = results_page.parse_table(section)
    assert len(table) == 6  # (world, reduction) pairs
    imae = {(r["world"], r["reduction"], r["method"]): r["imae"] for r in rows}
    for line in table:
        key = (line["world"], int(line["reduction %"]))
        for method in dict.fromkeys(r["method"] for r in rows):
            cell = line[bench_accuracy.method_label(method)]
            value = imae.get((*key, method))
            assert cell == ("–" if value is None else f"{value:.2f}"), (key, method, cell)
        vimd, ga, sml = (imae[(*key, m)] for m in ("vimd[3 it]", "ga", "sml"))
        assert float(line["VIMD 3 it / GA"]) == pytest.approx(vimd / ga, abs=5e-4)
        assert float(line["VIMD 3 it / SML"]) == pytest.approx(vimd / sml, abs=5e-4)
    assert bench_accuracy.method_label("vimd[3 it, poses +0.05m/1deg]") in table[0]
    for text_, ok in checks:
        assert f"- {'PASS' if ok else 'MISS'}: {text_}" in section


def test_speed_results_page_round_trip(tmp_path: Path) -> None:
    """`bench_models.py --write-results <out>` turns a saved speed.json into the page's speed
    section: every time, parameter count and Δ is the record's, "vs SML" is the time over
    SML's on the same runtime (eager SML for the eager and streaming rows)."""
    import results_page

    Row = bench_models.Row
    eager = [Row("vimd (3 it)", "torch", 0.56, 15.8, 120.0, 116.4), Row("sml", "torch", ms=150.0)]
    streams = {"vimd (3 it)": (90.0, 85.5)}
    runtimes = [
        Row("vimd (3 it), BN folded", "openvino", 0.5, 15.0, 80.0, 78.0, 0.0),
        Row("sml", "openvino", 21.32, 15.5, 40.0, 39.0, 0.005),
        Row("vimd (3 it), BN folded", "openvino-bf16", note="not installed (openvino)"),
    ]
    targets = ["header (dropped)", "  vimd (3 it): 120.0 ms, 0.80x sml per frame"]
    args = argparse.Namespace(threads=2, runs=10, warmup=3)
    stamp = results_page.Stamp(**STAMP)
    record = bench_models.speed_record(eager, streams, runtimes, targets, args, stamp)
    out = tmp_path / "bench"
    bench_models.save_speed_record(record, out)
    page = tmp_path / "results.md"
    bench_models.main(["--write-results", str(out), "--results-page", str(page)])
    section = results_page.read_section(page.read_text(), "speed")
    assert section.startswith("## Speed\n\nMeasured at commit `abc1234` on 2026-12-25")
    table = results_page.parse_table(section)
    by = {(r["model"], r["runtime"]): r for r in table}
    assert len(by) == len(table) == 6
    row = by[("vimd (3 it)", "torch")]
    assert (row["params (M)"], row["GFLOP"], row["median ms"], row["min ms"]) == (
        "0.56",
        "15.8",
        "120.0",
        "116.4",
    )
    assert row["vs SML"] == "0.80"
    streaming = by[("vimd (3 it) streaming, per frame (BN folded)", "torch")]
    assert (streaming["median ms"], streaming["min ms"], streaming["vs SML"]) == (
        "90.0",
        "85.5",
        "0.60",
    )
    ov = by[("vimd (3 it), BN folded", "openvino")]
    assert (ov["median ms"], ov["vs SML"], ov["Δ vs fp32"]) == ("80.0", "2.00", "0.000 %")
    assert by[("sml", "openvino")]["Δ vs fp32"] == "0.005 %"
    missing = by[("vimd (3 it), BN folded", "openvino-bf16")]
    assert missing["median ms"] == "" and missing["note"] == "not installed (openvino)"
    assert "- vimd (3 it): 120.0 ms, 0.80x sml per frame" in section
    assert "header (dropped)" not in section


def test_results_stamp_names_a_dirty_tree(tmp_path: Path) -> None:
    """The stamp's commit is `git rev-parse --short HEAD`, with -dirty while a tracked file
    differs from it; the machine names the cores and torch's version."""
    import results_page

    def git(*args: str) -> str:
        cmd = ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args]
        return subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    (tmp_path / "a.txt").write_text("1")
    git("add", "a.txt")
    git("commit", "-qm", "one")
    head = git("rev-parse", "--short", "HEAD").strip()
    (tmp_path / "untracked.txt").write_text("not part of the tree")
    assert results_page.git_commit(tmp_path) == head
    (tmp_path / "a.txt").write_text("2")
    assert results_page.git_commit(tmp_path) == f"{head}-dirty"
    stamp = results_page.Stamp.now("cmd", repo=tmp_path)
    assert stamp.commit == f"{head}-dirty" and f"({os.cpu_count()} cores)" in stamp.machine
    assert f"torch {torch.__version__.split('+')[0]}" in stamp.machine
    assert results_page.Stamp.load(tmp_path / "none.json").commit == "unrecorded"


def test_accuracy_run_writes_the_page_only_for_the_shipped_recipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A benchmark run (trainings and evaluations replaced by the fake result) saves its stamp
    and writes the accuracy section; with a --train-arg it is an experiment and leaves the
    page alone."""
    import bench_accuracy
    import results_page

    rows = _accuracy_rows()
    monkeypatch.setattr(bench_accuracy, "collect", lambda *a: rows)
    monkeypatch.setenv("WANDB_MODE", "offline")  # main() sets it when unset
    page = tmp_path / "results.md"
    common = ["--skip-train", "--results-page", str(page)]
    bench_accuracy.main(["--out", str(tmp_path / "exp"), "--train-arg", "seed=7", *common])
    assert not page.exists() and (tmp_path / "exp" / "stamp.json").is_file()
    bench_accuracy.main(["--out", str(tmp_path / "run"), *common])
    section = results_page.read_section(page.read_text(), "accuracy")
    stamp = results_page.Stamp.load(tmp_path / "run" / "stamp.json")
    assert stamp.text() in section and "--skip-train" in stamp.command
    assert f"| synthetic_large | 0 | {rows[0]['imae']:.2f} |" in section
