"""docker/run.sh builds the command a user runs (DRY_RUN=1 prints it): every writable mount is a
host folder of the caller's, the container runs as the caller's uid, and the synthetic world
and numba's cache go to the mounted /cache (under --user with another uid, the image's /cache,
owned by uid 1000, was not writable)."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _dry_run(tmp_path: Path, *args: str) -> list[str]:
    env = dict(
        os.environ,
        DRY_RUN="1",
        GPUS="",
        VIMD_DATA_DIR=str(tmp_path / "data"),
        VIMD_WEIGHTS_DIR=str(tmp_path / "weights"),
        VIMD_LOG_DIR=str(tmp_path / "logs"),
        VIMD_CACHE_DIR=str(tmp_path / "cache"),
        WANDB_PROJECT="p",
    )
    res = subprocess.run(
        ["bash", str(REPO / "docker" / "run.sh"), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=30,
    )
    assert res.returncode == 0, res.stderr
    return shlex.split(res.stdout)


def test_run_sh_mounts_a_writable_cache_for_any_uid(tmp_path: Path) -> None:
    cmd = _dry_run(tmp_path, "train.py", "experiment=paper_void150")
    assert cmd[:2] == ["docker", "run"] and cmd[-2:] == ["train.py", "experiment=paper_void150"]
    assert cmd[cmd.index("--user") + 1] == f"{os.getuid()}:{os.getgid()}"
    mounts = [cmd[i + 1] for i, a in enumerate(cmd) if a == "-v"]
    assert f"{tmp_path / 'cache'}:/cache" in mounts
    assert f"{tmp_path / 'logs'}:/logs" in mounts
    assert f"{tmp_path / 'data'}:/data:ro" in mounts
    env = {cmd[i + 1].split("=", 1)[0]: cmd[i + 1] for i, a in enumerate(cmd) if a == "-e"}
    assert env["VIMD_CACHE_DIR"] == "VIMD_CACHE_DIR=/cache"
    assert env["NUMBA_CACHE_DIR"] == "NUMBA_CACHE_DIR=/cache/numba"
    assert "WANDB_PROJECT" in env  # passed through by name, value not printed
    # The mounted host folders exist and belong to the caller.
    for name in ("cache", "logs", "weights"):
        assert (tmp_path / name).is_dir() and (tmp_path / name).stat().st_uid == os.getuid()
    assert "--gpus" not in cmd  # GPUS="" runs on the CPU
    assert _dry_run(tmp_path)[-1] == "train.py"  # the default command: the demo


def test_image_and_compose_give_any_uid_a_writable_cache() -> None:
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert "chmod 1777 /logs /cache" in dockerfile
    assert "NUMBA_CACHE_DIR=/cache/numba" in dockerfile
    compose = (REPO / "docker" / "compose.yaml").read_text()
    assert ":/cache" in compose and "NUMBA_CACHE_DIR=/cache/numba" in compose
