"""vimd-infer on a VOID-like sequence of the synthetic world: readable 16-bit PNG / .npy depth,
uncertainty and previews; GA without a checkpoint; clear errors for bad input."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import vimd
from vimd.data.dataset import MultiViewDataset
from vimd.preparation.indexers import detect_input
from vimd.workflow.inference import main, predict
from vimd.workflow.runs.checkpoint_files import CHECKSUM_KEY, state_dict_checksum


@pytest.fixture
def infer_sequence(trained_run: Path, synthetic_root: Path) -> Path:
    """A test sequence of the session's synthetic world (the trained run generated it)."""
    seqs = sorted(synthetic_root.glob("*/void_release/void_*/data/*test*"))
    assert seqs, "the synthetic world has no test sequence"
    return seqs[0]


def test_vimd_infer_writes_readable_outputs(
    tmp_path: Path, trained_run: Path, infer_sequence: Path
) -> None:
    seq = infer_sequence
    assert detect_input(seq) == "void"
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    out = tmp_path / "pred"
    assert main(["--input", str(seq), "--checkpoint", str(ckpt), "--out", str(out), "--quiet"]) == 0
    n_images = len(list((seq / "image").glob("*.png")))
    pngs = sorted((out / "depth").glob("*.png"))
    assert len(pngs) == n_images
    for png in pngs[:3]:
        raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (48, 64)
        depth = np.load(out / "depth_npy" / f"{png.stem}.npy")
        assert depth.dtype == np.float32 and depth.shape == raw.shape
        # value / 256 is the depth in metres, to the PNG's quantisation
        np.testing.assert_allclose(raw / 256.0, depth, atol=0.5 / 256 + 1e-6)
        assert depth.min() >= 0.1 - 1e-5 and depth.max() <= 8.0 + 1e-4
        unc = np.load(out / "uncertainty" / f"{png.stem}.npy")
        assert unc.shape == raw.shape and (unc > 0).all() and np.isfinite(unc).all()
        prev = cv2.imread(str(out / "preview" / f"{png.stem}.jpg"))
        assert prev is not None and prev.shape[1] > 3 * 64


def test_ga_inference_needs_no_checkpoint(tmp_path: Path, infer_sequence: Path) -> None:
    seq = infer_sequence
    # Through the package-level API users call (vimd.predict -> vimd.workflow.inference.predict).
    frames = vimd.predict(seq, None, tmp_path / "ga", model="ga", progress=False, previews=False)
    assert frames and all(f.uncertainty_npy is None and f.preview is None for f in frames)
    d = np.load(frames[0].depth_npy)
    # GA depth of the synthetic world lies in its room-sized range, not at a clamp.
    assert 0.2 < float(np.median(d)) < 8.0


def test_bad_inputs_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--input", str(tmp_path), "--model", "ga", "--out", str(tmp_path / "o")]) == 2
    assert "not a VOID-like sequence" in capsys.readouterr().err
    (tmp_path / "image").mkdir()
    (tmp_path / "K.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    assert main(["--input", str(tmp_path), "--model", "ga", "--out", str(tmp_path / "o")]) == 2
    assert "no *.png images" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--input", str(tmp_path), "--out", str(tmp_path / "o")])  # no checkpoint


@pytest.mark.slow
def test_infer_on_a_bag(tmp_path: Path) -> None:
    """A synthetic AR Table bag; the prior cache is filled with inverse ground truth (what
    `vimd-prepare cache-depth` would write with a perfect network), so GA must recover the
    ground-truth depth from the sparse points."""
    from vimd.data.io import read_depth
    from vimd.preparation.indexers import index_bag
    from vimd.synthetic.writers.bag import write_bag

    bag, _gt = write_bag(tmp_path / "table_synth.bag", n_frames=10, height=48, width=64)
    assert detect_input(bag) == "bag"
    out = tmp_path / "out"
    frames = index_bag(bag, out / ".bag_cache")[bag.stem]
    for f in frames:
        gt = read_depth(f.gt_path, f.gt_kind)
        Path(f.rel_depth_path).parent.mkdir(parents=True, exist_ok=True)
        inverse_gt = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-3), 0.0).astype(np.float32)
        np.save(f.rel_depth_path, inverse_gt)
    pred = predict(bag, None, out, model="ga", progress=False, previews=False, device="cpu")
    assert len(pred) == len(frames)
    raw = cv2.imread(str(pred[0].depth_png), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (48, 64)
    gt = read_depth(frames[0].gt_path, frames[0].gt_kind)
    depth = np.load(pred[0].depth_npy)
    ok = (gt > 0.2) & (gt < 5.0)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(depth[ok], gt[ok], rtol=0.05)


def test_infer_loads_the_checkpoints_own_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], trained_run: Path, infer_sequence: Path
) -> None:
    """A checkpoint carries its run's config: copied away from its run dir it still loads
    (vimd.predict, the same loader as eval.py / vimd-export); `--set model.KEY=VALUE` applies on
    top, other keys are refused; print(frames[0]) shows the paths and the frame's metadata."""
    import shutil

    import torch

    seq = infer_sequence
    src = trained_run / "checkpoints" / "last.ckpt"
    stored = torch.load(src, weights_only=True, map_location="cpu")["vimd_config"]
    assert stored["config"]["model"]["net"]["working_hw"] == [48, 64]
    alone = tmp_path / "elsewhere" / "model.ckpt"
    alone.parent.mkdir()
    shutil.copy(src, alone)
    frames = vimd.predict(
        seq, alone, tmp_path / "p", progress=False, overrides=["model.iterations=0"]
    )
    text = str(frames[0])
    for field in (
        "depth_png=",
        "uncertainty_npy=",
        "preview=",
        "sequence=",
        "timestamp=",
        "image=",
    ):
        assert field in text
    assert frames[0].sequence == seq.name and (frames[0].height, frames[0].width) == (48, 64)
    assert frames[0].image == sorted((seq / "image").glob("*.png"))[0]
    argv = ["--input", str(seq), "--checkpoint", str(alone), "--out", str(tmp_path / "q")]
    assert main([*argv, "--quiet", "--set", "data.height=3"]) == 2
    assert "not a model key" in capsys.readouterr().err
    # A model config that does not fit the weights is refused, naming the checkpoint.
    assert main([*argv, "--quiet", "--set", "model.net.widths.hidden=7"]) == 2
    assert "model.ckpt" in capsys.readouterr().err


def test_scaffold_inference_needs_no_checkpoint(tmp_path: Path, infer_sequence: Path) -> None:
    """`vimd-infer --model scaffold`: GA x scaffold differs from GA and needs no weights."""
    seq = infer_sequence
    assert main(["--input", str(seq), "--model", "scaffold", "--out", str(tmp_path / "s")]) == 0
    ga = vimd.predict(seq, None, tmp_path / "ga", model="ga", progress=False, previews=False)
    for f in ga:
        d_ga = np.load(f.depth_npy)
        d_sc = np.load(tmp_path / "s" / "depth_npy" / Path(f.depth_npy).name)
        assert d_sc.shape == d_ga.shape and np.isfinite(d_sc).all()
        assert np.abs(d_sc - d_ga).mean() > 1e-3  # the scaffold corrects GA locally


def test_onnxruntime_runtime_matches_torch(
    tmp_path: Path, trained_run: Path, infer_sequence: Path
) -> None:
    """``--runtime onnxruntime`` exports the refiner on the fly into the cache folder, feeds
    the session only its inputs, and gives the torch depth and uncertainty within 1e-4
    relative (float32 kernels of the two runtimes differ in summation order, ~1e-5 here);
    a second run reuses the cached graph. One thread for both: the comparison does not depend
    on it, and on a loaded 2-core machine 2-thread torch ran 10x slower (24 s vs 2 s)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _compare_runtimes(infer_sequence, trained_run, tmp_path)
    finally:
        torch.set_num_threads(threads)


def _compare_runtimes(seq: Path, trained_run: Path, tmp_path: Path) -> None:
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    common = dict(progress=False, previews=False, device="cpu")
    ref = predict(seq, ckpt, tmp_path / "torch", **common)
    cache = tmp_path / "graphs"
    argv = ["--input", str(seq), "--checkpoint", str(ckpt), "--quiet", "--no-preview"]
    argv += ["--device", "cpu", "--onnx-cache", str(cache)]
    assert main([*argv, "--runtime", "onnxruntime", "--out", str(tmp_path / "ort")]) == 0
    graphs = sorted(cache.glob("refiner-*.onnx"))
    assert len(graphs) == 1 and "-48x64-" in graphs[0].name
    for f in ref:
        got = np.load(tmp_path / "ort" / "depth_npy" / f"{f.name}.npy")
        np.testing.assert_allclose(got, np.load(f.depth_npy), rtol=1e-4, atol=0)
        unc = np.load(tmp_path / "ort" / "uncertainty" / f"{f.name}.npy")
        np.testing.assert_allclose(unc, np.load(f.uncertainty_npy), rtol=1e-4, atol=1e-6)
    stamp = graphs[0].stat().st_mtime_ns
    frames = predict(
        seq, ckpt, tmp_path / "ort2", runtime="onnxruntime", onnx_cache=cache, **common
    )
    assert len(frames) == len(ref) and graphs[0].stat().st_mtime_ns == stamp
    if importlib.util.find_spec("openvino") is not None:
        # OpenVINO runs the same cached graph (one file per weights and size, any engine).
        assert main([*argv, "--runtime", "openvino", "--out", str(tmp_path / "ov")]) == 0
        assert sorted(cache.glob("refiner-*.onnx")) == graphs
        for f in ref:
            got = np.load(tmp_path / "ov" / "depth_npy" / f"{f.name}.npy")
            np.testing.assert_allclose(got, np.load(f.depth_npy), rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="none to export"):
        predict(seq, None, tmp_path / "ga", model="ga", runtime="onnxruntime", **common)
    # int8: the cached fp32 graph quantized, calibrated on frames of the input itself.
    argv_int8 = [*argv, "--runtime", "onnxruntime-int8", "--calibration-frames", "2"]
    assert main([*argv_int8, "--out", str(tmp_path / "int8")]) == 0
    assert len(sorted(cache.glob("refiner-*.int8-*.onnx"))) == 1
    rel = [
        np.abs(
            np.load(tmp_path / "int8" / "depth_npy" / f"{f.name}.npy") / np.load(f.depth_npy) - 1
        )
        for f in ref
    ]
    assert 0 < float(np.mean(rel)) < 0.03, float(np.mean(rel))
    with pytest.raises(ValueError, match="runtime 'tensorrt'"):
        predict(seq, ckpt, tmp_path / "x", runtime="tensorrt", **common)


def _pose_sensitive_checkpoint(trained_run: Path, path: Path) -> Path:
    """The trained run's checkpoint with a seeded random output layer of the GRU's depth head:
    after two training steps it is still ~0 (ds = 1), so any reference would give the same
    depth and a comparison of reference choices could not fail."""
    ckpt = torch.load(trained_run / "checkpoints" / "last.ckpt", weights_only=True)
    gen = torch.Generator().manual_seed(0)
    for key in ("net.update.head.out.weight", "net.update.head.out.bias"):
        w = ckpt["state_dict"][key]
        ckpt["state_dict"][key] = 0.5 * torch.randn(w.shape, generator=gen, dtype=w.dtype)
    ckpt[CHECKSUM_KEY] = state_dict_checksum(ckpt["state_dict"])  # a deliberate edit
    torch.save(ckpt, path)
    return path


def test_streaming_equals_the_batched_pipeline_with_past_references(
    tmp_path: Path, trained_run: Path, infer_sequence: Path
) -> None:
    """``vimd-infer --streaming`` (every frame encoded once, references = the two most recent
    past frames) gives, from the third frame on, the depth of the batched pipeline
    (``DepthModule.forward_batch``) fed the same two past frames as references, within the
    float rounding of its BatchNorm-folded copy (1e-6 relative); the batched default (one
    past, one future reference) differs 100x more, so the comparison sees which references
    were used."""
    from vimd.data.dataset import MultiViewDataset
    from vimd.data.sample import collate_samples
    from vimd.preparation.indexers import index_void_sequence
    from vimd.workflow.runs.model_loader import load_model

    seq = infer_sequence
    ckpt = _pose_sensitive_checkpoint(trained_run, tmp_path / "sensitive.ckpt")
    argv = ["--input", str(seq), "--checkpoint", str(ckpt), "--out", str(tmp_path / "stream")]
    argv += ["--streaming", "--min-baseline", "0", "--quiet", "--no-preview", "--device", "cpu"]
    assert main(argv) == 0
    batched = predict(seq, ckpt, tmp_path / "batched", progress=False, previews=False, device="cpu")
    names = [f.name for f in batched]
    assert sorted(p.stem for p in (tmp_path / "stream" / "depth_npy").glob("*.npy")) == sorted(
        names
    )

    module, _ = load_model(ckpt)
    past = MultiViewDataset(
        index_void_sequence(seq),
        dataset="past",
        references=(-1, -2),
        min_translation=0.0,
        targets="all",
        reference_fallback=False,
    )
    assert len(past) == len(names) - 2  # the first two frames have no two past frames
    worst, default_gap = 0.0, []
    with torch.no_grad():
        for i in range(len(past)):
            batch = collate_samples([past[i]])
            want = (1.0 / module.forward_batch(batch).prediction.final_inv_depth)[0, 0].numpy()
            name = Path(batch["meta"]["image_path"][0]).stem
            got = np.load(tmp_path / "stream" / "depth_npy" / f"{name}.npy")
            worst = max(worst, float(np.abs(got / want - 1).max()))
            default = np.load(tmp_path / "batched" / "depth_npy" / f"{name}.npy")
            default_gap.append(float(np.abs(default / want - 1).mean()))
    # Measured: 3e-7 (float rounding of the folded BatchNorm) against a median 3.5e-5 for
    # the default's other references: the bar sits 10x below the gap and 3x above the noise.
    assert worst < 1e-6
    assert np.median(default_gap) > 1e-5
    with pytest.raises(ValueError, match="streaming needs the vimd refiner"):
        predict(seq, None, tmp_path / "ga", model="ga", streaming=True, progress=False)


def test_checkpoints_naming_moved_modules_still_load(
    tmp_path: Path, trained_run: Path, infer_sequence: Path
) -> None:
    """A checkpoint written before the modules moved (its stored config names
    ``vimd.lightning.DepthModule``, ``vimd.alignment.SparseAligner``) loads, with the moved
    classes renamed, and predicts the same depth as the checkpoint itself."""
    from vimd.workflow.runs.checkpoint_config import RUN_CONFIG_KEY

    src = trained_run / "checkpoints" / "last.ckpt"
    ckpt = torch.load(src, weights_only=True)
    model = ckpt[RUN_CONFIG_KEY]["config"]["model"]
    assert model["_target_"] == "vimd.models.depth_module.DepthModule"
    assert model["aligner"]["_target_"] == "vimd.ops.alignment.SparseAligner"
    model["_target_"] = "vimd.lightning.DepthModule"
    model["aligner"]["_target_"] = "vimd.alignment.SparseAligner"
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    common = dict(progress=False, previews=False, device="cpu")
    want = predict(infer_sequence, src, tmp_path / "new", **common)
    got = predict(infer_sequence, old, tmp_path / "old", **common)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(np.load(a.depth_npy), np.load(b.depth_npy))


def test_sequence_index_reads_ground_truth_only_when_asked(infer_sequence: Path) -> None:
    """A sequence folder's frames carry its ``ground_truth/`` (evaluation over a folder);
    vimd-infer's index (``ground_truth=False``) carries none, nor do its samples."""
    from vimd.preparation.indexers import index_void_sequence

    seq = infer_sequence
    frames = index_void_sequence(seq)[seq.name]
    assert [Path(f.gt_path).name for f in frames] == [Path(f.image_path).name for f in frames]
    assert all(Path(f.gt_path).parent.name == "ground_truth" for f in frames)
    assert all(f.gt_path is None for f in index_void_sequence(seq, ground_truth=False)[seq.name])
    sample = MultiViewDataset(
        index_void_sequence(seq, ground_truth=False),
        dataset="infer",
        min_translation=0.0,
        targets="all",
    )[0]
    assert "gt_depth" not in sample and "gt_valid" not in sample
