"""DDP on 2 CPU processes (gloo) gives the same test metrics as one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.workflow import methods

REPO = Path(__file__).resolve().parents[1]


def _eval(run_dir: Path, overrides: list[str]) -> tuple[dict, str]:
    env = dict(os.environ, WANDB_MODE="offline", HYDRA_FULL_ERROR="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "eval.py", *overrides, f"hydra.run.dir={run_dir}"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-4000:]
    return json.loads((run_dir / "metrics.json").read_text()), res.stdout + res.stderr


@pytest.mark.slow
def test_ddp_two_cpu_processes_match_one(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> None:
    base = [
        *(o for o in tiny_overrides if not o.startswith("trainer.limit_test_batches")),
        "model=ga",
        "trainer.limit_test_batches=null",  # every test image exactly once in both runs
        f"paths.log_dir={tmp_path_factory.mktemp('logs')}",
    ]
    out = tmp_path_factory.mktemp("ddp")
    single, _ = _eval(out / "single", [*base, "trainer.devices=1"])
    ddp, log = _eval(out / "ddp", [*base, "trainer.devices=2", "trainer.strategy=ddp"])
    assert "distributed_backend=gloo" in log and "Starting with 2 processes" in log
    assert methods(ddp) == methods(single) and methods(single) - {"scaffold"} == {"ga"}
    n = single["ga"]["0"]["n_images"]
    # 12 test frames split evenly over 2 ranks: no sample is duplicated by the sampler.
    assert n % 2 == 0 and ddp["ga"]["0"]["n_images"] == n
    for m in methods(single):
        for k, v in single[m]["0"].items():
            assert ddp[m]["0"][k] == pytest.approx(v, rel=1e-5), (m, k)
