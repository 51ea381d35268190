"""eval.py's job: metrics.json with the documented keys, reduction / iteration / pose-noise
levels, weights_only checkpoint loading, uncertainty metrics and plots."""

from __future__ import annotations

import csv
import importlib.util
import json
import re
from pathlib import Path

import cv2
import pytest
import torch
from helpers.workflow import METRIC_KEYS, compose, methods, read_metrics
from hydra.utils import instantiate

from vimd.results import print_results, reduction_key, write_metrics_files
from vimd.workflow.evaluate import evaluate, parse_pose_noise
from vimd.workflow.runs.checkpoint_files import load_weights
from vimd.workflow.runs.errors import CheckpointError


def test_ga_eval_over_reductions_writes_documented_metrics(
    tmp_path_factory: pytest.TempPathFactory,
    tiny_overrides: tuple[str, ...],
) -> None:
    tmp = tmp_path_factory.mktemp("eval_ga")
    cfg = compose("eval", [*tiny_overrides, "model=ga", "eval.reduction=[0,80]"], tmp)
    results = evaluate(cfg)
    metrics = read_metrics(Path(cfg.paths.output_dir))
    assert {m: metrics[m] for m in methods(metrics)} == results
    assert methods(metrics) <= {"ga", "scaffold"}  # GA as the model is the GA row itself
    assert list(metrics["ga"]) == ["0", "80"]
    for red in ("0", "80"):
        assert set(metrics["ga"][red]) >= METRIC_KEYS
        assert metrics["ga"][red]["n_images"] > 0
    # Removing 80 % of the sparse points changes the GA fit.
    assert metrics["ga"]["0"]["mae"] != pytest.approx(metrics["ga"]["80"]["mae"], rel=1e-6)
    md = (Path(cfg.paths.output_dir) / "metrics.md").read_text()
    assert "### sparse point reduction 80 %" in md and "| metric | unit | ga |" in md


def test_eval_of_a_checkpoint_reproduces_the_training_test(
    tmp_path_factory: pytest.TempPathFactory,
    trained_run: Path,
    tiny_overrides: tuple[str, ...],
) -> None:
    run = trained_run
    ckpt = sorted((run / "checkpoints").glob("epoch_*.ckpt"))[0]
    tmp = tmp_path_factory.mktemp("eval_vimd")
    cfg = compose(
        "eval",
        [
            *tiny_overrides,
            f"ckpt_path={ckpt}",
            "eval.iters=[0,2]",
            "eval.pose_noise=[[0,0],[0.1,5]]",
        ],
        tmp,
    )
    evaluate(cfg)
    out = Path(cfg.paths.output_dir)
    got = read_metrics(out)
    assert methods(got) - {"scaffold"} == {
        "ga",
        "vimd[iters=0]",
        "vimd[iters=2]",
        "vimd[iters=0,pose_noise=0.1m/5deg]",
        "vimd[iters=2,pose_noise=0.1m/5deg]",
    }
    # The training run tested the best checkpoint (the only one) with 3 iterations; GA does not
    # depend on the checkpoint at all.
    trained = read_metrics(run)
    for k in METRIC_KEYS - {"n_images"}:
        assert got["ga"]["0"][k] == pytest.approx(trained["ga"]["0"][k], rel=1e-5)
    # Pose noise moves the warped references, so with iterations it changes the prediction
    # (iters=0 never warps: identical).
    it0, it0n = got["vimd[iters=0]"]["0"], got["vimd[iters=0,pose_noise=0.1m/5deg]"]["0"]
    assert it0["mae"] == pytest.approx(it0n["mae"], rel=1e-6)
    # Uncertainty quality of the Laplace head at the first setting.
    first = got["vimd[iters=0]"]["0"]
    for k in ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse", "ece"):
        assert k in first and isinstance(first[k], float)
    assert first["ause_mae"] >= 0.0 and 0.0 <= first["ece"] <= 1.0
    for name in ("sparsification.png", "calibration.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100


def test_eval_default_settings_match_training_metrics(
    tmp_path_factory: pytest.TempPathFactory,
    trained_run: Path,
    tiny_overrides: tuple[str, ...],
) -> None:
    run = trained_run
    ckpt = sorted((run / "checkpoints").glob("epoch_*.ckpt"))[0]
    tmp = tmp_path_factory.mktemp("eval_default")
    cfg = compose("eval", [*tiny_overrides, f"ckpt_path={ckpt}"], tmp)
    got = evaluate(cfg)
    trained = read_metrics(run)
    assert set(got) - {"scaffold"} == {"ga", "vimd"}
    for k in METRIC_KEYS:
        assert got["vimd"]["0"][k] == pytest.approx(trained["vimd"]["0"][k], rel=1e-5), k


def test_checkpoint_loading_is_weights_only_and_checked(
    tmp_path: Path, trained_run: Path, tiny_overrides: tuple[str, ...]
) -> None:
    run = trained_run
    cfg = compose("eval", [*tiny_overrides, "model=vimd_large"], tmp_path)  # the run's model
    model = instantiate(cfg.model)
    ckpt = load_weights(model, run / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 2
    # A checkpoint holding a pickled object is refused by weights_only=True, naming the file.
    bad = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "obj": Path("x")}, bad)
    with pytest.raises(CheckpointError, match="pickled.ckpt"):
        load_weights(model, bad)
    sml_overrides = [*tiny_overrides, "model=sml", "model.net.working_hw=[64,64]"]
    sml = instantiate(compose("eval", sml_overrides, tmp_path).model)
    with pytest.raises(RuntimeError, match="does not fit"):
        load_weights(sml, run / "checkpoints" / "last.ckpt")
    with pytest.raises(ValueError, match="needs ckpt_path"):
        evaluate(compose("eval", tiny_overrides, tmp_path))


def test_eval_yaml_defines_the_test_protocol(tmp_path: Path) -> None:
    """conf/eval.yaml carries the `eval` node, so every test protocol option is a plain
    `eval.KEY=...` override (never `+eval.KEY=...`)."""
    cfg = compose("eval", [], tmp_path)
    keys = {"reduction", "pose_noise", "iters", "uncertainty", "runtime", "calibration"}
    assert set(cfg.eval) == keys
    assert cfg.eval.runtime == "torch"  # the refiner as trained unless asked otherwise
    # int8 calibrates on frames the test split never sees unless asked otherwise.
    assert dict(cfg.eval.calibration) == {"split": "train", "frames": 16, "method": "minmax"}


def test_option_parsing() -> None:
    assert parse_pose_noise(None) == [(0.0, 0.0)]
    assert parse_pose_noise([0.05, 2.5]) == [(0.05, 2.5)]
    assert parse_pose_noise([[0, 0], [0.1, 5]]) == [(0.0, 0.0), (0.1, 5.0)]
    with pytest.raises(ValueError, match="pose_noise"):
        parse_pose_noise([[0.1, -1]])
    assert reduction_key(10.0) == "10" and reduction_key(12.5) == "12.5"


def _entry(mae: float, **extra: float) -> dict:
    return {
        "mae": mae,
        "rmse": 2 * mae,
        "absrel": mae / 1000,
        "imae": mae / 4,
        "irmse": mae / 2,
        "iabsrel": mae / 1000,
        "n_images": 8,
        **extra,
    }


HAND_MADE = {
    "ga": {"0": _entry(400.0), "50": _entry(500.0)},
    "scaffold": {"0": _entry(320.0), "50": _entry(450.0)},
    "vimd[iters=0]": {"0": _entry(360.0), "50": _entry(470.0)},
    "vimd[iters=3]": {"0": _entry(300.0, ause_mae=12.5, ece=0.04), "50": _entry(420.0)},
}


def test_tables_show_baselines_and_models_side_by_side(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """metrics.md/csv and the console: GA | scaffold | each model | each model vs GA and vs
    scaffold, for whatever methods the results hold; suffixed names survive rich (its markup
    ate `[iters=0]`, so both model columns had the same header)."""
    write_metrics_files(HAND_MADE, tmp_path)
    md = (tmp_path / "metrics.md").read_text()
    header = "| metric | unit | ga | scaffold | vimd[iters=0] | vimd[iters=3] | vimd[iters=0] vs GA"
    assert header in md and "### sparse point reduction 50 %" in md
    mae0 = next(line for line in md.splitlines() if line.startswith("| mae |"))
    # 360 vs 400 = -10 %, vs 320 = +12.5 %; 300 vs 400 = -25 %, vs 320 = -6.25 %.
    assert mae0 == (
        "| mae | mm | 400.0000 | 320.0000 | 360.0000 | 300.0000 | -10.0 % | +12.5 % | -25.0 % "
        "| -6.2 % |"
    )
    assert "| ause_mae | mm | - | - | - | 12.5000 |" in md
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    r50 = next(r for r in rows if r["reduction %"] == "50" and r["metric"] == "mae")
    assert float(r50["vimd[iters=3] vs scaffold"]) == pytest.approx(100 * (420 - 450) / 450)
    assert float(r50["ga"]) == 500.0
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert methods(data) == set(HAND_MADE) and data["vimd[iters=3]"]["0"]["ause_mae"] == 12.5
    assert data["units"]["mae"] == data["units"]["ause_mae"] == "mm"
    assert data["units"]["imae"] == "1/km"

    print_results(HAND_MADE, title="eval: vimd [x]")
    out = capsys.readouterr().out
    assert "vimd[iters=0]" in out and "vimd[iters=3]" in out and "[x]" in out
    assert "vimd[iters=3] vs scaffold" in out
    assert "-25.0 %" in out and "-6.2 %" in out


def test_model_config_from_checkpoint_then_only_the_users_keys(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The checkpoint's model node wins over the composed one, except for the model keys and
    model groups on the command line; every differing key is listed in one warning."""
    from omegaconf import OmegaConf

    from vimd.workflow.runs.checkpoint_config import model_config_for_checkpoint
    from vimd.workflow.runtime import ensure_hydra_config

    stored = compose("eval", ["ablation=no_gru", "model.net.working_hw=[128,160]"], tmp_path)
    user = ["ablation=full", "model.net.working_hw=[32,48]"]
    composed = compose("eval", user, tmp_path)
    ensure_hydra_config(composed)
    with caplog.at_level("WARNING", logger="vimd.workflow.runs.checkpoint_config"):
        model = model_config_for_checkpoint(stored, composed, user, "ckpt", "eval.py")
    # ablation=full given: its keys (iterations, uncertainty, loss) come from the composed
    # config; the working size from the command line.
    assert model.iterations == 3 and model.net.working_hw == [32, 48]
    assert OmegaConf.select(model, "loss.kind") == OmegaConf.select(composed, "model.loss.kind")
    only_key = model_config_for_checkpoint(stored, composed, user[1:], "ckpt", "eval.py")
    assert only_key.iterations == 0 and only_key.net.working_hw == [32, 48]
    nothing = model_config_for_checkpoint(stored, composed, [], "ckpt", "eval.py")
    assert nothing.iterations == 0 and nothing.net.working_hw == [128, 160]
    text = caplog.text
    assert "model.iterations: checkpoint 0, composed 3 -> command line" in text
    assert "model.net.working_hw: checkpoint [128, 160], composed [32, 48] -> command line" in text
    # Without a composed config (vimd-infer --set): a dotlist of model keys only.
    dot = model_config_for_checkpoint(stored, None, ["model.iterations=0"], "ckpt", "vimd-infer")
    assert dot.iterations == 0
    with pytest.raises(ValueError, match="not a model key"):
        model_config_for_checkpoint(stored, None, ["trainer.max_epochs=1"], "ckpt", "vimd-infer")


def test_eval_runtime_runs_the_exported_graph_with_the_torch_metrics(
    tmp_path_factory: pytest.TempPathFactory,
    trained_run: Path,
    tiny_overrides: tuple[str, ...],
) -> None:
    """``eval.runtime=onnxruntime`` (and ``openvino`` where installed) evaluates the refiner's
    exported graph under its own metrics.json name and gives the torch metrics within 1e-4
    relative (the runtimes' float32 kernels differ in summation order); GA stays in torch and
    is identical; ``torch-bf16`` is within 2 % and not equal. A runtime that does not exist,
    or a model without a network, is refused naming ``eval.runtime``. One thread: on a loaded
    2-core machine 2-thread torch ran 10x slower, and the comparison does not depend on it."""
    ckpt = sorted((trained_run / "checkpoints").glob("epoch_*.ckpt"))[0]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        base = [*tiny_overrides, f"ckpt_path={ckpt}"]
        ref = evaluate(compose("eval", base, tmp_path_factory.mktemp("rt_torch")))
        runtimes = ["onnxruntime"]
        if importlib.util.find_spec("openvino") is not None:
            runtimes.append("openvino")
        for runtime in runtimes:
            tmp = tmp_path_factory.mktemp(f"rt_{runtime}")
            cfg = compose("eval", [*base, f"eval.runtime={runtime}"], tmp)
            got = evaluate(cfg)
            assert set(got) - {"scaffold"} == {"ga", f"vimd[runtime={runtime}]"}
            assert list((Path(cfg.paths.output_dir) / ".onnx_cache").glob("refiner-*.onnx"))
            assert got["ga"] == ref["ga"]
            for k in METRIC_KEYS - {"n_images"}:
                want = ref["vimd"]["0"][k]
                assert got[f"vimd[runtime={runtime}]"]["0"][k] == pytest.approx(want, rel=1e-4)
        # bf16 autocast: close to fp32 but not equal (it did run in bf16).
        got = evaluate(
            compose("eval", [*base, "eval.runtime=torch-bf16"], tmp_path_factory.mktemp("bf16"))
        )
        bf16, fp32 = got["vimd[runtime=torch-bf16]"]["0"]["imae"], ref["vimd"]["0"]["imae"]
        assert bf16 == pytest.approx(fp32, rel=0.02) and bf16 != fp32
        # The model is not GA in disguise, so equal metrics mean the graph computed the same.
        assert abs(ref["vimd"]["0"]["mae"] - ref["ga"]["0"]["mae"]) > 1e-3 * ref["ga"]["0"]["mae"]
        tmp = tmp_path_factory.mktemp("rt_bad")
        with pytest.raises(ValueError, match=r"eval\.runtime=tensorrt: expected one of torch"):
            evaluate(compose("eval", [*base, "eval.runtime=tensorrt"], tmp))
        with pytest.raises(ValueError, match="eval.runtime=onnxruntime .*none to export"):
            evaluate(
                compose("eval", [*tiny_overrides, "model=ga", "eval.runtime=onnxruntime"], tmp)
            )
    finally:
        torch.set_num_threads(threads)


def test_eval_int8_runtime_is_calibrated_on_frames_the_test_never_sees(
    tmp_path_factory: pytest.TempPathFactory,
    trained_run: Path,
    tiny_overrides: tuple[str, ...],
) -> None:
    """``eval.runtime=onnxruntime-int8`` quantizes the exported graph with ranges measured on
    ``eval.calibration.frames`` frames of the data's train split (no augmentation) and reports
    it under its own name: within 3 % of the torch metrics (int8 rounding) but not equal;
    calibrating on the test split instead builds another graph; a split or estimator that does
    not exist is refused naming it."""
    pytest.importorskip("onnxruntime")
    ckpt = sorted((trained_run / "checkpoints").glob("epoch_*.ckpt"))[0]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        base = [*tiny_overrides, f"ckpt_path={ckpt}", "eval.calibration.frames=3"]
        ref = evaluate(compose("eval", base, tmp_path_factory.mktemp("int8_torch")))
        cfg = compose(
            "eval", [*base, "eval.runtime=onnxruntime-int8"], tmp_path_factory.mktemp("i8")
        )
        got = evaluate(cfg)
        int8 = got["vimd[runtime=onnxruntime-int8]"]["0"]
        assert got["ga"] == ref["ga"]
        for k in METRIC_KEYS - {"n_images"}:
            assert int8[k] == pytest.approx(ref["vimd"]["0"][k], rel=0.03), k
        assert int8["mae"] != ref["vimd"]["0"]["mae"]
        cache = Path(cfg.paths.output_dir) / ".onnx_cache"
        graphs = sorted(p.name for p in cache.glob("refiner-*.int8-*.onnx"))
        assert len(graphs) == 1
        on_test = compose(
            "eval",
            [*base, "eval.runtime=onnxruntime-int8", "eval.calibration.split=test"],
            tmp_path_factory.mktemp("i8_test"),
        )
        evaluate(on_test)
        test_graphs = sorted(
            p.name for p in (Path(on_test.paths.output_dir) / ".onnx_cache").glob("*.int8-*.onnx")
        )
        assert len(test_graphs) == 1 and test_graphs != graphs  # other frames, other ranges
        tmp = tmp_path_factory.mktemp("i8_bad")
        bad = {
            "split=val": "eval.calibration.split=val: expected train or test",
            "method=kl": "eval.calibration.method=kl: expected one of minmax",
            "frames=0": "eval.calibration.frames=0: expected an integer >= 1",
            "frames=many": "eval.calibration.frames=many: expected an integer",
        }
        for override, message in bad.items():
            with pytest.raises(ValueError, match=re.escape(message)):
                evaluate(
                    compose(
                        "eval",
                        [*base, "eval.runtime=openvino-int8", f"eval.calibration.{override}"],
                        tmp,
                    )
                )
    finally:
        torch.set_num_threads(threads)
