"""Faults of the inputs of the commands (issue 31): frame order, numeric flags, sweeps.

* Unpadded frame names (``0.png ... 20.png``) are ordered by number, not as strings, by every
  reader that orders frames by file name, so the references are the same frames as with
  padded names.
* ``vimd-infer`` and ``vimd-export`` refuse a numeric flag out of its range in one argparse
  line (exit 2) naming the flag and the value: nothing runs as another value.
* ``vimd-report`` visits each run once through symlinks (loops included) and leaves a run with
  a non-finite metric out of everything a table says it left it out of.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vimd.data.dataset import MultiViewDataset
from vimd.data.io import frame_order_key, write_depth_png, write_rgb
from vimd.data.tartanair import trajectory_frames
from vimd.data.void import index_void
from vimd.preparation.indexers import index_void_sequence
from vimd.workflow.export.cli import main as export_main
from vimd.workflow.inference import main as infer_main

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
N_FRAMES = 21
STEP_M = 0.2  # camera motion per frame, above the 0.10 m reference filter


def _run(command: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``command`` run as a user runs it: the console script, this checkout's ``vimd``."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [str(BIN / command), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def _assert_one_line_refusal(res: subprocess.CompletedProcess[str], message: str) -> None:
    """Exit 2, no traceback, and argparse's usage then ``message`` as the one error line."""
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr[-2000:]
    assert res.stderr.splitlines()[-1] == message, res.stderr
    assert [line for line in res.stderr.splitlines() if "error" in line] == [message]


# ---------------------------------------------------------------------------------------------
# Silent 3: frames ordered by number
# ---------------------------------------------------------------------------------------------


def _names(padded: bool) -> list[str]:
    return [f"{i:02d}" if padded else str(i) for i in range(N_FRAMES)]


def _write_void_sequence(seq: Path, names: list[str]) -> None:
    """A VOID-like sequence whose frame ``i`` (named ``names[i]``) sits at x = i * STEP_M."""
    rng = np.random.default_rng(0)
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    seq.mkdir(parents=True)
    np.savetxt(seq / "K.txt", K)
    for i, name in enumerate(names):
        write_rgb(seq / "image" / f"{name}.png", rng.random((12, 16, 3)))
        sparse = np.zeros((12, 16))
        sparse[::3, ::3] = 2.0
        write_depth_png(seq / "sparse_depth" / f"{name}.png", sparse, "png256")
        write_depth_png(seq / "validity_map" / f"{name}.png", (sparse > 0) * 1.0, "png256")
        write_depth_png(seq / "ground_truth" / f"{name}.png", np.full((12, 16), 2.0), "png256")
        pose = np.eye(4)
        pose[0, 3] = i * STEP_M
        (seq / "absolute_pose").mkdir(exist_ok=True)
        np.savetxt(seq / "absolute_pose" / f"{name}.txt", pose)


def _references(sequences: dict) -> dict[int, list[int]]:  # type: ignore[type-arg]
    """``{target frame number: [reference frame numbers]}`` of the evaluation pairing."""
    ds = MultiViewDataset(sequences, dataset="t", targets="all", min_translation=0.1)
    return {int(t.timestamp): [int(r.timestamp) for r in refs] for t, refs in ds.items}


def test_frame_order_key_sorts_by_number() -> None:
    names = ["10", "2", "1552097915.5257", "0", "1"]
    assert sorted(names, key=frame_order_key) == ["0", "1", "2", "10", "1552097915.5257"]
    tartan = ["000010_left", "2_left", "000001_left"]
    assert sorted(tartan, key=frame_order_key) == ["000001_left", "2_left", "000010_left"]
    assert sorted(["frame_10", "frame_9"], key=frame_order_key) == ["frame_9", "frame_10"]


@pytest.mark.parametrize("padded", [True, False])
def test_sequence_folder_orders_unpadded_frames_by_number(tmp_path: Path, padded: bool) -> None:
    """The vimd-infer folder indexer: frame 2's past reference is frame 1 (as strings the
    unpadded names sort 0, 1, 10, ..., 19, 2 and it became frame 19)."""
    seq = tmp_path / "seq"
    _write_void_sequence(seq, _names(padded))
    frames = index_void_sequence(seq)["seq"]
    assert [int(f.timestamp) for f in frames] == list(range(N_FRAMES))
    refs = _references({"seq": frames})
    assert refs[2] == [1, 3] and refs[10] == [9, 11] and refs[19] == [18, 20]
    assert refs == {i: [i - 1, i + 1] for i in range(1, N_FRAMES - 1)} | {0: [1, 2], 20: [19, 18]}


@pytest.mark.parametrize("padded", [True, False])
def test_void_release_orders_unpadded_frames_by_number(tmp_path: Path, padded: bool) -> None:
    """The VOID release layout, its image list written in string order (as `ls` writes it)."""
    density = tmp_path / "void_release" / "void_150"
    _write_void_sequence(density / "data" / "seq", _names(padded))
    listed = sorted(f"data/seq/image/{n}.png" for n in _names(padded))
    (density / "test_image.txt").write_text("\n".join(listed) + "\n")
    frames = index_void(tmp_path / "void_release", 150, "test")["seq"]
    assert [int(f.timestamp) for f in frames] == list(range(N_FRAMES))
    assert _references({"seq": frames})[2] == [1, 3]


def test_tartanair_orders_unpadded_frames_by_number(tmp_path: Path) -> None:
    traj = tmp_path / "P000"
    for i in range(12):
        (traj / "image_left").mkdir(parents=True, exist_ok=True)
        (traj / "depth_left").mkdir(exist_ok=True)
        (traj / "image_left" / f"{i}_left.png").write_bytes(b"")
        np.save(traj / "depth_left" / f"{i}_left_depth.npy", np.ones((2, 2), np.float32))
    images, depths = trajectory_frames(traj)
    assert [p.name for p in images] == [f"{i}_left.png" for i in range(12)]
    assert [p.name for p in depths] == [f"{i}_left_depth.npy" for i in range(12)]


# ---------------------------------------------------------------------------------------------
# Silent 4 and vague: numeric flags out of range
# ---------------------------------------------------------------------------------------------

# (command, flag, value, the reason argparse gives); the first of each command runs as a user
# runs it (a subprocess of the console script), the others through the same `main`.
REFUSALS = [
    ("vimd-infer", "--stream-cache", "0", "0 is not a whole number >= 1"),
    ("vimd-infer", "--min-baseline", "-1", "-1 is not a finite number >= 0"),
    ("vimd-export", "--height", "0", "0 is not a whole number >= 1"),
]
MORE_REFUSALS = [
    ("vimd-infer", "--stream-cache", "-3", "-3 is not a whole number >= 1"),
    ("vimd-infer", "--min-baseline", "nan", "nan is not a finite number >= 0"),
    ("vimd-infer", "--batch-size", "0", "0 is not a whole number >= 1"),
    ("vimd-infer", "--calibration-frames", "0", "0 is not a whole number >= 1"),
    ("vimd-infer", "--height", "0", "0 is not a whole number >= 1"),
    ("vimd-infer", "--width", "-8", "-8 is not a whole number >= 1"),
    ("vimd-infer", "--iters", "-1", "-1 is not a whole number >= 0"),
    ("vimd-infer", "--iters", "2.5", "'2.5' is not a whole number"),
    ("vimd-export", "--width", "0", "0 is not a whole number >= 1"),
    ("vimd-export", "--batch", "0", "0 is not a whole number >= 1"),
    ("vimd-export", "--refs", "0", "0 is not a whole number >= 1"),
    ("vimd-export", "--iters", "-2", "-2 is not a whole number >= 0"),
]


def _required_args(command: str, tmp_path: Path) -> list[str]:
    """The command's other arguments: a real input for vimd-infer, so only the flag is wrong."""
    if command == "vimd-export":
        return ["--checkpoint", str(tmp_path / "run.ckpt"), "--out", str(tmp_path / "out")]
    seq = tmp_path / "seq"
    _write_void_sequence(seq, _names(padded=False)[:3])
    return ["--input", str(seq), "--model", "ga", "--out", str(tmp_path / "out"), "--streaming"]


@pytest.mark.parametrize(("command", "flag", "value", "why"), REFUSALS)
def test_numeric_flags_out_of_range_are_refused(
    tmp_path: Path, command: str, flag: str, value: str, why: str
) -> None:
    """Refused before anything runs (no output; not run as another value): ``--stream-cache 0``
    ran as 1, ``--min-baseline -1`` was accepted, ``--height 0`` was a ZeroDivisionError deep
    in the export (74 lines)."""
    res = _run(command, *_required_args(command, tmp_path), flag, value, cwd=tmp_path)
    _assert_one_line_refusal(res, f"{command}: error: argument {flag}: {why}")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("command", "flag", "value", "why"), MORE_REFUSALS)
def test_every_numeric_flag_has_its_range(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
    flag: str,
    value: str,
    why: str,
) -> None:
    main = {"vimd-infer": infer_main, "vimd-export": export_main}[command]
    with pytest.raises(SystemExit) as exit_info:
        main([*_required_args(command, tmp_path), flag, value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == f"{command}: error: argument {flag}: {why}"
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_infer_accepts_the_edges_of_the_ranges(tmp_path: Path) -> None:
    """``--stream-cache 1`` and ``--min-baseline 0`` pass the checks: the run goes on and
    fails on the missing input, not on a flag."""
    missing = tmp_path / "missing"
    args = ["--input", str(missing), "--model", "ga", "--out", str(tmp_path / "out")]
    res = _run("vimd-infer", *args, "--stream-cache", "1", "--min-baseline", "0", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert "argument" not in res.stderr and str(missing) in res.stderr


# ---------------------------------------------------------------------------------------------
# Silent 5: vimd-report through symlinks, and NaN runs
# ---------------------------------------------------------------------------------------------

ENTRY = {"mae": 1.0, "rmse": 2.0, "absrel": 0.1, "imae": 3.0, "irmse": 4.0, "iabsrel": 0.1}


def _write_run(run: Path, ablation: str, vimd: dict[str, float]) -> Path:
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(f"- ablation={ablation}\n- seed={run.name}\n")
    metrics = {"ga": {"0": ENTRY}, "vimd": {"0": vimd, "50": vimd}}
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


def test_report_visits_each_run_once_through_symlinks(tmp_path: Path) -> None:
    """A link loop inside the sweep and a second link to a run add no run; a link to a run
    kept elsewhere adds that run once."""
    sweep = tmp_path / "sweep"
    _write_run(sweep / "0", "a", ENTRY)
    _write_run(sweep / "1", "a", ENTRY)
    outside = _write_run(tmp_path / "kept_elsewhere" / "2", "a", ENTRY)
    (sweep / "0" / "loop").symlink_to("..")  # sweep/0/loop -> sweep
    (sweep / "1" / "loop").symlink_to(sweep / "1")  # a folder that is itself
    (sweep / "again").symlink_to("0")
    (sweep / "linked").symlink_to(outside)
    res = _run("vimd-report", str(sweep), "--out", str(tmp_path / "report"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = (tmp_path / "report" / "runs.csv").read_text().splitlines()[1:]
    assert sorted({row.split(",")[0] for row in rows}) == [
        str(sweep / "0"),
        str(sweep / "1"),
        str(sweep / "linked"),
    ]
    table = (tmp_path / "report" / "table_ablation.md").read_text()
    assert "| a | Ours |" in table and table.rstrip().endswith("| 3 |")


def test_report_leaves_nan_runs_out_of_what_it_says(tmp_path: Path) -> None:
    """A run with one NaN metric is left out of every mean of its row (its MAE of 5 was
    averaged in, "3.00 ± 2.83", under "1 of 2 (NaN dropped)"); a row or column whose runs
    are all NaN is not written as a row of dashes."""
    sweep = tmp_path / "sweep"
    _write_run(sweep / "0", "a", ENTRY)
    _write_run(sweep / "1", "a", dict(ENTRY, mae=5.0, rmse=float("nan")))
    _write_run(sweep / "2", "b", {k: float("nan") for k in ENTRY})
    res = _run("vimd-report", str(sweep), "--out", str(tmp_path / "report"), cwd=tmp_path)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    ablation = (tmp_path / "report" / "table_ablation.md").read_text().splitlines()
    row_a = next(line for line in ablation if line.startswith("| a | Ours |"))
    cells = [c.strip() for c in row_a.strip("|").split("|")]
    assert cells[3:7] == ["2.00", "1.00", "4.00", "3.00"], row_a  # RMSE MAE iRMSE iMAE of run 0
    assert cells[-1] == "1 of 2 (NaN dropped)"
    assert not any(line.startswith("| b |") for line in ablation), ablation
    reduction = (tmp_path / "report" / "table_reduction.csv").read_text()
    header, *rows = reduction.splitlines()
    assert "Ours (b)" not in header and "nan" not in reduction.lower()
    assert [r.split(",")[0] for r in rows] == ["0", "50"]
    assert "MAE Ours (a)" in header
    mae_a = header.split(",").index("MAE Ours (a)")
    assert [r.split(",")[mae_a] for r in rows] == ["1.00", "1.00"]
    for said in (
        f"run {sweep / '1'} has non-finite (NaN/inf) metrics, not averaged",
        "b vimd: no run with finite metrics, row left out",
        "Ours (b): no run with finite metrics, column left out",
    ):
        assert said in res.stderr, (said, res.stderr)
