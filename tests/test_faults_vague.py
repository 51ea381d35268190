"""Faults of issue 31 whose message was right but buried ("vague"): each now one line naming
the file, or a warning and a result where the input is valid.

* random bytes as a weights file: corrupt, never "load it with allow_pickle";
* a damaged cached ONNX graph of the refiner: one warning naming it, rebuilt, the run goes on;
* ``vimd-vio`` on a static sequence with ground truth: "no motion: ATE undefined", outputs and
  summary written;
* ``vimd-vio`` on a damaged bag: one ``vimd-vio: error:`` line naming the file, exit 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vimd.models.weights import load_weights_file
from vimd.synthetic.imu import simulate_imu
from vimd.synthetic.writers.bag import write_bag
from vimd.synthetic.writers.void import write_void

PICKLE_ADVICE = "allow_pickle"


def _vimd_vio(*args: str) -> subprocess.CompletedProcess[str]:
    """``vimd-vio ARGS`` as a user runs it (a child process; this checkout's ``vimd``)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "vimd.vio.cli", *args, "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


# ---------------------------------------------------------------------------------------------
# Weights files
# ---------------------------------------------------------------------------------------------


def test_random_bytes_are_a_corrupt_weights_file_not_one_to_unpickle(tmp_path: Path) -> None:
    what = "DPT-Hybrid weights (model.backbone.weights_path)"
    rng = np.random.default_rng(0)
    noise = tmp_path / "dpt_hybrid.pt"
    noise.write_bytes(rng.bytes(4096))
    with pytest.raises(RuntimeError) as err:
        load_weights_file(noise, what)
    msg = str(err.value)
    assert "dpt_hybrid.pt" in msg and "model.backbone.weights_path" in msg
    assert "neither a torch archive" in msg and "nor a safetensors file" in msg
    assert PICKLE_ADVICE not in msg and "unpickle" not in msg and "\n" not in msg
    # The same bytes named .safetensors: not a valid safetensors file (was safetensors' own
    # exception, naming no file).
    fake = tmp_path / "dpt_hybrid.safetensors"
    fake.write_bytes(noise.read_bytes())
    with pytest.raises(RuntimeError, match=r"dpt_hybrid\.safetensors.*not a valid safetensors"):
        load_weights_file(fake, what)


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_a_real_archive_with_objects_still_suggests_allow_pickle(
    tmp_path: Path, zip_format: bool
) -> None:
    """A valid torch file holding more than tensors (an old checkpoint's pickled hparams)
    keeps its message: this one may be unpickled if the user trusts it."""
    path = tmp_path / "old.pt"
    obj = {"w": torch.ones(2), "hparams": argparse.Namespace(lr=1e-3)}
    torch.save(obj, path, _use_new_zipfile_serialization=zip_format)
    with pytest.raises(RuntimeError) as err:
        load_weights_file(path, "SML checkpoint")
    msg = str(err.value)
    assert "old.pt" in msg and "holds objects other than tensors" in msg
    assert "allow_pickle=true" in msg
    # ...and the file is intact: the trusted load reads it.
    assert load_weights_file(path, allow_pickle=True)["hparams"].lr == 1e-3


def test_a_cut_legacy_archive_is_truncated(tmp_path: Path) -> None:
    good = tmp_path / "good.pt"
    torch.save({"w": torch.ones(64, 64)}, good, _use_new_zipfile_serialization=False)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(RuntimeError, match=r"cut\.pt.*torch archive that is truncated") as err:
        load_weights_file(cut)
    assert PICKLE_ADVICE not in str(err.value)


# ---------------------------------------------------------------------------------------------
# The refiner's ONNX graph cache (vimd-infer --runtime onnxruntime, eval.runtime=onnxruntime)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["half", "empty"])
def test_a_damaged_cached_graph_is_rebuilt_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    """Two runs share a cache; between them the graph file is cut (a full disk, a killed
    copy). The second run warns once naming the file, exports the graph again and gives the
    first run's depth (it was a 46-line onnxruntime traceback)."""
    pytest.importorskip("onnxruntime")
    from vimd.models.refiner import VIMDRefiner
    from vimd.workflow.export.onnx_graph import example_inputs, input_names
    from vimd.workflow.export.runtimes import OnnxRefiner

    torch.manual_seed(0)
    net = VIMDRefiner(working_hw=(32, 48), iterations=2).eval()
    names = input_names(net)
    x = dict(zip(names, example_inputs(1, 48, 64, 2, seed=3, names=names), strict=True))
    cache = tmp_path / "cache"
    with torch.no_grad():
        first = OnnxRefiner(net, cache, threads=1)(**x, iters=2).final_inv_depth
    (graph,) = cache.glob("refiner-*.onnx")
    size = graph.stat().st_size
    graph.write_bytes(graph.read_bytes()[: size // 2] if damage == "half" else b"")

    caplog.set_level(logging.WARNING, logger="vimd.workflow.export.runtimes")
    with torch.no_grad():
        second = OnnxRefiner(net, cache, threads=1)(**x, iters=2).final_inv_depth
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, warnings
    assert str(graph) in warnings[0] and "damaged" in warnings[0] and "again" in warnings[0]
    assert graph.stat().st_size == size, "the graph was exported again, whole"
    torch.testing.assert_close(second, first, rtol=0, atol=0)
    assert sorted(cache.iterdir()) == [graph], "no temporary file is left behind"
    # The rebuilt graph is intact: a third run reuses it without a word.
    caplog.clear()
    stamp = graph.stat().st_mtime_ns
    with torch.no_grad():
        OnnxRefiner(net, cache, threads=1)(**x, iters=2)
    assert not caplog.records and graph.stat().st_mtime_ns == stamp


# ---------------------------------------------------------------------------------------------
# vimd-vio
# ---------------------------------------------------------------------------------------------


def _static_copy(seq: Path, dst: Path) -> Path:
    """``seq`` with the camera at rest at its first pose: every frame (image, depths, poses)
    the first one, and the IMU of a device at rest there (gravity only, noise-free)."""
    shutil.copytree(seq, dst)
    images = sorted((dst / "image").glob("*.png"))
    times = np.array([float(p.stem) for p in images])
    T0 = np.loadtxt(dst / "absolute_pose_gt" / f"{images[0].stem}.txt")
    for sub in ("image", "ground_truth", "sparse_depth", "validity_map", "relative_depth"):
        files = sorted((dst / sub).iterdir())
        for f in files[1:]:
            shutil.copy(files[0], f)
    for sub in ("absolute_pose_gt", "absolute_pose"):
        for p in images:
            np.savetxt(dst / sub / f"{p.stem}.txt", T0)
    # T_cam_imu is the identity in the written sequence: the IMU pose is the camera's.
    imu = simulate_imu(times, np.tile(T0, (len(times), 1, 1)), noise=None)
    header = [x for x in (dst / "imu.txt").read_text().splitlines() if x.startswith("#")]
    rows = np.column_stack([imu.timestamps, imu.gyro, imu.accel])
    body = "\n".join(" ".join(f"{v:.9f}" for v in r) for r in rows)
    (dst / "imu.txt").write_text("\n".join(header) + "\n" + body + "\n")
    return dst


def test_vio_on_a_static_sequence_reports_no_motion_and_writes_the_outputs(
    tmp_path: Path,
) -> None:
    root = write_void(
        tmp_path / "void_release",
        seed=1,
        n_train_sequences=0,
        n_test_sequences=1,
        n_frames=20,
        height=120,
        width=160,
    )
    seq = _static_copy(root / "void_150" / "data" / "synth_test_000", tmp_path / "at_rest")
    out = tmp_path / "out"
    res = _vimd_vio(str(seq), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "Degenerate" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("WARNING"), res.stderr
    assert str(seq) in lines[0] and "no motion: ATE undefined" in lines[0]
    assert "no motion: ATE undefined" in res.stdout and "RPE" in res.stdout
    summary = json.loads((out / "vio_summary.json").read_text())
    tr = summary["trajectory"]
    assert tr["ate_rmse_m_se3"] is None and tr["ate_rmse_m_sim3"] is None
    assert tr["ate_undefined"].startswith("no motion") and tr["path_length_m"] == 0.0
    assert tr["evaluated_frames"] == 20 and tr["rpe_trans_m"] < 1e-6  # RPE needs no alignment
    names = sorted(p.stem for p in (seq / "image").glob("*.png"))
    assert sorted(p.stem for p in (out / "absolute_pose").glob("*.txt")) == names
    assert len(list((out / "sparse_depth").glob("*.png"))) == len(names)
    assert np.loadtxt(out / "trajectory.txt").shape == (len(names), 8)


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 54x96: the AR Table aspect ratio, so the default calibration scales without a warning.
    bag, _ = write_bag(
        tmp_path_factory.mktemp("bag") / "table1.bag", seed=0, n_frames=12, height=54, width=96
    )
    return bag


def _vio_error_line(res: subprocess.CompletedProcess[str], bag: Path) -> str:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vimd-vio: error: "), res.stderr
    assert str(bag) in lines[0]
    return lines[0]


def test_vio_on_a_truncated_bag_is_one_line(small_bag: Path, tmp_path: Path) -> None:
    bag = tmp_path / "table1.bag"
    data = small_bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    line = _vio_error_line(_vimd_vio(str(bag), "--out", str(tmp_path / "out")), bag)
    assert "cannot read the bag" in line and "truncated or damaged" in line
    assert not (tmp_path / "out").exists()


def test_vio_on_a_bag_with_a_damaged_chunk_is_one_line(small_bag: Path, tmp_path: Path) -> None:
    """The index reads fine but points into overwritten bytes: rosbags failed mid-stream
    (``ReaderError: Got only ... bytes``, a 24-line traceback)."""
    bag = tmp_path / "table1.bag"
    data = bytearray(small_bag.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 2000] = b"\xff" * 2000
    bag.write_bytes(bytes(data))
    line = _vio_error_line(_vimd_vio(str(bag), "--out", str(tmp_path / "out")), bag)
    assert "cannot read the bag" in line and "truncated or damaged" in line


def test_ar_table_extraction_of_a_damaged_bag_is_one_line(small_bag: Path, tmp_path: Path) -> None:
    """``vimd-prepare ar_table`` read the window's messages past the wrapper that names the bag
    (rosbags' ``ReaderError`` traceback); now the same one line as ``vimd-vio``."""
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(small_bag.with_name("table1_groundtruth.txt"), root)
    bag = root / "table1.bag"
    data = bytearray(small_bag.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 2000] = b"\xff" * 2000
    bag.write_bytes(bytes(data))
    cmd = ["ar_table", "--root", str(root), "--cache-root", str(tmp_path / "cache")]
    res = subprocess.run(
        [sys.executable, "-c", "import sys; from vimd.workflow.prepare_cli import main; "
         "sys.exit(main(sys.argv[1:]))", *cmd, "--sequences", "table1"],
        capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    errors = [line for line in res.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("vimd-prepare ar_table: error: "), res.stderr
    assert str(bag) in errors[0] and "truncated or damaged" in errors[0]


def test_a_plain_pickle_is_named_for_what_it_is(tmp_path: Path) -> None:
    """``pickle.dump`` output is no torch.save file: torch.load fails on it even with
    allow_pickle ("Invalid magic number"), so that advice would be wrong too."""
    path = tmp_path / "dumped.pt"
    with path.open("wb") as fh:
        pickle.dump({"model": {"w": torch.ones(2)}, "optimizer": argparse.Namespace()}, fh)
    with pytest.raises(RuntimeError) as err:
        load_weights_file(path, "SML checkpoint (model.net.checkpoint)")
    msg = str(err.value)
    assert "dumped.pt" in msg and "plain pickle" in msg and "re-save" in msg
    assert "allow_pickle=true" not in msg
    with pytest.raises(RuntimeError, match="plain pickle"):
        load_weights_file(path, allow_pickle=True)
